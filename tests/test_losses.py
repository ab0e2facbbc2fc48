"""PoseCriterion: paper defaults, zero at perfect predictions, empty images, normalisation, symmetric objects."""

import dataclasses

import numpy as np
import pytest
import torch
import torch.distributed as dist
from conftest import box_object_meta
from pydantic import ValidationError

from datagen.format.objects import IBB_CROSS_RATIO, IBB_EDGE_POINTS
from yolopose.model.geometry import centroid_from_translation, project_points, rot6d_to_matrix
from yolopose.model.losses import LossConfig, PoseCriterion

NUM_QUERIES = 6
SIZE = torch.tensor([480.0, 640.0])
K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def meta():
    return box_object_meta((1, 2, 13))


def make_targets(meta, sizes, seed=0):
    gen = torch.Generator().manual_seed(seed)
    targets = []
    for n in sizes:
        labels = torch.randint(0, meta.num_objects, (n,), generator=gen)
        R = rot6d_to_matrix(torch.randn(n, 6, generator=gen))
        t = torch.cat([torch.rand(n, 2, generator=gen) * 0.2 - 0.1, torch.rand(n, 1, generator=gen) + 0.6], 1)
        points = torch.as_tensor(meta.keypoints_ibb)[labels]
        keypoints = project_points(points, R, t, K) / SIZE.flip(0)
        centroid, _ = centroid_from_translation(t, K, SIZE)
        boxes = torch.cat([centroid, torch.rand(n, 2, generator=gen) * 0.2 + 0.1], 1)
        targets.append(dict(labels=labels, boxes=boxes, keypoints=keypoints, R=R, t=t, centroid=centroid, K=K))
    return targets


def perfect_outputs(meta, targets):
    """Predictions equal to the targets in queries 0..n-1, confident no-object elsewhere."""
    batch = len(targets)
    logits = torch.full((batch, NUM_QUERIES, meta.num_objects + 1), -20.0)
    logits[..., -1] = 20.0
    out = {
        "pred_logits": logits,
        "pred_boxes": torch.full((batch, NUM_QUERIES, 4), 0.5),
        "pred_keypoints": torch.rand(batch, NUM_QUERIES, targets[0]["keypoints"].shape[1], 2),
        "pred_R": torch.eye(3).repeat(batch, NUM_QUERIES, 1, 1),
        "pred_t": torch.ones(batch, NUM_QUERIES, 3),
    }
    for b, tgt in enumerate(targets):
        n = len(tgt["labels"])
        logits[b, :n] = -20.0
        logits[b, torch.arange(n), tgt["labels"]] = 20.0
        for key, target_key in [
            ("pred_boxes", "boxes"),
            ("pred_keypoints", "keypoints"),
            ("pred_R", "R"),
            ("pred_t", "t"),
        ]:
            out[key][b, :n] = tgt[target_key]
    return {k: v.clone().requires_grad_() for k, v in out.items()}


def test_defaults_are_the_papers():
    config = LossConfig()
    assert (config.no_object_weight, config.giou_weight, config.l1_weight) == (0.1, 2.0, 10.0)
    assert (config.keypoint_l1_weight, config.cross_ratio_weight, config.pose_weight) == (1.0, 10.0, 0.05)
    # Symmetry is the object set's (PoseCNN's 13, 16, 19, 20, 21 by default), not a loss setting.
    assert PoseCriterion(config, box_object_meta((1, 13, 16, 19, 20, 21))).symmetric.tolist() == [False] + [True] * 5
    with pytest.raises(ValidationError, match="the object set decides symmetry"):
        LossConfig(symmetric_obj_ids=(13, 16, 19, 20, 21))
    with pytest.raises(ValidationError, match="pose_weight"):
        LossConfig(pose_weight=-0.1)
    with pytest.raises(ValidationError, match="Extra inputs"):
        LossConfig(mask_weight=1.0)


def test_perfect_predictions_have_zero_matched_losses(meta):
    targets = make_targets(meta, [2, 1, 0])
    losses = PoseCriterion(LossConfig(), meta)(perfect_outputs(meta, targets), targets)
    for name in ("loss_ce", "loss_bbox", "loss_giou", "loss_kp", "loss_cr", "loss_rot", "loss_trans"):
        assert losses[name].item() == pytest.approx(0.0, abs=1e-5), name


