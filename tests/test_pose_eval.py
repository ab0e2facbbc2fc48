"""evaluate_poses: matching, per-class / MEAN / pooled tables, @0.1d, cardinality, timing and the written files."""

import json
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import box_object_meta
from scipy.spatial.transform import Rotation

from datagen.format.objects import ObjectSetMeta
from datagen.format.shards import DatasetReader, Frame, FrameLabels, ShardWriter, init_dataset
from yolopose.data.dataset import DataConfig, PoseDataset, SourceConfig
from yolopose.detections import ImageDetections
from yolopose.evaluate.evaluator import GroundTruth, evaluation_data_config
from yolopose.evaluate.pose_eval import COLUMNS, evaluate_poses

# Three objects: two non-symmetric with diameters 0.1 m and 0.4 m, and the symmetric bowl (id 13).
OBJ_IDS = np.array([1, 5, 13], np.int32)
NAMES = ("002_master_chef_can", "006_mustard_bottle", "024_bowl")
DIAMETERS = np.array([0.1, 0.4, 0.2], np.float32)
R0 = Rotation.from_euler("xyz", [10, 40, -70], degrees=True).as_matrix()
FLIP_Z = Rotation.from_euler("z", 180, degrees=True).as_matrix()


def box_points(size, n=5) -> np.ndarray:
    """A grid on the surface of a centred box: symmetric under a 180 deg rotation about z."""
    axes = [np.linspace(-s / 2, s / 2, n) for s in size]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid[np.any(np.isclose(np.abs(grid), np.array(size) / 2), axis=1)]


def make_meta() -> ObjectSetMeta:
    sizes = [(0.06, 0.06, 0.08), (0.1, 0.05, 0.38), (0.16, 0.16, 0.06)]
    return ObjectSetMeta(
        obj_ids=OBJ_IDS,
        names=NAMES,
        diameters=DIAMETERS,
        symmetric=np.array([False, False, True]),
        bbox_min=np.zeros((3, 3), np.float32),
        bbox_size=np.array(sizes, np.float32),
        keypoints_ibb=np.zeros((3, 32, 3), np.float32),
        keypoints_fps=np.zeros((3, 8, 3), np.float32),
        model_points=np.stack([box_points(s) for s in sizes]).astype(np.float32),
    )


@dataclass
class Labels:
    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray


def labels(obj_ids, ts) -> Labels:
    ts = np.asarray(ts, np.float64).reshape(-1, 3)
    return Labels(np.asarray(obj_ids, np.int32), np.repeat(R0[None], len(ts), axis=0), ts)


def dets(scene_id, im_id, obj_ids, ts, scores=None, Rs=None, time_s=0.02) -> ImageDetections:
    n = len(obj_ids)
    ts = np.asarray(ts, np.float32).reshape(n, 3)
    Rs = np.repeat(R0[None], n, axis=0) if Rs is None else np.asarray(Rs)
    scores = np.linspace(0.9, 0.5, n) if scores is None else np.asarray(scores)
    return ImageDetections(
        scene_id,
        im_id,
        np.asarray(obj_ids, np.int32),
        scores.astype(np.float32),
        np.zeros((n, 4), np.float32),
        Rs.astype(np.float32),
        ts,
        np.zeros((n, 32, 2), np.float32),
        time_s,
    )


T = np.array([0.0, 0.0, 0.8])


def test_perfect_detections_and_symmetric_bowl():
    meta = make_meta()
    gt = [(48, 1, labels([1, 13], [T, T + [0.1, 0, 0]]))]
    det = dets(48, 1, [1, 13], [T, T + [0.1, 0, 0]], Rs=[R0, R0 @ FLIP_Z])
    res = evaluate_poses(gt, [det], meta)
    assert res.add[0] == pytest.approx(0.0, abs=1e-6)
    assert res.adds[1] == pytest.approx(0.0, abs=1e-6)
    assert res.add[1] > 0.03  # the flip moves the bowl's points
    assert res.add_s[1] == res.adds[1]  # ADD(-S) of a symmetric object is its ADD-S
    assert res.per_class["auc_add_s"][2] == pytest.approx(100.0)
    assert res.per_class["auc_add_s"][0] == pytest.approx(100.0)
    assert np.isnan(res.per_class["auc_add_s"][1])  # no mustard bottle in the ground truth
    assert res.cardinality_error == 0.0
    assert res.n_missed == 0


