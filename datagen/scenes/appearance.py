"""Appearance: how a scene looks beyond its geometry, i.e. its lights, exposure and table / room surfaces.

Lights are point lights and shadow-casting spot lights aimed at the look-at point; the exposure (log-uniform)
multiplies every light and the ambient term; the table (top and four sides), floor, walls and ceiling are textured
rectangles, each of table, floor and walls + ceiling with its own texture (an image of `AppearanceConfig.texture_dir`,
mirror-tiled, else a procedural one) and tile size. The object meshes keep their own materials.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from datagen.scenes.config import (
    FLOOR_BELOW_TABLE,
    ROOM_HEIGHT,
    AppearanceConfig,
    Range,
    SceneConfig,
    SceneConfigError,
    texture_files,
)
from datagen.scenes.record import Light, Surface
from datagen.scenes.trajectory import spherical_direction

TEXTURE_SIZE = 128
MAX_IMAGE_TEXTURE_SIDE = 512  # pixels; a user's image is shrunk to this before mirror-tiling (GPU memory, upload time)


def sample_lights(config: SceneConfig, look_at: np.ndarray, rng: np.random.Generator) -> tuple[Light, ...]:
    """The scene's lights; the first `appearance.spot_lights` of them are spot lights aimed at the look-at point."""
    count = int(rng.integers(config.lights_per_scene[0], config.lights_per_scene[1] + 1))
    spots = config.appearance.spot_lights
    n_spots = int(rng.integers(min(spots[0], count), min(spots[1], count) + 1))
    lights = []
    for k in range(count):
        direction = spherical_direction(
            rng.uniform(0.0, 2.0 * math.pi), rng.uniform(math.radians(25), math.radians(75))
        )
        position = look_at + rng.uniform(*config.light_distance) * direction
        color = 1.0 - rng.uniform(0.0, config.light_color_jitter, size=3)
        intensity = float(rng.uniform(*config.light_intensity))
        if k < n_spots:
            cone = float(rng.uniform(*config.appearance.spot_cone_deg))
            lights.append(Light(position, color, intensity, cone_deg=cone, target=np.array(look_at, np.float64)))
        else:
            lights.append(Light(position, color, intensity))
    return tuple(lights)


def sample_exposure(appearance: AppearanceConfig, rng: np.random.Generator) -> float:
    """The scene's exposure, log-uniform in `appearance.exposure`."""
    return float(np.exp(rng.uniform(*np.log(appearance.exposure))))


def _surface_pose(rotation: np.ndarray, centre: tuple[float, float, float]) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = centre
    return pose


