"""Bootstrap intervals over scenes: they contain the figure, narrow with more scenes, repeat, travel through the
evaluation's files, and a paired difference tells a better run from a worse one on the same frames."""

import functools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import box_object_meta
from scipy.spatial.transform import Rotation

from benchmarks.compare import compare
from yolopose.detections import ImageDetections
from yolopose.evaluate.evaluator import GroundTruth
from yolopose.evaluate.intervals import (
    IMAGES_CSV,
    INSTANCES_CSV,
    IntervalError,
    SceneErrors,
    paired_differences,
    scene_intervals,
)
from yolopose.evaluate.pose_eval import PoseEvalResult, evaluate_poses

ROOT = Path(__file__).resolve().parents[1]
META = box_object_meta((1, 2, 13))
FRAMES = 2


def scenes(n_scenes: int, noise_m: float, seed: int = 0, first_scene: int = 0):
    """Ground truth of n_scenes scenes x FRAMES frames (1 to 3 objects each, a scene's objects in all its frames) and
    detections whose translation is off by a per-scene offset (some scenes are hard) plus a smaller per-frame noise;
    about every fifth object is missed in all frames of its scene and some frames get a spurious detection, so the
    cardinality error varies too."""
    rng = np.random.default_rng(seed)
    ground_truth, detections = [], []
    for scene in range(first_scene, first_scene + n_scenes):
        obj_ids = np.sort(rng.choice(META.obj_ids, size=rng.integers(1, 4), replace=False)).astype(np.int32)
        R = Rotation.random(len(obj_ids), random_state=int(rng.integers(1 << 31))).as_matrix()
        t = np.column_stack([rng.uniform(-0.2, 0.2, (len(obj_ids), 2)), rng.uniform(0.6, 1.0, len(obj_ids))])
        offset = rng.exponential(noise_m, 3)
        found = rng.random(len(obj_ids)) > 0.2
        for im_id in range(FRAMES):
            ground_truth.append((scene, im_id, GroundTruth(obj_ids, R, t)))
            extra = int(rng.random() < 0.3)
            n = int(found.sum()) + extra
            t_det = np.vstack([t[found] + offset + rng.normal(0, noise_m / 4, (int(found.sum()), 3)), t[:extra]])
            detections.append(
                ImageDetections(
                    scene, im_id, np.concatenate([obj_ids[found], obj_ids[:extra]]), np.full(n, 0.9, np.float32),
                    np.zeros((n, 4), np.float32), np.concatenate([R[found], R[:extra]]).astype(np.float32),
                    t_det.astype(np.float32), np.zeros((n, 32, 2), np.float32), 0.01,
                )
            )  # fmt: skip
    return ground_truth, detections


@functools.cache
def evaluated(n_scenes: int, noise_m: float = 0.02, seed: int = 0) -> PoseEvalResult:
    return evaluate_poses(*scenes(n_scenes, noise_m, seed), META, score_threshold=0.5)


def test_intervals_contain_the_figures_and_narrow_with_more_scenes():
    few, many = evaluated(15), evaluated(150)
    for result in (few, many):
        iv = result.intervals
        assert iv["auc_adds"].estimate == result.class_mean["auc_adds"]
        assert iv["auc_add_s"].estimate == result.class_mean["auc_add_s"]
        assert iv["cardinality_error"].estimate == pytest.approx(result.cardinality_error)
        for key in ("auc_adds", "auc_add_s", "cardinality_error"):
            assert iv[key].low <= iv[key].estimate <= iv[key].high and iv[key].low < iv[key].high
    for key in ("auc_adds", "auc_add_s", "cardinality_error"):
        width = {n: r.intervals[key].high - r.intervals[key].low for n, r in ((15, few), (150, many))}
        assert width[150] < 0.6 * width[15], (key, width)  # 1 / sqrt(10) = 0.32 expected


def test_intervals_repeat_and_resample_whole_scenes():
    result = evaluated(12)
    again = scene_intervals(result.scene_errors)
    assert again == result.intervals  # a fixed seed: the same figures every time
    # The frames of a scene are one unit: the same errors relabelled as one scene per frame give a narrower interval.
    errors = result.scene_errors
    per_frame = SceneErrors(
        errors.inst_scene_id * FRAMES + errors.inst_im_id, errors.inst_im_id, errors.inst_obj_id, errors.adds,
        errors.add_s, errors.image_scene_id * FRAMES + errors.image_im_id, errors.image_im_id,
        errors.image_cardinality,
    )  # fmt: skip
    frames = scene_intervals(per_frame)["auc_add_s"]
    assert frames.estimate == pytest.approx(result.intervals["auc_add_s"].estimate)
    assert frames.high - frames.low < result.intervals["auc_add_s"].high - result.intervals["auc_add_s"].low


