"""The generator driver with real rendering and real shards: shard plan, resume, shard ranges, workers, real meshes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from datagen.format.camera import Camera
from datagen.format.objects import ObjectSetError
from datagen.format.shards import INSTANCE_FIELDS, DatasetError, DatasetReader, completed_shards
from datagen.format.shards.schema import LOCK_NAME, MANIFEST_NAME, WRITERS_LOCK_NAME
from datagen.generate import GeneratorConfig, check_shard_range, generate_dataset

SMALL_CAMERA = Camera().scaled(160, 120)


def tiny_config(**overrides) -> GeneratorConfig:
    """3 built-in objects, 3 sequences of 2 frames, 2 sequences per shard (so the last shard is shorter), 160x120."""
    values = dict(
        obj_ids=[1, 2, 5],
        num_sequences=3,
        frames_per_sequence=2,
        sequences_per_shard=2,
        seed=7,
        camera=SMALL_CAMERA,
    )
    values.update(overrides)
    return GeneratorConfig(**values)


def manifest_shards(root: Path) -> list[dict]:
    return json.loads((root / "manifest.json").read_text())["shards"]


def assert_same_dataset(a: Path, b: Path) -> None:
    """Same manifest shard list (names, counts, sha256) and, frame by frame, identical images and labels."""
    layout = [{k: s[k] for k in ("file", "shard_index", "frames", "instances")} for s in manifest_shards(a)]
    assert layout == [{k: s[k] for k in ("file", "shard_index", "frames", "instances")} for s in manifest_shards(b)]
    reader_a, reader_b = DatasetReader(a), DatasetReader(b)
    assert len(reader_a) == len(reader_b) > 0
    for i in range(len(reader_a)):
        frame_a, frame_b = reader_a[i], reader_b[i]
        assert (frame_a.scene_id, frame_a.im_id) == (frame_b.scene_id, frame_b.im_id)
        np.testing.assert_array_equal(frame_a.image, frame_b.image)
        np.testing.assert_array_equal(frame_a.K, frame_b.K)
        for name in INSTANCE_FIELDS:
            a_values, b_values = getattr(frame_a.labels, name), getattr(frame_b.labels, name)
            np.testing.assert_array_equal(a_values, b_values, err_msg=f"frame {i} labels.{name}")
    # Byte-identical files last: a content difference above says more than a checksum difference.
    assert manifest_shards(a) == manifest_shards(b)


def leftovers(root: Path) -> list[str]:
    """Files that are neither the manifest, the dataset's lock files nor a committed shard."""
    kept = {s["file"] for s in manifest_shards(root)} | {MANIFEST_NAME, LOCK_NAME, WRITERS_LOCK_NAME}
    return sorted(p.name for p in root.iterdir() if p.name not in kept)


def test_shard_plan_holds_whole_sequences_and_a_shorter_last_shard():
    config = tiny_config(num_sequences=7, sequences_per_shard=3)
    assert config.num_shards == 3
    assert [list(config.shard_scene_ids(s)) for s in range(3)] == [[0, 1, 2], [3, 4, 5], [6]]
    assert [config.shard_frames(s) for s in range(3)] == [6, 6, 2]


def test_default_shards_have_hundreds_of_frames():
    config = GeneratorConfig()
    assert 200 <= config.sequences_per_shard * config.frames_per_sequence <= 1000


@pytest.mark.parametrize(
    "overrides",
    [
        {"frames_per_sequence": -3},
        {"num_sequences": 0},
        {"sequences_per_shard": 0},
        {"sequences_per_shard": 1000, "frames_per_sequence": 1000},
        {"jpeg_quality": 101},
        {"min_visib_fract": 1.5},
        {"image_encoding": "webp"},
        {"obj_ids": []},
        {"unknown_field": 1},
    ],
)
def test_impossible_configs_are_rejected(overrides):
    with pytest.raises(ValidationError):
        tiny_config(**overrides)


def test_objects_source_is_stored_in_a_resumable_form(tmp_path: Path, monkeypatch):
    assert tiny_config(objects=None).objects == "builtin"
    monkeypatch.chdir(tmp_path)
    assert tiny_config(objects="models").objects == str(tmp_path / "models")


