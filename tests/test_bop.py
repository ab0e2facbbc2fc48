"""BOP import / export on real files: the real YCB-V test frame 48/1 and shards rendered by the generator."""

import json
import re
import shlex
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.bop import BopFormatError, ImportConfig, export_bop, import_bop, load_scene_gt, read_keyframes
from datagen.cli import main as datagen_main
from datagen.format.codecs import CodecError, decode_image
from datagen.format.geometry import project_points
from datagen.format.shards import DatasetError, DatasetReader, completed_shards
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.importing import ImportFormatError
from datagen.objects import load_bop_models
from yolopose.evaluate.evaluator import bop_results_name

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
    # The shards' pixel convention (OpenCV: pixel i centred at i) is BOP's shifted by half a pixel.
    np.testing.assert_array_equal(labels.bbox_obj, np.array([i["bbox_obj"] for i in info]) + [0.5, 0.5, 0, 0])
    np.testing.assert_array_equal(labels.bbox_visib, np.array([i["bbox_visib"] for i in info]) + [0.5, 0.5, 0, 0])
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
    )  # depth and masks are not asked for: the export wrote them, so the import reads them back
    summary = import_bop(config, out, progress=False)
    name = exported.name.replace("_", "")  # the root folder's name, letters and digits only
    assert (summary.frames, summary.shards, summary.source) == (6, 2, f"bop:{name}/train_synt")
    assert summary.extras == ("depth", "mask_visib")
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
    with pytest.raises(ImportFormatError, match=match):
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


def _principal_point_outside(cameras: dict) -> None:
    cameras["1"]["cam_K"][2] = 700.0  # cx beyond the 640 px wide image (a K of a larger one)


def _cam_K_cut_short(cameras: dict) -> None:
    cameras["1"]["cam_K"] = cameras["1"]["cam_K"][:8]


def _cam_K_missing(cameras: dict) -> None:
    del cameras["1"]["cam_K"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            _principal_point_outside,
            r"image 1 cam_K: the principal point \(700\.0, 241\.3109\) lies outside the 640x480 image",
        ),
        (_cam_K_cut_short, r"image 1 cam_K: intrinsics need 9 finite values, got \[1066\.778, .*\]"),
        (_cam_K_missing, r"image 1: a camera entry needs cam_K"),
    ],
)
def test_bad_cam_K_is_one_line_naming_the_file_and_image(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str], change, message: str
) -> None:
    """cam_K is checked as a Camera of its image (datagen.format.camera: the one check of K)."""
    path = copied_root / "test" / "000048" / "scene_camera.json"
    _edit_json(path, change)
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), "--models", str(ycbv_models_dir))
    assert re.fullmatch(rf"datagen: error: {re.escape(str(path))}: {message}", err), err
    assert not (tmp_path / "out").exists()


def test_a_dataset_camera_json_is_checked_as_a_camera(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    camera = {"cx": 312.9869, "cy": 241.3109, "fx": 0.0, "fy": 1067.487, "width": 640, "height": 480}
    (copied_root / "camera.json").write_text(json.dumps(camera))
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), "--models", str(ycbv_models_dir))
    assert err == f"datagen: error: {copied_root / 'camera.json'}: fx: Input should be greater than 0 (got 0.0)"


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


# --- import checks as strict as verify ---------------------------------------------------------------------------


def _edit_json(path: Path, change) -> None:
    content = json.loads(path.read_text())
    change(content)
    path.write_text(json.dumps(content))


def _scale_R(gt: dict) -> None:
    gt["1"][2]["cam_R_m2c"] = [2.0 * v for v in gt["1"][2]["cam_R_m2c"]]


def _negative_t_z(gt: dict) -> None:
    gt["1"][2]["cam_t_m2c"][2] *= -1.0


def _t_in_metres(gt: dict) -> None:
    gt["1"][2]["cam_t_m2c"] = [v / 1000.0 for v in gt["1"][2]["cam_t_m2c"]]


def _visib_fract(info: dict) -> None:
    info["1"][2]["visib_fract"] = 1.7


def _px_count(info: dict) -> None:
    info["1"][2]["px_count_visib"] = info["1"][2]["px_count_all"] + 1


@pytest.mark.parametrize(
    ("file", "change", "message"),
    [
        ("scene_gt.json", _scale_R, r"R is not a rotation \(orthonormal with det \+1 within 0\.001\)"),
        ("scene_gt.json", _negative_t_z, r"t_z is not positive \(object not in front of the camera\)"),
        ("scene_gt_info.json", _visib_fract, r"visib_fract is outside \[0, 1\]"),
        ("scene_gt_info.json", _px_count, r"px_count_visib exceeds px_count_all or a count is negative"),
        (
            "scene_gt.json",
            _t_in_metres,
            r"the projected 3D box does not cover bbox_obj .*; t looks like metres, BOP uses mm",
        ),
    ],
)
def test_import_rejects_labels_verify_would_reject(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, file: str, change, message: str
) -> None:
    _edit_json(copied_root / "test" / "000048" / file, change)
    _expect_error(copied_root, tmp_path / "out", rf"000048: image 1 instance 2: {message}$", ycbv_models_dir)


