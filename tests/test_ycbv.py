"""Native YCB-Video import on a native-layout fixture built from the real test frame 48/1, against its BOP import."""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from datagen.bop import ImportConfig, import_bop, load_scene_camera, load_scene_gt, load_scene_gt_info
from datagen.cli import main as datagen_main
from datagen.format.camera import Camera
from datagen.format.objects import YCBV_NAMES
from datagen.format.shards import DatasetReader
from datagen.labels import bbox_from_mask
from datagen.objects import load_bop_models
from datagen.rendering.renderer import Renderer
from datagen.scenes.record import PlacedObject, Scene
from datagen.ycbv import (
    FRAMES_CACHE,
    NativeFormatError,
    YcbvImportConfig,
    derive_native_frame,
    import_ycbv,
    load_points_xyz,
    native_frames,
    read_image_set,
)
from datagen.ycbv.native import NativeMeta, NativePaths, write_native_frame

FRAME_OBJ_IDS = [1, 6, 14, 19, 20]  # the objects in YCB-V test frame 48/1
FACTOR_DEPTH = 10_000.0


@pytest.fixture(scope="module")
def objects(ycbv_models_dir: Path):  # noqa: ANN201
    return load_bop_models(ycbv_models_dir, FRAME_OBJ_IDS)


@pytest.fixture(scope="module")
def frames_cache(objects, ycbv_dir: Path, ycbv_models_dir: Path) -> tuple[dict, dict]:  # noqa: ANN001
    """The derived native frames of the five objects (derived once per module, as an import caches them)."""
    sources = {
        o.obj_id: (ycbv_dir / "models_points_xyz" / o.name / "points.xyz", ycbv_models_dir / f"obj_{o.obj_id:06d}.ply")
        for o in objects
    }
    return native_frames(sources, {o.obj_id: o.mesh for o in objects})


@pytest.fixture(scope="module")
def native_root(objects, frames_cache, ycbv_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: ANN001
    """Frame 48/1 in the native layout: poses in the native frames (the inverse of the derived transforms), the label
    image and depth rendered from the BOP models at the BOP ground truth, box.txt, an image set, points.xyz."""
    frames, _ = frames_cache
    scene_dir = ycbv_dir / "test_sample" / "000048"
    gt = load_scene_gt(scene_dir / "scene_gt.json")[1]
    info = load_scene_gt_info(scene_dir / "scene_gt_info.json")[1]
    camera = Camera.from_bop(load_scene_camera(scene_dir / "scene_camera.json")[1], 640, 480)
    root = tmp_path_factory.mktemp("ycbv_native")
    placed, rotations, translations = [], [], []
    for inst in gt:
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = inst["cam_R_m2c"], inst["cam_t_m2c"] / 1000.0
        placed.append(PlacedObject(objects.by_id(inst["obj_id"]), pose))
        R, t = frames[inst["obj_id"]].pose_from_bop(pose[:3, :3], pose[:3, 3])  # noqa: N806
        rotations.append(R)
        translations.append(t)
    with Renderer(camera) as renderer:
        renderer.set_scene(Scene(tuple(placed), (), (), (), 0.0, np.zeros(2), np.zeros(3)))
        out = renderer.render(np.eye(4))
    ids = np.array([inst["obj_id"] for inst in gt])
    label = np.where(out.visible_mask >= 0, ids[np.maximum(out.visible_mask, 0)], 0)
    meta = NativeMeta(ids, np.array(rotations), np.array(translations), camera.K, FACTOR_DEPTH)
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (i["bbox_visib"] for i in info)])
    color = (scene_dir / "rgb" / "000001.png").read_bytes()
    write_native_frame(NativePaths(root).frame("data", 48, 1), color, out.depth, label, meta, boxes)
    # What the renderer says each model covers (for the expected px_count_all), kept beside the native root.
    (root.parent / f"{root.name}_px_count_all.json").write_text(json.dumps(out.amodal_masks.sum(axis=(1, 2)).tolist()))
    (root / "image_sets").mkdir()
    (root / "image_sets" / "keyframe.txt").write_text("0048/000001\n")
    for obj_id in FRAME_OBJ_IDS:
        name = YCBV_NAMES[obj_id]
        (root / "models" / name).mkdir(parents=True)
        (root / "models" / name / "points.xyz").symlink_to(ycbv_dir / "models_points_xyz" / name / "points.xyz")
    return root