def test_the_evaluation_files_carry_the_intervals_and_the_errors(tmp_path):
    result = evaluated(8)
    result.write(tmp_path / "eval")
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    block = metrics["intervals"]
    assert block["scenes"] == 8 and block["confidence"] == 0.95 and block["unit"] == "scene"
    assert block["auc_add_s"]["estimate"] == pytest.approx(metrics["class_mean"]["auc_add_s"])
    assert block["auc_adds"]["low"] == pytest.approx(result.intervals["auc_adds"].low)
    table = (tmp_path / "eval" / "table.md").read_text()
    iv = result.intervals["auc_adds"]
    assert f"AUC ADD-S {iv.estimate:.1f} [{iv.low:.1f}, {iv.high:.1f}]" in table and "over 8 scenes" in table
    read = SceneErrors.read(tmp_path / "eval")
    np.testing.assert_array_equal(read.adds, result.adds)  # inf (missed) included, every digit kept
    np.testing.assert_array_equal(read.image_cardinality, result.image_cardinality)
    assert scene_intervals(read) == result.intervals


def test_a_single_scene_has_no_interval():
    result = evaluated(1)
    assert np.isnan(result.intervals["auc_adds"].low)
    assert "one scene: no interval" in result.to_markdown()
    assert result.to_json()["intervals"]["auc_adds"]["low"] is None


def test_scenes_without_ground_truth_count_for_the_cardinality_error_only():
    # As in real frames whose objects are all outside the object set: resamples of only such scenes have no AUC.
    ground_truth, detections = scenes(2, 0.02, seed=5)
    empty = GroundTruth(np.zeros(0, np.int32), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    ground_truth += [(50, im_id, empty) for im_id in range(FRAMES)]
    result = evaluate_poses(ground_truth, detections, META, 0.5)
    assert result.n_scenes == 3
    for iv in result.intervals.values():
        assert np.isfinite([iv.low, iv.high]).all() and iv.low <= iv.estimate <= iv.high
    all_wrong = evaluate_poses(ground_truth, [], META, 0.5).intervals["auc_adds"]
    assert (all_wrong.estimate, all_wrong.low, all_wrong.high) == (0.0, 0.0, 0.0)  # every resample agrees


def test_paired_difference_resolves_a_better_run_on_the_same_frames(tmp_path):
    ground_truth, good = scenes(20, 0.01, seed=3)
    _, bad = scenes(20, 0.03, seed=3)
    a = evaluate_poses(ground_truth, good, META, 0.5).scene_errors
    b = evaluate_poses(ground_truth, bad, META, 0.5).scene_errors
    diff = paired_differences(a, b)
    for k, key in enumerate(("auc_adds", "auc_add_s")):
        assert diff[key].estimate == pytest.approx(a.figures()[k] - b.figures()[k])
        assert 0 < diff[key].low <= diff[key].estimate <= diff[key].high
    same = paired_differences(a, a)
    assert all(iv.estimate == iv.low == iv.high == 0 for iv in same.values())
    # Pairing removes what the scenes share: the paired interval is narrower than either run's own.
    own = scene_intervals(a)["auc_add_s"]
    assert diff["auc_add_s"].high - diff["auc_add_s"].low < own.high - own.low


def test_runs_on_other_frames_and_malformed_files_are_refused(tmp_path):
    a = evaluated(6).scene_errors
    other = evaluate_poses(*scenes(6, 0.02, first_scene=100), META, 0.5).scene_errors
    with pytest.raises(IntervalError, match="not evaluations of the same frames: their images differ"):
        paired_differences(a, other, ("runs/a", "runs/b"))
    a.write(tmp_path)
    lines = (tmp_path / INSTANCES_CSV).read_text().splitlines()
    (tmp_path / INSTANCES_CSV).write_text("\n".join([*lines[:2], "1,x,2,0.1,0.1", *lines[3:]]) + "\n")
    with pytest.raises(IntervalError, match=rf"{INSTANCES_CSV} line 3: .* is not 3 integers and 2 numbers"):
        SceneErrors.read(tmp_path)
    (tmp_path / IMAGES_CSV).unlink()
    with pytest.raises(IntervalError, match=f"{IMAGES_CSV} does not exist"):
        SceneErrors.read(tmp_path)


def test_compare_command_prints_the_paired_differences_and_refuses_other_frames(tmp_path):
    ground_truth, good = scenes(20, 0.01, seed=3)
    _, bad = scenes(20, 0.03, seed=3)
    evaluate_poses(ground_truth, good, META, 0.5).write(tmp_path / "good")
    evaluate_poses(ground_truth, bad, META, 0.5).write(tmp_path / "bad")
    evaluated(6).write(tmp_path / "other")
    text = compare(tmp_path / "good", tmp_path / "bad")
    adds = next(line for line in text.splitlines() if line.strip().startswith("AUC ADD-S:"))
    assert adds.endswith("(resolved)") and "20 scenes, 40 images" in text
    command = [sys.executable, "-m", "benchmarks.compare", str(tmp_path / "good"), str(tmp_path / "other")]
    refused = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert refused.returncode == 2 and refused.stdout == ""
    assert refused.stderr.count("\n") == 1 and "not evaluations of the same frames" in refused.stderr