def test_terms_grow_away_from_the_target_and_total_is_the_weighted_sum(meta):
    targets = make_targets(meta, [3, 2])
    outputs = perfect_outputs(meta, targets)
    noisy = {k: (v + 0.05 * torch.randn_like(v)).detach() for k, v in outputs.items()}
    noisy["pred_logits"] *= 0.1  # less confident: a non-zero class loss
    noisy = {k: v.requires_grad_() for k, v in noisy.items()}
    noisy["aux_outputs"] = [dict(noisy), dict(noisy)]
    criterion = PoseCriterion(LossConfig(), meta)
    losses = criterion(noisy, targets)
    base = ["loss_ce", "loss_bbox", "loss_giou", "loss_kp", "loss_cr", "loss_rot", "loss_trans"]
    assert set(losses) == {"loss"} | set(base) | {f"{n}_{i}" for n in base for i in (0, 1)}
    assert all(losses[n].item() > 0 for n in base)
    expected = sum(criterion.weights[n] * losses[n] * 3 for n in base)  # 3 identical layers
    assert losses["loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    losses["loss"].backward()
    assert all(torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0 for k, v in noisy.items() if k != "aux_outputs")


def test_matched_terms_are_normalised_by_the_number_of_objects(meta):
    targets = make_targets(meta, [2, 1], seed=3)
    outputs = perfect_outputs(meta, targets)
    noisy = {k: (v + 0.05 * torch.randn_like(v)).detach() for k, v in outputs.items()}
    doubled = {k: torch.cat([v, v]) for k, v in noisy.items()}
    criterion = PoseCriterion(LossConfig(), meta)
    single, double = criterion(noisy, targets), criterion(doubled, targets + targets)
    for name in single:
        assert double[name].item() == pytest.approx(single[name].item(), rel=1e-5), name


def test_empty_targets_give_finite_losses_and_gradients(meta):
    targets = make_targets(meta, [0, 0])
    outputs = perfect_outputs(meta, make_targets(meta, [1, 1]))
    outputs["aux_outputs"] = [{k: v * 1.0 for k, v in outputs.items()}]
    losses = PoseCriterion(LossConfig(), meta)(outputs, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert torch.isfinite(outputs["pred_logits"].grad).all() and outputs["pred_logits"].grad.abs().sum() > 0


def test_more_objects_than_queries_is_an_error(meta):
    targets = make_targets(meta, [NUM_QUERIES + 1])
    outputs = perfect_outputs(meta, make_targets(meta, [1]))
    with pytest.raises(ValueError, match=f"{NUM_QUERIES + 1} target objects .* only {NUM_QUERIES}"):
        PoseCriterion(LossConfig(), meta)(outputs, targets)


def test_symmetric_objects_use_sloss(meta):
    targets = make_targets(meta, [1], seed=5)
    targets[0]["labels"][:] = 2  # obj_id 13, symmetric by default
    outputs = {k: v.detach() for k, v in perfect_outputs(meta, targets).items()}
    turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))  # a box turned 180 degrees about its z axis looks the same
    outputs["pred_R"][0, 0] = targets[0]["R"][0] @ turn
    with_sloss = PoseCriterion(LossConfig(), meta)(outputs, targets)["loss_rot"]
    no_symmetry = dataclasses.replace(meta, symmetric=np.zeros(meta.num_objects, bool))
    with_ploss = PoseCriterion(LossConfig(), no_symmetry)(outputs, targets)["loss_rot"]
    assert with_sloss.item() < 0.1 * with_ploss.item()


def test_cross_ratio_term_only_for_ibb32_and_keypoint_count_checked(meta):
    targets = make_targets(meta, [2])
    for t in targets:
        t["keypoints"] = t["keypoints"][:, :8]
    outputs = perfect_outputs(meta, targets)
    outputs["pred_keypoints"] = outputs["pred_keypoints"][:, :, :8]
    losses = PoseCriterion(LossConfig(), meta, keypoints="bb8")(outputs, targets)
    assert "loss_cr" not in losses and losses["loss_kp"].item() == pytest.approx(0.0, abs=1e-6)
    outputs["pred_keypoints"] = torch.rand(1, NUM_QUERIES, 32, 2)
    with pytest.raises(ValueError, match="one representation"):
        PoseCriterion(LossConfig(), meta)(outputs, targets)


def test_plain_detr_outputs_get_class_and_box_terms_only(meta):
    targets = make_targets(meta, [2])
    outputs = {k: v for k, v in perfect_outputs(meta, targets).items() if k in ("pred_logits", "pred_boxes")}
    assert set(PoseCriterion(LossConfig(), meta)(outputs, targets)) == {"loss", "loss_ce", "loss_bbox", "loss_giou"}


