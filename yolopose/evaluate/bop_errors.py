"""BOP's pose errors of one estimate against one ground-truth pose: MSSD, MSPD and VSD, as bop_toolkit defines them
(`pose_error.py`, `visibility.py`; docs/evaluation.md). Metres (MSSD, depths, VSD's delta), pixels (MSPD).

The symmetry transforms come from datagen.format.symmetry; VSD takes depth maps already rendered (this module renders
nothing). The scores built on these errors are yolopose.evaluate.bop_scores.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from datagen.format.geometry import project_points

# YCB-V's VSD settings in BOP 2019-2023 (eval_bop19_pose.py): the visibility tolerance and the misalignment taus.
VSD_DELTA_M = 0.015
VSD_TAUS = np.round(np.arange(1, 11) * 0.05, 2)  # of the object diameter
# Points of MSSD / MSPD per estimate and symmetry chunk: bounds the memory of the (symmetries, points) arrays.
_CHUNK_POINTS = 1 << 21


def symmetric_gt_poses(
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    sym_R: np.ndarray,
    sym_t: np.ndarray,  # noqa: N803
) -> tuple[np.ndarray, np.ndarray]:
    """The ground-truth pose composed with each symmetry transform (S, 3, 3), (S, 3): indistinguishable poses."""
    R_gt, t_gt = np.asarray(R_gt, np.float64), np.asarray(t_gt, np.float64)  # noqa: N806
    return R_gt @ sym_R, sym_t @ R_gt.T + t_gt


def _min_max_distance(squared: Callable[[slice], np.ndarray], n_sym: int, n_points: int) -> float:
    """min over symmetries of max over points of the distance whose squares squared(symmetry slice) gives (s, P),
    in chunks of the symmetries (squares compared: one square root per pose pair)."""
    step = max(1, _CHUNK_POINTS // max(n_points, 1))
    least = min(squared(slice(s, s + step)).max(axis=1).min() for s in range(0, n_sym, step))
    return math.sqrt(max(float(least), 0.0))  # the expanded square of MSSD may round below 0


def mssd_error(
    R_est: np.ndarray,  # noqa: N803
    t_est: np.ndarray,
    R_gt: np.ndarray,  # noqa: N803
    t_gt: np.ndarray,
    points: np.ndarray,
    sym_R: np.ndarray,  # noqa: N803
    sym_t: np.ndarray,
) -> float:
    """MSSD (metres): min over the symmetries of the max over points of |R_e x + t_e - (R_g S x + R_g t_s + t_g)|.

    Per symmetry the squared distance is a quadratic form of x, |A x + b|^2 with A = R_e - R_g S, so all symmetries'
    distances of all points are one matrix product of the points' 10 monomials with the forms' coefficients.
    """
    R_sym, t_sym = symmetric_gt_poses(R_gt, t_gt, sym_R, sym_t)  # noqa: N806
    A = np.asarray(R_est, np.float64) - R_sym  # noqa: N806
    b = np.asarray(t_est, np.float64) - t_sym
    M = np.einsum("ski,skj->sij", A, A)  # noqa: N806
    coefficients = np.concatenate(
        [M[:, [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], np.einsum("ski,sk->si", A, b), (b * b).sum(1, keepdims=True)],
        axis=1,
    )
    x = np.asarray(points, np.float64)
    monomials = np.concatenate(
        [x * x, 2 * x[:, [0, 0, 1]] * x[:, [1, 2, 2]], 2 * x, np.ones((len(x), 1))], axis=1
    )  # (P, 10), in the order of the coefficients

    def squared(s: slice) -> np.ndarray:
        return coefficients[s] @ monomials.T

    return _min_max_distance(squared, len(R_sym), len(x))


def mspd_error(
    R_est: np.ndarray,  # noqa: N803
    t_est: np.ndarray,
    R_gt: np.ndarray,  # noqa: N803
    t_gt: np.ndarray,
    K: np.ndarray,  # noqa: N803
    points: np.ndarray,
    sym_R: np.ndarray,  # noqa: N803
    sym_t: np.ndarray,
) -> float:
    """MSPD (pixels): as MSSD, with the distances between the points' projections by K (datagen.format.geometry's
    pinhole model, as one matrix product of the homogeneous points with every symmetric pose's K [R | t])."""
    est = project_points(points, R_est, t_est, K)
    R_sym, t_sym = symmetric_gt_poses(R_gt, t_gt, sym_R, sym_t)  # noqa: N806
    K = np.asarray(K, np.float64)  # noqa: N806
    cameras = K @ np.concatenate([R_sym, t_sym[:, :, None]], axis=2)  # (S, 3, 4)
    homogeneous = np.concatenate([np.asarray(points, np.float64), np.ones((len(points), 1))], axis=1)

    def squared(s: slice) -> np.ndarray:
        uvw = (cameras[s].reshape(-1, 4) @ homogeneous.T).reshape(-1, 3, len(homogeneous))  # (s, 3, P)
        return (uvw[:, 0] / uvw[:, 2] - est[:, 0]) ** 2 + (uvw[:, 1] / uvw[:, 2] - est[:, 1]) ** 2

    return _min_max_distance(squared, len(R_sym), len(points))


def sphere_projections_overlap(radius: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """Whether the images of two spheres of `radius` centred at t_a and t_b (camera frame) overlap, approximately
    (bop_toolkit's test before rendering for VSD: centres' projections closer than the sum of the apparent radii)."""
    if t_a[2] == 0 or t_b[2] == 0:
        return False
    gap = np.linalg.norm(t_a[:2] / t_a[2] - t_b[:2] / t_b[2])
    return bool(gap < radius * (1.0 / t_a[2] + 1.0 / t_b[2]))


def vsd_errors(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,  # noqa: N803
    diameter: float,
    delta: float = VSD_DELTA_M,
    taus: np.ndarray = VSD_TAUS,
) -> np.ndarray:
    """VSD for each tau (len(taus),), with BOP's 'step' cost and 'bop19' visibility (missing depth counts visible).

    Depths in metres (0: none) are turned into distances from the camera centre; the ground-truth model is visible
    where it is at most `delta` behind the test surface, the estimated one likewise or where it covers the visible
    ground truth. VSD = (pixels of the union not in the intersection + intersection pixels whose distances differ by
    at least tau * diameter) / union pixels; 1 for an empty union.
    """
    rows, cols = np.nonzero((depth_est > 0) | (depth_gt > 0))  # both masks lie inside the rendered models
    if rows.size == 0:
        return np.ones(len(taus))
    K = np.asarray(K, np.float64)  # noqa: N806
    scale = np.sqrt(((cols - K[0, 2]) / K[0, 0]) ** 2 + ((rows - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    est = depth_est[rows, cols].astype(np.float64) * scale
    gt = depth_gt[rows, cols].astype(np.float64) * scale
    test = depth_test[rows, cols].astype(np.float64) * scale
    visib_gt = (gt > 0) & ((gt - test <= delta) | (test == 0))
    visib_est = ((est > 0) & ((est - test <= delta) | (test == 0))) | (visib_gt & (est > 0))
    inter = visib_gt & visib_est
    union = int(np.count_nonzero(visib_gt | visib_est))
    if union == 0:
        return np.ones(len(taus))
    dists = np.abs(gt[inter] - est[inter]) / diameter
    outside = union - int(np.count_nonzero(inter))
    costs = np.count_nonzero(dists[None, :] >= np.asarray(taus, np.float64)[:, None], axis=1)
    return (costs + outside) / union
