"""Geometry: 6D rotations, centroid + depth <-> translation, projected cross-ratios, PLoss / SLoss properties."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from datagen.format import geometry as np_geometry
from datagen.format.objects import IBB_CROSS_RATIO, IBB_EDGE_POINTS, ibb_keypoints
from yolopose.model.geometry import (
    centroid_from_translation,
    matrix_to_rot6d,
    project_points,
    rot6d_to_matrix,
    squared_cross_ratio,
    transform_points,
    translation_from_centroid,
)
from yolopose.model.losses import point_matching_loss, symmetric_point_matching_loss

seeds = st.integers(0, 2**32 - 1)


def random_rotation(rng: np.random.Generator, n: int = 1) -> torch.Tensor:
    return torch.as_tensor(Rotation.random(n, random_state=rng.integers(2**31)).as_matrix())


def random_camera(rng: np.random.Generator) -> torch.Tensor:
    f = rng.uniform(300, 1500, 2)
    c = rng.uniform(100, 500, 2)
    return torch.tensor([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]], dtype=torch.float64)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_rot6d_gives_proper_rotations_and_round_trips(seed):
    rng = np.random.default_rng(seed)
    rot6d = torch.as_tensor(rng.normal(size=(16, 6)))
    R = rot6d_to_matrix(rot6d)
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16, dtype=R.dtype), atol=1e-9, rtol=0)
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-9, rtol=0)
    R_true = random_rotation(rng, 16)
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(R_true)), R_true, atol=1e-9, rtol=0)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_centroid_depth_translation_round_trip(seed):
    rng = np.random.default_rng(seed)
    K = random_camera(rng)
    size = torch.tensor([480.0, 640.0], dtype=torch.float64)
    t = torch.as_tensor(np.c_[rng.uniform(-0.5, 0.5, (8, 2)), rng.uniform(0.2, 3.0, 8)])
    centroid, depth = centroid_from_translation(t, K, size)
    torch.testing.assert_close(translation_from_centroid(centroid, depth, K, size), t)
    # the centroid is the projected origin, normalised by width / height
    torch.testing.assert_close(centroid * size.flip(-1), project_points(t[:, None], None, None, K)[:, 0])


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_projected_ibb_edges_keep_cross_ratio(seed):
    rng = np.random.default_rng(seed)
    size = rng.uniform(0.02, 0.3, 3)
    points = torch.as_tensor(ibb_keypoints(-size / 2, size))
    R = random_rotation(rng)[0]
    t = torch.as_tensor(np.r_[rng.uniform(-0.3, 0.3, 2), rng.uniform(0.5, 2.0)])
    uv = project_points(points, R, t, random_camera(rng))
    uv = uv / torch.tensor([640.0, 480.0], dtype=uv.dtype)  # normalising by the image sides is affine: no change
    a, b, c, d = (uv[IBB_EDGE_POINTS[:, i]] for i in range(4))
    expected = torch.full((12,), IBB_CROSS_RATIO**2, dtype=uv.dtype)
    torch.testing.assert_close(squared_cross_ratio(a, b, c, d), expected, atol=1e-6, rtol=1e-6)


def symmetric_points(rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A box-like point set invariant under a 180 degree turn about z, and that turn."""
    half = torch.as_tensor(rng.uniform(-1, 1, (60, 3)) * np.array([0.05, 0.03, 0.08]))
    turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=half.dtype))
    return torch.cat([half, half @ turn.T]), turn


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_sloss_is_invariant_under_the_symmetry(seed):
    rng = np.random.default_rng(seed)
    points, turn = symmetric_points(rng)
    gt_R, pred_R = random_rotation(rng, 2)

    def sloss(pred, gt):
        return symmetric_point_matching_loss(pred[None], gt[None], points[None])

    torch.testing.assert_close(sloss(pred_R, gt_R), sloss(pred_R, gt_R @ turn))
    torch.testing.assert_close(sloss(gt_R @ turn, gt_R), torch.zeros(1, dtype=points.dtype))
    # PLoss does see the turn: it is the loss for objects without symmetries
    assert point_matching_loss((gt_R @ turn)[None], gt_R[None], points[None]).item() > 1e-3


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_point_losses_vanish_at_the_ground_truth_only(seed):
    rng = np.random.default_rng(seed)
    points = torch.as_tensor(rng.uniform(-0.05, 0.05, (4, 100, 3)))
    R = random_rotation(rng, 4)
    zeros = torch.zeros(4, dtype=points.dtype)
    torch.testing.assert_close(point_matching_loss(R, R, points), zeros)
    torch.testing.assert_close(symmetric_point_matching_loss(R, R, points), zeros)
    other = random_rotation(rng, 4)
    assert torch.all(point_matching_loss(other, R, points) >= symmetric_point_matching_loss(other, R, points))


def test_point_matching_loss_is_the_l1_norm_per_point():
    points = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    quarter = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])  # 90 degrees about z
    # each point moves by (-1, 1, 0) or (-1, -1, 0): l1 norm 2
    torch.testing.assert_close(point_matching_loss(quarter, torch.eye(3)[None], points), torch.tensor([2.0]))


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_numpy_and_torch_twins_agree(seed):
    """datagen.format.geometry and yolopose.model.geometry: same names, same argument order, same values."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.2, 0.2, (4, 7, 3))  # 4 poses of 7 points each
    R = Rotation.random(4, random_state=rng.integers(2**31)).as_matrix()
    t = np.c_[rng.uniform(-0.3, 0.3, (4, 2)), rng.uniform(0.5, 2.0, 4)]
    K = random_camera(rng).numpy()
    for args in ((points, R, t), (points, R), (points, None, t)):
        expected = np_geometry.transform_points(*args)
        got = transform_points(*(None if a is None else torch.as_tensor(a) for a in args))
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-12)
    for args in ((points, R, t, K), (points[0], R[0], t[0], K), (points + [0, 0, 1], None, None, K)):
        expected = np_geometry.project_points(*args)
        got = project_points(*(None if a is None else torch.as_tensor(a) for a in args))
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-9, atol=1e-9)
    # The numpy projection is the pinhole formula, point by point (what the former four projections computed).
    cam = np.einsum("nij,nkj->nki", R, points) + t[:, None, :]
    by_hand = np.stack(
        [K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2], K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2]], -1
    )
    np.testing.assert_allclose(np_geometry.project_points(points, R, t, K), by_hand, rtol=1e-9, atol=1e-9)


def test_points_behind_the_camera_are_not_in_front():
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    assert np_geometry.all_in_front(np.array([[0.0, 0.0, 0.1], [0.1, 0.0, -0.4]]), R, t)
    assert not np_geometry.all_in_front(np.array([[0.0, 0.0, 0.1], [0.0, 0.0, -0.5]]), R, t)