def test_real_instances_pass_the_geometry_rule(real_import: DatasetReader) -> None:
    """The projected 3D box covers BOP's bbox_obj on every real instance, with room to spare for the tolerance."""
    frame, meta = real_import[0], real_import.objects
    labels = frame.labels
    keypoints = project_points(meta.keypoints_ibb[meta.class_index(labels.obj_id)], labels.R, labels.t, frame.K)
    x, y, w, h = labels.bbox_obj.T
    assert np.all(keypoints[..., 0].min(axis=1) <= x) and np.all(keypoints[..., 1].min(axis=1) <= y)
    assert np.all(keypoints[..., 0].max(axis=1) >= x + w) and np.all(keypoints[..., 1].max(axis=1) >= y + h)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"01": [], "1": []}', r"has image 1 twice \(keys '01' and '1'\)"),
        ('{"1": [], "1": []}', r"has the key '1' more than once in one object"),
    ],
)
def test_duplicate_image_keys_are_an_error(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, text: str, message: str
) -> None:
    path = copied_root / "test" / "000048" / "scene_camera.json"
    camera = json.loads(path.read_text())["1"]
    path.write_text(text.replace("[]", json.dumps(camera)))
    _expect_error(copied_root, tmp_path / "out", rf"000048/scene_camera\.json {message}", ycbv_models_dir)


# --- pixel convention ----------------------------------------------------------------------------------------------


def test_imported_boxes_follow_the_opencv_pixel_convention(
    real_import: DatasetReader, ycbv_dir: Path, ycbv_models_dir: Path
) -> None:
    """BOP's masks (OpenGL) centre pixel i at i + 0.5, the shards at i: the imported boxes are BOP's + 0.5, and so
    match the box of the pixel centres (OpenCV) that the projected model covers, where BOP's numbers sit 0.5 px
    up-left of it (frame 48/1, 5 instances x 4 sides)."""
    frame = real_import[0]
    labels = frame.labels
    objects = load_bop_models(ycbv_models_dir, FRAME_OBJ_IDS)
    info = json.loads((ycbv_dir / "test_sample" / "000048" / "scene_gt_info.json").read_text())["1"]
    ours, theirs, covered = [], [], []
    for k, obj_id in enumerate(labels.obj_id):
        points = project_points(objects.by_id(int(obj_id)).mesh.vertices, labels.R[k], labels.t[k], frame.K)
        covered.append(np.r_[np.ceil(points.min(axis=0)), np.floor(points.max(axis=0))])  # extreme pixel centres
        x, y, w, h = labels.bbox_obj[k]
        ours.append([x, y, x + w, y + h])
        bx, by, bw, bh = info[k]["bbox_obj"]
        theirs.append([bx, by, bx + bw, by + bh])
    ours_off, theirs_off = np.array(ours) - covered, np.array(theirs) - covered
    assert np.all(np.abs(ours_off) <= 0.5)  # half-integers (BOP's raster) against integers (ours): 0.5 at most
    assert abs(ours_off.mean()) < 0.15 and theirs_off.mean() < -0.35
    # The visible boxes and masks: the mask raster stays BOP's (a half-pixel shift has no exact raster), and the
    # stored box is that mask's box in the shards' convention.


def test_export_of_an_import_gives_bop_numbers_back(real_import: DatasetReader, ycbv_dir: Path, tmp_path: Path) -> None:
    export_bop(real_import.root, tmp_path, "test", progress=False)
    source = ycbv_dir / "test_sample" / "000048" / "scene_gt_info.json"
    original = json.loads(source.read_text())["1"]
    exported = json.loads((tmp_path / "test" / "000048" / "scene_gt_info.json").read_text())["1"]
    for key in ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib"):
        assert [e[key] for e in exported] == [o[key] for o in original], key


# --- JPEG import ---------------------------------------------------------------------------------------------------


