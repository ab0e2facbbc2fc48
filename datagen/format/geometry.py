"""Rigid transforms and pinhole projection of 3D points, numpy (the torch twins: `yolopose.model.geometry`).

Conventions (as bop_toolkit's `misc.project_pts`): OpenCV camera frame, metres, `x_cam = R @ x_obj + t`, and
`(u, v) = (K @ x_cam)[:2] / (K @ x_cam)[2]`, pixel coordinates whose integers are pixel centres. Both functions take
`(points, R, t[, K])` and broadcast over leading dimensions: points (..., P, 3), R (..., 3, 3), t (..., 3), K
(..., 3, 3). Points behind the camera are projected as the formula says (mirrored); callers that must not draw or
label them check `all_in_front` first.
"""

from __future__ import annotations

import numpy as np

MIN_DEPTH = 1e-6  # metres; points closer to (or behind) the camera plane have no meaningful projection


def transform_points(points: np.ndarray, R: np.ndarray | None, t: np.ndarray | None = None) -> np.ndarray:
    """`R @ x + t` (float64) for points (..., P, 3); R None is the identity, t None is zero."""
    out = np.asarray(points, np.float64)
    if R is not None:
        out = out @ np.swapaxes(np.asarray(R, np.float64), -1, -2)
    if t is not None:
        out = out + np.asarray(t, np.float64)[..., None, :]
    return out


def project_points(
    points: np.ndarray,
    R: np.ndarray | None,
    t: np.ndarray | None,
    K: np.ndarray,
) -> np.ndarray:
    """Pixel coordinates (..., P, 2) of object-frame points (..., P, 3) posed by R, t (None: camera-frame points)."""
    uvw = transform_points(points, R, t) @ np.swapaxes(np.asarray(K, np.float64), -1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


def all_in_front(points: np.ndarray, R: np.ndarray | None, t: np.ndarray | None, min_depth: float = MIN_DEPTH) -> bool:
    """Whether every posed point lies more than min_depth in front of the camera (so its projection is meaningful)."""
    return bool(np.all(transform_points(points, R, t)[..., 2] > min_depth))
