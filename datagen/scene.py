"""A tabletop scene: its settings (`SceneConfig` and its sections), its record (`Scene`) and the camera path through it.

World frame: z up, the table top is the plane z = 0 centred on the origin. A `Scene` is plain data (numpy arrays), so
that `datagen.render` and `datagen.labels` derive all from it. `datagen.scene_sampling.sample_scene` draws one from a
seeded RNG in the generator's order: the objects (balanced over the dataset), their placement by the pose prior
(`datagen.placement`), settling (`datagen.physics`), then lights and textures (`datagen.appearance`);
`camera_trajectory` then draws one sequence's arc of camera poses aimed at it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from datagen.objects import ObjectModel
from datagen.physics import PhysicsConfig

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere", "cone")
FLOOR_BELOW_TABLE = 0.75  # metres from the table top down to the floor
ROOM_HEIGHT = 2.6  # metres from the floor to the ceiling
MAX_OBJECT_HEIGHT = 0.35  # metres; bounds the look-at height (YCB objects stand < 0.3 m tall)


class SceneConfigError(ValueError):
    """A scene or camera configuration that cannot be sampled (e.g. an object id outside the object set)."""


Range = tuple[float, float]
IntRange = tuple[int, int]
TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg")


def ordered_range(value: tuple, name: str) -> tuple:
    """A config range (low, high) with 0 <= low <= high, else a ValueError naming the field."""
    low, high = value
    if low < 0 or low > high:
        raise ValueError(f"{name} must be (low, high) with 0 <= low <= high, got {value}")
    return value


class AppearanceConfig(BaseModel):
    """How a scene looks beyond its geometry (drawn by datagen.appearance): spot lights, exposure, textures."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    spot_lights: IntRange = Field((1, 2), description="how many of the scene's lights are shadow-casting spot lights")
    spot_cone_deg: Range = Field((45.0, 65.0), description="outer half-angle of a spot light's cone (degrees)")
    exposure: Range = Field((0.25, 0.8), description="multiplier of all light (log-uniform): the camera's exposure")
    texture_saturation: Range = Field((0.0, 0.3), description="HSV saturation of the procedural textures' colours")
    texture_dir: str | None = Field(
        None, description="folder of images (png/jpg) for the table, floor and wall textures; None: procedural"
    )

    @field_validator("spot_lights", "spot_cone_deg", "exposure", "texture_saturation")
    @classmethod
    def _ordered(cls, value: tuple, info) -> tuple:  # noqa: ANN001
        return ordered_range(value, info.field_name)

    @field_validator("spot_cone_deg")
    @classmethod
    def _cone_below_90(cls, value: Range) -> Range:
        if value[0] <= 0 or value[1] >= 90.0:
            raise ValueError(f"spot_cone_deg must lie in (0, 90) degrees, got {value}")
        return value

    @field_validator("exposure")
    @classmethod
    def _positive_exposure(cls, value: Range) -> Range:
        if value[0] <= 0:
            raise ValueError(f"exposure must be positive, got {value}")
        return value

    @field_validator("texture_dir", mode="before")
    @classmethod
    def _existing_texture_dir(cls, value: str | Path | None) -> str | None:
        if value is None:
            return None
        path = Path(value).expanduser().resolve()
        texture_files(str(path))  # fails now, with the folder named, rather than at the first scene
        return str(path)


@functools.cache
def texture_files(texture_dir: str) -> tuple[Path, ...]:
    """The image files of a texture folder, sorted by name (so every process draws the same file for a seed)."""
    folder = Path(texture_dir)
    if not folder.is_dir():
        raise SceneConfigError(f"texture folder {folder} does not exist")
    files = tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in TEXTURE_SUFFIXES and p.is_file()))
    if not files:
        raise SceneConfigError(f"texture folder {folder} holds no {'/'.join(TEXTURE_SUFFIXES)} images")
    return files


