"""verify_dataset on real, deliberately damaged datasets: every problem is found and names its shard."""

import json
import multiprocessing
import os
import re
import shutil
import signal
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_shards import CONFIG, make_object_set_meta, write_shard
from test_shards import make_frames as make_random_frames

from datagen.format.atomic import file_sha256
from datagen.format.label_rules import COVER_RULE, KEYPOINT_RULE, VISIBLE_INSIDE_RULE
from datagen.format.objects import OBJECT_SET_TOLERANCE_M, ObjectSetMismatchError
from datagen.format.shards import (
    DatasetError,
    DatasetReader,
    ShardWriter,
    completed_shards,
    incomplete_files,
    init_dataset,
    planned_shards,
)
from datagen.format.summary import dataset_summary, format_summary
from datagen.format.verify import read_listing, verify_dataset
from yolopose.data.dataset import DataConfig, PoseDataset, SourceConfig

BAD = "shard_000001.h5"


def make_frames(seed: int, count: int, scene_id: int = 0) -> list:
    """test_shards' frames, with each visible box inside its amodal box as verify requires (their boxes are random)."""
    frames = make_random_frames(seed, count, scene_id)
    for frame in frames:
        box = frame.labels.bbox_obj
        frame.labels.bbox_visib = np.column_stack([box[:, :2] + box[:, 2:] / 4, box[:, 2:] / 2]).astype(np.float32)
    return frames


def make_dataset(root: Path, objects, shard_frames: tuple[int, ...]) -> None:
    init_dataset(root, CONFIG)
    for s, n in enumerate(shard_frames):
        write_shard(root, s, make_frames(100 + s, n, scene_id=s), objects)


@pytest.fixture(scope="session")
def objects():
    return make_object_set_meta()


@pytest.fixture
def dataset(tmp_path: Path, objects) -> Path:
    root = tmp_path / "data"
    make_dataset(root, objects, shard_frames=(3, 4))
    return root


def verify(root: Path) -> list[str]:
    return verify_dataset(root, progress=False)


def assert_only_bad_shard(problems: list[str], *fragments: str) -> None:
    assert problems, "expected problems"
    assert all(p.startswith(f"{BAD}: ") for p in problems), problems
    for fragment in fragments:
        assert any(fragment in p for p in problems), (fragment, problems)


def edit(root: Path, edit_file) -> None:
    with h5py.File(root / BAD, "r+") as shard:
        edit_file(shard)


def test_a_clean_dataset_has_no_problems(dataset: Path):
    assert verify(dataset) == []


def test_flipped_bytes_are_found(dataset: Path):
    path = dataset / BAD
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 16] = bytes(b ^ 0xFF for b in data[middle : middle + 16])
    path.write_bytes(bytes(data))
    assert_only_bad_shard(verify(dataset), "sha256 checksum does not match")


def test_a_truncated_file_is_found(dataset: Path):
    path = dataset / BAD
    path.write_bytes(path.read_bytes()[:4096])
    assert_only_bad_shard(verify(dataset), "size is 4096 bytes", "cannot be read as HDF5")


def test_a_wrong_keypoint_shape_is_found(dataset: Path):
    def eight_keypoints(shard: h5py.File) -> None:
        count = len(shard["keypoints_2d"])
        del shard["keypoints_2d"]
        shard.create_dataset("keypoints_2d", data=np.zeros((count, 8, 2), np.float32))

    edit(dataset, eight_keypoints)
    assert_only_bad_shard(verify(dataset), "keypoints_2d is (", "expected (", "the manifest says")


def test_instance_slices_that_do_not_cover_the_instances_are_found(dataset: Path):
    def shift(shard: h5py.File) -> None:
        shard["inst_start"][-1] += 1

    edit(dataset, shift)
    assert_only_bad_shard(verify(dataset), "inst_start / inst_count do not cover")


