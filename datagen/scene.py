"""Tabletop scenes and camera trajectories: one sequence's arrangement, lights and camera path from one seeded RNG.

World frame: z up, the table top is the plane z = 0 centred on the origin. Objects rest on it in one of their stable
poses (trimesh's quasi-static analysis of the convex hull), with random yaw, and never overlap: their 2D footprints
(convex hulls of the resting hull projected onto the table) are kept apart by a separating-axis test with a small gap.
Everything here is plain data (numpy arrays) so that `datagen.render` and `datagen.labels` derive all from a `Scene`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from datagen.objects import ObjectModel, ObjectSet

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere", "cone")
TEXTURE_SIZE = 128
FLOOR_BELOW_TABLE = 0.75  # metres from the table top down to the floor
ROOM_HEIGHT = 2.6  # metres from the floor to the ceiling
MAX_OBJECT_HEIGHT = 0.35  # metres; bounds the look-at height (YCB objects stand < 0.3 m tall)
_MAX_PLACEMENT_TRIES = 100
_STABLE_POSE_MERGE_DEG = 10.0  # poses whose "down" directions in the object frame differ less are one pose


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
    exposure: Range = Field((0.8, 2.4), description="multiplier of all light (log-uniform): the camera's exposure")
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


class SceneConfig(BaseModel):
    """How tabletop scenes and their camera trajectories are sampled. Ranges are (low, high), inclusive."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    objects_per_scene: IntRange = (3, 9)  # clipped to the number of objects in the set
    obj_ids: tuple[int, ...] | None = None  # subset of the object set to draw from (None: all)
    distractors_per_scene: IntRange = (0, 3)  # unlabeled primitive shapes
    distractor_size: Range = (0.03, 0.12)  # metres, largest extent
    table_size: Range = (0.9, 1.6)  # metres, side length of the (rectangular) table, sampled per side
    placement_area: Range = (0.4, 0.6)  # metres, side of the square in the table centre where objects stand
    object_gap: float = Field(0.005, ge=0.0)  # metres, minimum distance between footprints
    room_half_size: Range = (1.8, 3.0)  # metres from the table centre to the walls
    camera_distance: Range = (0.6, 1.25)  # metres from the camera to the look-at point (YCB-V test range)
    elevation_deg: Range = (20.0, 70.0)  # camera elevation above the table plane
    roll_max_deg: float = Field(10.0, ge=0.0, le=45.0)  # in-plane rotation about the optical axis
    arc_deg: Range = (20.0, 90.0)  # azimuth swept by one sequence's camera
    lights_per_scene: IntRange = (1, 4)  # point lights
    light_intensity: Range = (4.0, 20.0)  # pyrender point-light intensity (candela)
    light_distance: Range = (0.8, 1.6)  # metres from the look-at point
    light_color_jitter: float = Field(0.25, ge=0.0, le=1.0)  # each channel is 1 - U(0, jitter)
    ambient: Range = (0.15, 0.45)  # ambient light, grey level
    appearance: AppearanceConfig = Field(default_factory=AppearanceConfig)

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


_STABLE_POSE_CACHE: dict[tuple[int, str], StablePoses] = {}


def stable_poses(obj: ObjectModel) -> StablePoses:
    """The object's stable resting rotations, cached per mesh because trimesh's analysis takes up to seconds."""
    key = (obj.obj_id, obj.mesh.identifier_hash)
    if key not in _STABLE_POSE_CACHE:
        _STABLE_POSE_CACHE[key] = _compute_stable_poses(obj.mesh)
    return _STABLE_POSE_CACHE[key]


