"""Sampling one tabletop `Scene` (datagen.scenes.record) from a seeded RNG, in the generator's order: which objects
(balanced over the dataset), where they stand (`datagen.scenes.placement`, settled by `datagen.scenes.physics`), then
the table, room and lights around them (`datagen.scenes.appearance`). The draws' order is part of the seeding
contract: reordering them changes every dataset.
"""

from __future__ import annotations

import numpy as np

from datagen.format.geometry import transform_points
from datagen.objects import ObjectModel, ObjectSet
from datagen.scenes.appearance import room_surfaces, sample_exposure, sample_lights, table_surfaces
from datagen.scenes.config import SceneConfig, SceneConfigError
from datagen.scenes.physics import object_collision_shape
from datagen.scenes.placement import arrange_objects, stable_poses
from datagen.scenes.record import PlacedObject, Scene

_BALANCE_STREAM = 0x0B1EC7  # separates the dataset-level object rotation's RNG stream from the scenes' streams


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
    placed, distractors = arrange_objects(chosen, table_size, config, rng)
    placed.sort(key=lambda p: p.obj_id)
    room_half = float(rng.uniform(*config.room_half_size))
    look_at = _objects_centre(placed)
    appearance = config.appearance
    return Scene(
        objects=tuple(placed),
        distractors=tuple(distractors),
        surfaces=table_surfaces(table_size, appearance, rng) + room_surfaces(room_half, appearance, rng),
        lights=sample_lights(config, look_at, rng),
        ambient=float(rng.uniform(*config.ambient)),
        table_size=table_size,
        look_at=look_at,
        exposure=sample_exposure(appearance, rng),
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


def _objects_centre(placed: list[PlacedObject]) -> np.ndarray:
    if not placed:
        return np.array([0.0, 0.0, 0.05])
    corners = []
    for p in placed:
        vertices = p.model.mesh.convex_hull.vertices
        corners.append(transform_points(vertices, p.world_from_obj[:3, :3], p.world_from_obj[:3, 3]))
    points = np.concatenate(corners)
    return (points.min(axis=0) + points.max(axis=0)) / 2
