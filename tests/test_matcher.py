"""HungarianMatcher: optimal against brute force, batched costs split per image, empty images, too many objects."""

import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from torchvision.ops import box_convert, generalized_box_iou

from yolopose.model.matcher import HungarianMatcher, MatcherConfig


def random_boxes(gen: torch.Generator, n: int) -> torch.Tensor:
    centre = torch.rand(n, 2, generator=gen) * 0.6 + 0.2
    size = torch.rand(n, 2, generator=gen) * 0.3 + 0.05
    return torch.cat([centre, size], dim=1)


def cost_matrix(logits, boxes, labels, tgt_boxes, config):
    """The matching cost of one image, written out independently of the batched implementation."""
    l1 = (boxes[:, None] - tgt_boxes[None]).abs().sum(-1)
    giou = generalized_box_iou(box_convert(boxes, "cxcywh", "xyxy"), box_convert(tgt_boxes, "cxcywh", "xyxy"))
    return -config.cost_class * logits.softmax(-1)[:, labels] + config.cost_bbox * l1 - config.cost_giou * giou


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.integers(0, 5), min_size=1, max_size=3))
def test_matching_is_optimal_against_brute_force(seed, sizes):
    gen = torch.Generator().manual_seed(seed)
    num_queries, num_classes = 5, 4
    batch = len(sizes)
    outputs = {
        "pred_logits": torch.randn(batch, num_queries, num_classes + 1, generator=gen),
        "pred_boxes": random_boxes(gen, batch * num_queries).view(batch, num_queries, 4),
    }
    targets = [
        {"labels": torch.randint(0, num_classes, (n,), generator=gen), "boxes": random_boxes(gen, n)} for n in sizes
    ]
    config = MatcherConfig()
    indices = HungarianMatcher(config)(outputs, targets)
    for b, ((query, target), tgt) in enumerate(zip(indices, targets, strict=True)):
        n = len(tgt["labels"])
        assert len(query) == len(target) == n
        assert sorted(target.tolist()) == list(range(n)) and len(set(query.tolist())) == n
        cost = cost_matrix(outputs["pred_logits"][b], outputs["pred_boxes"][b], tgt["labels"], tgt["boxes"], config)
        got = cost[query, target].sum().item()
        best = min(
            (
                sum(cost[q, j].item() for j, q in enumerate(perm))
                for perm in itertools.permutations(range(num_queries), n)
            ),
            default=0.0,
        )
        assert got == pytest.approx(best, abs=1e-5)


def test_all_images_empty_gives_empty_indices():
    outputs = {"pred_logits": torch.randn(2, 3, 4), "pred_boxes": torch.rand(2, 3, 4)}
    empty = {"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)}
    indices = HungarianMatcher()(outputs, [empty, empty])
    assert [(len(q), len(t)) for q, t in indices] == [(0, 0), (0, 0)]
    assert all(q.dtype == torch.int64 for q, _ in indices)


def test_more_objects_than_queries_is_an_error_naming_the_counts():
    outputs = {"pred_logits": torch.randn(2, 3, 4), "pred_boxes": torch.rand(2, 3, 4)}
    targets = [
        {"labels": torch.zeros(1, dtype=torch.int64), "boxes": torch.rand(1, 4)},
        {"labels": torch.zeros(4, dtype=torch.int64), "boxes": torch.rand(4, 4)},
    ]
    with pytest.raises(ValueError, match=r"image 1 .* 4 target objects .* only 3"):
        HungarianMatcher()(outputs, targets)


def test_config_defaults_and_validation():
    assert (MatcherConfig().cost_class, MatcherConfig().cost_bbox, MatcherConfig().cost_giou) == (1.0, 5.0, 2.0)
    with pytest.raises(ValidationError, match="greater than or equal to 0"):
        MatcherConfig(cost_bbox=-1)
    with pytest.raises(ValidationError, match="cannot all be 0"):
        MatcherConfig(cost_class=0, cost_bbox=0, cost_giou=0)
    with pytest.raises(ValidationError, match="Extra inputs"):
        MatcherConfig(cost_mask=1.0)