def test_jpeg_sources_are_stored_unchanged(
    exported: Path, generated: Path, ycbv_models_dir: Path, copied_root: Path, tmp_path: Path
) -> None:
    config = ImportConfig(dataset_root=exported, split="train_synt", models_dir=ycbv_models_dir, obj_ids=GEN_OBJ_IDS)
    import_bop(config, tmp_path / "synt", progress=False)
    before, after = DatasetReader(generated), DatasetReader(tmp_path / "synt")
    assert all(before.image_bytes(i) == after.image_bytes(i) for i in range(len(before)))  # shards -> BOP -> shards
    # A real frame as JPEG: its bytes go into the shard, and an export writes them out again.
    scene = copied_root / "test" / "000048"
    png = scene / "rgb" / "000001.png"
    assert cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 80])
    png.unlink()
    config = ImportConfig(dataset_root=copied_root, split="test", models_dir=ycbv_models_dir)
    import_bop(config, tmp_path / "real", progress=False)
    assert DatasetReader(tmp_path / "real").image_bytes(0) == (scene / "rgb" / "000001.jpg").read_bytes()
    export_bop(tmp_path / "real", tmp_path / "bop", "test", progress=False)
    assert (tmp_path / "bop" / "test" / "000048" / "rgb" / "000001.jpg").read_bytes() == (
        scene / "rgb" / "000001.jpg"
    ).read_bytes()


def test_png_sources_get_full_colour_jpeg(real_import: DatasetReader, ycbv_dir: Path) -> None:
    """The import default (quality 95, 4:4:4) on the real frame 48/1: 39 dB at 41 % of the PNG's size."""
    data = real_import.image_bytes(0)
    png = ycbv_dir / "test_sample" / "000048" / "rgb" / "000001.png"
    source = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    error = real_import[0].image.astype(np.float64) - source
    psnr = 10 * np.log10(255.0**2 / np.mean(error**2))
    assert data[:2] == b"\xff\xd8" and 200_000 < len(data) < 250_000 and psnr > 38.5


# --- import-bop's messages, through the real CLI -------------------------------------------------------------------


def _cli_error(capfd: pytest.CaptureFixture[str], *args: str) -> str:
    """Run `datagen import-bop ARGS`; the one line it writes to stderr (captured at the file descriptor, so output
    of C libraries such as libpng counts too)."""
    capfd.readouterr()
    assert datagen_main(["import-bop", *args, "--no-progress"]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and err.startswith("datagen: error: "), err
    return err.strip()


def test_cli_names_the_models_flag(copied_root: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"))
    assert err.endswith(
        "has no models/models_info.json or models_eval/models_info.json; give the models directory (--models DIR)"
    )
    assert "models_dir" not in err


def test_cli_a_missing_root_is_not_missing_models(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    err = _cli_error(capfd, str(tmp_path / "nowhere"), "test", str(tmp_path / "out"))
    assert err == f"datagen: error: {tmp_path / 'nowhere'} is not a directory (expected a BOP dataset root)"


def test_cli_a_truncated_png_is_one_line(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    rgb = copied_root / "test" / "000048" / "rgb" / "000001.png"
    rgb.write_bytes(rgb.read_bytes()[:200_000])
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), "--models", str(ycbv_models_dir))
    assert err == f"datagen: error: {rgb} is a truncated PNG (no IEND chunk at the end)"
    assert not (tmp_path / "out").exists()
    # The same file met while decoding (the shard reader, a mask in a worker) gives no libpng line either.
    with pytest.raises(CodecError, match="truncated PNG"):
        decode_image(rgb.read_bytes())
    assert capfd.readouterr().err == ""


def test_cli_names_the_scene_folder_once(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    scene = copied_root / "test" / "000048"
    models = ("--models", str(ycbv_models_dir))
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), *models, "--masks")
    assert err == (
        f"datagen: error: {scene / 'mask_visib' / '000001_000000.png'} is missing "
        "(instance of image 1 in scene_gt.json)"
    )
    _edit_json(scene / "scene_gt_info.json", lambda info: info["1"].pop())
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), *models)
    assert err.count(str(scene)) == 1
    assert err.endswith("scene_gt_info.json: image 1 has 4 instances but scene_gt.json lists 5")


