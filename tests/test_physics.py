"""Physics-based placement on the real YCB-V meshes: settled, in contact, deterministic; the pose prior, the balanced
object rotation, the per-object cache, and the realism statistics of `datagen info` on real shards."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from datagen.cache import CACHE_DIR_ENV
from datagen.format.realism import realism_summary
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.objects import load_bop_models
from datagen.scenes.config import PhysicsConfig, SceneConfig
from datagen.scenes.physics import Simulation, convex_collision_shape, object_collision_shape
from datagen.scenes.placement import stable_poses
from datagen.scenes.sampling import balanced_objects, sample_scene

ROOT = Path(__file__).resolve().parents[1]
OBJ_IDS = [1, 2, 10, 14]  # can, cracker box, banana, mug: cheap to decompose, two of them tall
DROPPING = SceneConfig(
    pose_prior={"upright": 0.3, "stable": 0.0, "drop": 0.7, "clutter": (0.6, 0.8)},
    placement_area=(0.15, 0.3),
    distractors_per_scene=(0, 1),
)


@pytest.fixture(scope="module")
def objects(ycbv_models_dir):
    return load_bop_models(ycbv_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def settled(objects):
    return [sample_scene(objects, DROPPING, np.random.default_rng(seed)) for seed in range(4)]


def lowest_point(objects, placed) -> float:
    pose = placed.world_from_obj
    return float((objects.by_id(placed.obj_id).mesh.vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2].min())


def test_settled_objects_rest_on_the_table(objects, settled):
    for scene in settled:
        assert len(scene.objects) >= 3
        half = scene.table_size / 2
        for placed in scene.objects:
            assert lowest_point(objects, placed) > -2e-3, f"object {placed.obj_id} sinks into the table"
            assert np.all(np.abs(placed.world_from_obj[:2, 3]) < half)


def test_default_scenes_have_objects_in_contact(objects):
    """Standing objects slid side by side (pose_prior.contact, default 0.8) stay in contact after settling: most
    scenes of the default prior have a touching pair, as YCB-Video's tabletops do."""
    scenes = [sample_scene(objects, SceneConfig(), np.random.default_rng(seed)) for seed in range(4)]
    touching: set[tuple[int, int]] = set()
    for index, scene in enumerate(scenes):
        with Simulation(scene.table_size, PhysicsConfig()) as sim:
            bodies = [
                sim.add(object_collision_shape(objects.by_id(p.obj_id).mesh), p.world_from_obj) for p in scene.objects
            ]
            for i, a in enumerate(bodies):
                for b in bodies[i + 1 :]:
                    if sim._pb.getClosestPoints(a, b, 0.003, physicsClientId=sim._client):
                        touching |= {(index, a), (index, b)}
    instances = sum(len(scene.objects) for scene in scenes)
    assert len({index for index, _ in touching}) > len(scenes) // 2, "most scenes have objects in contact"
    assert len(touching) / instances >= 0.4, f"{len(touching)} of {instances} instances touch another"


def test_stack_prior_sets_objects_on_the_tops_of_others(objects):
    """pose_prior.stack stands objects on the flat tops of standing ones (the cracker box, the can), and physics
    leaves them there: resting above the table, on the table's area."""
    config = SceneConfig(
        pose_prior={"upright": 0.5, "stable": 0.0, "drop": 0.0, "stack": 0.5}, distractors_per_scene=(0, 0)
    )
    on_top, instances = 0, 0
    for seed in range(8):
        scene = sample_scene(objects, config, np.random.default_rng(seed))
        instances += len(scene.objects)
        for placed in scene.objects:
            assert np.all(np.abs(placed.world_from_obj[:2, 3]) < scene.table_size / 2)
            on_top += lowest_point(objects, placed) > 0.02  # on another object, not on the table
    assert on_top >= 3, f"{on_top} of {instances} instances stacked"
    # Without it nothing stacks.
    plain = SceneConfig(pose_prior={"stack": 0.0, "drop": 0.0}, distractors_per_scene=(0, 0))
    for seed in range(3):
        for placed in sample_scene(objects, plain, np.random.default_rng(seed)).objects:
            assert lowest_point(objects, placed) < 0.01


def test_settled_scenes_stay_put_when_simulated_again(objects, settled):
    """An independent check of 'at rest': half a second more of simulation moves no object by more than 3 mm."""
    for scene in settled[:2]:
        with Simulation(scene.table_size, PhysicsConfig()) as sim:
            bodies = [
                sim.add(object_collision_shape(objects.by_id(p.obj_id).mesh), p.world_from_obj) for p in scene.objects
            ]
            for d in scene.distractors:  # objects may lean on them
                sim.add(convex_collision_shape(d.mesh()), d.world_from_shape)
            for _ in range(120):
                sim._pb.stepSimulation(physicsClientId=sim._client)
            for body, placed in zip(bodies, scene.objects, strict=True):
                moved = np.linalg.norm(sim.pose(body)[:3, 3] - placed.world_from_obj[:3, 3])
                assert moved < 3e-3, f"object {placed.obj_id} moved {moved * 1000:.1f} mm"


def test_physics_is_deterministic(objects, settled):
    again = sample_scene(objects, DROPPING, np.random.default_rng(0))
    assert [p.obj_id for p in again.objects] == [p.obj_id for p in settled[0].objects]
    for p, q in zip(again.objects, settled[0].objects, strict=True):
        np.testing.assert_array_equal(p.world_from_obj, q.world_from_obj)


