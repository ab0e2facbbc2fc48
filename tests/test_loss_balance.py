"""benchmarks.loss_balance: the per-term gradient norms add up to the gradient the trainer clips."""

import math

import torch
from conftest import box_object_meta
from torch import nn

from benchmarks.loss_balance import ADAMW_EPS, SHARED, gradient_balance, group_of, term_of
from tests.test_model import K, targets_for
from yolopose.model.detector import ModelConfig, build_model
from yolopose.model.losses import LossConfig, PoseCriterion


def test_term_gradients_add_up_to_the_clipped_gradient():
    meta = box_object_meta((1, 5, 13))
    tiny = dict(hidden_dim=32, nheads=2, enc_layers=1, dec_layers=2, dim_feedforward=64, rotest_hidden_dim=64)
    config = ModelConfig(backbone="resnet18", backbone_from_scratch=True, rotest_layers=2, **tiny)
    torch.manual_seed(0)
    model = build_model(config, meta)
    criterion = PoseCriterion(LossConfig(pose_units="mm"), meta)
    batch = (torch.rand(2, 3, 64, 64), K, targets_for([3, 1]))
    figures = gradient_balance(model, criterion, batch, clip=0.1)
    assert set(figures["terms"]) == {
        "loss_ce",
        "loss_bbox",
        "loss_giou",
        "loss_kp",
        "loss_cr",
        "loss_rot",
        "loss_trans",
    }
    assert figures["grad_norm"]["loss_rot"]["rotest"] > 0 and figures["grad_norm"]["loss_ce"]["rotest"] == 0
    # The same batch through the trainer's path: one backward of the total, clip_grad_norm_.
    model.zero_grad()
    torch.manual_seed(0)
    criterion(model(*batch[:2]), batch[2])["loss"].backward()
    total = nn.utils.clip_grad_norm_(model.parameters(), 0.1)
    assert math.isclose(figures["total_norm"], float(total), rel_tol=1e-4)
    assert math.isclose(figures["clip_factor"], 0.1 / float(total), rel_tol=1e-4)
    rotest = [p.grad for p in model.rotest.parameters()]
    rms = math.sqrt(sum(float(g.square().sum()) for g in rotest) / sum(g.numel() for g in rotest))
    assert math.isclose(figures["post_clip_rms_over_eps"]["rotest"], rms / ADAMW_EPS, rel_tol=1e-3)


def test_groups_and_terms():
    assert group_of("rotest.layers.0.weight") == "rotest" and group_of("transformer.encoder.x") == SHARED
    assert term_of("loss_kp_3") == "loss_kp" and term_of("loss_kp") == "loss_kp" and term_of("loss_ce") == "loss_ce"