def test_object_count_is_averaged_over_processes(meta, tmp_path):
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        targets = make_targets(meta, [2, 1])
        assert PoseCriterion._num_boxes(targets, torch.device("cpu")) == 3.0
        assert PoseCriterion._num_boxes(make_targets(meta, [0]), torch.device("cpu")) == 1.0
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("clamp", [4.0, 2.0])
def test_cross_ratio_term_stays_bounded_for_collapsed_keypoints(meta, clamp):
    targets = make_targets(meta, [2])
    outputs = perfect_outputs(meta, targets)
    with torch.no_grad():  # collapse the 1/3 point of every edge onto the 2/3 point: the raw ratio explodes
        edges = torch.as_tensor(IBB_EDGE_POINTS, dtype=torch.long)
        kp = outputs["pred_keypoints"]
        kp[:, :, edges[:, 1]] = kp[:, :, edges[:, 2]] + 1e-7
    losses = PoseCriterion(LossConfig(cross_ratio_clamp=clamp), meta)(outputs, targets)
    at_clamp = (clamp - 1) * IBB_CROSS_RATIO**2 - 0.5  # smooth-L1 (beta 1) of the clamped ratio
    assert 0 < losses["loss_cr"].item() <= at_clamp + 1e-4
    losses["loss"].backward()
    assert torch.isfinite(outputs["pred_keypoints"].grad).all()
    assert outputs["pred_keypoints"].grad.abs().max() < 1e3


def test_pose_terms_in_millimetres_are_a_thousand_times_those_in_metres(meta):
    """pose_units scales PLoss / SLoss and the translation L1 (BOP's unit), and nothing else."""
    targets = make_targets(meta, [2, 1])
    outputs = perfect_outputs(meta, targets)
    gen = torch.Generator().manual_seed(1)
    turn = rot6d_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]) + 0.1 * torch.randn(6, generator=gen))
    outputs["pred_R"] = outputs["pred_R"] @ turn
    outputs["pred_t"] = outputs["pred_t"] + 0.01 * torch.randn(outputs["pred_t"].shape, generator=gen)
    metres = PoseCriterion(LossConfig(), meta)(outputs, targets)
    millimetres = PoseCriterion(LossConfig(pose_units="mm"), meta)(outputs, targets)
    assert metres["loss_rot"] > 0 and metres["loss_trans"] > 0
    for name, value in metres.items():
        scale = 1000.0 if name.startswith(("loss_rot", "loss_trans")) else 1.0
        if name != "loss":
            torch.testing.assert_close(millimetres[name], value * scale, rtol=1e-6, atol=0)


def test_dense_class_term_targets_the_cell_of_each_box_centre(meta):
    # One image, a 2 x 2 token grid, one object of class 1 centred at (x, y) = (0.75, 0.25): cell (row 0, column 1).
    targets = make_targets(meta, [1])
    targets[0]["labels"] = torch.tensor([1])
    targets[0]["boxes"] = torch.tensor([[0.75, 0.25, 0.2, 0.2]])
    outputs = perfect_outputs(meta, targets)
    criterion = PoseCriterion(LossConfig(dense_class_weight=2.0), meta)
    # Zero logits: p = 0.5 everywhere; focal loss (alpha 0.25, gamma 2) is 0.25 * 0.25 * ln 2 for the one positive
    # and 0.75 * 0.25 * ln 2 for each of the 2 * 2 * 3 - 1 negatives, over one target object.
    zero = dict(outputs, dense_logits=torch.zeros(1, 2, 2, meta.num_objects, requires_grad=True))
    losses = criterion(zero, targets)
    expected = 0.25 * 0.25 * np.log(2) + 11 * 0.75 * 0.25 * np.log(2)
    assert losses["loss_dense"].item() == pytest.approx(expected, rel=1e-5)
    assert losses["loss"].item() == pytest.approx(
        2.0 * expected
        + sum(criterion.weights[k] * v.item() for k, v in losses.items() if k not in ("loss", "loss_dense")),
        rel=1e-5,
    )
    # Confident and right: near zero; confident at the wrong cell: larger than unsure.
    right = torch.full((1, 2, 2, meta.num_objects), -8.0)
    right[0, 0, 1, 1] = 8.0
    wrong = torch.full((1, 2, 2, meta.num_objects), -8.0)
    wrong[0, 1, 0, 1] = 8.0
    assert criterion(dict(outputs, dense_logits=right), targets)["loss_dense"].item() < 1e-4
    assert criterion(dict(outputs, dense_logits=wrong), targets)["loss_dense"].item() > expected