def test_a_bad_rotation_is_found_with_its_instance_and_frame(tmp_path: Path, objects):
    frames = make_frames(0, 4)
    frames[2].labels.R[0] *= 1.1  # frame 2 holds instances 3 and 4 (frames hold 0, 1, 2, 3 instances)
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, make_frames(1, 2), objects)
    write_shard(tmp_path, 1, frames, objects)
    assert verify(tmp_path) == [
        f"{BAD}: R is not a rotation (orthonormal with det +1 within 0.001): 1 instances (first: instance 1, frame 2)"
    ]


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda labels: labels.t[:, 2].__imul__(-1), "t_z is not positive"),
        (lambda labels: labels.visib_fract.__iadd__(1.5), "visib_fract is outside [0, 1]"),
        (lambda labels: labels.px_count_visib.__iadd__(10_000), "px_count_visib exceeds px_count_all"),
        (lambda labels: labels.bbox_visib[:, 3].__isub__(100), "negative width or height"),
        (lambda labels: labels.keypoints_2d.__imul__(np.nan), "values are not finite"),
    ],
)
def test_values_out_of_range_are_found(tmp_path: Path, objects, damage, message: str):
    frames = make_frames(0, 3)
    damage(frames[2].labels)
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, make_frames(1, 1), objects)
    write_shard(tmp_path, 1, frames, objects)
    assert_only_bad_shard(verify(tmp_path), message, "frame 2")


def test_unknown_object_ids_and_a_wrong_image_size_are_found(dataset: Path):
    def damage(shard: h5py.File) -> None:
        shard["obj_id"][0] = 42
        shard["image_size"][1] = (10, 10)

    edit(dataset, damage)
    assert_only_bad_shard(verify(dataset), "obj_id is not in the shard's object set", "images of frame 1 decodes to")


def test_missing_attributes_and_datasets_are_found(dataset: Path):
    def damage(shard: h5py.File) -> None:
        del shard.attrs["format"]
        del shard["visib_fract"]

    edit(dataset, damage)
    assert_only_bad_shard(verify(dataset), "attributes ['format'] are missing", "datasets ['visib_fract'] are missing")


def test_a_listed_file_that_is_missing_and_an_unlisted_shard_are_found(dataset: Path):
    shutil.copy(dataset / BAD, dataset / "shard_000009.h5")
    (dataset / BAD).unlink()
    assert verify(dataset) == [
        f"{BAD}: listed in the manifest but the file is missing",
        "shard_000009.h5: incomplete (not in the manifest; resume regenerates it)",
    ]


def test_a_missing_manifest_is_one_problem(tmp_path: Path):
    problems = verify(tmp_path)
    assert len(problems) == 1 and "manifest.json is missing" in problems[0]


def _write_and_get_killed(root: Path, objects) -> None:
    writer = ShardWriter(root, 2, objects=objects, source="generated", seed=0, config=CONFIG)
    writer.add(make_frames(5, 1)[0])
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_writer_leaves_an_unlisted_temp_file_that_verify_reports(dataset: Path, objects):
    child = multiprocessing.get_context("fork").Process(target=_write_and_get_killed, args=(dataset, objects))
    child.start()
    child.join(timeout=60)
    assert child.exitcode == -signal.SIGKILL
    temp = dataset / f"shard_000002.h5.tmp-{child.pid}"
    assert temp.is_file()
    assert sorted(completed_shards(dataset)) == [0, 1]
    assert len(DatasetReader(dataset)) == 7
    assert incomplete_files(dataset) == [temp]
    assert verify(dataset) == [f"{temp.name}: incomplete (temp file of an interrupted writer, not in the manifest)"]


def test_summary_counts_and_text(dataset: Path, objects):
    summary = dataset_summary(dataset)
    assert json.loads(json.dumps(summary)) == summary
    assert (summary["shards"], summary["frames"], summary["sequences"]) == (2, 7, 2)
    instances = sum(i % 4 for i in range(3)) + sum(i % 4 for i in range(4))
    assert summary["instances"] == instances == sum(summary["instances_per_object"].values())
    assert list(summary["instances_per_object"]) == list(objects.names)
    assert sum(summary["visibility_histogram"]["counts"]) == instances
    assert len(summary["visibility_histogram"]["bin_edges"]) == 11
    assert summary["image_sizes"] == [{"height": 48, "width": 64, "frames": 7}]
    text = format_summary(summary)
    assert "7 in 2 sequences" in text and "64 x 48 px" in text and "box_5" in text