def _import(native_root: Path, models: Path, out: Path, frames_cache: tuple, **options: object) -> DatasetReader:
    out.mkdir(parents=True)
    (out / FRAMES_CACHE).write_text(json.dumps(frames_cache[1]))  # the derived frames, as a resume finds them
    config = YcbvImportConfig(
        dataset_root=native_root, models_dir=models, image_set="keyframe", obj_ids=FRAME_OBJ_IDS, **options
    )
    summary = import_ycbv(config, out, progress=False)
    assert (summary.frames, summary.instances, summary.shards_written) == (1, 5, 1)
    return DatasetReader(out)


@pytest.fixture(scope="module")
def bop_import(ycbv_dir: Path, ycbv_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> DatasetReader:
    out = tmp_path_factory.mktemp("bop") / "ds"
    config = ImportConfig(dataset_root=ycbv_dir, split="test_sample", models_dir=ycbv_models_dir, obj_ids=FRAME_OBJ_IDS)
    import_bop(config, out, progress=False)
    return DatasetReader(out)


def test_derived_frames_match_the_independent_offsets(frames_cache: tuple, ycbv_dir: Path) -> None:
    """The ICP fit agrees with derived/'s offsets (found another way: via the gazebo meshes' box centres)."""
    offsets = json.loads((ycbv_dir / "derived" / "frame_offsets_gazebo_native_bop.json").read_text())["objects"]
    for obj_id, frame in frames_cache[0].items():
        c = np.array(offsets[str(obj_id)]["c_native_bbox_center_mm"]) / 1000.0
        np.testing.assert_allclose(frame.t, -c, atol=3e-4)  # p_bop = p_native - c (same axes)
        assert np.degrees(np.arccos(np.clip((np.trace(frame.R) - 1) / 2, -1, 1))) < 0.5
        assert frame.mean_residual_m < 1e-3 and frame.max_residual_m < 4e-3


def test_wrong_object_does_not_fit(objects, ycbv_dir: Path) -> None:  # noqa: ANN001
    """The scissors' points do not fit the master chef can: a large residual, which native_frames refuses."""
    scissors = load_points_xyz(ycbv_dir / "models_points_xyz" / "037_scissors" / "points.xyz")
    assert derive_native_frame(1, scissors, objects.by_id(1).mesh).mean_residual_m > 3e-3


def test_native_import_matches_the_bop_import(
    native_root: Path, ycbv_models_dir: Path, bop_import: DatasetReader, frames_cache: tuple, tmp_path: Path
) -> None:
    native = _import(native_root, ycbv_models_dir, tmp_path / "ds", frames_cache, with_depth=True, with_masks=True)
    a, b = native[0], bop_import[0]
    assert (a.scene_id, a.im_id) == (b.scene_id, b.im_id) == (48, 1)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_allclose(a.K, b.K)
    la, lb = a.labels, b.labels
    assert la.obj_id.tolist() == lb.obj_id.tolist() == FRAME_OBJ_IDS
    np.testing.assert_allclose(la.R, lb.R, atol=2e-6)
    np.testing.assert_allclose(la.t, lb.t, atol=2e-7)  # metres
    np.testing.assert_allclose(la.keypoints_2d, lb.keypoints_2d, atol=2e-3)  # pixels
    # bbox_obj: ours from the projected textured stand-in model, BOP's from the official one (integer pixels).
    np.testing.assert_allclose(la.bbox_obj, lb.bbox_obj, atol=3.0)
    # The label image was rendered from the same models: masks, visible boxes and counts agree with it exactly.
    label = cv2.imread(str(native_root / "data" / "0048" / "000001-label.png"), cv2.IMREAD_UNCHANGED)
    for k, obj_id in enumerate(FRAME_OBJ_IDS):
        visible = label == obj_id
        np.testing.assert_array_equal(a.mask_visib == k + 1, visible)
        assert la.px_count_visib[k] == visible.sum()
        np.testing.assert_array_equal(la.bbox_visib[k], bbox_from_mask(visible))
    # px_count_all: the models' silhouettes, as the fixture's renderer drew them (the label lies inside them), and
    # within 2 % of BOP's counts for the official models. visib_fract is not compared with BOP's: BOP's visibility
    # test tolerates 15 mm of depth, so where objects touch it counts pixels visible that a z-buffer hides.
    rendered = json.loads((native_root.parent / f"{native_root.name}_px_count_all.json").read_text())
    np.testing.assert_array_equal(la.px_count_all, rendered)
    np.testing.assert_allclose(la.px_count_all, lb.px_count_all, rtol=0.02)
    np.testing.assert_allclose(la.visib_fract, la.px_count_visib / la.px_count_all, rtol=1e-6)
    depth = cv2.imread(str(native_root / "data" / "0048" / "000001-depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(a.depth, depth / FACTOR_DEPTH, atol=1e-4)


def test_toolbox_points_travel_with_the_shards(
    native_root: Path, ycbv_models_dir: Path, frames_cache: tuple, ycbv_dir: Path, tmp_path: Path
) -> None:
    reader = _import(native_root, ycbv_models_dir, tmp_path / "ds", frames_cache)
    meta = reader.objects
    assert meta.metric_points_source == "points.xyz" and meta.metric_points.shape == (5, 2621, 3)
    points = load_points_xyz(ycbv_dir / "models_points_xyz" / "002_master_chef_can" / "points.xyz")
    np.testing.assert_allclose(meta.points_for_metrics(0), frames_cache[0][1].points_to_bop(points), atol=1e-6)
    sampled = _import(native_root, ycbv_models_dir, tmp_path / "ds2", frames_cache, model_points="sampled")
    assert sampled.objects.metric_points_source == "sampled" and sampled.objects.metric_points is None


def test_image_set_lines(tmp_path: Path) -> None:
    path = tmp_path / "set.txt"
    path.write_text("0048/000001\ndata/0049/000002\ndata_syn/000007\n\n")
    assert read_image_set(path, "data") == [(48, 1), (49, 2)]
    assert read_image_set(path, "data_syn") == [(10_000, 7)]
    path.write_text("../0048/000001\n")
    with pytest.raises(NativeFormatError, match="outside the dataset root"):
        read_image_set(path, "data")


def _copy_root(native_root: Path, tmp_path: Path) -> Path:
    root = tmp_path / "root"
    shutil.copytree(native_root, root, symlinks=True)
    return root


def _edit_meta(root: Path, change, frame: str = "000001") -> None:  # noqa: ANN001
    """Rewrite a frame of video 48's -meta.mat with change(mat) applied (the arrays as scipy.io.loadmat gives them)."""
    meta_path = root / "data" / "0048" / f"{frame}-meta.mat"
    mat = scipy.io.loadmat(meta_path)
    change(mat)
    scipy.io.savemat(meta_path, {k: v for k, v in mat.items() if not k.startswith("__")})


def _cli_import(root: Path, models: Path, out: Path, *flags: str) -> int:
    ids = ",".join(map(str, FRAME_OBJ_IDS))
    return datagen_main(["import-ycbv", str(root), str(out), "--models", str(models), "--obj-ids", ids, "--no-progress",
                         *flags])  # fmt: skip


def test_bad_meta_is_one_line_error_and_writes_nothing(
    native_root: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root = _copy_root(native_root, tmp_path)
    _edit_meta(root, lambda mat: mat["poses"][:3, :3, 0].__imul__(2.0))  # not a rotation
    out = tmp_path / "out"
    code = _cli_import(root, ycbv_models_dir, out)
    err = capsys.readouterr().err
    assert code == 2 and "000001-meta.mat: pose 0 (class 1) has no rotation matrix" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def _intrinsics_of_another_size(mat: dict) -> None:
    mat["intrinsic_matrix"][:2] *= 3.0  # the principal point moves out of the 640x480 image


def _intrinsics_not_finite(mat: dict) -> None:
    mat["intrinsic_matrix"][0, 0] = np.nan


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            _intrinsics_of_another_size,
            r"-meta\.mat intrinsic_matrix: the principal point \(.*\) lies outside the 640x480 image$",
        ),
        (_intrinsics_not_finite, r"000001-meta\.mat intrinsic_matrix: intrinsics need 9 finite values"),
    ],
)
def test_bad_intrinsics_are_one_line_errors_naming_the_meta(
    native_root: Path,
    ycbv_models_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    change,  # noqa: ANN001
    message: str,
) -> None:
    """The -meta.mat's K is checked as a Camera of the color image (datagen.format.camera: the one check of K)."""
    root = _copy_root(native_root, tmp_path)
    _edit_meta(root, change)
    out = tmp_path / "out"
    code = _cli_import(root, ycbv_models_dir, out)
    err = capsys.readouterr().err.strip()
    assert code == 2 and re.search(message, err), err
    assert len(err.splitlines()) == 1 and not out.exists()


def _t_in_millimetres(mat: dict) -> None:
    mat["poses"][:, 3, :] *= 1000.0


def _classes_swapped(mat: dict) -> None:
    mat["cls_indexes"][[0, 1]] = mat["cls_indexes"][[1, 0]]  # poses of 1 and 6 given to 6 and 1


def _no_poses(mat: dict) -> None:
    mat["poses"], mat["cls_indexes"] = np.zeros((3, 4, 0)), np.zeros((0, 1))


def _last_class_left_out(mat: dict) -> None:
    mat["poses"], mat["cls_indexes"] = mat["poses"][:, :, :-1], mat["cls_indexes"][:-1]


@pytest.mark.parametrize(
    ("change", "box_lines", "message"),
    [
        (_t_in_millimetres, 5, r"000001-label\.png: 0\.0% of the \d+ pixels labelled 1 lie inside object 1 rendered"),
        (_classes_swapped, 5, r"000001-label\.png: [0-4]\.\d% of the \d+ pixels labelled 6 lie inside object 6"),
        (_no_poses, 0, r"000001-meta\.mat has no poses, but 000001-label\.png labels classes \[1, 6, 14, 19, 20\]"),
        (_last_class_left_out, 4, r"000001-label\.png labels classes \[20\] that 000001-meta\.mat lacks"),
    ],
)
def test_poses_that_disagree_with_the_label_image_are_refused(
    native_root: Path,
    ycbv_models_dir: Path,
    frames_cache: tuple,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    change,  # noqa: ANN001
    box_lines: int,
    message: str,
) -> None:
    """Each of these imported with exit 0 (and verify said ok) before the frame was checked against its label image.
    The -box.txt keeps the meta's objects, so that the label check is what refuses the frame."""
    root = _copy_root(native_root, tmp_path)
    _edit_meta(root, change)
    box = root / "data" / "0048" / "000001-box.txt"
    box.write_text("".join(f"{line}\n" for line in box.read_text().splitlines()[:box_lines]))
    out = tmp_path / "out"
    out.mkdir()
    (out / FRAMES_CACHE).write_text(json.dumps(frames_cache[1]))  # as a resume finds them: no ICP in this test
    code = _cli_import(root, ycbv_models_dir, out)
    err = capsys.readouterr().err
    assert code == 2 and re.search(message, err), err
    assert len(err.strip().splitlines()) == 1
    assert [p.name for p in out.iterdir()] == [FRAMES_CACHE]  # no manifest, no shard


def test_the_label_check_in_worker_processes_names_the_bad_frame(
    native_root: Path, ycbv_models_dir: Path, frames_cache: tuple, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """With --workers 2 the frames are checked in spawned processes; the bad one (the second) is still named."""
    root = _copy_root(native_root, tmp_path)
    video = root / "data" / "0048"
    for path in video.glob("000001-*"):
        shutil.copy(path, video / path.name.replace("000001", "000002"))
    _edit_meta(root, _t_in_millimetres, frame="000002")
    out = tmp_path / "out"
    out.mkdir()
    (out / FRAMES_CACHE).write_text(json.dumps(frames_cache[1]))
    code = _cli_import(root, ycbv_models_dir, out, "--workers", "2")
    err = capsys.readouterr().err
    assert code == 2 and "000002-label.png: 0.0% of the" in err and "000001" not in err, err
    assert [p.name for p in out.iterdir()] == [FRAMES_CACHE]


def test_frames_without_meta_are_counted(
    native_root: Path, ycbv_models_dir: Path, frames_cache: tuple, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The default selection (every frame with a -meta.mat) names the frames it cannot import in its summary."""
    root = _copy_root(native_root, tmp_path)
    video = root / "data" / "0048"
    shutil.copy(video / "000001-color.png", video / "000002-color.png")
    out = tmp_path / "out"
    out.mkdir()
    (out / FRAMES_CACHE).write_text(json.dumps(frames_cache[1]))
    assert _cli_import(root, ycbv_models_dir, out) == 0
    printed = capsys.readouterr().out
    assert "1 frames from 1 scenes" in printed
    assert f"1 frames without a -meta.mat skipped (first: {video / '000002-meta.mat'})" in printed


def test_box_names_must_match_the_meta(native_root: Path, ycbv_models_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(native_root, root, symlinks=True)
    box = root / "data" / "0048" / "000001-box.txt"
    box.write_text("\n".join(box.read_text().splitlines()[1:]) + "\n")
    config = YcbvImportConfig(dataset_root=root, models_dir=ycbv_models_dir, obj_ids=FRAME_OBJ_IDS)
    with pytest.raises(NativeFormatError, match="box.txt lists"):
        import_ycbv(config, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
