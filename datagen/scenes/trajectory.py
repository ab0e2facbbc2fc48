"""A sequence's camera path: an arc of world-from-camera poses aimed at the scene's look-at point.

`spherical_direction` is the azimuth / elevation convention of the world frame (z up), which the lights of
`datagen.scenes.appearance` are placed by too.
"""

from __future__ import annotations

import math

import numpy as np

from datagen.scenes.config import SceneConfig, SceneConfigError
from datagen.scenes.record import Scene


def spherical_direction(azimuth: float, elevation: float) -> np.ndarray:
    """The unit vector at `azimuth` about +z from +x and `elevation` above the table plane (radians)."""
    return np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )


def look_at_pose(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-from-camera 4x4 in the OpenCV convention (x right, y down, z forward) looking from eye at target."""
    z = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image because x is right and z forward
    c, s = math.cos(roll), math.sin(roll)
    rotation = np.stack([x, y, z], axis=1) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = eye
    return pose


def camera_trajectory(scene: Scene, config: SceneConfig, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth arc of n_frames world-from-camera poses (n, 4, 4), OpenCV convention, aimed at scene.look_at.

    Azimuth sweeps a random arc; distance, elevation and roll ease (cosine) between two random values each, so they
    vary slowly and stay inside their configured ranges.
    """
    if n_frames < 1:
        raise SceneConfigError(f"n_frames must be >= 1, got {n_frames}")
    azimuth_start = rng.uniform(0.0, 2.0 * math.pi)
    arc = math.radians(rng.uniform(*config.arc_deg)) * (1.0 if rng.random() < 0.5 else -1.0)
    distance = rng.uniform(*config.camera_distance, size=2)
    elevation = np.radians(rng.uniform(*config.elevation_deg, size=2))
    roll = np.radians(rng.uniform(-config.roll_max_deg, config.roll_max_deg, size=2))
    s = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    ease = 0.5 - 0.5 * np.cos(math.pi * s)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        blend = float(ease[i])
        d = distance[0] + (distance[1] - distance[0]) * blend
        el = elevation[0] + (elevation[1] - elevation[0]) * blend
        rl = roll[0] + (roll[1] - roll[0]) * blend
        eye = scene.look_at + d * spherical_direction(azimuth_start + arc * float(s[i]), float(el))
        poses[i] = look_at_pose(eye, scene.look_at, rl)
    return poses
