"""Differentiable pose geometry in torch: 6D rotations, projection, translation from centroid + depth, cross-ratio.

Conventions follow docs/architecture.md: OpenCV camera frame, metres, `x_cam = R @ x_obj + t`, 2D points normalised
by image width / height where a function says "normalised". `transform_points` and `project_points` are the torch
twins of `datagen.format.geometry` (same names, same `(points, R, t[, K])` order, same broadcasting). Box conversions
and GIoU are torchvision.ops'.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def rot6d_to_matrix(rot6d: Tensor, eps: float = 1e-8) -> Tensor:
    """Rotation matrices (..., 3, 3) from the 6D representation (..., 6) of Zhou et al. (first two columns of R).

    Gram-Schmidt: the first column is a1 normalised, the second a2 minus its component along it, the third their
    cross product, so the result is orthonormal with det +1 for any input where a1, a2 are not parallel.
    """
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = F.normalize(a1, dim=-1, eps=eps)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(rotation: Tensor) -> Tensor:
    """The 6D representation (..., 6) of rotation matrices (..., 3, 3): their first two columns, concatenated."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def transform_points(points: Tensor, R: Tensor | None, t: Tensor | None = None) -> Tensor:
    """`R @ x + t` for points (..., P, 3), R (..., 3, 3), t (..., 3); R None is the identity, t None is zero."""
    out = points if R is None else points @ R.transpose(-1, -2)
    return out if t is None else out + t.unsqueeze(-2)


def project_points(points: Tensor, R: Tensor | None, t: Tensor | None, K: Tensor) -> Tensor:
    """Pixel coordinates (..., P, 2) of object-frame points (..., P, 3) posed by R, t (None: camera-frame points)."""
    uvw = transform_points(points, R, t) @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


def translation_from_centroid(centroid: Tensor, depth: Tensor, camera: Tensor, image_size: Tensor) -> Tensor:
    """Object origins t (..., 3) from projected centroids and depths (PoseCNN): `t = tz * K^-1 [u, v, 1]`.

    centroid (..., 2) normalised by width / height, depth (..., 1) metres (t_z), camera (..., 3, 3) and image_size
    (..., 2) as (h, w), all broadcastable; `u = cx * w`, `v = cy * h`.
    """
    uv = centroid * image_size.flip(-1).to(centroid.dtype)
    # K is upper triangular, so K^-1 [u, v, 1] is back-substitution: no general inverse (which ONNX lacks).
    fx, skew, cx = camera[..., 0, 0], camera[..., 0, 1], camera[..., 0, 2]
    fy, cy = camera[..., 1, 1], camera[..., 1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return depth * torch.stack([x, y, torch.ones_like(x)], dim=-1)


def centroid_from_translation(translation: Tensor, camera: Tensor, image_size: Tensor) -> tuple[Tensor, Tensor]:
    """The inverse of translation_from_centroid: (normalised centroid (..., 2), depth (..., 1))."""
    uv = project_points(translation.unsqueeze(-2), None, None, camera).squeeze(-2)
    return uv / image_size.flip(-1).to(uv.dtype), translation[..., 2:3]


def squared_cross_ratio(a: Tensor, b: Tensor, c: Tensor, d: Tensor, eps: float = 1e-30) -> Tensor:
    """`|c-a|^2 |d-b|^2 / (|c-b|^2 |d-a|^2)` of collinear points (..., D), the form of the paper's cross-ratio loss.

    Squared norms avoid square roots (whose gradient is infinite at 0); eps only guards the division by zero when
    predicted points coincide (a larger one would bias sub-pixel edges in normalised coordinates, whose denominators
    reach 1e-13); the loss bounds the ratio itself. Affine maps of the line (e.g. normalising x and y by different
    image sides) leave it unchanged.
    """
    return _sq_dist(c, a) * _sq_dist(d, b) / (_sq_dist(c, b) * _sq_dist(d, a)).clamp_min(eps)


def _sq_dist(u: Tensor, v: Tensor) -> Tensor:
    return (u - v).pow(2).sum(-1)


def cell_centres(grid: torch.Size, device: torch.device, dtype: torch.dtype) -> Tensor:
    """The normalised (x, y) centres (h, w, 2) of an h x w grid's cells."""
    h, w = grid
    y = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    x = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)


def grid_cells(points: Tensor, grid: tuple[int, int] | torch.Size) -> tuple[Tensor, Tensor]:
    """The (row, column) of the h x w grid cell holding each normalised point (..., 2) (x, y); points on or past
    the border fall into the border cells."""
    h, w = grid
    return (points[..., 1] * h).long().clamp(0, h - 1), (points[..., 0] * w).long().clamp(0, w - 1)