class PosePrior(BaseModel):
    """How objects are posed on the table (drawn by datagen.placement): the weights (normalised) of four ways, and how
    tightly they stand.

    - upright: resting on its natural base, the stable pose whose "down" is nearest the model frame's -z (BOP YCB-V
      models are z-up: cans, boxes and bottles stand, flat objects lie flat), within `upright_max_tilt_deg`; an object
      with no such pose uses its most probable stable pose;
    - stable: one of its stable poses drawn by its probability (trimesh's quasi-static analysis);
    - drop: a uniformly random orientation, dropped from above onto the table and the other objects (with physics
      only; without it, a drop counts as `stable`);
    - stack: upright on the flat top of a standing object (a box, a can) that is at least half its footprint's area,
      clear of the neighbours, and settled there by physics (with physics only; without it, and when no top holds
      it, the object stands on the table like an upright one).
    `clutter` is the fraction of the placement square that the standing objects' footprints cover: it sets the
    square's side (within `SceneConfig.placement_area`), so higher values pack objects closer (more occlusion and
    contact). `contact` is the probability that a standing object, once it has a free spot, is slid toward the
    nearest standing one until their footprints are `SceneConfig.object_gap` apart: side by side, as YCB-Video's
    objects often stand (most of frame 48/1's instances touch another). Objects that find no free spot are dropped
    too (with physics), so large objects are not left out.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    upright: float = Field(0.5, ge=0.0)
    stable: float = Field(0.1, ge=0.0)
    drop: float = Field(0.15, ge=0.0)
    stack: float = Field(0.25, ge=0.0)
    upright_max_tilt_deg: float = Field(20.0, ge=0.0, le=90.0)
    clutter: Range = (0.25, 0.45)
    contact: float = Field(0.8, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _some_weight(self) -> PosePrior:
        if self.upright + self.stable + self.drop + self.stack <= 0:
            raise ValueError("pose_prior weights upright + stable + drop + stack must be positive")
        if not 0.0 < self.clutter[0] <= self.clutter[1] <= 1.0:
            raise ValueError(f"pose_prior.clutter must be (low, high) with 0 < low <= high <= 1, got {self.clutter}")
        return self


class SceneConfig(BaseModel):
    """How tabletop scenes and their camera trajectories are sampled. Ranges are (low, high), inclusive."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    objects_per_scene: IntRange = (3, 9)  # clipped to the number of objects in the set
    obj_ids: tuple[int, ...] | None = None  # subset of the object set to draw from (None: all)
    distractors_per_scene: IntRange = (0, 3)  # unlabeled primitive shapes
    distractor_size: Range = (0.03, 0.12)  # metres, largest extent
    table_size: Range = (0.9, 1.6)  # metres, side length of the (rectangular) table, sampled per side
    placement_area: Range = (0.25, 0.6)  # metres, bounds of the side of the square where objects stand (see clutter)
    object_gap: float = Field(0.002, ge=0.0)  # metres, minimum distance between standing objects' footprints
    room_half_size: Range = (1.8, 3.0)  # metres from the table centre to the walls
    camera_distance: Range = (0.6, 1.25)  # metres from the camera to the look-at point (YCB-V test range)
    elevation_deg: Range = (10.0, 70.0)  # camera elevation above the table plane (YCB-V test frames reach ~13)
    roll_max_deg: float = Field(10.0, ge=0.0, le=45.0)  # in-plane rotation about the optical axis
    arc_deg: Range = (20.0, 90.0)  # azimuth swept by one sequence's camera
    lights_per_scene: IntRange = (1, 4)  # point lights
    light_intensity: Range = (4.0, 20.0)  # pyrender point-light intensity (candela)
    light_distance: Range = (0.8, 1.6)  # metres from the look-at point
    light_color_jitter: float = Field(0.25, ge=0.0, le=1.0)  # each channel is 1 - U(0, jitter)
    ambient: Range = (0.15, 0.45)  # ambient light, grey level
    appearance: AppearanceConfig = Field(default_factory=AppearanceConfig)
    pose_prior: PosePrior = Field(default_factory=PosePrior)
    physics: PhysicsConfig = Field(default_factory=PhysicsConfig)

    @field_validator(
        "objects_per_scene",
        "distractors_per_scene",
        "distractor_size",
        "table_size",
        "placement_area",
        "room_half_size",
        "camera_distance",
        "elevation_deg",
        "arc_deg",
        "lights_per_scene",
        "light_intensity",
        "light_distance",
        "ambient",
    )
    @classmethod
    def _ordered_non_negative(cls, value: tuple, info) -> tuple:  # noqa: ANN001
        return ordered_range(value, info.field_name)

    @field_validator("elevation_deg")
    @classmethod
    def _elevation_above_table(cls, value: Range) -> Range:
        if value[1] >= 90.0:
            raise ValueError(f"elevation_deg must stay below 90 (the look-at is undefined overhead), got {value}")
        return value

    @model_validator(mode="after")
    def _fits_on_table(self) -> SceneConfig:
        if self.placement_area[1] > self.table_size[0]:
            raise ValueError(
                f"placement_area {self.placement_area} must fit on the smallest table (table_size {self.table_size})"
            )
        if self.camera_distance[0] <= 0:
            raise ValueError(f"camera_distance must be positive, got {self.camera_distance}")
        if self.room_half_size[0] <= self.table_size[1] / 2 + 0.1:
            raise ValueError(f"room_half_size {self.room_half_size} must leave room around the table {self.table_size}")
        # The look-at point lies within half the placement area of the centre and below the tallest object.
        reach = self.camera_distance[1] + max(self.placement_area[1] / 2, MAX_OBJECT_HEIGHT)
        if reach >= min(self.room_half_size[0], ROOM_HEIGHT - FLOOR_BELOW_TABLE):
            raise ValueError(
                f"camera_distance {self.camera_distance} would put the camera outside the room "
                f"(room_half_size {self.room_half_size}, ceiling {ROOM_HEIGHT - FLOOR_BELOW_TABLE} m above the table)"
            )
        if self.obj_ids is not None and len(self.obj_ids) == 0:
            raise ValueError("obj_ids must name at least one object (or be None for the whole set)")
        return self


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