def test_dense_pose_term_supervises_every_token_inside_a_visible_box_by_its_smallest_box(meta):
    """A 4 x 4 grid: object 0's box covers the left half, object 1's small box sits inside it at the top left.
    Tokens predicting their owner's keypoints, centroid and depth give zero; an error on object 1's tokens counts
    once per object however many tokens it has."""
    targets = make_targets(meta, [2])
    targets[0]["boxes"] = torch.tensor([[0.25, 0.5, 0.5, 1.0], [0.25, 0.25, 0.3, 0.3]])
    outputs = perfect_outputs(meta, targets)
    criterion = PoseCriterion(LossConfig(cross_ratio_weight=0.0), meta)
    cells = [((x + 0.5) / 4, (y + 0.5) / 4) for y in range(4) for x in range(4)]
    # The cells at x = 0.125 and 0.375 lie in the left half; of those, (0.125 or 0.375, 0.125 or 0.375) in object 1.
    owner = [1 if x < 0.5 and y < 0.5 else 0 if x < 0.5 else -1 for x, y in cells]
    keypoints = torch.zeros(1, 4, 4, 32, 2)
    centroid, depth = torch.zeros(1, 4, 4, 2), torch.zeros(1, 4, 4, 1)
    for index, o in enumerate(owner):
        y, x = divmod(index, 4)
        if o >= 0:
            keypoints[0, y, x], centroid[0, y, x] = targets[0]["keypoints"][o], targets[0]["centroid"][o]
            depth[0, y, x, 0] = targets[0]["t"][o, 2]
    dense = {"keypoints": keypoints, "centroid": centroid, "depth": depth}
    assert criterion(dict(outputs, dense_pose=dense), targets)["loss_dense_pose"].item() == pytest.approx(0, abs=1e-6)
    shifted = dict(dense, keypoints=keypoints.clone())
    for index, o in enumerate(owner):
        if o == 1:
            shifted["keypoints"][0, index // 4, index % 4] += 0.01
    # Object 1's 4 tokens all off by 0.01 in 64 coordinates: its mean error 0.64, over 2 target objects.
    loss = criterion(dict(outputs, dense_pose=shifted), targets)["loss_dense_pose"].item()
    assert loss == pytest.approx(0.64 / 2, rel=1e-4)
    # Outside every box (the right half) nothing is supervised.
    far = dict(dense, depth=depth + torch.tensor([0.0, 0.0, 5.0, 5.0]).view(1, 1, 4, 1))
    assert criterion(dict(outputs, dense_pose=far), targets)["loss_dense_pose"].item() == pytest.approx(0, abs=1e-6)


def test_denoising_outputs_get_every_term_matched_by_construction(meta):
    """Denoising outputs that equal their targets add nothing; the padding of a smaller image has no class target."""
    targets = make_targets(meta, [2, 1])
    outputs = perfect_outputs(meta, targets)
    dn = perfect_outputs(meta, targets)  # queries 0..n-1 reconstruct targets 0..n-1
    dn["query_valid"] = torch.tensor([[True, True] + [False] * 4, [True] + [False] * 5])
    indices = [(torch.arange(2), torch.arange(2)), (torch.arange(1), torch.arange(1))]
    criterion = PoseCriterion(LossConfig(), meta)
    losses = criterion({**outputs, "dn_outputs": [dn], "dn_indices": indices}, targets)
    plain = criterion(outputs, targets)
    dn_terms = {name for name in losses if "_dn" in name}
    assert dn_terms == {f"{name}_dn" for name in plain if name != "loss"}
    assert all(losses[name].item() < 1e-3 for name in dn_terms)
    # A wrong class on a padding query is not a target: it changes nothing.
    dn["pred_logits"] = dn["pred_logits"].detach().clone()
    dn["pred_logits"][1, 3] = torch.tensor([20.0, -20.0, -20.0, -20.0])
    again = criterion({**outputs, "dn_outputs": [dn], "dn_indices": indices}, targets)
    assert again["loss_ce_dn"].item() == pytest.approx(losses["loss_ce_dn"].item())
    dn["pred_logits"][1, 0] = torch.tensor([-20.0, -20.0, -20.0, 20.0])  # a denoising query that says no-object
    assert criterion({**outputs, "dn_outputs": [dn], "dn_indices": indices}, targets)["loss_ce_dn"].item() > 1.0
