"""Tabletop scenes and camera trajectories: one sequence's arrangement, lights and camera path from one seeded RNG.

World frame: z up, the table top is the plane z = 0 centred on the origin. Each object's orientation comes from the
pose prior (`PosePrior`: upright on its natural base, a stable pose by probability, or a random orientation dropped
from above); standing objects get a random yaw and a spot where their 2D footprints (convex hulls projected onto the
table) keep a small gap (separating-axis test), the rest are dropped onto them, and PyBullet (datagen.physics) lets
everything settle into contact: leaning, stacked. Labels are computed from the settled poses. Without physics the
footprints stay disjoint and nothing touches. Everything here is plain data (numpy arrays) so that `datagen.render`
and `datagen.labels` derive all from a `Scene`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from scipy.spatial import ConvexHull, QhullError

from datagen.cache import cached_arrays, mesh_digest
from datagen.format.geometry import transform_points
from datagen.objects import ObjectModel, ObjectSet
from datagen.physics import CollisionShape, PhysicsConfig, Simulation, convex_collision_shape, object_collision_shape

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere", "cone")
TEXTURE_SIZE = 128
FLOOR_BELOW_TABLE = 0.75  # metres from the table top down to the floor
ROOM_HEIGHT = 2.6  # metres from the floor to the ceiling
MAX_OBJECT_HEIGHT = 0.35  # metres; bounds the look-at height (YCB objects stand < 0.3 m tall)
_MAX_PLACEMENT_TRIES = 100
_CONTACT_TOLERANCE = 2e-4  # metres: how close to the contact position the bisection of a slide ends
_FLAT_TOP_TOLERANCE = 0.004  # metres: hull vertices this close below a body's highest point form its top face
_STACK_LIFT = 0.002  # metres above the support's top a stacked object starts, before physics settles it
_STACK_YAW_TRIES = 4  # yaws tried per support
_STABLE_POSE_MERGE_DEG = 10.0  # poses whose "down" directions in the object frame differ less are one pose
_BALANCE_STREAM = 0x0B1EC7  # separates the dataset-level object rotation's RNG stream from the scenes' streams


class SceneConfigError(ValueError):
    """A scene or camera configuration that cannot be sampled (e.g. an object id outside the object set)."""


Range = tuple[float, float]
IntRange = tuple[int, int]
TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg")
MAX_IMAGE_TEXTURE_SIDE = 512  # pixels; a user's image is shrunk to this before mirror-tiling (GPU memory, upload time)


def ordered_range(value: tuple, name: str) -> tuple:
    """A config range (low, high) with 0 <= low <= high, else a ValueError naming the field."""
    low, high = value
    if low < 0 or low > high:
        raise ValueError(f"{name} must be (low, high) with 0 <= low <= high, got {value}")
    return value


class AppearanceConfig(BaseModel):
    """How a scene looks beyond its geometry: shadow-casting lights, exposure, table / room textures."""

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
    """How objects are posed on the table: the weights (normalised) of three ways, and how tightly they stand.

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
    """A labeled object instance: its obj_id and 4x4 world-from-object pose."""

    obj_id: int
    world_from_obj: np.ndarray


@dataclass(frozen=True)
class Distractor:
    """An unlabeled primitive resting on the table; `mesh()` builds its geometry in its own frame."""

    shape: str  # one of DISTRACTOR_SHAPES
    extents: np.ndarray  # (3,) metres: box sides, or (diameter, diameter, height) for round shapes
    world_from_shape: np.ndarray  # (4, 4)
    color: np.ndarray  # (3,) linear RGB in [0, 1]

    def mesh(self) -> trimesh.Trimesh:
        return distractor_mesh(self.shape, self.extents)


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
    object_set: ObjectSet = field(repr=False)  # the set the objects were drawn from: their meshes and keypoints
    exposure: float = 1.0  # multiplies every light's intensity and the ambient term (the camera's exposure)


# ---------------------------------------------------------------------------------------------------------------------
# Stable poses


@dataclass(frozen=True)
class StablePoses:
    """Resting rotations (n, 3, 3) of an object on a plane z = 0 with their probabilities (n,), summing to 1."""

    rotations: np.ndarray
    probabilities: np.ndarray


_STABLE_POSES: dict[str, StablePoses] = {}