def test_highest_scoring_detection_of_the_object_is_used():
    meta = make_meta()
    gt = [(1, 1, labels([1], [T]))]
    det = dets(1, 1, [1, 1, 5], [T + [0.01, 0, 0], T, T], scores=[0.9, 0.5, 0.95])
    res = evaluate_poses(gt, [det], meta)
    assert res.add[0] == pytest.approx(0.01, abs=1e-6)
    assert res.inst_score[0] == pytest.approx(0.9)
    assert res.cardinality_error == 2.0  # 1 GT, 3 detections


def test_several_instances_of_one_object_are_matched_by_score_then_translation():
    meta = make_meta()
    t1, t2 = T + [-0.2, 0, 0], T + [0.2, 0, 0]
    gt = [(1, 1, labels([1, 1], [t1, t2]))]
    # The best detection lies at t2, the second at t1 (+5 mm): each GT gets the one nearest to it.
    det = dets(1, 1, [1, 1], [t2, t1 + [0.005, 0, 0]], scores=[0.9, 0.8])
    res = evaluate_poses(gt, [det], meta)
    np.testing.assert_allclose(res.add, [0.005, 0.0], atol=1e-6)


def test_missed_objects_are_infinite_errors_and_the_threshold_only_counts():
    meta = make_meta()
    gt = [(1, 1, labels([1, 5], [T, T + [0.1, 0, 0]])), (1, 2, labels([1], [T])), (1, 3, labels([], []))]
    detections = [dets(1, 1, [1, 5], [T, T + [0.1, 0, 0]], scores=[0.9, 0.2]), dets(1, 3, [13], [T])]
    res = evaluate_poses(gt, detections, meta, score_threshold=0.5)
    assert res.n_images == 3
    # Image 2 has no detection of object 1: its instance is the only miss. The score-0.2 detection of object 5
    # is below the threshold but still scores the pose (PoseCNN's protocol).
    assert len(res.add) == 3 and res.n_missed == 1
    assert np.isinf(res.add[2]) and res.add[1] == pytest.approx(0.0, abs=1e-6)
    assert res.inst_score[1] == pytest.approx(0.2)
    # |2 - 1| (one detection under the threshold), |1 - 0| (no detections), |0 - 1| (a false positive)
    assert res.cardinality_error == pytest.approx(1.0)
    # Class 1 has errors [0, inf]: the AUC of ADD(-S) is half of the perfect one; class 5 has [0]: 100.
    assert res.per_class["auc_add_s"][0] == pytest.approx(50.0)
    assert res.per_class["auc_add_s"][1] == pytest.approx(100.0)
    assert res.class_mean["auc_add_s"] == pytest.approx(75.0)


def test_top_scoring_detection_is_used_even_when_a_lower_scored_one_is_better():
    meta = make_meta()
    gt = [(1, 1, labels([1], [T]))]
    # Both below the threshold: the 0.3 one is 4 cm off, the exact 0.1 one is ignored.
    det = dets(1, 1, [1, 1], [T + [0.04, 0, 0], T], scores=[0.3, 0.1])
    res = evaluate_poses(gt, [det], meta, score_threshold=0.5)
    assert res.add[0] == pytest.approx(0.04, abs=1e-6)
    assert res.inst_score[0] == pytest.approx(0.3)
    # One instance with error 0.04 <= 0.1 m scores 100 (toolbox rule); at 0.1 d = 1 cm it is a failure: 0.
    assert res.per_class["auc_add_s"][0] == pytest.approx(100.0)
    assert res.per_class["auc_add_s_01d"][0] == 0.0
    assert res.cardinality_error == 1.0  # |1 - 0|: nothing reaches the threshold


