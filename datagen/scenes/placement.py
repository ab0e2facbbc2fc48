"""Placement: where and how each chosen object stands on the table, from the pose prior to the settled poses.

Each object's orientation comes from the pose prior (`datagen.scenes.config.PosePrior`: upright on its natural
base, a stable pose by probability, stacked on a standing object, or a random orientation dropped from above);
standing objects get a random yaw and a spot where their 2D footprints (convex hulls projected onto the table) keep
a small gap (separating-axis test), optionally slid into contact with the nearest one; stacked ones are centred on a
support's flat top; distractors are placed like standing objects; the rest are dropped onto them, and PyBullet
(datagen.scenes.physics) lets everything settle into contact: leaning, stacked. Without physics the footprints stay
disjoint and nothing touches. Labels come from the settled poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib.metadata import version

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from datagen.cache import cached_arrays, mesh_digest
from datagen.format.geometry import transform_points
from datagen.objects import ObjectModel
from datagen.scenes.config import PhysicsConfig, SceneConfig
from datagen.scenes.physics import CollisionShape, Simulation, convex_collision_shape, object_collision_shape
from datagen.scenes.record import DISTRACTOR_SHAPES, Distractor, PlacedObject, distractor_mesh

_MAX_PLACEMENT_TRIES = 100
_CONTACT_TOLERANCE = 2e-4  # metres: how close to the contact position the bisection of a slide ends
_FLAT_TOP_TOLERANCE = 0.004  # metres: hull vertices this close below a body's highest point form its top face
_STACK_LIFT = 0.002  # metres above the support's top a stacked object starts, before physics settles it
_STACK_YAW_TRIES = 4  # yaws tried per support
_STABLE_POSE_MERGE_DEG = 10.0  # poses whose "down" directions in the object frame differ less are one pose


def arrange_objects(
    chosen: list[ObjectModel],
    table_size: np.ndarray,
    config: SceneConfig,
    rng: np.random.Generator,
) -> tuple[list[PlacedObject], list[Distractor]]:
    """Pose and place `chosen` on a table of `table_size`: the standing ones, then the stacked ones on
    their supports, then the distractors around them; with physics the ones to drop (and those that found no spot)
    are dropped and everything settles. Objects that find no place are left out."""
    standing, dropped, stacked = _draw_orientations(chosen, config, rng)
    half_area = _placement_half_side(standing, config, rng)
    footprints: list[np.ndarray] = []
    placed: list[PlacedObject] = []
    for obj, resting in standing:
        contact = bool(rng.random() < config.pose_prior.contact)
        result = _place(resting, half_area, footprints, config.object_gap, contact, rng)
        if result is not None:
            placed.append(PlacedObject(obj, result[0]))
            footprints.append(result[1])
        elif config.physics.enabled:  # no free spot on the table: on top of the others
            dropped.append(obj)
    # The supports: the objects standing on the table (only needed when something is to be stacked).
    tops = [_top_face(p.model.mesh.convex_hull.vertices, p.world_from_obj) for p in placed if stacked]
    free_tops = list(range(len(tops)))  # one object per support
    for obj, resting in stacked:
        found = _stack(resting, tops, free_tops, footprints, config.object_gap, rng)
        if found is None:  # no top holds it: it stands on the table
            found = _place(resting, half_area, footprints, config.object_gap, False, rng)
        if found is None:
            dropped.append(obj)
            continue
        placed.append(PlacedObject(obj, found[0]))
        footprints.append(found[1])  # keeps distractors clear of an overhang
    distractors = _sample_distractors(config, half_area, footprints, rng)
    if config.physics.enabled:
        placed, distractors = _settle(placed, dropped, distractors, table_size, half_area, config, rng)
    return placed, distractors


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
    rotated = transform_points(hull_vertices, rotation)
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
    placed: list[PlacedObject],
    dropped: list[ObjectModel],
    distractors: list[Distractor],
    table_size: np.ndarray,
    half_area: float,
    config: SceneConfig,
    rng: np.random.Generator,
) -> tuple[list[PlacedObject], list[Distractor]]:
    """Drop `dropped` from random orientations above the placed bodies and let everything settle
    (datagen.scenes.physics).

    Objects that fall off the table, keep moving or sink into another body are removed and dropped again (up to
    max_attempts rounds); distractors that do are left out. Returns the objects and distractors at their final poses.
    """
    physics = config.physics
    with Simulation(table_size, physics) as sim:
        owners: dict[int, ObjectModel | Distractor] = {}
        for p in placed:
            owners[sim.add(object_collision_shape(p.model.mesh), p.world_from_obj)] = p.model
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
    settled_objects = [PlacedObject(o, final[b]) for b, o in owners.items() if isinstance(o, ObjectModel)]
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
    rotated = transform_points(obj.mesh.convex_hull.vertices, rotation)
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