def stable_poses(obj: ObjectModel) -> StablePoses:
    """The object's stable resting rotations: trimesh's analysis takes seconds, so it is cached in memory and on disk
    (content-addressed by the mesh, datagen.cache), computed once per object for all workers and runs."""
    digest = mesh_digest(obj.mesh)
    if digest not in _STABLE_POSES:
        key = {"mesh": digest, "trimesh": version("trimesh"), "merge_deg": _STABLE_POSE_MERGE_DEG}
        arrays = cached_arrays("stable_poses", key, lambda: _compute_stable_poses(obj.mesh))
        _STABLE_POSES[digest] = StablePoses(arrays["rotations"], arrays["probabilities"])
    return _STABLE_POSES[digest]


def _compute_stable_poses(mesh: trimesh.Trimesh) -> dict[str, np.ndarray]:
    # Resting faces are faces of the convex hull, so analysing the hull gives the same poses, much faster.
    transforms, probabilities = trimesh.poses.compute_stable_poses(mesh.convex_hull)
    if len(transforms) == 0:
        return {"rotations": np.eye(3)[None], "probabilities": np.ones(1)}
    order = np.argsort(-np.asarray(probabilities), kind="stable")
    # Poses differing only by a rotation about the vertical are duplicates: yaw is sampled anyway.
    merge_cos = math.cos(math.radians(_STABLE_POSE_MERGE_DEG))
    kept_rotations: list[np.ndarray] = []
    kept_down: list[np.ndarray] = []
    kept_prob: list[float] = []
    for index in order:
        rotation = np.asarray(transforms[index][:3, :3], np.float64)
        down_in_object = rotation.T @ np.array([0.0, 0.0, -1.0])
        match = next((k for k, d in enumerate(kept_down) if float(d @ down_in_object) > merge_cos), None)
        if match is None:
            kept_rotations.append(rotation)
            kept_down.append(down_in_object)
            kept_prob.append(float(probabilities[index]))
        else:
            kept_prob[match] += float(probabilities[index])
    prob = np.asarray(kept_prob)
    return {"rotations": np.stack(kept_rotations), "probabilities": prob / prob.sum()}