def test_shard_range_must_lie_inside_the_plan():
    config = tiny_config()
    assert check_shard_range(config, None) == range(2)
    for bad in (range(1, 1), range(-1, 1), range(0, 3)):
        with pytest.raises(ValueError, match="shard range"):
            check_shard_range(config, bad)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The tiny dataset generated in one uninterrupted, single-worker run."""
    root = tmp_path_factory.mktemp("reference") / "data"
    records = generate_dataset(tiny_config(), root, progress=False)
    assert [r.shard_index for r in records] == [0, 1]
    assert [r.frames for r in records] == [4, 2]
    return root


def test_resume_skips_committed_shards(reference: Path):
    before = {p.name: p.stat().st_mtime_ns for p in reference.glob("shard_*.h5")}
    records = generate_dataset(tiny_config(), reference, progress=False)
    assert [r.shard_index for r in records] == [0, 1]
    assert {p.name: p.stat().st_mtime_ns for p in reference.glob("shard_*.h5")} == before


def test_shard_ranges_generated_separately_equal_one_run(reference: Path, tmp_path: Path):
    root = tmp_path / "data"
    records = generate_dataset(tiny_config(), root, shard_range=range(1, 2), progress=False)
    assert [r.shard_index for r in records] == [1]
    assert sorted(completed_shards(root)) == [1]
    generate_dataset(tiny_config(), root, shard_range=range(0, 1), progress=False)
    assert_same_dataset(root, reference)
    assert leftovers(root) == []


def test_two_workers_equal_one(reference: Path, tmp_path: Path):
    root = tmp_path / "data"
    generate_dataset(tiny_config(), root, workers=2, progress=False)
    assert_same_dataset(root, reference)
    assert leftovers(root) == []


def test_resume_with_another_config_fails_and_changes_nothing(reference: Path):
    before = sorted(p.name for p in reference.iterdir())
    with pytest.raises(DatasetError):
        generate_dataset(tiny_config(seed=8), reference, progress=False)
    assert sorted(p.name for p in reference.iterdir()) == before


def test_unknown_object_id_writes_nothing(tmp_path: Path):
    with pytest.raises(ObjectSetError):
        generate_dataset(tiny_config(obj_ids=[1, 99]), tmp_path / "data", progress=False)
    assert not (tmp_path / "data").exists()


def test_scene_object_ids_outside_the_set_write_nothing(tmp_path: Path):
    with pytest.raises(ObjectSetError, match="scene.obj_ids"):
        generate_dataset(tiny_config(scene={"obj_ids": (1, 7)}), tmp_path / "data", progress=False)
    assert not (tmp_path / "data").exists()


def test_real_ycbv_meshes(ycbv_models_dir: Path, tmp_path: Path):
    config = tiny_config(objects=str(ycbv_models_dir), obj_ids=[2, 5, 14], num_sequences=1, frames_per_sequence=2)
    root = tmp_path / "data"
    generate_dataset(config, root, progress=False)
    reader = DatasetReader(root)
    assert len(reader) == 2
    assert reader.objects.names == ("003_cracker_box", "006_mustard_bottle", "025_mug")
    # BOP meshes are in millimetres; the object set must hold them in metres.
    assert np.all((reader.objects.diameters > 0.05) & (reader.objects.diameters < 0.5))
    assert sum(len(reader.labels(i)[3]) for i in range(len(reader))) > 0


def test_scenes_without_objects_give_frames_without_labels(tmp_path: Path):
    """objects_per_scene (0, k): an empty table is a valid negative frame, not a crash that every rerun repeats."""
    from datagen.format.verify import verify_dataset
    from datagen.scenes.config import SceneConfig

    generate_dataset(tiny_config(scene=SceneConfig(objects_per_scene=(0, 0))), tmp_path, progress=False)
    reader = DatasetReader(tmp_path)
    assert len(reader) > 0 and all(len(reader.labels(i)[3]) == 0 for i in range(len(reader)))
    assert verify_dataset(tmp_path, progress=False) == []


def test_a_non_empty_directory_that_is_not_a_dataset_is_refused(tmp_path: Path):
    (tmp_path / "notes.txt").write_text("my thesis")
    with pytest.raises(DatasetError, match="not empty and not a dataset.*notes.txt"):
        generate_dataset(tiny_config(), tmp_path, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_resume_refuses_changed_model_files(ycbv_models_dir: Path, tmp_path: Path):
    """The manifest records the sha256 of every PLY and texture; a texture changed between runs is named."""
    import shutil

    import cv2

    models = tmp_path / "models"
    models.mkdir()
    info = json.loads((ycbv_models_dir / "models_info.json").read_text())
    (models / "models_info.json").write_text(json.dumps({"2": info["2"]}))
    for name in ("obj_000002.ply", "obj_000002.png"):
        shutil.copyfile(ycbv_models_dir / name, models / name)
    config = tiny_config(objects=str(models), obj_ids=[2], num_sequences=2, sequences_per_shard=1,
                         frames_per_sequence=1, camera=Camera().scaled(64, 48))  # fmt: skip
    root = tmp_path / "data"
    generate_dataset(config, root, shard_range=range(0, 1), progress=False)
    stored = json.loads((root / MANIFEST_NAME).read_text())["config"]["model_files"]
    assert sorted(stored) == ["obj_000002.ply", "obj_000002.png"] and all(len(v) == 64 for v in stored.values())
    texture = cv2.imread(str(models / "obj_000002.png"))
    cv2.imwrite(str(models / "obj_000002.png"), 255 - texture)  # still a valid texture, another one
    with pytest.raises(DatasetError, match=r"model file .*obj_000002\.png changed since dataset"):
        generate_dataset(config, root, progress=False)
    assert len(manifest_shards(root)) == 1


def test_physics_scenes_resume_byte_identical(ycbv_models_dir: Path, tmp_path: Path):
    """Settled (PyBullet) scenes on the real meshes: shard ranges run separately and two workers equal one run."""
    from datagen.scenes.config import SceneConfig

    scene = SceneConfig(pose_prior={"upright": 0.4, "stable": 0.0, "drop": 0.6})
    config = tiny_config(objects=str(ycbv_models_dir), obj_ids=[1, 2, 10, 14], sequences_per_shard=1, scene=scene)
    assert config.scene.physics.enabled
    generate_dataset(config, tmp_path / "one", progress=False)
    generate_dataset(config, tmp_path / "split", shard_range=range(2, 3), progress=False)
    generate_dataset(config, tmp_path / "split", workers=2, progress=False)
    assert_same_dataset(tmp_path / "split", tmp_path / "one")