def test_no_threshold_on_the_auc():
    meta = make_meta()
    # Errors 2 cm and 5 cm from detections of score 0.9 and 0.05, and one image without a detection of object 5.
    gt = [(1, k, labels([5], [T])) for k in range(3)]
    detections = [dets(1, 0, [5], [T + [0.02, 0, 0]], scores=[0.9]), dets(1, 1, [5], [T + [0.05, 0, 0]], scores=[0.05])]
    expected = (0.02 * 1 / 3 + 0.03 * 2 / 3 + 0.05 * 2 / 3) / 0.1 * 100  # [0.02, 0.05, inf]: 60.0
    for threshold in (0.0, 0.5, 0.95):
        res = evaluate_poses(gt, detections, meta, score_threshold=threshold)
        assert res.per_class["auc_add_s"][1] == pytest.approx(expected, abs=1e-3)
        assert res.n_missed == 1
    # Only the cardinality error moves: |1-1|+|1-0|+|1-0| at 0.5 -> 2/3; every image |1-0| at 0.95 -> 1.
    assert evaluate_poses(gt, detections, meta, score_threshold=0.5).cardinality_error == pytest.approx(2 / 3)
    assert evaluate_poses(gt, detections, meta, score_threshold=0.95).cardinality_error == pytest.approx(1.0)


def test_detections_of_another_object_leave_the_instance_missed():
    meta = make_meta()
    gt = [(1, 1, labels([1], [T]))]
    res = evaluate_poses(gt, [dets(1, 1, [5, 13], [T, T], scores=[0.9, 0.8])], meta)
    assert np.isinf(res.add[0]) and np.isinf(res.adds[0]) and res.n_missed == 1
    assert res.per_class["auc_adds"][0] == 0.0


def test_invisible_ground_truth_is_evaluated(tmp_path):
    meta = box_object_meta((1, 5))  # a shard needs full object geometry (1500 model points)
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    # Object 1 visible (box 10 x 8 px), object 5 fully occluded: visib_fract 0 and BOP's no-box [-1, -1, -1, -1].
    frame_labels = FrameLabels(
        obj_id=np.array([1, 5], np.int32),
        R=np.stack([R0, R0]),
        t=np.stack([T, T + [0.1, 0, 0]]),
        bbox_obj=np.array([[20, 20, 10, 8], [40, 20, 10, 8]], np.float32),
        bbox_visib=np.array([[20, 20, 10, 8], [-1, -1, -1, -1]], np.float32),
        px_count_all=np.array([80, 80], np.int32),
        px_count_visib=np.array([80, 0], np.int32),
        visib_fract=np.array([1.0, 0.0], np.float32),
        keypoints_2d=np.zeros((2, 32, 2)),
    )
    init_dataset(tmp_path, {"test": True})
    with ShardWriter(tmp_path, 0, objects=meta, source="generated", seed=0, config={}) as writer:
        writer.add(Frame(np.zeros((48, 64, 3), np.uint8), K, 0, 0, frame_labels))
        writer.commit()
    train_data = DataConfig(sources=[SourceConfig(path=tmp_path)], augment={"enabled": False})
    training = PoseDataset(train_data.sources[0], train_data, input_size=(48, 64))
    assert training[0][1]["obj_id"].tolist() == [1]  # training drops it
    eval_data = evaluation_data_config(tmp_path)
    target = PoseDataset(eval_data.sources[0], eval_data, input_size=(48, 64))[0][1]
    assert target["obj_id"].tolist() == [1, 5]
    gt = [(0, 0, GroundTruth.of_target(target))]
    res = evaluate_poses(gt, [dets(0, 0, [1], [T])], meta)
    # Object 1 exact (100), object 5 missed (0): the class mean is 50, not the 100 of dropping the instance.
    assert res.n_missed == 1 and res.class_mean["auc_adds"] == pytest.approx(50.0)


