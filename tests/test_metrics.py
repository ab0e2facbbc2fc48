"""ADD / ADD-S / AUC on hand-computed cases and against a literal port of the YCB-Video toolbox's VOCap."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from yolopose.evaluate.metrics import (
    accuracy_at,
    accuracy_curve,
    add_error,
    add_errors,
    adds_error,
    adds_errors,
    auc,
)


def box_points(size=(0.1, 0.06, 0.04), n=5) -> np.ndarray:
    """A grid on the surface of a centred box: symmetric under (x, y, z) -> (-x, -y, z), i.e. 180 deg about z."""
    axes = [np.linspace(-s / 2, s / 2, n) for s in size]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_surface = np.any(np.isclose(np.abs(grid), np.array(size) / 2), axis=1)
    return grid[on_surface]


def toolbox_auc(errors, max_dis=0.1):
    """Literal port of the toolbox (plot_accuracy_keyframe.m + VOCap.m, as in DenseFusion / PVN3D), max_dis general."""
    D = np.array(errors, np.float64)
    D[np.where(D > max_dis)] = np.inf
    D = np.sort(D)
    n = len(errors)
    acc = np.cumsum(np.ones((1, n)), dtype=np.float64) / n
    idx = np.where(D != np.inf)
    if len(idx[0]) == 0:
        return 0.0
    rec, prec = D[idx], acc[idx]
    mrec = np.array([0.0] + list(rec) + [max_dis])
    mpre = np.array([0.0] + list(prec) + [prec[-1]])
    for i in range(1, prec.shape[0]):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.where(mrec[1:] != mrec[0:-1])[0] + 1
    return np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_dis * 100


POINTS = box_points()
R0 = Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix()
T0 = np.array([0.05, -0.02, 0.8])


def test_identity_pose_has_zero_error():
    assert add_error(R0, T0, R0, T0, POINTS) == pytest.approx(0.0, abs=1e-15)
    assert adds_error(R0, T0, R0, T0, POINTS) == pytest.approx(0.0, abs=1e-15)


def test_translation_offset_gives_add_equal_to_offset_and_adds_not_larger():
    offset = np.array([0.003, -0.004, 0.012])  # |offset| = 0.013
    add = add_error(R0, T0, R0, T0 + offset, POINTS)
    adds = adds_error(R0, T0, R0, T0 + offset, POINTS)
    assert add == pytest.approx(0.013, abs=1e-12)
    assert adds <= add + 1e-12


def test_symmetric_object_rotated_by_its_symmetry():
    flip_z = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    R_pred = R0 @ flip_z  # the same object surface, points permuted
    assert adds_error(R0, T0, R_pred, T0, POINTS) == pytest.approx(0.0, abs=1e-9)
    assert add_error(R0, T0, R_pred, T0, POINTS) > 0.02


def test_adds_is_the_mean_nearest_neighbour_distance():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3)) * 0.05
    R1 = Rotation.random(random_state=1).as_matrix()
    t1 = T0 + rng.normal(size=3) * 0.01
    gt, pred = points @ R0.T + T0, points @ R1.T + t1
    brute = np.linalg.norm(gt[:, None] - pred[None], axis=-1).min(axis=1).mean()
    assert adds_error(R0, T0, R1, t1, points) == pytest.approx(brute, rel=1e-12)


def test_batched_errors_match_single_ones():
    R = Rotation.random(4, random_state=2).as_matrix()
    t = T0 + np.arange(12).reshape(4, 3) * 1e-3
    R_gt, t_gt = np.repeat(R0[None], 4, axis=0), np.repeat(T0[None], 4, axis=0)
    add, adds = add_errors(R_gt, t_gt, R, t, POINTS), adds_errors(R_gt, t_gt, R, t, POINTS)
    for k in range(4):
        assert add[k] == pytest.approx(add_error(R0, T0, R[k], t[k], POINTS), rel=1e-12)
        assert adds[k] == pytest.approx(adds_error(R0, T0, R[k], t[k], POINTS), rel=1e-12)


def test_auc_extremes():
    assert auc(np.zeros(7)) == pytest.approx(100.0)
    assert auc(np.full(5, np.inf)) == 0.0
    assert auc(np.array([0.5, 0.2])) == 0.0  # all above 0.1 m
    assert np.isnan(auc(np.array([])))


def test_auc_hand_computed():
    # errors [0.02, 0.05, inf, inf]: n = 4, accuracy of the finite ones 1/4, 2/4.
    # mrec = [0, 0.02, 0.05, 0.1], mpre = [0, 0.25, 0.5, 0.5]
    # area = 0.02*0.25 + 0.03*0.5 + 0.05*0.5 = 0.005 + 0.015 + 0.025 = 0.045; / 0.1 * 100 = 45.0
    assert auc(np.array([0.02, 0.05, np.inf, np.inf])) == pytest.approx(45.0)
    # An error above the threshold is a failure: [0.05, 0.2] -> mrec [0, 0.05, 0.1], mpre [0, 0.5, 0.5] -> 50.0
    assert auc(np.array([0.05, 0.2])) == pytest.approx(50.0)
    # Ties take the first rank (the toolbox's `mrec(2:end) ~= mrec(1:end-1)`): [0.02, 0.02]
    # mrec [0, 0.02, 0.02, 0.1], mpre [0, 0.5, 1, 1]: used i = 1, 3 -> 0.02*0.5 + 0.08*1 = 0.09 -> 90.0
    assert auc(np.array([0.02, 0.02])) == pytest.approx(90.0)
    # Order of the input does not matter.
    assert auc(np.array([np.inf, 0.05, np.inf, 0.02])) == pytest.approx(45.0)


def test_missed_detections_scale_the_auc():
    errors = np.array([0.001, 0.013, 0.04, 0.07, 0.09])
    base = auc(errors)
    # Each missed GT (inf) multiplies every accuracy by n / (n + m), hence the area too.
    assert auc(np.concatenate([errors, [np.inf]])) == pytest.approx(base * 5 / 6)
    assert auc(np.concatenate([errors, [np.inf, np.inf, np.inf]])) == pytest.approx(base * 5 / 8)


def test_nan_error_counts_as_failure():
    assert auc(np.array([0.02, 0.05, np.nan, np.inf])) == pytest.approx(45.0)
    assert accuracy_at(np.array([0.01, np.nan]), 0.05) == pytest.approx(50.0)


def test_auc_threshold_is_scale_invariant():
    errors = np.array([0.001, 0.004, 0.006, 0.02, np.inf])
    assert auc(errors, max_threshold=0.01) == pytest.approx(auc(errors * 10, max_threshold=0.1))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.one_of(st.floats(0, 0.15), st.just(np.inf)), min_size=1, max_size=30),
    st.sampled_from([0.1, 0.01, 0.037]),
)
def test_auc_matches_toolbox_port(errors, max_threshold):
    errors = np.array(errors)
    assert auc(errors, max_threshold) == pytest.approx(toolbox_auc(errors, max_threshold), abs=1e-9)
    assert 0.0 <= auc(errors, max_threshold) <= 100.0 + 1e-9


def test_accuracy_is_strictly_below_threshold():
    errors = np.array([0.01, 0.02, np.inf])
    assert accuracy_at(errors, 0.02) == pytest.approx(100 / 3)
    assert accuracy_at(errors, 0.0201) == pytest.approx(200 / 3)
    np.testing.assert_allclose(accuracy_curve(errors, [0.0, 0.015, 1.0]), [0.0, 100 / 3, 200 / 3])
    assert np.isnan(accuracy_at(np.array([]), 0.1))