def natural_rotation(obj: ObjectModel, max_tilt_deg: float = 20.0) -> np.ndarray:
    """The rotation resting `obj` on its natural base: the stable pose whose "down" direction is nearest the model
    frame's -z (z-up models), if within max_tilt_deg of it, else the most probable stable pose."""
    poses = stable_poses(obj)
    down = poses.rotations.transpose(0, 2, 1) @ np.array([0.0, 0.0, -1.0])  # (n, 3) in the object frame
    best = int(np.argmax(-down[:, 2]))
    if -down[best, 2] >= math.cos(math.radians(max_tilt_deg)):
        return poses.rotations[best]
    return poses.rotations[int(np.argmax(poses.probabilities))]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation (a normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------------------------------------------------------------
# Footprints and placement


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


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (m, 2) of 2D points (Qhull via scipy); degenerate input gives its extremes."""
    points = np.asarray(points, np.float64)
    unique = np.unique(points, axis=0)
    if len(unique) <= 2:
        return unique
    try:
        return points[ConvexHull(points).vertices]  # counter-clockwise for 2D input
    except QhullError:  # collinear points: the segment's two ends
        return unique[[0, -1]]


def polygon_area(polygon: np.ndarray) -> float:
    """Area of a simple polygon (m, 2) (shoelace formula); 0 for fewer than 3 vertices."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def polygon_separation(a: np.ndarray, b: np.ndarray) -> float:
    """Separating-axis distance between two convex polygons: > 0 apart (a lower bound of the gap), <= 0 overlapping."""
    best = -math.inf
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        proj_a, proj_b = a @ normals.T, b @ normals.T
        gaps = np.maximum(proj_b.min(axis=0) - proj_a.max(axis=0), proj_a.min(axis=0) - proj_b.max(axis=0))
        best = max(best, float(gaps.max()))
    return best


@dataclass(frozen=True)
class _Resting:
    """A body's resting rotation with its footprint (in its own xy) and the height lifting its lowest point to z=0."""

    rotation: np.ndarray
    footprint: np.ndarray
    lift: float

    @property
    def area(self) -> float:
        return polygon_area(self.footprint)


def _resting(hull_vertices: np.ndarray, rotation: np.ndarray) -> _Resting:
    rotated = hull_vertices @ rotation.T
    return _Resting(rotation, convex_hull_2d(rotated[:, :2]), float(-rotated[:, 2].min()))


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _slide_into_contact(shape: np.ndarray, placed: list[np.ndarray], gap: float) -> np.ndarray:
    """The translation that moves the free footprint `shape` toward the nearest placed one until it comes `gap` from
    a placed footprint (bisection on the straight path; at its end the centroids meet, which overlaps)."""
    centre = shape.mean(axis=0)
    target = min(placed, key=lambda other: float(np.linalg.norm(other.mean(axis=0) - centre))).mean(axis=0)
    path = target - centre
    free, blocked = 0.0, 1.0
    while (blocked - free) * np.linalg.norm(path) > _CONTACT_TOLERANCE:
        middle = (free + blocked) / 2
        if all(polygon_separation(shape + middle * path, other) >= gap for other in placed):
            free = middle
        else:
            blocked = middle
    return free * path


def _place(
    resting: _Resting,
    half_area: float,
    placed: list[np.ndarray],
    gap: float,
    contact: bool,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Try random yaw + position in the square [-half_area, half_area]^2; returns (4x4 pose, footprint) or None.
    With `contact`, the free spot found is then slid against the nearest placed footprint.

    A yaw about the vertical turns the footprint in the plane, so the hull is projected once, not once per try."""
    for _ in range(_MAX_PLACEMENT_TRIES):
        yaw = _yaw(rng.uniform(0.0, 2.0 * math.pi))
        footprint = resting.footprint @ yaw[:2, :2].T
        low, high = footprint.min(axis=0), footprint.max(axis=0)
        x_range = (-half_area - low[0], half_area - high[0])
        y_range = (-half_area - low[1], half_area - high[1])
        if x_range[0] > x_range[1] or y_range[0] > y_range[1]:
            continue  # too large in this yaw for the placement area
        xy = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
        shape = footprint + xy
        if all(polygon_separation(shape, other) >= gap for other in placed):
            if contact and placed:
                xy = xy + _slide_into_contact(shape, placed, gap)
                shape = footprint + xy
            pose = np.eye(4)
            pose[:3, :3] = yaw @ resting.rotation
            pose[:3, 3] = [xy[0], xy[1], resting.lift]
            return pose, shape
    return None


# ---------------------------------------------------------------------------------------------------------------------
# Scene sampling


def balanced_objects(pool_size: int, per_scene: int, seed: int, scene_id: int) -> list[int]:
    """`per_scene` distinct pool indices for scene `scene_id`, so that every object appears equally often over the
    dataset: scenes come in cycles of `pool_size`; in a cycle, scene row r holds sigma[(r + o_j) % pool_size] for
    distinct offsets o_j (a Latin-square design over a shuffled object order sigma, rows shuffled), so each object is
    in exactly `per_scene` scenes of each cycle. A pure function of (seed, scene_id), like the rest of a scene."""
    cycle, row = divmod(scene_id, pool_size)
    rng = np.random.default_rng(np.random.SeedSequence([seed, cycle, _BALANCE_STREAM]))
    order = rng.permutation(pool_size)
    offsets = rng.choice(pool_size, size=per_scene, replace=False)
    rows = rng.permutation(pool_size)
    return [int(order[(rows[row] + offset) % pool_size]) for offset in offsets]


def sample_scene(
    objects: ObjectSet, config: SceneConfig, rng: np.random.Generator, *, balance: tuple[int, int] | None = None
) -> Scene:
    """Sample one tabletop scene. `balance` = (dataset seed, scene_id) draws the objects from the dataset-wide
    balanced rotation (`balanced_objects`); None draws them uniformly. Objects that find no place are left out."""
    pool = _object_pool(objects, config)
    low, high = min(config.objects_per_scene[0], len(pool)), min(config.objects_per_scene[1], len(pool))
    count = int(rng.integers(low, high + 1))
    if balance is None:
        candidates = rng.choice(len(pool), size=high, replace=False).tolist()
    else:
        candidates = rng.permutation(balanced_objects(len(pool), high, *balance)).tolist()
    chosen = [pool[i] for i in sorted(candidates[:count])]
    table_size = rng.uniform(config.table_size[0], config.table_size[1], size=2)
    standing, dropped, stacked = _draw_orientations(chosen, config, rng)
    half_area = _placement_half_side(standing, config, rng)
    footprints: list[np.ndarray] = []
    placed: list[PlacedObject] = []
    for obj, resting in standing:
        contact = bool(rng.random() < config.pose_prior.contact)
        result = _place(resting, half_area, footprints, config.object_gap, contact, rng)
        if result is not None:
            placed.append(PlacedObject(obj.obj_id, result[0]))
            footprints.append(result[1])
        elif config.physics.enabled:  # no free spot on the table: on top of the others
            dropped.append(obj)
    # The supports: the objects standing on the table (only needed when something is to be stacked).
    tops = [_top_face(objects.by_id(p.obj_id).mesh.convex_hull.vertices, p.world_from_obj) for p in placed if stacked]
    free_tops = list(range(len(tops)))  # one object per support
    for obj, resting in stacked:
        found = _stack(resting, tops, free_tops, footprints, config.object_gap, rng)
        if found is None:  # no top holds it: it stands on the table
            found = _place(resting, half_area, footprints, config.object_gap, False, rng)
        if found is None:
            dropped.append(obj)
            continue
        placed.append(PlacedObject(obj.obj_id, found[0]))
        footprints.append(found[1])  # keeps distractors clear of an overhang
    distractors = _sample_distractors(config, half_area, footprints, rng)
    if config.physics.enabled:
        placed, distractors = _settle(objects, placed, dropped, distractors, table_size, half_area, config, rng)
    placed.sort(key=lambda p: p.obj_id)
    room_half = float(rng.uniform(*config.room_half_size))
    look_at = _objects_centre(objects, placed)
    appearance = config.appearance
    return Scene(
        objects=tuple(placed),
        distractors=tuple(distractors),
        surfaces=_table_surfaces(table_size, appearance, rng) + _room_surfaces(room_half, appearance, rng),
        lights=_sample_lights(config, look_at, rng),
        ambient=float(rng.uniform(*config.ambient)),
        table_size=table_size,
        look_at=look_at,
        object_set=objects,
        exposure=float(np.exp(rng.uniform(*np.log(appearance.exposure)))),
    )


def prepare_objects(objects: ObjectSet, config: SceneConfig) -> None:
    """Compute (or load from the cache) every per-object analysis scenes need: stable poses and, with physics, the
    convex decompositions. The generator's driver calls it once, so its workers only read the cache."""
    for obj in _object_pool(objects, config):
        stable_poses(obj)
        if config.physics.enabled:
            object_collision_shape(obj.mesh)


def _object_pool(objects: ObjectSet, config: SceneConfig) -> list[ObjectModel]:
    if config.obj_ids is None:
        return list(objects)
    missing = sorted(set(config.obj_ids) - set(objects.ids))
    if missing:
        raise SceneConfigError(f"SceneConfig.obj_ids {missing} are not in the object set {objects.ids}")
    return [objects.by_id(i) for i in sorted(set(config.obj_ids))]


def _draw_orientations(
    chosen: list[ObjectModel], config: SceneConfig, rng: np.random.Generator
) -> tuple[list[tuple[ObjectModel, _Resting]], list[ObjectModel], list[tuple[ObjectModel, _Resting]]]:
    """Each object's way of posing (pose prior): standing ones with their resting rotation, largest footprint first
    (so large objects find a spot while the table is empty), the ones to drop, and the upright ones to stack."""
    prior, physics = config.pose_prior, config.physics.enabled
    # Without physics nothing is dropped, and what would be stacked stands upright on the table.
    weights = np.array([prior.upright + (0.0 if physics else prior.stack), prior.stable, prior.drop, prior.stack])
    weights[2:] *= physics
    if weights.sum() <= 0:  # only drops were asked for, without physics: stable poses instead
        weights = np.array([0.0, 1.0, 0.0, 0.0])
    standing, dropped, stacked = [], [], []
    for obj in chosen:
        way = int(rng.choice(4, p=weights / weights.sum()))
        if way == 2:
            dropped.append(obj)
            continue
        if way == 1:
            poses = stable_poses(obj)
            rotation = poses.rotations[rng.choice(len(poses.rotations), p=poses.probabilities)]
        else:
            rotation = natural_rotation(obj, prior.upright_max_tilt_deg)
        resting = _resting(obj.mesh.convex_hull.vertices, rotation)
        (stacked if way == 3 else standing).append((obj, resting))
    standing.sort(key=lambda item: -item[1].area)
    return standing, dropped, stacked


def _top_face(hull_vertices: np.ndarray, world_from_obj: np.ndarray) -> tuple[np.ndarray, float]:
    """A placed body's top face: the world xy hull (m, 2) of its hull vertices near its top, and its height."""
    world = transform_points(hull_vertices, world_from_obj[:3, :3], world_from_obj[:3, 3])
    height = float(world[:, 2].max())
    return convex_hull_2d(world[world[:, 2] >= height - _FLAT_TOP_TOLERANCE, :2]), height


def _stack(
    resting: _Resting,
    tops: list[tuple[np.ndarray, float]],
    free_tops: list[int],
    footprints: list[np.ndarray],
    gap: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray] | None:
    """A pose (4x4) and footprint for `resting` centred on a free support's top face (`tops[i]`, i in `free_tops`,
    taken from it on success): the face must be at least half the footprint's area, and the footprint clear of every
    other standing body that reaches above the face. None if no free top holds it."""
    for i in rng.permutation(free_tops).tolist():
        face, height = tops[i]
        if polygon_area(face) < 0.5 * resting.area:
            continue
        taller = [footprints[j] for j, (_, top) in enumerate(tops) if j != i and top > height]
        for _ in range(_STACK_YAW_TRIES):
            yaw = _yaw(rng.uniform(0.0, 2.0 * math.pi))
            footprint = resting.footprint @ yaw[:2, :2].T
            xy = face.mean(axis=0) - footprint.mean(axis=0) + rng.normal(0.0, 0.005, size=2)
            if all(polygon_separation(footprint + xy, other) >= gap for other in taller):
                free_tops.remove(i)
                pose = np.eye(4)
                pose[:3, :3] = yaw @ resting.rotation
                pose[:3, 3] = [xy[0], xy[1], height + resting.lift + _STACK_LIFT]
                return pose, footprint + xy
    return None


def _placement_half_side(
    standing: list[tuple[ObjectModel, _Resting]], config: SceneConfig, rng: np.random.Generator
) -> float:
    """Half the side of the placement square: the standing footprints cover a `clutter` fraction of it."""
    clutter = float(rng.uniform(*config.pose_prior.clutter))
    area = sum(resting.area for _, resting in standing)
    side = math.sqrt(area / clutter) if area > 0 else float(rng.uniform(*config.placement_area))
    return float(np.clip(side, *config.placement_area)) / 2


def _settle(
    objects: ObjectSet,
    placed: list[PlacedObject],
    dropped: list[ObjectModel],
    distractors: list[Distractor],
    table_size: np.ndarray,
    half_area: float,
    config: SceneConfig,
    rng: np.random.Generator,
) -> tuple[list[PlacedObject], list[Distractor]]:
    """Drop `dropped` from random orientations above the placed bodies and let everything settle (datagen.physics).

    Objects that fall off the table, keep moving or sink into another body are removed and dropped again (up to
    max_attempts rounds); distractors that do are left out. Returns the objects and distractors at their final poses.
    """
    physics = config.physics
    with Simulation(table_size, physics) as sim:
        owners: dict[int, ObjectModel | Distractor] = {}
        for p in placed:
            obj = objects.by_id(p.obj_id)
            owners[sim.add(object_collision_shape(obj.mesh), p.world_from_obj)] = obj
        for d in distractors:
            owners[sim.add(convex_collision_shape(d.mesh()), d.world_from_shape)] = d
        pending = list(dropped)
        for _ in range(physics.max_attempts):
            for obj in pending:
                owners[_drop(sim, obj, object_collision_shape(obj.mesh), half_area, physics, rng)] = obj
            removed = sim.settle()
            pending = [o for o in (owners.pop(b) for b in removed) if isinstance(o, ObjectModel)]
            if not pending:
                break
        final = {body: sim.pose(body) for body in owners}
    settled_objects = [PlacedObject(o.obj_id, final[b]) for b, o in owners.items() if isinstance(o, ObjectModel)]
    settled_distractors = [
        Distractor(o.shape, o.extents, final[b], o.color) for b, o in owners.items() if isinstance(o, Distractor)
    ]
    return settled_objects, settled_distractors


def _drop(
    sim: Simulation,
    obj: ObjectModel,
    shape: CollisionShape,
    half_area: float,
    physics: PhysicsConfig,
    rng: np.random.Generator,
) -> int:
    """Add `obj` in a random orientation above everything in the sim: over a body already there (so it lands on it
    or leans against it) or, as often, over a random point of the placement square."""
    rotation = random_rotation(rng)
    rotated = obj.mesh.convex_hull.vertices @ rotation.T
    xy = rng.uniform(-half_area, half_area, size=2)
    targets = sim.positions()
    if len(targets) and rng.random() < 0.5:
        xy = targets[int(rng.integers(len(targets)))][:2] + rng.normal(0.0, 0.02, size=2)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = [xy[0], xy[1], sim.top() + rng.uniform(*physics.drop_height) - rotated[:, 2].min()]
    return sim.add(shape, pose)


def _sample_distractors(
    config: SceneConfig, half_area: float, footprints: list[np.ndarray], rng: np.random.Generator
) -> list[Distractor]:
    distractors = []
    for _ in range(int(rng.integers(config.distractors_per_scene[0], config.distractors_per_scene[1] + 1))):
        shape = DISTRACTOR_SHAPES[int(rng.integers(len(DISTRACTOR_SHAPES)))]
        size = rng.uniform(*config.distractor_size, size=3)
        if shape != "box":
            size[1] = size[0]  # round shapes: equal diameters
        if shape == "sphere":
            size[2] = size[0]
        mesh = distractor_mesh(shape, size)
        result = _place(_resting(mesh.vertices, np.eye(3)), half_area, footprints, config.object_gap, False, rng)
        if result is not None:
            color = rng.uniform(0.05, 0.95, size=3)
            distractors.append(Distractor(shape, size, result[0], color))
            footprints.append(result[1])
    return distractors


def _objects_centre(objects: ObjectSet, placed: list[PlacedObject]) -> np.ndarray:
    if not placed:
        return np.array([0.0, 0.0, 0.05])
    corners = []
    for p in placed:
        vertices = objects.by_id(p.obj_id).mesh.convex_hull.vertices
        corners.append(transform_points(vertices, p.world_from_obj[:3, :3], p.world_from_obj[:3, 3]))
    points = np.concatenate(corners)
    return (points.min(axis=0) + points.max(axis=0)) / 2


def _sample_lights(config: SceneConfig, look_at: np.ndarray, rng: np.random.Generator) -> tuple[Light, ...]:
    """The scene's lights; the first `appearance.spot_lights` of them are spot lights aimed at the look-at point."""
    count = int(rng.integers(config.lights_per_scene[0], config.lights_per_scene[1] + 1))
    spots = config.appearance.spot_lights
    n_spots = int(rng.integers(min(spots[0], count), min(spots[1], count) + 1))
    lights = []
    for k in range(count):
        direction = _spherical(rng.uniform(0.0, 2.0 * math.pi), rng.uniform(math.radians(25), math.radians(75)))
        position = look_at + rng.uniform(*config.light_distance) * direction
        color = 1.0 - rng.uniform(0.0, config.light_color_jitter, size=3)
        intensity = float(rng.uniform(*config.light_intensity))
        if k < n_spots:
            cone = float(rng.uniform(*config.appearance.spot_cone_deg))
            lights.append(Light(position, color, intensity, cone_deg=cone, target=np.array(look_at, np.float64)))
        else:
            lights.append(Light(position, color, intensity))
    return tuple(lights)


def _spherical(azimuth: float, elevation: float) -> np.ndarray:
    return np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )


# ---------------------------------------------------------------------------------------------------------------------
# Table, room and procedural textures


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


def _table_surfaces(size: np.ndarray, appearance: AppearanceConfig, rng: np.random.Generator) -> tuple[Surface, ...]:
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


def _room_surfaces(half: float, appearance: AppearanceConfig, rng: np.random.Generator) -> tuple[Surface, ...]:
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


# ---------------------------------------------------------------------------------------------------------------------
# Camera trajectory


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
        eye = scene.look_at + d * _spherical(azimuth_start + arc * float(s[i]), float(el))
        poses[i] = look_at_pose(eye, scene.look_at, rl)
    return poses