def test_relative_threshold_uses_each_objects_diameter():
    meta = make_meta()
    # Pure translation offsets, so ADD = the offset exactly: 5 mm and 20 mm for both non-symmetric objects.
    offsets = [np.array([0.005, 0, 0]), np.array([0, 0.02, 0])]
    gt, detections = [], []
    for im_id, off in enumerate(offsets):
        gt.append((2, im_id, labels([1, 5], [T, T + [0.3, 0, 0]])))
        detections.append(dets(2, im_id, [1, 5], [T + off, T + [0.3, 0, 0] + off]))
    res = evaluate_poses(gt, detections, meta)
    np.testing.assert_allclose(res.add, [0.005, 0.005, 0.02, 0.02], atol=1e-6)
    # Object 1, d = 0.1 m, threshold 0.01: [0.005, inf] -> mrec [0, .005, .01], mpre [0, .5, .5] -> 50.0
    # Object 5, d = 0.4 m, threshold 0.04: [0.005, 0.02] -> .005*.5 + .015*1 + .02*1 = .0375 / .04 -> 93.75
    assert res.per_class["auc_add_s_01d"][0] == pytest.approx(50.0, abs=1e-3)
    assert res.per_class["auc_add_s_01d"][1] == pytest.approx(93.75, abs=1e-3)
    # ADD(-S) < 0.1 d: one of two for object 1, both for object 5.
    assert res.per_class["acc_add_s_01d"][0] == pytest.approx(50.0)
    assert res.per_class["acc_add_s_01d"][1] == pytest.approx(100.0)
    # With the 0.1 m threshold both objects are the same: [.005, .02] -> .0025 + .015 + .08 = .0975 -> 97.5
    np.testing.assert_allclose(res.per_class["auc_add_s"][:2], [97.5, 97.5], atol=1e-3)


def test_mean_row_is_the_mean_of_class_rows_and_pooled_differs():
    meta = make_meta()
    # Object 1: three exact poses; object 5: one miss. Pooled: [0, 0, 0, inf]; classes: 100 and 0.
    gt = [(3, k, labels([1], [T])) for k in range(3)] + [(3, 9, labels([5], [T]))]
    detections = [dets(3, k, [1], [T]) for k in range(3)]
    res = evaluate_poses(gt, detections, meta)
    for key, _ in COLUMNS:
        present = res.per_class[key][res.n_instances > 0]
        assert res.class_mean[key] == pytest.approx(np.mean(present))
    assert res.class_mean["auc_add_s"] == pytest.approx(50.0)
    assert res.pooled["auc_add_s"] == pytest.approx(75.0)
    assert res.pooled["acc_add_s_01d"] == pytest.approx(75.0)


def test_inference_time_mean_and_median_ignore_unknown_times():
    meta = make_meta()
    gt = [(4, k, labels([1], [T])) for k in range(4)]
    detections = [dets(4, k, [1], [T], time_s=s) for k, s in enumerate([0.01, 0.02, 0.06, -1.0])]
    res = evaluate_poses(gt, detections, meta)
    assert res.time_ms_mean == pytest.approx(30.0)
    assert res.time_ms_median == pytest.approx(20.0)
    assert res.n_timed_images == 3


def test_duplicate_images_and_unknown_objects_are_rejected():
    meta = make_meta()
    with pytest.raises(ValueError, match="ground truth given twice"):
        evaluate_poses([(1, 1, labels([1], [T]))] * 2, [], meta)
    with pytest.raises(ValueError, match="detections given twice"):
        evaluate_poses([], [dets(1, 1, [1], [T])] * 2, meta)
    with pytest.raises(ValueError, match="not in the object set"):
        evaluate_poses([(1, 1, labels([7], [T]))], [], meta)


def test_markdown_layout():
    meta = make_meta()
    gt = [(5, 0, labels([1, 13], [T, T + [0.1, 0, 0]])), (5, 1, labels([1], [T]))]
    res = evaluate_poses(gt, [dets(5, 0, [1, 13], [T, T + [0.1, 0, 0]])], meta)
    lines = res.to_markdown().splitlines()
    assert lines[0] == "| Object | AUC ADD-S | AUC ADD(-S) | AUC ADD-S @0.1d | AUC ADD(-S) @0.1d | ADD(-S) @0.1d |"
    assert lines[1] == "|---|---:|---:|---:|---:|---:|"
    assert lines[2] == "| master_chef_can | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 |"
    assert lines[3] == "| mustard_bottle | - | - | - | - | - |"
    assert lines[4] == "| bowl* | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 |"
    assert lines[5] == "| MEAN | 75.0 | 75.0 | 75.0 | 75.0 | 75.0 |"
    assert lines[6] == "| ALL (pooled) | 66.7 | 66.7 | 66.7 | 66.7 | 66.7 |"
    assert "mean over the 2 classes" in res.to_markdown()