def test_cli_a_wrong_split_lists_the_splits(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    (copied_root / "models").mkdir()  # not a split: it holds no scene folders
    err = _cli_error(capfd, str(copied_root), "tset", str(tmp_path / "out"), "--models", str(ycbv_models_dir))
    assert (
        err == f"datagen: error: {copied_root / 'tset'} is missing: {copied_root} has the splits ['test'] "
        "(folders of scene folders)"
    )


def test_cli_an_empty_scene_is_an_error(
    copied_root: Path, tmp_path: Path, ycbv_models_dir: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    scene = copied_root / "test" / "000048"
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        (scene / name).write_text("{}")
    err = _cli_error(capfd, str(copied_root), "test", str(tmp_path / "out"), "--models", str(ycbv_models_dir))
    assert err == (
        f"datagen: error: {scene / 'scene_gt.json'} lists no images: an empty scene (leave it out with --scene-ids)"
    )


def test_cli_summary_mentions_obj_ids_only_when_given(
    real_root: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["import-bop", str(real_root), "test", str(tmp_path / "all"), "--models", str(ycbv_models_dir)]
    assert datagen_main([*args, "--no-progress"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.endswith("5 instances (0 with visib_fract 0, kept); 1 shards (1 written, 0 already complete)"), out
    args[3] = str(tmp_path / "some")
    assert datagen_main([*args, "--obj-ids", "6,20", "--no-progress"]) == 0
    assert "2 instances (0 with visib_fract 0, kept; 3 of objects outside --obj-ids dropped)" in capsys.readouterr().out


def test_an_invisible_instance_is_imported(copied_root: Path, tmp_path: Path, ycbv_models_dir: Path) -> None:
    def hide(info: dict) -> None:
        info["1"][2].update(bbox_visib=[-1, -1, -1, -1], px_count_visib=0, visib_fract=0.0)

    _edit_json(copied_root / "test" / "000048" / "scene_gt_info.json", hide)
    config = ImportConfig(dataset_root=copied_root, split="test", models_dir=ycbv_models_dir)
    assert import_bop(config, tmp_path / "out", progress=False).invisible_instances == 1
    assert DatasetReader(tmp_path / "out").labels(0)[3].bbox_visib[2].tolist() == [-1, -1, -1, -1]


def test_the_recorded_bop_dataset_name_names_the_results_file(
    copied_root: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    def imported(root: Path, out: str, *flags: str) -> DatasetReader:
        args = ["import-bop", str(root), "test", str(tmp_path / out), "--models", str(ycbv_models_dir), *flags]
        assert datagen_main([*args, "--no-progress"]) == 0
        return DatasetReader(tmp_path / out)

    reader = imported(copied_root, "named")  # the root folder is called ycbv: BOP's name
    assert reader.shard_attributes(0)["source"] == "bop:ycbv/test"
    assert bop_results_name(reader) == "yolopose_ycbv-test.csv"
    assert "note" not in capsys.readouterr().err

    elsewhere = tmp_path / "My-Copy_2"
    shutil.copytree(copied_root, elsewhere)
    reader = imported(elsewhere, "unnamed")
    assert bop_results_name(reader) == "yolopose_mycopy2-test.csv"
    err = capsys.readouterr().err
    assert "datagen: note: the root folder 'My-Copy_2' is not a BOP dataset name" in err and "--bop-dataset" in err

    reader = imported(elsewhere, "given", "--bop-dataset", "ycbv")
    assert bop_results_name(reader) == "yolopose_ycbv-test.csv"
    assert datagen_main(["import-bop", str(elsewhere), "test", str(tmp_path / "bad"), "--bop-dataset", "ycb-v"]) == 2
    assert "bop_dataset" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_reimporting_an_export_without_meshes_names_the_models_flag(
    exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert datagen_main(["import-bop", str(exported), "train_synt", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("datagen: error: ") and "\n" not in err
    assert f"{exported / 'models'} has models_info.json but no meshes" in err and "(--models DIR)" in err
    assert not (tmp_path / "out").exists()


def test_verify_names_an_unfinished_import_and_the_command_that_completes_it(
    exported: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "ds"
    args = ["import-bop", str(exported), "train_synt", str(out), "--models", str(ycbv_models_dir), "--obj-ids",
            "1,6,14", "--frames-per-shard", "2", "--no-progress"]  # fmt: skip
    assert datagen_main(args) == 0
    complete = completed_shards(out)
    damaged = out / complete[2].file  # and shard 2 damaged on disk: a rerun writes it again
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    # An import stopped after shards 0 and 2 (a kill, a time limit): shard 1 is not in the manifest.
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"] = [entry for entry in manifest["shards"] if entry["shard_index"] != 1]
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / complete[1].file).unlink()
    capsys.readouterr()

    assert datagen_main(["verify", str(out), "--no-progress"]) == 1
    captured = capsys.readouterr()
    assert "manifest.json: shards not written yet: 1 (1 of the 3 planned)" in captured.out
    assert f"{complete[2].file}: sha256 checksum does not match the manifest" in captured.out
    command = re.search(r"rerun `([^`]+)`", captured.err)
    assert command, captured.err
    words = shlex.split(command.group(1))
    assert words[:5] == ["datagen", "import-bop", str(exported.absolute()), "train_synt", str(out)]
    assert {"--depth", "--masks", "--obj-ids", "--frames-per-shard", "--models"} <= set(words)

    assert datagen_main([*words[1:], "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "3 shards (2 written, 1 already complete)" in captured.out
    assert f"datagen: note: {damaged}: sha256 checksum does not match the manifest" in captured.err
    assert "importing it again" in captured.err
    assert datagen_main(["verify", str(out), "--no-progress"]) == 0
    assert f"{out}: ok (3 of 3 planned shards)" in capsys.readouterr().out
    assert completed_shards(out) == complete  # the same shards, byte for byte