def _facing(normal: tuple[float, float, float]) -> np.ndarray:
    """A rotation taking local +z to `normal` (axis-aligned normals only), keeping local y vertical for walls."""
    z = np.asarray(normal, np.float64)
    y = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.5 else np.array([0.0, 1.0, 0.0])
    x = np.cross(y, z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def table_surfaces(size: np.ndarray, appearance: AppearanceConfig, rng: np.random.Generator) -> tuple[Surface, ...]:
    texture, tile = surface_texture(appearance, rng), float(rng.uniform(0.2, 0.8))
    sx, sy, h = float(size[0]), float(size[1]), FLOOR_BELOW_TABLE
    sides = [
        ("table_side_+x", (1, 0, 0), (sx / 2, 0, -h / 2), (sy, h)),
        ("table_side_-x", (-1, 0, 0), (-sx / 2, 0, -h / 2), (sy, h)),
        ("table_side_+y", (0, 1, 0), (0, sy / 2, -h / 2), (sx, h)),
        ("table_side_-y", (0, -1, 0), (0, -sy / 2, -h / 2), (sx, h)),
    ]
    top = Surface("table_top", np.array([sx, sy]), _surface_pose(np.eye(3), (0, 0, 0)), texture, tile)
    return (top,) + tuple(
        Surface(name, np.array(extent), _surface_pose(_facing(n), c), texture, tile) for name, n, c, extent in sides
    )


def room_surfaces(half: float, appearance: AppearanceConfig, rng: np.random.Generator) -> tuple[Surface, ...]:
    floor_z, ceiling_z = -FLOOR_BELOW_TABLE, ROOM_HEIGHT - FLOOR_BELOW_TABLE
    mid_z, height, side = (floor_z + ceiling_z) / 2, ROOM_HEIGHT, 2 * half
    wall_texture, wall_tile = surface_texture(appearance, rng), float(rng.uniform(0.3, 1.5))
    floor = Surface(
        "floor",
        np.array([side, side]),
        _surface_pose(np.eye(3), (0, 0, floor_z)),
        surface_texture(appearance, rng),
        float(rng.uniform(0.3, 1.2)),
    )
    ceiling = Surface(
        "ceiling",
        np.array([side, side]),
        _surface_pose(_facing((0, 0, -1)), (0, 0, ceiling_z)),
        wall_texture,
        wall_tile,
    )
    walls = tuple(
        Surface(f"wall_{name}", np.array([side, height]), _surface_pose(_facing(n), c), wall_texture, wall_tile)
        for name, n, c in [
            ("+x", (-1, 0, 0), (half, 0, mid_z)),
            ("-x", (1, 0, 0), (-half, 0, mid_z)),
            ("+y", (0, -1, 0), (0, half, mid_z)),
            ("-y", (0, 1, 0), (0, -half, mid_z)),
        ]
    )
    return (floor, ceiling) + walls


def surface_texture(appearance: AppearanceConfig, rng: np.random.Generator) -> np.ndarray:
    """A table / room texture: an image of `appearance.texture_dir` (mirror-tiled), else a procedural one."""
    if appearance.texture_dir is None:
        return random_texture(rng, saturation=appearance.texture_saturation)
    files = texture_files(appearance.texture_dir)
    return image_texture(files[int(rng.integers(len(files)))])


def image_texture(path: Path) -> np.ndarray:
    """An image file as a seamless tileable texture (h, w, 3) uint8 RGB: shrunk, then mirrored into a 2 x 2 block."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SceneConfigError(f"texture image {path} cannot be read as an image")
    scale = MAX_IMAGE_TEXTURE_SIDE / 2 / max(image.shape[:2])
    if scale < 1.0:
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    top = np.concatenate([image, image[:, ::-1]], axis=1)
    return np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))


def random_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE, saturation: Range = (0.0, 0.3)) -> np.ndarray:
    """A tileable procedural texture (size, size, 3) uint8 in muted colours, like painted walls, wood or stone.

    Two colours of one hue family (saturation in `saturation`, value 0.25-0.85, the second a little darker) are
    mixed by smooth noise (plaster, stone), warped stripes (wood grain) or a low-contrast checker (tiles), plus grain.
    """
    hue = rng.uniform(0.0, 1.0)
    sat = rng.uniform(*saturation)
    value = rng.uniform(0.25, 0.85)
    base = _hsv_to_rgb(hue, sat, value)
    accent = _hsv_to_rgb(
        (hue + rng.uniform(-0.05, 0.05)) % 1.0, sat * rng.uniform(0.6, 1.2), value * rng.uniform(0.55, 0.9)
    )
    kind = int(rng.integers(3))
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="xy")
    if kind == 0:
        pattern = _smooth_noise(rng, size)
    elif kind == 1:
        periods = int(rng.choice([3, 5, 8, 12]))
        warp = 0.15 * _smooth_noise(rng, size)  # periodic, so the grain still tiles
        along = u if rng.random() < 0.5 else v
        pattern = (0.5 + 0.5 * np.sin(2 * math.pi * (periods * along + warp))) ** 2
    else:
        cells = int(rng.choice([2, 4, 8]))
        pattern = 0.35 * ((np.floor(u * cells) + np.floor(v * cells)) % 2)
    grain = 0.04 * rng.standard_normal((size, size))  # a little texture so no surface is perfectly flat in colour
    image = base + (accent - base) * pattern[..., None] + grain[..., None]
    return (np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)


def _hsv_to_rgb(hue: float, saturation: float, value: float) -> np.ndarray:
    """(3,) RGB in [0, 1] of an HSV colour (hue in turns)."""
    hsv = np.array([[[hue * 180.0, np.clip(saturation, 0, 1) * 255.0, np.clip(value, 0, 1) * 255.0]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _smooth_noise(rng: np.random.Generator, size: int) -> np.ndarray:
    # Low-frequency periodic noise (a few random Fourier modes), so it tiles seamlessly.
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="xy")
    field = np.zeros((size, size))
    for _ in range(6):
        fu, fv = rng.integers(1, 5, size=2)
        field += rng.uniform(0.3, 1.0) * np.sin(2 * math.pi * (fu * u + fv * v) + rng.uniform(0, 2 * math.pi))
    return (field - field.min()) / max(float(np.ptp(field)), 1e-9)