def test_csv_json_and_written_files(tmp_path):
    meta = make_meta()
    gt = [(6, 0, labels([1, 5], [T, T + [0.2, 0, 0]]))]
    res = evaluate_poses(gt, [dets(6, 0, [1], [T + [0.004, 0, 0]], time_s=0.017)], meta)
    rows = res.to_csv().splitlines()
    assert rows[0] == "obj_id,name,symmetric,instances,auc_adds,auc_add_s,auc_adds_01d,auc_add_s_01d,acc_add_s_01d"
    assert rows[3] == "13,024_bowl,1,0,,,,,"
    assert rows[4].startswith(",MEAN,,2,") and rows[5].startswith(",ALL,,2,")
    paths = res.write(tmp_path / "eval")
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == sorted(p.name for p in paths)
    data = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert data == res.to_json()
    assert data["classes"][2]["auc_add_s"] is None
    assert data["inference_time_ms"]["mean"] == pytest.approx(17.0)
    assert data["n_missed"] == 1
    assert (tmp_path / "eval" / "table.md").read_text() == res.to_markdown()
    assert (tmp_path / "eval" / "accuracy_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shard_frame_labels_are_accepted():
    from datagen.format.shards import INSTANCE_FIELDS, FrameLabels

    fields = {name: np.zeros((2, *trailing), dtype) for name, (dtype, trailing) in INSTANCE_FIELDS.items()}
    fields.update(obj_id=np.array([1, 13]), R=np.stack([R0, R0]), t=np.stack([T, T + [0.1, 0, 0]]))
    gt = [(7, 0, FrameLabels(**fields)), (7, 1, FrameLabels.empty())]
    res = evaluate_poses(gt, [dets(7, 0, [1, 13], [T, T + [0.1, 0, 0]])], make_meta())
    assert res.n_images == 2 and res.cardinality_error == 0.0
    np.testing.assert_allclose(res.add_s, [0.0, 0.0], atol=1e-6)


def test_metric_points_are_used_and_recorded(tmp_path):
    """With metric_points (the toolbox's points.xyz) ADD uses them, not model_points; metrics.json says which."""
    sampled = make_meta()
    # Points all on the x axis: a rotation about x moves none of them, so ADD is 0 with these, > 0 with the box.
    line = np.zeros((3, 7, 3), np.float32)
    line[:, :, 0] = np.linspace(-0.05, 0.05, 7)
    toolbox = ObjectSetMeta(**{**sampled.__dict__, "metric_points": line})
    turned = R0 @ Rotation.from_euler("x", 30, degrees=True).as_matrix()
    gt, det = [(48, 1, labels([1], [T]))], dets(48, 1, [1], [T], Rs=[turned])
    res_sampled, res_toolbox = evaluate_poses(gt, [det], sampled), evaluate_poses(gt, [det], toolbox)
    assert res_sampled.add[0] > 0.005 and res_toolbox.add[0] == pytest.approx(0.0, abs=1e-7)
    assert (res_sampled.metric_points_source, res_sampled.metric_points_count) == (
        "sampled",
        len(box_points((1, 1, 1))),
    )
    res_toolbox.write(tmp_path)
    written = json.loads((tmp_path / "metrics.json").read_text())["model_points"]
    assert written == {"source": "points.xyz", "per_object": 7}
    assert "ADD / ADD-S points: points.xyz (7 per object)" in (tmp_path / "table.md").read_text()


def test_metric_points_travel_through_a_shard(tmp_path):
    meta = box_object_meta((1, 5))
    points = np.random.default_rng(0).normal(0, 0.02, (2, 11, 3)).astype(np.float32)
    with_points = ObjectSetMeta(**{**meta.__dict__, "metric_points": points})
    init_dataset(tmp_path, {"test": True})
    frame_labels = FrameLabels.empty()
    with ShardWriter(tmp_path, 0, objects=with_points, source="generated", seed=0, config={}) as writer:
        writer.add(Frame(np.zeros((48, 64, 3), np.uint8), np.eye(3), 0, 0, frame_labels))
        writer.commit()
    read = DatasetReader(tmp_path).objects
    assert read.metric_points_source == "points.xyz"
    np.testing.assert_array_equal(read.metric_points, points)
    np.testing.assert_array_equal(read.points_for_metrics(1), points[1])
