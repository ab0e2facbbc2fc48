"""Pose error functions and the AUC of the accuracy-threshold curve (PoseCNN / YCB-Video toolbox convention).

Poses are object-to-camera `R (3, 3), t (3,)` in metres (`x_cam = R @ x_obj + t`); `points` are an object's model
points `(P, 3)` in metres (`ObjectSetMeta.model_points[c]`). Every error is in metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from datagen.format.geometry import transform_points

# The PoseCNN threshold range of the AUC: 0 .. 10 cm.
AUC_MAX_THRESHOLD = 0.1


def add_errors(
    R_gt: np.ndarray, t_gt: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """ADD of n pose pairs of one object (n,): mean distance between corresponding model points.

    R_* (n, 3, 3), t_* (n, 3), points (P, 3).
    """
    diff = transform_points(points, R_gt, t_gt) - transform_points(points, R_pred, t_pred)
    return np.linalg.norm(diff, axis=-1).mean(axis=-1)


def adds_errors(
    R_gt: np.ndarray, t_gt: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """ADD-S of n pose pairs of one object (n,): mean distance from each ground-truth point to the closest point.

    As bop_toolkit's `adi`: the k-d tree holds the points in the predicted pose and is queried with the points in
    the ground-truth pose (the tree is rebuilt per pose, so a not exactly orthonormal R_pred is measured as it is).
    """
    pts_gt = transform_points(points, R_gt, t_gt)
    pts_pred = transform_points(points, R_pred, t_pred)
    errors = np.empty(len(pts_gt))
    for k, (gt, pred) in enumerate(zip(pts_gt, pts_pred, strict=True)):
        dist, _ = cKDTree(pred).query(gt, k=1)
        errors[k] = dist.mean()
    return errors


def add_error(R_gt: np.ndarray, t_gt: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray, points: np.ndarray) -> float:
    """ADD of one pose pair (metres)."""
    one = [np.asarray(a)[None] for a in (R_gt, t_gt, R_pred, t_pred)]
    return float(add_errors(*one, points)[0])


def adds_error(R_gt: np.ndarray, t_gt: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray, points: np.ndarray) -> float:
    """ADD-S of one pose pair (metres)."""
    one = [np.asarray(a)[None] for a in (R_gt, t_gt, R_pred, t_pred)]
    return float(adds_errors(*one, points)[0])


def auc(errors: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """Area under the accuracy-threshold curve for thresholds 0..max_threshold, in percent [0, 100].

    The YCB-Video toolbox procedure (plot_accuracy_keyframe.m / VOCap.m): errors above max_threshold become
    failures, the sorted errors are the recall axis and their rank / n the accuracy, the points (0, 0) and
    (max_threshold, last accuracy) are appended, the accuracy is made monotone and the area is
    sum(delta error * accuracy), divided by max_threshold. A missed detection is an error of inf (NaN, from a
    failed pose, counts the same), so it only enlarges n. Returns NaN for no errors (a class without instances).
    """
    d = np.sort(np.asarray(errors, np.float64).ravel())
    n = d.size
    if n == 0:
        return float("nan")
    accuracy = np.arange(1, n + 1, dtype=np.float64) / n
    ok = d <= max_threshold  # False for inf and NaN, which sort last, so the successes are the first ranks
    if not np.any(ok):
        return 0.0
    rec, prec = d[ok], accuracy[ok]
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    # The toolbox's monotone step: a no-op for a sorted accuracy, kept so the procedure is the toolbox's.
    mpre = np.maximum.accumulate(np.concatenate([[0.0], prec, [prec[-1]]]))
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold * 100.0)


def accuracy_curve(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Percent of errors strictly below each threshold (len(thresholds),); NaN for no errors."""
    d = np.sort(np.asarray(errors, np.float64).ravel())
    thresholds = np.asarray(thresholds, np.float64)
    if d.size == 0:
        return np.full(thresholds.shape, np.nan)
    d = np.where(np.isnan(d), np.inf, d)  # a NaN error is a failure, never below a threshold
    return np.searchsorted(d, thresholds, side="left") / d.size * 100.0


def accuracy_at(errors: np.ndarray, threshold: float) -> float:
    """Percent of errors strictly below threshold (e.g. ADD(-S) < 0.1 d); NaN for no errors."""
    return float(accuracy_curve(errors, np.array([threshold]))[0])
