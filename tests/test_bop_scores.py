"""BOP's errors and AR (yolopose.evaluate.bop_errors, bop_scores): hand-computable cases, the published formulas on
real YCB-V frames (the real meshes and renderer, the real depth of a YCB-Video frame) and `yolopose evaluate` on a
BOP test split with depth."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import box_object_meta
from scipy.spatial.transform import Rotation

from benchmarks.bop_scores_bench import native_frame, perturbed
from datagen.bop import ImportConfig, export_bop, import_bop
from datagen.format.camera import Camera
from datagen.format.objects import read_models_info
from datagen.format.shards import DatasetReader
from datagen.format.symmetry import MAX_SYM_DISC_STEP, symmetry_transforms
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.rendering.pose_render import ObjectMeshes
from yolopose.cli import main
from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_errors import VSD_TAUS, mspd_error, mssd_error, sphere_projections_overlap, vsd_errors
from yolopose.evaluate.bop_results import BOP19_HEADER
from yolopose.evaluate.bop_scores import (
    MSPD_THRESHOLDS_PX,
    MSSD_THRESHOLDS,
    BopImage,
    BopScoreError,
    evaluate_bop,
    greedy_matches,
    read_bop_targets,
)

FRAME_OBJ_IDS = (1, 6, 14, 19, 20)  # test_sample 48/1
K_YCBV = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def models_info(ycbv_models_dir: Path) -> dict[int, dict]:
    return read_models_info(ycbv_models_dir)


@pytest.fixture(scope="module")
def meshes(ycbv_models_dir: Path):  # noqa: ANN201
    with ObjectMeshes(ycbv_models_dir, (1, 2, 3, 5, 6, 13, 14, 19, 20)) as meshes:
        yield meshes


def _test_frame(ycbv_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """obj_id, R, t (metres), visib_fract of the real test frame 48/1 (BOP ground truth)."""
    scene = ycbv_dir / "test_sample" / "000048"
    gt = json.loads((scene / "scene_gt.json").read_text())["1"]
    info = json.loads((scene / "scene_gt_info.json").read_text())["1"]
    obj_id = np.array([g["obj_id"] for g in gt])
    R = np.array([g["cam_R_m2c"] for g in gt], np.float64).reshape(-1, 3, 3)  # noqa: N806
    t = np.array([g["cam_t_m2c"] for g in gt], np.float64) / 1000.0
    return obj_id, R, t, np.array([i["visib_fract"] for i in info])


# -- symmetries ------------------------------------------------------------------------------------------------------


def test_symmetry_transforms_of_the_ycbv_objects(models_info: dict) -> None:
    steps = math.ceil(math.pi / MAX_SYM_DISC_STEP)
    counts = {1: 2, 2: 1, 13: steps, 16: 8, 18: steps, 19: 2}
    for obj_id, count in counts.items():
        R, t = symmetry_transforms(models_info[obj_id])  # noqa: N806
        assert R.shape == (count, 3, 3) and t.shape == (count, 3), obj_id
        np.testing.assert_allclose(R[0], np.eye(3))
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-4)
    # The bowl's sampled rotations are about z, 2 pi / 315 apart; the wood block's translations came in mm.
    R, _ = symmetry_transforms(models_info[13])  # noqa: N806
    angles = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    np.testing.assert_allclose(np.diff(angles), 2 * math.pi / steps)
    np.testing.assert_allclose(R[:, 2], [[0, 0, 1]] * steps, atol=1e-12)
    _, t = symmetry_transforms(models_info[16])
    np.testing.assert_allclose(t[1], np.array(models_info[16]["symmetries_discrete"][0]).reshape(4, 4)[:3, 3] / 1000)


def test_continuous_symmetry_about_an_offset_axis_keeps_the_axis_fixed() -> None:
    entry = {"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [10.0, 0, 0]}]}
    R, t = symmetry_transforms(entry, max_step=0.5)  # noqa: N806
    assert len(R) == math.ceil(math.pi / 0.5)
    on_axis = np.array([0.01, 0.0, 0.3])  # metres: a point of the axis x = 10 mm
    np.testing.assert_allclose(np.einsum("sij,j->si", R, on_axis) + t, [on_axis] * len(R), atol=1e-12)


# -- MSSD and MSPD ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("obj_id", [1, 13])  # the can: 180 degrees about z (discrete); the bowl: about z (continuous)
def test_a_pose_turned_about_a_symmetry_axis_has_zero_mssd_and_mspd(obj_id: int, models_info: dict, meshes) -> None:  # noqa: ANN001
    points = meshes.vertices(obj_id)
    sym_R, sym_t = symmetry_transforms(models_info[obj_id])  # noqa: N806
    R_gt = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()  # noqa: N806
    t_gt = np.array([0.05, -0.02, 0.8])
    k = 1 if obj_id == 1 else 97  # the can's 180-degree turn; one of the bowl's sampled angles
    R_e, t_e = R_gt @ sym_R[k], R_gt @ sym_t[k] + t_gt  # noqa: N806
    assert mssd_error(R_e, t_e, R_gt, t_gt, points, sym_R, sym_t) < 1e-9
    assert mspd_error(R_e, t_e, R_gt, t_gt, K_YCBV, points, sym_R, sym_t) < 1e-6
    # Without the symmetry the same pose is far off: the turn moves the rim by centimetres.
    identity = (np.eye(3)[None], np.zeros((1, 3)))
    assert mssd_error(R_e, t_e, R_gt, t_gt, points, *identity) > 0.05
    if obj_id == 13:  # between two samples the error stays below half a step along the rim
        turn = Rotation.from_rotvec([0, 0, 0.5 * 2 * math.pi / len(sym_R)]).as_matrix()
        error = mssd_error(R_gt @ sym_R[k] @ turn, t_gt, R_gt, t_gt, points, sym_R, sym_t)
        assert 0 < error <= MAX_SYM_DISC_STEP * models_info[13]["diameter"] / 1000 / 2


def test_a_pure_shift_of_x_mm_has_mssd_x(models_info: dict, meshes) -> None:  # noqa: ANN001
    for obj_id in (1, 2):  # with and without a symmetry
        sym = symmetry_transforms(models_info[obj_id])
        R = Rotation.from_euler("zyx", [0.4, 0.2, -0.7]).as_matrix()  # noqa: N806
        t = np.array([0.0, 0.0, 0.9])
        shift = np.array([0.003, -0.004, 0.012])  # 13 mm
        assert mssd_error(R, t + shift, R, t, meshes.vertices(obj_id), *sym) == pytest.approx(0.013, abs=1e-12)


def _bop_mssd_mspd(R_e, t_e, R_g, t_g, K, pts_mm, info):  # noqa: ANN001, ANN202, N803
    """bop_toolkit's published definitions, transcribed in its units (mm): the symmetry dicts of
    misc.get_symmetry_transformations, then pose_error.mssd / mspd."""
    syms = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for sym in info.get("symmetries_discrete", []):
        m = np.reshape(sym, (4, 4))
        syms.append({"R": m[:3, :3], "t": m[:3, 3:4]})
    cont = []
    for sym in info.get("symmetries_continuous", []):
        n = int(np.ceil(np.pi / MAX_SYM_DISC_STEP))
        axis, offset = np.array(sym["axis"], float), np.array(sym["offset"], float).reshape(3, 1)
        for i in range(n):
            R = Rotation.from_rotvec(i * 2 * np.pi / n * axis / np.linalg.norm(axis)).as_matrix()  # noqa: N806
            cont.append({"R": R, "t": -R @ offset + offset})
    if cont:
        syms = [{"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]} for d in syms for c in cont]

    def project(pts, R, t):  # noqa: ANN001, ANN202, N803
        p = K @ (R @ pts.T + t.reshape(3, 1))
        return (p[:2] / p[2]).T

    est = (R_e @ pts_mm.T + t_e.reshape(3, 1)).T
    mssd = min(np.linalg.norm(est - (R_g @ s["R"] @ pts_mm.T + (R_g @ s["t"]) + t_g.reshape(3, 1)).T, axis=1).max()
               for s in syms)  # fmt: skip
    proj = project(pts_mm, R_e, t_e)
    mspd = min(np.linalg.norm(proj - project(pts_mm, R_g @ s["R"], R_g @ s["t"] + t_g.reshape(3, 1)), axis=1).max()
               for s in syms)  # fmt: skip
    return mssd, mspd


def test_mssd_and_mspd_equal_bop_toolkits_formulas_on_the_real_test_frame(ycbv_dir: Path, models_info, meshes) -> None:  # noqa: ANN001
    obj_id, R, t, _ = _test_frame(ycbv_dir)  # noqa: N806
    R_e, t_e = perturbed(R, t, seed=3)  # noqa: N806
    for k, i in enumerate(obj_id):
        sym = symmetry_transforms(models_info[int(i)])
        points = meshes.vertices(int(i))
        ours = (
            mssd_error(R_e[k], t_e[k], R[k], t[k], points, *sym) * 1000,
            mspd_error(R_e[k], t_e[k], R[k], t[k], K_YCBV, points, *sym),
        )
        bop = _bop_mssd_mspd(R_e[k], t_e[k] * 1000, R[k], t[k] * 1000, K_YCBV, points * 1000, models_info[int(i)])
        np.testing.assert_allclose(ours, bop, rtol=1e-9, err_msg=str(i))


# -- VSD -------------------------------------------------------------------------------------------------------------


def _render(meshes, obj_id: int, R: np.ndarray, t: np.ndarray, size=(640, 480)) -> np.ndarray:  # noqa: ANN001, N803
    return meshes.render_depths(Camera.from_K(K_YCBV, *size), np.array([obj_id]), R[None], t[None])[0]


def test_vsd_of_the_true_pose_is_zero_and_of_a_pose_behind_a_perfect_occluder_one(meshes) -> None:  # noqa: ANN001
    R = Rotation.from_euler("xyz", [2.0, 0.3, 0.1]).as_matrix()  # noqa: N806
    t_gt, t_est = np.array([-0.12, 0.0, 0.8]), np.array([0.12, 0.0, 0.8])
    gt, est = _render(meshes, 2, R, t_gt), _render(meshes, 2, R, t_est)
    assert gt.max() > 0 and est.max() > 0 and not np.any((gt > 0) & (est > 0))
    diameter = 0.269573
    # The test image: the box where the ground truth says, and a wall 0.3 m from the camera over the right half,
    # in front of where the estimate puts it.
    test = np.where(gt > 0, gt, 1.5).astype(np.float32)
    test[:, 320:] = 0.3
    np.testing.assert_array_equal(vsd_errors(gt, gt, test, K_YCBV, diameter), np.zeros(len(VSD_TAUS)))
    np.testing.assert_array_equal(vsd_errors(est, gt, test, K_YCBV, diameter), np.ones(len(VSD_TAUS)))
    # Nor does an estimate that is hidden but overlaps the visible truth escape: there it counts as visible.
    half = _render(meshes, 2, R, np.array([-0.06, 0.0, 0.8]))
    assert np.all(vsd_errors(half, gt, test, K_YCBV, diameter) < 1)
    # bop_toolkit renders only where the bounding spheres' images overlap (else VSD is 1 unrendered).
    assert sphere_projections_overlap(diameter / 2, t_gt, np.array([0.3, 0.0, 0.8])) is False
    assert sphere_projections_overlap(diameter / 2, t_gt, np.array([-0.06, 0.0, 0.8])) is True


def _bop_vsd(depth_est, depth_gt, depth_test, K, delta, taus, diameter):  # noqa: ANN001, ANN202, N803
    """bop_toolkit's published definition (pose_error.vsd with visibility 'bop19' and the 'step' cost) on whole
    images, in its units (mm), with its float32 depth differences."""
    xs, ys = np.meshgrid(np.arange(depth_test.shape[1]), np.arange(depth_test.shape[0]))

    def dist(depth):  # noqa: ANN001, ANN202
        return np.sqrt(((xs - K[0, 2]) / K[0, 0] * depth) ** 2 + ((ys - K[1, 2]) / K[1, 1] * depth) ** 2 + depth**2)

    d_test, d_gt, d_est = dist(depth_test), dist(depth_gt), dist(depth_est)

    def visible(d_model):  # noqa: ANN001, ANN202
        diff = d_model.astype(np.float32) - d_test.astype(np.float32)
        return ((diff <= delta) | (d_test == 0)) & (d_model > 0)

    v_gt = visible(d_gt)
    v_est = visible(d_est) | (v_gt & (d_est > 0))
    inter, union = v_gt & v_est, v_gt | v_est
    if union.sum() == 0:
        return [1.0] * len(taus)
    dists = np.abs(d_gt[inter] - d_est[inter]) / diameter
    return [((dists >= tau).sum() + union.sum() - inter.sum()) / union.sum() for tau in taus]


def test_vsd_equals_bop_toolkits_formula_on_a_real_depth_frame(ycbv_dir: Path, models_info, meshes) -> None:  # noqa: ANN001
    if not (ycbv_dir / "real_native" / "data" / "0001" / "000001-depth.png").is_file():
        pytest.skip(f"the real YCB-Video depth frame 0001/000001 is not in {ycbv_dir / 'real_native'}")
    obj_id, R, t, K, depth = native_frame(ycbv_dir, "0001", "000001")  # noqa: N806
    R_e, t_e = perturbed(R, t, seed=5)  # noqa: N806
    camera = Camera.from_K(K, 640, 480)
    gts = meshes.render_depths(camera, obj_id, R, t)
    ests = meshes.render_depths(camera, obj_id, R_e, t_e)
    for k, i in enumerate(obj_id):
        diameter = models_info[int(i)]["diameter"] / 1000.0
        ours = vsd_errors(ests[k], gts[k], depth, K, diameter)
        bop = _bop_vsd(ests[k] * 1000.0, gts[k] * 1000.0, depth * 1000.0, K, 15.0, VSD_TAUS, diameter * 1000)
        # Equal: no pixel's depth difference lies within bop's float32 rounding of delta on this frame.
        np.testing.assert_allclose(ours, bop, rtol=0, atol=1e-9, err_msg=str(i))
        assert 0 < ours[0] < 1 and np.all(np.diff(ours) <= 0)  # a larger tolerance forgives more
        # The true pose agrees with itself whatever the depth says.
        np.testing.assert_array_equal(vsd_errors(gts[k], gts[k], depth, K, diameter), 0.0)


class _CountingMeshes:
    """The real meshes, counting the poses rendered."""

    def __init__(self, meshes) -> None:  # noqa: ANN001
        self.meshes, self.poses = meshes, 0

    def vertices(self, obj_id: int) -> np.ndarray:
        return self.meshes.vertices(obj_id)

    def render_depths(self, camera, obj_ids, R, t) -> np.ndarray:  # noqa: ANN001, N803
        self.poses += len(obj_ids)
        return self.meshes.render_depths(camera, obj_ids, R, t)


def test_vsd_renders_only_poses_whose_bounding_spheres_images_overlap(meshes) -> None:  # noqa: ANN001
    R = Rotation.from_euler("xyz", [2.0, 0.3, 0.1]).as_matrix()  # noqa: N806
    truth = np.array([[-0.12, 0.0, 0.8], [0.15, 0.05, 0.9]])
    test = meshes.render_depths(Camera.from_K(K_YCBV, 640, 480), np.array([2, 5]), np.stack([R, R]), truth)
    depth = np.where(test > 0, test, np.inf).min(axis=0)
    image = BopImage(0, 1, K_YCBV, 640, 480, np.array([2, 5]), np.stack([R, R]), truth, np.ones(2),
                     np.where(np.isfinite(depth), depth, 0).astype(np.float32))  # fmt: skip
    # Object 2 estimated at its pose, object 5 half a metre aside: its pair is VSD 1 without a render.
    dets = ImageDetections(0, 1, np.array([2, 5], np.int32), np.ones(2, np.float32), np.zeros((2, 4)),
                           np.stack([R, R]).astype(np.float32), (truth + [[0, 0, 0], [0.5, 0, 0]]).astype(np.float32),
                           np.zeros((2, 0, 2)))  # fmt: skip
    counting = _CountingMeshes(meshes)
    meta = meshes.meta()
    scores = evaluate_bop([image], [dets], meta, meshes=counting)
    assert counting.poses == 2  # object 2's estimate and instance; nothing of object 5
    c2, c5 = meta.class_index([2, 5])
    assert scores.per_object["vsd"][c2] == 1.0 and scores.per_object["vsd"][c5] == 0.0


# -- matching and recall ---------------------------------------------------------------------------------------------


def test_greedy_matching_takes_estimates_by_score() -> None:
    errors = np.array([[0.10, 0.05], [0.02, 0.50]])  # rows: estimates in descending score; columns: instances
    assert greedy_matches(errors, np.array([True, True]), 0.2) == 2
    assert greedy_matches(errors, np.array([True, True]), 0.04) == 1
    assert greedy_matches(errors, np.array([True, False]), 0.2) == 1
    # The first estimate takes the instance the second fits better: greedy by score, not an optimal assignment.
    assert greedy_matches(np.array([[0.02, 0.5], [0.01, 0.5]]), np.array([True, True]), 0.1) == 1


def _image(obj_id, t, visib, K=None, width=640) -> BopImage:  # noqa: ANN001, N803
    n = len(obj_id)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]) if K is None else K  # noqa: N806
    return BopImage(0, 1, K, width, 480, np.array(obj_id), np.tile(np.eye(3), (n, 1, 1)), np.array(t, float),
                    np.array(visib, float))  # fmt: skip


def _dets(obj_id, t, score) -> ImageDetections:  # noqa: ANN001
    n = len(obj_id)
    return ImageDetections(0, 1, np.array(obj_id, np.int32), np.array(score, np.float32), np.zeros((n, 4)),
                           np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)), np.array(t, np.float32),
                           np.zeros((n, 0, 2)))  # fmt: skip


def test_recalls_of_a_shifted_estimate_are_the_thresholds_it_passes() -> None:
    meta = box_object_meta((1, 2))
    shift = 0.023
    image = _image([1, 2], [[0, 0, 1.0], [0.2, 0, 1.0]], [0.9, 0.5])
    scores = evaluate_bop([image], [_dets([1], [[shift, 0, 1.0]], [0.8])], meta)
    diameter = float(meta.diameters[0])
    near = 1.0 - float(np.max(-meta.model_points[0][:, 2]))  # MSPD: the nearest points move most, fx s / z
    mssd_recall = np.mean(shift / diameter < MSSD_THRESHOLDS)
    mspd_recall = np.mean(500 * np.float32(shift) / near < MSPD_THRESHOLDS_PX)
    assert 0 < mssd_recall < 1 and 0 < mspd_recall < 1
    assert scores.per_object["mssd"][0] == pytest.approx(mssd_recall)
    assert scores.per_object["mspd"][0] == pytest.approx(mspd_recall)
    assert scores.per_object["mssd"][1] == 0  # object 2 has no estimate
    assert scores.ar["mssd"] == pytest.approx(mssd_recall / 2)  # pooled over both instances
    assert np.isnan(scores.ar["vsd"]) and np.isnan(scores.ar_total) and "VSD needs" in scores.vsd_note
    assert scores.n_targets.tolist() == [1, 1] and scores.n_estimates == 1
    # The MSPD thresholds scale with the image width: the same pixels at twice the width are half as far.
    wide = evaluate_bop([_image([1], [[0, 0, 1.0]], [0.9], width=1280)], [_dets([1], [[shift, 0, 1.0]], [0.8])], meta)
    assert wide.per_object["mspd"][0] == pytest.approx(np.mean(500 * np.float32(shift) / near / 2 < MSPD_THRESHOLDS_PX))


def test_targets_are_the_visible_instances_and_as_many_estimates_as_instances() -> None:
    meta = box_object_meta((1,))
    # Three instances of object 1, the last 5 % visible: two targets. Three estimates: only the two best-scored
    # count, and the lowest-scored one (the only one on the second instance) is left out.
    image = _image([1, 1, 1], [[0, 0, 1.0], [0.3, 0, 1.0], [-0.3, 0, 1.2]], [0.9, 0.4, 0.05])
    dets = _dets([1, 1, 1], [[0, 0, 1.0], [-0.3, 0, 1.2], [0.3, 0, 1.0]], [0.9, 0.8, 0.1])
    scores = evaluate_bop([image], [dets], meta)
    assert scores.n_targets.tolist() == [2] and scores.n_estimates == 2
    assert scores.ar["mssd"] == pytest.approx(0.5) and scores.ar["mspd"] == pytest.approx(0.5)
    # A targets file may ask for all three: the third estimate then finds its instance, the second the hidden one.
    targets = {(0, 1): {1: 3}}
    scores = evaluate_bop([image], [dets], meta, targets=targets)
    assert scores.n_targets.tolist() == [3] and scores.ar["mssd"] == pytest.approx(1.0)
    # Images the targets do not name are not scored.
    assert evaluate_bop([image], [dets], meta, targets={(0, 2): {1: 1}}).n_images == 0


def test_bop_targets_file_is_read_and_bad_entries_are_named(tmp_path: Path) -> None:
    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps([{"scene_id": 48, "im_id": 1, "obj_id": 1, "inst_count": 1},
                                {"scene_id": 48, "im_id": 1, "obj_id": 6, "inst_count": 2}]))  # fmt: skip
    assert read_bop_targets(path) == {(48, 1): {1: 1, 6: 2}}
    path.write_text(json.dumps([{"scene_id": 48, "im_id": 1, "obj_id": 1}]))
    with pytest.raises(BopScoreError, match=r"test_targets_bop19.json: target 0 must have the integers"):
        read_bop_targets(path)


# -- yolopose evaluate -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered(ycbv_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A BOP test set with depth, imported: two rendered frames of three real YCB-V objects exported as BOP's
    test split and read back by import-bop."""
    config = GeneratorConfig(
        objects=str(ycbv_models_dir), obj_ids=[2, 5, 14], num_sequences=1, frames_per_sequence=2, with_depth=True
    )
    config = config.model_copy(update={"camera": config.camera.scaled(160, 120)})
    work = tmp_path_factory.mktemp("rendered")
    generate_dataset(config, work / "generated", progress=False)
    export_bop(work / "generated", work / "bop", "test", progress=False)
    imported = ImportConfig(
        dataset_root=work / "bop", split="test", models_dir=ycbv_models_dir, obj_ids=[2, 5, 14], with_depth=True
    )
    import_bop(imported, work / "ds", progress=False)
    assert DatasetReader(work / "ds")[0].depth is not None
    return work / "ds"


