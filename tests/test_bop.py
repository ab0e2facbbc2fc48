"""BOP import / export on real files: the real YCB-V test frame 48/1 and shards rendered by the generator."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.bop import BopFormatError, ImportConfig, export_bop, import_bop, load_scene_gt, read_keyframes
from datagen.cli import main as datagen_main
from datagen.format.geometry import project_points
from datagen.format.shards import DatasetError, DatasetReader, completed_shards
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.objects import load_bop_models

FRAME_OBJ_IDS = [1, 6, 14, 19, 20]  # the objects in YCB-V test frame 48/1
GEN_OBJ_IDS = [1, 6, 14]


@pytest.fixture(scope="module")
def real_root(ycbv_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A BOP root whose test split is the real scene 48, symlinked (a symlinked scene folder is allowed)."""
    root = tmp_path_factory.mktemp("ycbv")
    (root / "test").mkdir()
    (root / "test" / "000048").symlink_to(ycbv_dir / "test_sample" / "000048", target_is_directory=True)
    return root


@pytest.fixture(scope="module")
def real_import(real_root: Path, ycbv_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> DatasetReader:
    out = tmp_path_factory.mktemp("imported") / "ds"
    config = ImportConfig(dataset_root=real_root, split="test", models_dir=ycbv_models_dir)
    summary = import_bop(config, out, progress=False)
    assert (summary.frames, summary.instances, summary.shards_written, summary.source) == (
        1,
        5,
        1,
        f"bop:{real_root.name}/test",
    )
    return DatasetReader(out)


@pytest.fixture()
def copied_root(ycbv_dir: Path, tmp_path: Path) -> Path:
    """A writable copy of the real frame for the bad-input tests."""
    root = tmp_path / "ycbv"
    shutil.copytree(ycbv_dir / "test_sample" / "000048", root / "test" / "000048")
    return root


def test_real_frame_labels(real_import: DatasetReader, ycbv_dir: Path, ycbv_models_dir: Path) -> None:
    frame = real_import[0]
    scene_dir = ycbv_dir / "test_sample" / "000048"
    gt = load_scene_gt(scene_dir / "scene_gt.json")[1]
    info = json.loads((scene_dir / "scene_gt_info.json").read_text())["1"]
    labels = frame.labels
    assert (frame.scene_id, frame.im_id, frame.image.shape) == (48, 1, (480, 640, 3))
    assert labels.obj_id.tolist() == FRAME_OBJ_IDS
    np.testing.assert_allclose(frame.K[0], [1066.778, 0.0, 312.9869])
    np.testing.assert_allclose(labels.t, [g["cam_t_m2c"] / 1000.0 for g in gt], rtol=1e-6)
    np.testing.assert_allclose(labels.R, [g["cam_R_m2c"] for g in gt], atol=1e-7)
    np.testing.assert_array_equal(labels.bbox_obj, [i["bbox_obj"] for i in info])
    np.testing.assert_array_equal(labels.px_count_visib, [i["px_count_visib"] for i in info])
    objects = load_bop_models(ycbv_models_dir, FRAME_OBJ_IDS)
    for k, obj_id in enumerate(FRAME_OBJ_IDS):
        x, y, w, h = labels.bbox_obj[k]
        vertices = project_points(objects.by_id(obj_id).mesh.vertices, labels.R[k], labels.t[k], frame.K)
        # The model projected with the imported pose spans BOP's amodal box (BOP: w = x_max - x_min).
        np.testing.assert_allclose(vertices.min(axis=0), [x, y], atol=3.0)
        np.testing.assert_allclose(vertices.max(axis=0), [x + w, y + h], atol=3.0)
        # The IBB-32 keypoints are the projected 3D box, which encloses the object's projection.
        kp = labels.keypoints_2d[k]
        assert kp[:, 0].min() <= x + 1 and kp[:, 1].min() <= y + 1
        assert kp[:, 0].max() >= x + w - 1 and kp[:, 1].max() >= y + h - 1


def test_real_frame_overlay_lands_on_objects(real_import: DatasetReader, tmp_path: Path) -> None:
    frame = real_import[0]
    meta = real_import.objects
    overlay = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
    for k, c in enumerate(meta.class_index(frame.labels.obj_id)):
        points = project_points(meta.model_points[c], frame.labels.R[k], frame.labels.t[k], frame.K)
        x, y, w, h = frame.labels.bbox_visib[k]
        inside = (
            (points[:, 0] >= x - 3)
            & (points[:, 0] <= x + w + 3)
            & (points[:, 1] >= y - 3)
            & (points[:, 1] <= y + h + 3)
        )
        assert inside.mean() > 0.97, f"object {frame.labels.obj_id[k]}: model points leave the visible box"
        hull = cv2.convexHull(np.round(points).astype(np.int32))
        cv2.polylines(overlay, [hull], True, (0, 255, 0), 2)
        for u, v in np.round(frame.labels.keypoints_2d[k, :8]).astype(int):
            cv2.circle(overlay, (int(u), int(v)), 3, (0, 0, 255), -1)
    path = tmp_path / "overlay_48_1.png"
    assert cv2.imwrite(str(path), overlay)
    written = cv2.imread(str(path))
    changed = np.any(written != cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR), axis=2)
    assert path.stat().st_size > 100_000 and 2_000 < changed.sum() < 0.2 * changed.size