def test_the_next_writer_of_a_killed_shard_removes_its_orphan(dataset: Path, objects):
    """Every producer (generator, BOP import) writes through ShardWriter, so the clean-up holds for all of them."""
    child = multiprocessing.get_context("fork").Process(target=_write_and_get_killed, args=(dataset, objects))
    child.start()
    child.join(timeout=60)
    orphan = dataset / f"shard_000002.h5.tmp-{child.pid}"
    assert orphan.is_file()
    with ShardWriter(dataset, 2, objects=objects, source="bop:ycbv/test", seed=0, config=CONFIG) as writer:
        assert not orphan.exists()
        writer.add(make_frames(5, 1)[0])
        writer.commit()
    assert verify(dataset) == []


def _rehash(root: Path) -> None:
    """Update the manifest's size and sha256 of the edited shard, as a careless tool would."""
    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["shards"]:
        if entry["file"] == BAD:
            entry["sha256"] = file_sha256(root / BAD)
            entry["bytes"] = (root / BAD).stat().st_size
    (root / "manifest.json").write_text(json.dumps(manifest))


def test_shifted_keypoints_with_an_updated_checksum_are_found(dataset: Path):
    edit(dataset, lambda shard: shard["keypoints_2d"].__setitem__(2, shard["keypoints_2d"][2] + 50.0))
    _rehash(dataset)
    assert verify(dataset) == [
        f"{BAD}: {KEYPOINT_RULE}: 1 instances (first: instance 2, frame 2)"  # frames hold 0, 1, 2, 3 instances
    ]


def test_a_bbox_obj_outside_the_projected_box_is_found(dataset: Path):
    def shift(shard: h5py.File) -> None:  # the visible box moves with it: only the projected 3D box disagrees
        for name in ("bbox_obj", "bbox_visib"):
            shard[name][3] = shard[name][3] + [30.0, 0.0, 0.0, 0.0]

    edit(dataset, shift)
    _rehash(dataset)
    assert verify(dataset) == [f"{BAD}: {COVER_RULE}: 1 instances (first: instance 3, frame 3)"]


@pytest.mark.parametrize(("grow_px", "found"), [(0.9, False), (1.5, True)])
def test_a_visible_box_outside_the_amodal_box_is_found(dataset: Path, grow_px: float, found: bool):
    """bbox_visib may stick out of bbox_obj by at most a pixel (the tolerance of label images drawn elsewhere)."""

    def widen(shard: h5py.File) -> None:
        shard["bbox_visib"][3] = shard["bbox_obj"][3] + [0.0, 0.0, grow_px, 0.0]

    edit(dataset, widen)
    _rehash(dataset)
    problem = f"{BAD}: {VISIBLE_INSIDE_RULE}: 1 instances (first: instance 3, frame 3)"
    assert verify(dataset) == ([problem] if found else [])


def test_the_reader_verifies_checksums_on_open_unless_told_not_to(dataset: Path, objects):
    edit(dataset, lambda shard: shard["t"].__setitem__(0, shard["t"][0] * 1.01))
    message = rf"{BAD}: sha256 checksum does not match the manifest"
    with pytest.raises(DatasetError, match=message):
        DatasetReader(dataset)
    assert len(DatasetReader(dataset, verify_checksums=False)) == 7  # sizes only: the edit kept the size
    # The loaders (training, evaluation, predict) open their sources through data.verify_checksums.
    config = DataConfig(sources=[SourceConfig(path=dataset)])
    with pytest.raises(DatasetError, match=message):
        PoseDataset(config.sources[0], config, input_size=(48, 64))
    unchecked = config.model_copy(update={"verify_checksums": False})
    assert len(PoseDataset(unchecked.sources[0], unchecked, input_size=(48, 64))) == 7