def _results_csv(data: Path, path: Path, shift_mm: float = 0.0) -> Path:
    """Every instance of the data as a results row, t moved along x by shift_mm."""
    reader = DatasetReader(data)
    rows = [BOP19_HEADER]
    for i in range(len(reader)):
        scene_id, im_id, _, labels = reader.labels(i)
        for k in range(len(labels)):
            R = " ".join(f"{v:.9g}" for v in labels.R[k].reshape(9))  # noqa: N806
            t = " ".join(f"{v * 1000 + (shift_mm if a == 0 else 0):.9g}" for a, v in enumerate(labels.t[k]))
            rows.append(f"{scene_id},{im_id},{labels.obj_id[k]},0.9,{R},{t},0.05")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_evaluate_writes_bop_ar_with_vsd_from_the_renderer(
    rendered: Path, ycbv_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    csv = _results_csv(rendered, tmp_path / "gt.csv")
    out = tmp_path / "eval"
    assert main(["evaluate", str(csv), str(rendered), "--out", str(out), "--models", str(ycbv_models_dir)]) == 0
    printed = capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert {k: metrics[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")} == dict.fromkeys(
        ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"), 1.0
    )
    assert "class_mean" in metrics and metrics["bop"]["points"] == "the mesh vertices"  # beside the AUC entries
    assert "BOP: AR 1.000  AR_VSD 1.000" in printed
    table = (out / "bop_table.md").read_text()
    assert "| ALL (pooled) | 1.000 | 1.000 | 1.000 | 1.000 |" in table
    targets = int(metrics["bop"]["n_targets"])
    rows = [line for line in table.splitlines() if line.startswith("| 0")]  # one per object, e.g. | 003_cracker_box |
    assert len(rows) == 3 and sum(int(row.split("|")[-2]) for row in rows) == targets > 0
    # Shifted by 30 mm, the poses fail the tighter thresholds of every error.
    shifted = _results_csv(rendered, tmp_path / "shifted.csv", shift_mm=30.0)
    assert main(["evaluate", str(shifted), str(rendered), "--out", str(out), "--models", str(ycbv_models_dir)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(0 < metrics[k] < 1 for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")), metrics


def test_evaluate_without_meshes_gives_mssd_and_mspd_and_says_vsd_needs_them(
    rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    csv = _results_csv(rendered, tmp_path / "gt.csv")
    out = tmp_path / "eval"
    assert main(["evaluate", str(csv), str(rendered), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["AR"] is None and metrics["AR_VSD"] is None
    assert metrics["AR_MSSD"] == 1.0 and metrics["AR_MSPD"] == 1.0
    assert "VSD needs the object meshes: --models DIR" in capsys.readouterr().out
    # A BOP targets file: only the images and objects it names are scored.
    reader = DatasetReader(rendered)
    scene_id, im_id, _, labels = reader.labels(0)
    targets = [{"scene_id": scene_id, "im_id": im_id, "obj_id": int(i), "inst_count": 1} for i in labels.obj_id[:2]]
    (tmp_path / "targets.json").write_text(json.dumps(targets))
    flags = ["--bop-targets", str(tmp_path / "targets.json")]
    assert main(["evaluate", str(csv), str(rendered), "--out", str(out), *flags]) == 0
    bop = json.loads((out / "metrics.json").read_text())["bop"]
    assert (bop["n_images"], bop["n_targets"]) == (1, 2)
    (tmp_path / "targets.json").write_text(json.dumps([{**targets[0], "obj_id": 99}]))
    assert main(["evaluate", str(csv), str(rendered), "--out", str(tmp_path / "other"), *flags]) == 2
    assert "targets.json: target 0 is of object 99, which" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()


def test_evaluate_refuses_meshes_of_other_objects(
    rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    csv = _results_csv(rendered, tmp_path / "gt.csv")
    out = tmp_path / "eval"
    assert main(["evaluate", str(csv), str(rendered), "--out", str(out), "--models", "builtin"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "not the same objects" in err, err
    assert not out.exists()