def test_real_frame_obj_ids_restriction_drops_instances(real_root: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    config = ImportConfig(dataset_root=real_root, split="test", models_dir=ycbv_models_dir, obj_ids=[6, 20])
    summary = import_bop(config, tmp_path / "ds", progress=False)
    assert (summary.instances, summary.dropped_instances) == (2, 3)
    reader = DatasetReader(tmp_path / "ds")
    assert reader.objects.obj_ids.tolist() == [6, 20] and reader.labels(0)[3].obj_id.tolist() == [6, 20]


@pytest.fixture(scope="module")
def generated(ycbv_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six rendered frames (two sequences, one shard each) with depth and masks, from three real YCB-V models."""
    config = GeneratorConfig(
        objects=str(ycbv_models_dir),
        obj_ids=GEN_OBJ_IDS,
        num_sequences=2,
        frames_per_sequence=3,
        sequences_per_shard=1,
        with_depth=True,
        with_masks=True,
    )
    config = config.model_copy(update={"camera": config.camera.scaled(160, 120)})
    out = tmp_path_factory.mktemp("generated") / "ds"
    generate_dataset(config, out, progress=False)
    return out


@pytest.fixture(scope="module")
def exported(generated: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bop_export")
    summary = export_bop(generated, root, "train_synt", progress=False)
    assert (summary.scenes, summary.frames, summary.with_depth, summary.with_masks) == (2, 6, True, True)
    return root


def test_export_layout(exported: Path, generated: Path) -> None:
    reader = DatasetReader(generated)
    scene = exported / "train_synt" / "000000"
    assert sorted(p.name for p in scene.iterdir()) == [
        "depth",
        "mask_visib",
        "rgb",
        "scene_camera.json",
        "scene_gt.json",
        "scene_gt_info.json",
    ]
    assert not list((exported / "train_synt").glob("*.tmp-*"))
    # JPEG shards are written through byte for byte.
    assert (scene / "rgb" / "000000.jpg").read_bytes() == reader.image_bytes(0)
    info = json.loads((scene / "scene_gt_info.json").read_text())["0"][0]
    assert all(isinstance(v, int) for v in info["bbox_obj"] + info["bbox_visib"])
    camera = json.loads((exported / "camera.json").read_text())
    assert (camera["width"], camera["height"], camera["depth_scale"]) == (160, 120, 0.1)
    models_info = json.loads((exported / "models" / "models_info.json").read_text())
    assert sorted(int(k) for k in models_info) == GEN_OBJ_IDS
    with pytest.raises(BopFormatError, match="already exists"):
        export_bop(generated, exported, "train_synt", progress=False)


def test_export_second_split_needs_same_camera(generated: Path, tmp_path: Path) -> None:
    export_bop(generated, tmp_path, "train_synt", with_depth=False, with_masks=False, progress=False)
    summary = export_bop(generated, tmp_path, "test", with_depth=False, with_masks=False, progress=False)
    assert (summary.scenes, summary.with_depth) == (2, False)
    assert not (tmp_path / "test" / "000000" / "depth").exists()
    camera = json.loads((tmp_path / "camera.json").read_text())
    (tmp_path / "camera.json").write_text(json.dumps({**camera, "fx": 500.0}))
    with pytest.raises(BopFormatError, match=r"camera\.json exists with other content"):
        export_bop(generated, tmp_path, "val", progress=False)
    assert not (tmp_path / "val").exists()


def test_round_trip(exported: Path, generated: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "reimported"
    config = ImportConfig(
        dataset_root=exported,
        split="train_synt",
        models_dir=ycbv_models_dir,
        obj_ids=GEN_OBJ_IDS,
        frames_per_shard=4,
        image_encoding="png",
        with_depth=True,
        with_masks=True,
    )
    summary = import_bop(config, out, progress=False)
    assert (summary.frames, summary.shards, summary.source) == (6, 2, f"bop:{exported.name}/train_synt")
    before, after = DatasetReader(generated), DatasetReader(out)
    np.testing.assert_array_equal(before.scene_ids, after.scene_ids)
    np.testing.assert_array_equal(before.im_ids, after.im_ids)
    for i in range(len(before)):
        a, b = before[i], after[i]
        np.testing.assert_array_equal(a.image, b.image)  # decoded JPEG stored losslessly as PNG
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.mask_visib, b.mask_visib)
        np.testing.assert_array_equal(a.K, b.K)
        la, lb = a.labels, b.labels
        np.testing.assert_array_equal(la.obj_id, lb.obj_id)
        np.testing.assert_allclose(la.R, lb.R, atol=1e-7)
        np.testing.assert_allclose(la.t, lb.t, rtol=1e-6)
        np.testing.assert_allclose(la.bbox_obj, lb.bbox_obj, atol=0.5)  # BOP stores integer boxes
        np.testing.assert_allclose(la.bbox_visib, lb.bbox_visib, atol=0.5)
        np.testing.assert_array_equal(la.px_count_all, lb.px_count_all)
        np.testing.assert_array_equal(la.px_count_visib, lb.px_count_visib)
        np.testing.assert_allclose(la.visib_fract, lb.visib_fract, rtol=1e-6)
        np.testing.assert_allclose(la.keypoints_2d, lb.keypoints_2d, atol=1e-3)


def test_resume_and_workers_give_identical_shards(exported: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    config = ImportConfig(
        dataset_root=exported, split="train_synt", models_dir=ycbv_models_dir, obj_ids=GEN_OBJ_IDS, frames_per_shard=2
    )
    serial = import_bop(config, tmp_path / "a", progress=False)
    parallel = import_bop(config, tmp_path / "b", workers=2, progress=False)
    assert serial.shards == parallel.shards == 3
    sha = {d: {i: r.sha256 for i, r in completed_shards(tmp_path / d).items()} for d in "ab"}
    assert sha["a"] == sha["b"]
    again = import_bop(config, tmp_path / "a", progress=False)
    assert (again.shards_written, again.shards_skipped) == (0, 3)
    with pytest.raises(DatasetError, match="different config"):
        import_bop(config.model_copy(update={"frames_per_shard": 3}), tmp_path / "a", progress=False)


def test_keyframes_and_targets_select_frames(exported: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    keyframes = tmp_path / "keyframe.txt"
    keyframes.write_text("0000/000001\n0001/000000\n0001/000002\n")
    targets = tmp_path / "targets.json"
    targets.write_text(
        json.dumps(
            [
                {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1},
                {"scene_id": 0, "im_id": 1, "obj_id": 6, "inst_count": 1},
            ]
        )
    )
    assert read_keyframes(keyframes) == [(0, 1), (1, 0), (1, 2)]
    kwargs = dict(dataset_root=exported, split="train_synt", models_dir=ycbv_models_dir, obj_ids=GEN_OBJ_IDS)
    import_bop(ImportConfig(keyframes_file=keyframes, **kwargs), tmp_path / "k", progress=False)
    reader = DatasetReader(tmp_path / "k")
    assert list(zip(reader.scene_ids.tolist(), reader.im_ids.tolist(), strict=True)) == [(0, 1), (1, 0), (1, 2)]
    config = ImportConfig(keyframes_file=keyframes, targets_file=targets, **kwargs)
    import_bop(config, tmp_path / "kt", progress=False)
    reader = DatasetReader(tmp_path / "kt")
    assert list(zip(reader.scene_ids.tolist(), reader.im_ids.tolist(), strict=True)) == [(0, 1), (1, 2)]
    import_bop(ImportConfig(scene_ids=[1], im_ids=[0, 2], **kwargs), tmp_path / "s", progress=False)
    assert DatasetReader(tmp_path / "s").im_ids.tolist() == [0, 2]


def _expect_error(root: Path, out: Path, match: str, ycbv_models_dir: Path, **kwargs: object) -> None:
    with pytest.raises(BopFormatError, match=match):
        import_bop(
            ImportConfig(dataset_root=root, split="test", models_dir=ycbv_models_dir, **kwargs), out, progress=False
        )
    assert not out.exists(), "bad input must leave no dataset directory behind"


def test_missing_scene_gt_info(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    (copied_root / "test" / "000048" / "scene_gt_info.json").unlink()
    _expect_error(copied_root, tmp_path / "out", r"000048/scene_gt_info\.json is missing", ycbv_models_dir)


def test_count_mismatch(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    path = copied_root / "test" / "000048" / "scene_gt_info.json"
    info = json.loads(path.read_text())
    info["1"].pop()
    path.write_text(json.dumps(info))
    _expect_error(
        copied_root,
        tmp_path / "out",
        r"scene_gt_info\.json: image 1 has 4 instances but .*scene_gt\.json lists 5",
        ycbv_models_dir,
    )


def test_unknown_object_id(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    path = copied_root / "test" / "000048" / "scene_gt.json"
    gt = json.loads(path.read_text())
    gt["1"][2]["obj_id"] = 99
    path.write_text(json.dumps(gt))
    _expect_error(
        copied_root, tmp_path / "out", r"scene_gt\.json: image 1 instance 2 has object id 99", ycbv_models_dir
    )


def test_missing_rgb(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    (copied_root / "test" / "000048" / "rgb" / "000001.png").unlink()
    _expect_error(copied_root, tmp_path / "out", r"000048/rgb/000001\.png \(or \.jpg\) is missing", ycbv_models_dir)


def test_image_size_differs_from_camera(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    camera = {"cx": 156.5, "cy": 120.7, "fx": 533.4, "fy": 533.7, "width": 320, "height": 240, "depth_scale": 0.1}
    (copied_root / "camera.json").write_text(json.dumps(camera))
    _expect_error(
        copied_root, tmp_path / "out", r"rgb/000001\.png is 640x480 but .*camera\.json says 320x240", ycbv_models_dir
    )


def test_keyframe_escaping_root(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    keyframes = tmp_path / "keyframe.txt"
    keyframes.write_text("0048/000001\n../../0048/000001\n")
    _expect_error(
        copied_root,
        tmp_path / "out",
        r"keyframe\.txt line 2: .* points outside the dataset root",
        ycbv_models_dir,
        keyframes_file=keyframes,
    )


def test_symlinked_file_escaping_scene(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    rgb = copied_root / "test" / "000048" / "rgb" / "000001.png"
    outside = tmp_path / "elsewhere.png"
    shutil.move(rgb, outside)
    rgb.symlink_to(outside)
    _expect_error(
        copied_root, tmp_path / "out", r"rgb/000001\.png is a symlink to .*outside its scene folder", ycbv_models_dir
    )


def test_missing_masks_when_requested(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    _expect_error(
        copied_root, tmp_path / "out", r"mask_visib/000001_000000\.png is missing", ycbv_models_dir, with_masks=True
    )


def test_cli_import_export(
    exported: Path, copied_root: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (copied_root / "test" / "000048" / "scene_camera.json").unlink()
    rc = datagen_main(["import-bop", str(copied_root), "test", str(tmp_path / "bad"), "--models", str(ycbv_models_dir)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("datagen: error: ") and "scene_camera.json is missing" in err and "\n" not in err
    out = tmp_path / "ds"
    args = [
        "import-bop",
        str(exported),
        "train_synt",
        str(out),
        "--models",
        str(ycbv_models_dir),
        "--obj-ids",
        "1,6,14",
        "--scene-ids",
        "1",
        "--no-progress",
    ]
    assert datagen_main(args) == 0
    assert "3 frames from 1 scenes" in capsys.readouterr().out
    assert datagen_main(["export-bop", str(out), str(tmp_path / "bop"), "--split", "test", "--no-progress"]) == 0
    assert sorted(p.name for p in (tmp_path / "bop" / "test" / "000001" / "rgb").iterdir()) == [
        "000000.jpg",
        "000001.jpg",
        "000002.jpg",
    ]


def test_failure_in_a_worker_keeps_completed_shards_only(exported: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "bop"
    shutil.copytree(exported, root)
    # Mask sizes are only checked when decoding (train_pbr has too many masks to open twice): a failure mid-import.
    mask = root / "train_synt" / "000001" / "mask_visib" / "000000_000000.png"
    assert cv2.imwrite(str(mask), np.zeros((60, 80), np.uint8))
    out = tmp_path / "ds"
    with pytest.raises(BopFormatError, match=r"000001/mask_visib/000000_000000\.png is 80x60, its image .* is not"):
        config = ImportConfig(
            dataset_root=root,
            split="train_synt",
            models_dir=ycbv_models_dir,
            obj_ids=GEN_OBJ_IDS,
            frames_per_shard=1,
            with_masks=True,
        )
        import_bop(config, out, progress=False)
    assert sorted(completed_shards(out)) == [0, 1, 2]
    assert sorted(p.name for p in out.glob("shard_*")) == ["shard_000000.h5", "shard_000001.h5", "shard_000002.h5"]