def test_an_invisible_instance_with_the_no_box_passes(tmp_path: Path, objects):
    """BOP keeps instances without visible pixels, with bbox_visib [-1, -1, -1, -1]: valid, not a negative box."""
    frames = make_frames(0, 3)
    labels = frames[2].labels
    labels.bbox_visib[0] = -1.0
    labels.px_count_visib[0], labels.visib_fract[0] = 0, 0.0
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, frames, objects)
    assert verify(tmp_path) == []


def test_shards_of_other_keypoints_are_refused_by_the_reader_and_verify(tmp_path: Path, objects):
    """The shards of one dataset follow the one object-set rule: the same ids are not enough."""
    moved = objects.keypoints_ibb.copy()
    moved[0, :, 0] += 2 * OBJECT_SET_TOLERANCE_M  # object 1's keypoints, 2 mm along x: another mesh of it
    root = tmp_path / "data"
    init_dataset(root, CONFIG)
    write_shard(root, 0, make_frames(100, 3, scene_id=0), objects)
    write_shard(root, 1, make_frames(101, 3, scene_id=1), replace(objects, keypoints_ibb=moved))

    def mismatch(shard: Path, first: Path) -> str:
        return rf"^{re.escape(str(shard))}: object 1 \(box_1\) has other keypoints_ibb than {re.escape(str(first))} "

    with pytest.raises(ObjectSetMismatchError, match=mismatch(root / BAD, root / "shard_000000.h5")) as info:
        DatasetReader(root)
    assert "\n" not in str(info.value) and "(up to 2.0 mm apart" in str(info.value)
    problems = [p for p in verify(root) if "other keypoints_ibb" in p]
    assert len(problems) == 1 and re.match(mismatch(Path(BAD), Path("shard_000000.h5")), problems[0]), problems
    assert "\n" not in problems[0]


def test_planned_shards_that_are_not_written_are_named(tmp_path: Path, objects):
    root = tmp_path / "data"
    init_dataset(root, CONFIG, planned_shards=5)
    for s in (0, 2):  # e.g. two tasks of a five-task job array finished
        write_shard(root, s, make_frames(100 + s, 2, scene_id=s), objects)
    assert verify(root) == ["manifest.json: shards not written yet: 1, 3-4 (3 of the 5 planned)"]
    assert verify_dataset(root, allow_partial=True, progress=False) == []
    listing = read_listing(root)
    assert (listing.planned, listing.missing) == (5, [1, 3, 4])
    (root / "shard_000003.h5.tmp-4242").write_bytes(b"running")  # a task still writing its shard: expected
    (root / "shard_000000.h5.tmp-4243").write_bytes(b"stale")  # of a shard that is listed already: a leftover
    assert verify_dataset(root, allow_partial=True, progress=False) == [
        "shard_000000.h5.tmp-4243: incomplete (temp file of an interrupted writer, not in the manifest)"
    ]
    assert len(verify(root)) == 3  # a complete set may hold no temp file at all
    for temp in root.glob("*.tmp-*"):
        temp.unlink()
    edit_manifest = json.loads((root / "manifest.json").read_text())
    (root / "manifest.json").write_text(json.dumps({**edit_manifest, "planned_shards": 2}))
    assert verify(root) == ["manifest.json: shards not written yet: 1 (1 of the 2 planned)",
                            "manifest.json: lists shards 2 beyond the 2 planned shards"]  # fmt: skip
    (root / "manifest.json").write_text(json.dumps({**edit_manifest, "planned_shards": "five"}))
    assert verify(root) == [f"{root / 'manifest.json'}: planned_shards must be a positive integer"]


def test_a_resume_records_the_plan_in_a_manifest_without_one(tmp_path: Path):
    root = tmp_path / "data"
    init_dataset(root, CONFIG)
    listing = read_listing(root)
    assert planned_shards(root) is None and (listing.planned, listing.missing) == (None, [])
    init_dataset(root, CONFIG, planned_shards=3)
    assert planned_shards(root) == 3
    init_dataset(root, CONFIG, planned_shards=3)  # recorded once; the config check is unchanged
    assert planned_shards(root) == 3