def test_default_prior_stands_tall_objects_upright(objects):
    """Most tall objects stand on their base (model z vertical), as in YCB-Video."""
    config = SceneConfig(physics={"enabled": False})
    standing = Counter()
    for seed in range(12):
        for placed in sample_scene(objects, config, np.random.default_rng(seed)).objects:
            standing[placed.obj_id, abs(placed.world_from_obj[2, 2]) > np.cos(np.radians(20))] += 1
    for obj_id in (1, 2):
        assert standing[obj_id, True] / (standing[obj_id, True] + standing[obj_id, False]) >= 0.6


def test_balanced_objects_cover_each_object_equally():
    counts = Counter(i for scene_id in range(3 * 21) for i in balanced_objects(21, 6, 5, scene_id))
    assert set(counts.values()) == {3 * 6}  # exactly per_scene times per cycle of 21 scenes
    for scene_id in range(21):
        chosen = balanced_objects(21, 9, 5, scene_id)
        assert len(set(chosen)) == 9
    assert balanced_objects(21, 6, 5, 4) == balanced_objects(21, 6, 5, 4) != balanced_objects(21, 6, 6, 4)


def test_decompositions_and_stable_poses_are_cached_across_processes(tmp_path: Path, monkeypatch):
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path))
    # A tube is concave: V-HACD splits it into several convex parts (its hull would fill the hole).
    code = (
        "import trimesh; from datagen.scenes.physics import object_collision_shape;"
        "m = trimesh.creation.annulus(r_min=0.03, r_max=0.04, height=0.08);"
        "print(object_collision_shape(m).obj_file)"
    )
    env = {**os.environ, CACHE_DIR_ENV: str(tmp_path), "PYTHONPATH": str(ROOT)}
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    path = Path(first.stdout.strip())
    assert first.stdout.count("\n") == 1 and first.stderr == ""  # no PyBullet banner, no V-HACD progress
    assert path.is_relative_to(tmp_path) and path.read_text().count("o convex_") > 1
    written = path.stat().st_mtime_ns
    second = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert second.stdout.strip() == str(path) and path.stat().st_mtime_ns == written


def test_a_corrupt_cache_entry_is_recomputed(objects, tmp_path: Path, monkeypatch):
    import datagen.scenes.placement as placement

    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path))
    monkeypatch.setattr(placement, "_STABLE_POSES", {})
    box = objects.by_id(2)
    reference = stable_poses(box)
    [entry] = list((tmp_path / "stable_poses").glob("*.npz"))
    entry.write_bytes(b"not an npz")
    monkeypatch.setattr(placement, "_STABLE_POSES", {})
    again = stable_poses(box)
    np.testing.assert_array_equal(again.rotations, reference.rotations)
    assert entry.stat().st_size > 100


def test_realism_statistics_of_generated_and_real_shards(ycbv_models_dir: Path, ycbv_dir: Path, tmp_path: Path):
    from datagen.bop import ImportConfig, import_bop
    from datagen.format.camera import Camera

    # Known truth: physics off, everything upright, camera elevation fixed at 35 deg.
    scene = SceneConfig(
        physics={"enabled": False}, pose_prior={"upright": 1.0, "stable": 0.0, "drop": 0.0}, elevation_deg=(35.0, 35.0)
    )
    config = GeneratorConfig(objects=str(ycbv_models_dir), obj_ids=OBJ_IDS, num_sequences=2, frames_per_sequence=2,
                             sequences_per_shard=2, camera=Camera().scaled(160, 120), scene=scene)  # fmt: skip
    generate_dataset(config, tmp_path / "synth", progress=False)
    synth = realism_summary(tmp_path / "synth")
    assert synth["frames_sampled"] == 4 and synth["upright_fraction"] == 1.0 and synth["stacked_fraction"] == 0.0
    assert abs(synth["camera_elevation_deg"]["p50"] - 35.0) < 4.0
    assert 0.6 <= synth["camera_distance_m"]["p50"] <= 1.3
    assert 0.0 <= synth["clipped_pixel_fraction"] <= 1.0 and synth["objects_per_frame"]["mean"] > 0

    real_root = tmp_path / "ycbv"
    (real_root / "test").mkdir(parents=True)
    (real_root / "test" / "000048").symlink_to(ycbv_dir / "test_sample" / "000048", target_is_directory=True)
    import_bop(
        ImportConfig(dataset_root=real_root, split="test", models_dir=ycbv_models_dir),
        tmp_path / "real",
        progress=False,
    )
    real = realism_summary(tmp_path / "real")
    assert real["objects_per_frame"]["mean"] == 5.0
    assert 10.0 < real["camera_elevation_deg"]["p50"] < 30.0  # frame 48/1 is seen from low (~16 deg)
    assert 0.5 < real["camera_distance_m"]["p50"] < 1.2

    result = subprocess.run(
        [sys.executable, "-m", "datagen.cli", "info", str(tmp_path / "synth"), "--compare", str(tmp_path / "real")],
        capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    for row in (
        "occluded > 10 %",
        "upright",
        "stacked",
        "touching",
        "clipped pixels",
        "brightness",
        "elevation deg",
        "002_master_chef_can",
    ):
        assert row in result.stdout
