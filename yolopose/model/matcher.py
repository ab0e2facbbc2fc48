"""Hungarian matching of predictions to targets on class probability, box L1 and GIoU (DETR's costs).

The paper matches on the box and class only: the pose components do not enter the cost.
"""

from __future__ import annotations

import torch
from pydantic import Field, model_validator
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn
from torchvision.ops import box_convert, generalized_box_iou

from datagen.format.config import StrictConfig


class MatcherConfig(StrictConfig):
    """Matching cost weights; defaults are DETR's (class 1, L1 5, GIoU 2)."""

    cost_class: float = Field(1.0, ge=0.0)
    cost_bbox: float = Field(5.0, ge=0.0)
    cost_giou: float = Field(2.0, ge=0.0)

    @model_validator(mode="after")
    def _not_all_zero(self) -> MatcherConfig:
        if self.cost_class == self.cost_bbox == self.cost_giou == 0:
            raise ValueError("matcher costs cannot all be 0: the matching would be arbitrary")
        return self


class HungarianMatcher(nn.Module):
    def __init__(self, config: MatcherConfig | None = None) -> None:
        super().__init__()
        self.config = config or MatcherConfig()

    @torch.no_grad()
    def forward(self, outputs: dict, targets: list[dict]) -> list[tuple[Tensor, Tensor]]:
        """Per image (query indices, target indices), int64, of the cost-minimising one-to-one assignment.

        outputs: pred_logits (B, N, C), pred_boxes (B, N, 4) cxcywh; targets: per image labels (n,), boxes (n, 4).
        The cost matrix of the whole batch is computed at once, then split per image for scipy.
        """
        logits, boxes = outputs["pred_logits"], outputs["pred_boxes"]
        batch, num_queries = logits.shape[:2]
        sizes = [len(t["boxes"]) for t in targets]
        _check_counts(sizes, batch, num_queries)
        empty = torch.empty(0, dtype=torch.int64)
        if sum(sizes) == 0:
            return [(empty, empty) for _ in sizes]
        prob = logits.flatten(0, 1).float().softmax(-1)
        pred_boxes = boxes.flatten(0, 1).float()
        tgt_labels = torch.cat([t["labels"] for t in targets]).to(prob.device)
        tgt_boxes = torch.cat([t["boxes"] for t in targets]).to(pred_boxes)
        # -p(class) approximates the class NLL; it is on the same scale as the box costs.
        cost = (
            -self.config.cost_class * prob[:, tgt_labels]
            + self.config.cost_bbox * torch.cdist(pred_boxes, tgt_boxes, p=1)
            - self.config.cost_giou
            * generalized_box_iou(box_convert(pred_boxes, "cxcywh", "xyxy"), box_convert(tgt_boxes, "cxcywh", "xyxy"))
        )
        cost = cost.view(batch, num_queries, -1).cpu()
        indices = [linear_sum_assignment(c[b]) for b, c in enumerate(cost.split(sizes, dim=-1))]
        return [(torch.as_tensor(q, dtype=torch.int64), torch.as_tensor(t, dtype=torch.int64)) for q, t in indices]


def _check_counts(sizes: list[int], batch: int, num_queries: int) -> None:
    if len(sizes) != batch:
        raise ValueError(f"got {len(sizes)} target dicts for a batch of {batch} images")
    for image, size in enumerate(sizes):
        if size > num_queries:
            raise ValueError(
                f"image {image} of the batch has {size} target objects but the model predicts only {num_queries} "
                f"(num_queries): raise ModelConfig.num_queries or drop objects in the data loader"
            )
