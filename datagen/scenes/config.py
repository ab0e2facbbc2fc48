"""A tabletop scene's settings: `SceneConfig` and its sections (appearance, pose prior, physics), checked on load.

Every stage of `datagen.scenes` reads its settings here, and this module imports none of them: the record
(`datagen.scenes.record`), the physics engine (`datagen.scenes.physics`) and the appearance sampler
(`datagen.scenes.appearance`) all point here. World frame: z up, the table top is the plane z = 0 centred on the
origin, the floor FLOOR_BELOW_TABLE below it.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationInfo, field_validator, model_validator

from datagen.format.config import StrictConfig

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


def ordered_ranges(*fields: str) -> Any:
    """A field validator of a config class (assigned in its body): each of `fields` is a range ordered_range
    accepts."""

    def check(cls: type, value: tuple, info: ValidationInfo) -> tuple:
        return ordered_range(value, info.field_name)

    return field_validator(*fields)(check)


class AppearanceConfig(StrictConfig):
    """How a scene looks beyond its geometry (drawn by datagen.scenes.appearance): spot lights, exposure, textures."""

    spot_lights: IntRange = Field((1, 2), description="how many of the scene's lights are shadow-casting spot lights")
    spot_cone_deg: Range = Field((45.0, 65.0), description="outer half-angle of a spot light's cone (degrees)")
    exposure: Range = Field((0.25, 0.8), description="multiplier of all light (log-uniform): the camera's exposure")
    texture_saturation: Range = Field((0.0, 0.3), description="HSV saturation of the procedural textures' colours")
    texture_dir: str | None = Field(
        None, description="folder of images (png/jpg) for the table, floor and wall textures; None: procedural"
    )

    _ordered = ordered_ranges("spot_lights", "spot_cone_deg", "exposure", "texture_saturation")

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


class PosePrior(StrictConfig):
    """How objects are posed on the table (drawn by datagen.scenes.placement): the weights (normalised) of four ways,
    and how tightly they stand.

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


class PhysicsConfig(StrictConfig):
    """How scenes are settled. `enabled=False` keeps the kinematic placement (disjoint footprints, no contact)."""

    enabled: bool = True
    time_step: float = Field(1.0 / 240.0, gt=0.0, le=0.01)  # seconds per simulation step (fixed)
    max_steps: int = Field(1200, ge=24)  # per settling round; bodies still moving after it are resampled
    linear_rest: float = Field(0.005, gt=0.0)  # m/s: slower than this counts as at rest
    angular_rest: float = Field(0.05, gt=0.0)  # rad/s
    friction: float = Field(0.6, ge=0.0)  # lateral friction of every body and the table
    rolling_friction: float = Field(0.002, ge=0.0)  # stops cans rolling for ever
    max_penetration: float = Field(0.003, gt=0.0)  # metres: bodies sunk deeper into another are resampled
    drop_height: tuple[float, float] = (0.01, 0.08)  # metres: a dropped body starts this far above everything
    max_attempts: int = Field(3, ge=1)  # settling rounds; objects still failing after them are left out


class SceneConfig(StrictConfig):
    """How tabletop scenes and their camera trajectories are sampled. Ranges are (low, high), inclusive."""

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

    _ordered = ordered_ranges(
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
