"""A tabletop scene's record: `Scene`, plain data (numpy arrays) that the renderer (`datagen.rendering`) and the
labels (`datagen.labels`) derive all from, and its parts (placed objects, distractors, surfaces, lights).

Frames: the world frame of `datagen.scenes.config` (z up, table top at z = 0); every pose is a 4x4 world-from-local.
`datagen.scenes.sampling.sample_scene` draws one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from datagen.objects import ObjectModel
from datagen.scenes.config import SceneConfigError

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere", "cone")


@dataclass(frozen=True)
class PlacedObject:
    """A labeled object instance: its model (mesh, keypoints, id) and 4x4 world-from-object pose."""

    model: ObjectModel
    world_from_obj: np.ndarray

    @property
    def obj_id(self) -> int:
        return self.model.obj_id


@dataclass(frozen=True)
class Distractor:
    """An unlabeled primitive resting on the table; `mesh()` builds its geometry in its own frame."""

    shape: str  # one of DISTRACTOR_SHAPES
    extents: np.ndarray  # (3,) metres: box sides, or (diameter, diameter, height) for round shapes
    world_from_shape: np.ndarray  # (4, 4)
    color: np.ndarray  # (3,) linear RGB in [0, 1]

    def mesh(self) -> trimesh.Trimesh:
        return distractor_mesh(self.shape, self.extents)


def distractor_mesh(shape: str, extents: np.ndarray) -> trimesh.Trimesh:
    """A distractor primitive centred on its own origin."""
    extents = np.asarray(extents, np.float64)
    if shape == "box":
        return trimesh.creation.box(extents=extents)
    radius, height = float(extents[0]) / 2, float(extents[2])
    if shape == "cylinder":
        return trimesh.creation.cylinder(radius=radius, height=height, sections=24)
    if shape == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=radius)
    if shape == "cone":
        cone = trimesh.creation.cone(radius=radius, height=height, sections=24)
        cone.apply_translation([0.0, 0.0, -height / 2])  # trimesh's cone starts at z = 0
        return cone
    raise SceneConfigError(f"unknown distractor shape {shape!r}; choose one of {DISTRACTOR_SHAPES}")


@dataclass(frozen=True)
class Surface:
    """A textured rectangle (table top or side, floor, wall, ceiling) facing its local +z axis."""

    name: str
    size: np.ndarray  # (2,) metres along local x and y
    world_from_surface: np.ndarray  # (4, 4)
    texture: np.ndarray  # (h, w, 3) uint8, tileable, repeated every texture_tile metres
    texture_tile: float = 0.5  # metres covered by one copy of the texture


@dataclass(frozen=True)
class Light:
    """A point light, or a spot light aimed at `target` (cone_deg > 0) whose shadow the renderer can cast."""

    position: np.ndarray  # (3,) world, metres
    color: np.ndarray  # (3,) in [0, 1]
    intensity: float  # candela, before the scene's exposure
    cone_deg: float = 0.0  # outer half-angle of a spot light's cone; 0 for a point light
    target: np.ndarray | None = None  # (3,) world point a spot light is aimed at


@dataclass(frozen=True)
class Scene:
    """One sequence's static world: labeled objects, distractors, table + room surfaces, lights."""

    objects: tuple[PlacedObject, ...]
    distractors: tuple[Distractor, ...]
    surfaces: tuple[Surface, ...]
    lights: tuple[Light, ...]
    ambient: float
    table_size: np.ndarray  # (2,) metres
    look_at: np.ndarray  # (3,) world point the camera aims at: the centre of the objects' bounding box
    exposure: float = 1.0  # multiplies every light's intensity and the ambient term (the camera's exposure)

    @classmethod
    def of_poses(cls, models: list[ObjectModel], R: np.ndarray, t: np.ndarray) -> Scene:  # noqa: N803
        """Objects alone at object-to-camera poses, the camera frame as the world (render with the identity camera
        pose): what the renderer draws for labels of given poses (YCB-V silhouettes, BOP's VSD depths)."""
        placed = []
        for model, rotation, translation in zip(models, R, t, strict=True):
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = rotation, translation
            placed.append(PlacedObject(model, pose))
        return cls(tuple(placed), (), (), (), 0.0, np.zeros(2), np.zeros(3))