def _compute_stable_poses(mesh: trimesh.Trimesh) -> StablePoses:
    # Resting faces are faces of the convex hull, so analysing the hull gives the same poses, much faster.
    transforms, probabilities = trimesh.poses.compute_stable_poses(mesh.convex_hull)
    if len(transforms) == 0:
        return StablePoses(np.eye(3)[None], np.ones(1))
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
    return StablePoses(np.stack(kept_rotations), prob / prob.sum())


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
    """Counter-clockwise convex hull (m, 2) of 2D points (Andrew's monotone chain: exact, dependency-free)."""
    pts = sorted(set(map(tuple, np.round(np.asarray(points, np.float64), 9))))
    if len(pts) <= 2:
        return np.asarray(pts)

    def half(seq: list) -> list:
        chain: list = []
        for p in seq:
            while len(chain) >= 2 and _cross(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(pts), half(pts[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def _cross(o: tuple, a: tuple, b: tuple) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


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


def _resting(hull_vertices: np.ndarray, rotation: np.ndarray) -> _Resting:
    rotated = hull_vertices @ rotation.T
    return _Resting(rotation, convex_hull_2d(rotated[:, :2]), float(-rotated[:, 2].min()))


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _place(
    hull_vertices: np.ndarray,
    rotation: np.ndarray,
    half_area: float,
    placed: list[np.ndarray],
    gap: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Try random yaw + position in the square [-half_area, half_area]^2; returns (4x4 pose, footprint) or None."""
    for _ in range(_MAX_PLACEMENT_TRIES):
        resting = _resting(hull_vertices, _yaw(rng.uniform(0.0, 2.0 * math.pi)) @ rotation)
        low, high = resting.footprint.min(axis=0), resting.footprint.max(axis=0)
        x_range = (-half_area - low[0], half_area - high[0])
        y_range = (-half_area - low[1], half_area - high[1])
        if x_range[0] > x_range[1] or y_range[0] > y_range[1]:
            continue  # too large in this yaw for the placement area
        xy = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
        shape = resting.footprint + xy
        if all(polygon_separation(shape, other) >= gap for other in placed):
            pose = np.eye(4)
            pose[:3, :3] = resting.rotation
            pose[:3, 3] = [xy[0], xy[1], resting.lift]
            return pose, shape
    return None


# ---------------------------------------------------------------------------------------------------------------------
# Scene sampling


def sample_scene(objects: ObjectSet, config: SceneConfig, rng: np.random.Generator) -> Scene:
    """Sample one tabletop scene. Objects that find no free spot after many tries are left out."""
    pool = _object_pool(objects, config)
    count = int(
        rng.integers(min(config.objects_per_scene[0], len(pool)), min(config.objects_per_scene[1], len(pool)) + 1)
    )
    chosen = sorted(rng.choice(len(pool), size=count, replace=False).tolist())
    half_area = rng.uniform(*config.placement_area) / 2
    footprints: list[np.ndarray] = []
    placed_objects: list[PlacedObject] = []
    for index in chosen:
        obj = pool[index]
        poses = stable_poses(obj)
        rotation = poses.rotations[rng.choice(len(poses.rotations), p=poses.probabilities)]
        result = _place(obj.mesh.convex_hull.vertices, rotation, half_area, footprints, config.object_gap, rng)
        if result is not None:
            placed_objects.append(PlacedObject(obj.obj_id, result[0]))
            footprints.append(result[1])
    distractors = _sample_distractors(config, half_area, footprints, rng)
    table_size = rng.uniform(config.table_size[0], config.table_size[1], size=2)
    room_half = float(rng.uniform(*config.room_half_size))
    look_at = _objects_centre(objects, placed_objects)
    appearance = config.appearance
    return Scene(
        objects=tuple(placed_objects),
        distractors=distractors,
        surfaces=_table_surfaces(table_size, appearance, rng) + _room_surfaces(room_half, appearance, rng),
        lights=_sample_lights(config, look_at, rng),
        ambient=float(rng.uniform(*config.ambient)),
        table_size=table_size,
        look_at=look_at,
        object_set=objects,
        exposure=float(np.exp(rng.uniform(*np.log(appearance.exposure)))),
    )


def _object_pool(objects: ObjectSet, config: SceneConfig) -> list[ObjectModel]:
    if config.obj_ids is None:
        return list(objects)
    missing = sorted(set(config.obj_ids) - set(objects.ids))
    if missing:
        raise SceneConfigError(f"SceneConfig.obj_ids {missing} are not in the object set {objects.ids}")
    return [objects.by_id(i) for i in sorted(set(config.obj_ids))]


def _sample_distractors(
    config: SceneConfig, half_area: float, footprints: list[np.ndarray], rng: np.random.Generator
) -> tuple[Distractor, ...]:
    distractors = []
    for _ in range(int(rng.integers(config.distractors_per_scene[0], config.distractors_per_scene[1] + 1))):
        shape = DISTRACTOR_SHAPES[int(rng.integers(len(DISTRACTOR_SHAPES)))]
        size = rng.uniform(*config.distractor_size, size=3)
        if shape != "box":
            size[1] = size[0]  # round shapes: equal diameters
        if shape == "sphere":
            size[2] = size[0]
        mesh = distractor_mesh(shape, size)
        result = _place(mesh.vertices, np.eye(3), half_area, footprints, config.object_gap, rng)
        if result is not None:
            color = rng.uniform(0.05, 0.95, size=3)
            distractors.append(Distractor(shape, size, result[0], color))
            footprints.append(result[1])
    return tuple(distractors)


def _objects_centre(objects: ObjectSet, placed: list[PlacedObject]) -> np.ndarray:
    if not placed:
        return np.array([0.0, 0.0, 0.05])
    corners = []
    for p in placed:
        vertices = objects.by_id(p.obj_id).mesh.convex_hull.vertices
        corners.append(vertices @ p.world_from_obj[:3, :3].T + p.world_from_obj[:3, 3])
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
