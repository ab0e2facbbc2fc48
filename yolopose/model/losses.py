"""The Hungarian loss of YOLOPose: class NLL, box GIoU + L1, keypoint L1 + cross-ratio, PLoss / SLoss + translation L1.

All terms but the class loss are on matched pairs, summed over objects and divided by the number of target objects
in the batch (averaged over processes under torch.distributed). With `aux_loss`, every decoder layer's predictions
get the same terms (suffix `_i` for layer i). See docs/model.md for the choices the paper leaves open.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
import torch.distributed as dist
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import Tensor, nn
from torchvision.ops import box_convert, generalized_box_iou_loss, sigmoid_focal_loss

from datagen.format.config import StrictConfig
from datagen.format.objects import (
    DEFAULT_KEYPOINTS,
    IBB_CROSS_RATIO,
    IBB_EDGE_POINTS,
    KeypointRepresentation,
    ObjectSetMeta,
    keypoint_layout,
)
from yolopose.model.geometry import cell_centres, grid_cells, squared_cross_ratio, transform_points
from yolopose.model.matcher import HungarianMatcher, MatcherConfig


class LossConfig(StrictConfig):
    """Loss weights, paper defaults (lambda_kp is not given in the paper: 1). The pose units and the cross-ratio
    clamp, which the paper does not give, default to metres and 4; yolopose/configs/paper.yaml sets mm and 2
    (docs/model.md, "Loss units")."""

    class_weight: float = Field(1.0, ge=0.0)
    no_object_weight: float = Field(0.1, ge=0.0)  # class-loss weight of the no-object class
    giou_weight: float = Field(2.0, ge=0.0)  # alpha
    l1_weight: float = Field(10.0, ge=0.0)  # beta: "GIoU and l1 with 2 and 10 factors"
    keypoint_weight: float = Field(1.0, ge=0.0)  # lambda_kp
    keypoint_l1_weight: float = Field(1.0, ge=0.0)  # gamma
    cross_ratio_weight: float = Field(10.0, ge=0.0)  # delta; applies to IBB-32 keypoints only
    # Squared cross ratios above this multiple of the ideal (16/9) get no gradient (see PoseCriterion.loss_cr).
    cross_ratio_clamp: float = Field(4.0, gt=1.0)
    pose_weight: float = Field(0.05, ge=0.0)  # lambda_pose, on rotation + translation
    # The length unit of PLoss / SLoss and the translation L1: metres, or millimetres, the unit of BOP's models and
    # poses, in which lambda_pose's 0.05 leaves the pose terms a share of the gradient (docs/model.md, "Loss units").
    pose_units: Literal["m", "mm"] = "m"
    dense_class_weight: float = Field(1.0, ge=0.0)  # loss_dense, for models with ModelConfig.dense_class_head
    # loss_dense_pose, for models with ModelConfig.dense_pose_head: per object the L1 of keypoints and centroid
    # (normalised image coordinates, as loss_kp) and of depth (metres) over the tokens inside its visible box.
    dense_pose_weight: float = Field(1.0, ge=0.0)
    aux_loss: bool = True
    matcher: MatcherConfig = MatcherConfig()

    @model_validator(mode="before")
    @classmethod
    def _symmetry_is_the_object_sets(cls, values: object) -> object:
        if isinstance(values, dict) and "symmetric_obj_ids" in values:
            raise ValueError(
                "symmetric_obj_ids is no longer a loss setting: the object set decides symmetry when the shards are "
                "generated / imported (datagen.objects.load_object_set symmetric_ids, default PoseCNN's 13, 16, 19, "
                "20, 21) and stores it as ObjectSetMeta.symmetric, which the loss and ADD(-S) both read"
            )
        return values


def point_matching_loss(pred_R: Tensor, gt_R: Tensor, points: Tensor) -> Tensor:
    """PLoss per object (M,): mean over model points (M, P, 3) of `||R x - R_hat x||_1` (the paper's l1 norm)."""
    return (transform_points(points, gt_R) - transform_points(points, pred_R)).abs().sum(-1).mean(-1)


def symmetric_point_matching_loss(pred_R: Tensor, gt_R: Tensor, points: Tensor) -> Tensor:
    """SLoss per object (M,): mean over ground-truth points of the l1 distance to the closest predicted point.

    The closest points are found without gradients, one object at a time (a P x P distance matrix each), then the
    distances recomputed with gradients: the gradient of a min is that of its argmin, at a fraction of the memory.
    """
    gt_points = transform_points(points, gt_R)
    pred_points = transform_points(points, pred_R)
    with torch.no_grad():
        nearest = torch.stack([torch.cdist(g, p, p=1).argmin(-1) for g, p in zip(gt_points, pred_points, strict=True)])
    closest = torch.gather(pred_points, 1, nearest.unsqueeze(-1).expand(-1, -1, 3))
    return (gt_points - closest).abs().sum(-1).mean(-1)


def rotation_loss(pred_R: Tensor, gt_R: Tensor, points: Tensor, symmetric: Tensor) -> Tensor:
    """Per object (M,): SLoss where `symmetric` (M,) is set, PLoss elsewhere."""
    loss = point_matching_loss(pred_R, gt_R, points)
    if symmetric.any():
        sloss = symmetric_point_matching_loss(pred_R[symmetric], gt_R[symmetric], points[symmetric])
        loss = loss.index_put((symmetric,), sloss)
    return loss


@dataclass(frozen=True)
class Matches:
    """The Hungarian matching of one decoder layer: matched (image, query) pairs and their targets' values."""

    image: Tensor  # (M,) batch index of each matched prediction
    query: Tensor  # (M,) its query index
    targets: list[dict]
    indices: list[tuple[Tensor, Tensor]]  # per image: (query indices, target indices), the matcher's output

    def target(self, key: str) -> Tensor:
        """The targets' `key` of every matched pair (M, ...), on the predictions' device."""
        values = [t[key][j.to(t[key].device)] for t, (_, j) in zip(self.targets, self.indices, strict=True)]
        return torch.cat(values).to(self.query.device)


# One loss term of one layer: (outputs, matches, num_boxes) -> unweighted scalar.
LossFn = Callable[[dict, Matches, float], Tensor]


@dataclass(frozen=True)
class LossTerm:
    """A row of PoseCriterion's table: how to compute the term, its weight in the total, and the output it reads
    (a term whose output the model does not have, e.g. the pose terms of a plain DETR, is left out)."""

    compute: LossFn
    weight: float
    output: str


class PoseCriterion(nn.Module):
    """Matches predictions to targets (HungarianMatcher) and computes the named loss terms and their weighted total.

    Every term is one method `(outputs, matches, num_boxes) -> Tensor` and one row of `self.terms` (DETR's
    `get_loss` table). Returns unweighted terms `loss_ce`, `loss_bbox`, `loss_giou` and, for models with pose heads,
    `loss_kp`, `loss_cr` (IBB-32 only), `loss_rot`, `loss_trans`; the same with suffix `_i` for aux layer i; and
    `loss`, the total with the weights in `self.weights` (kp: lambda_kp * gamma / delta; rot, trans: lambda_pose).
    """

    def __init__(
        self, config: LossConfig, meta: ObjectSetMeta, keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS
    ) -> None:
        super().__init__()
        self.config = config
        self.num_classes = meta.num_objects
        self.matcher = HungarianMatcher(config.matcher)
        class_weights = torch.ones(self.num_classes + 1)
        class_weights[-1] = config.no_object_weight
        self.register_buffer("class_weights", class_weights, persistent=False)
        self.register_buffer("model_points", torch.as_tensor(meta.model_points, dtype=torch.float32), persistent=False)
        # SLoss for the objects the object set marks symmetric (the same set ADD(-S) uses), PLoss for the others.
        self.register_buffer("symmetric", torch.as_tensor(meta.symmetric, dtype=torch.bool), persistent=False)
        self.register_buffer("edge_points", torch.as_tensor(IBB_EDGE_POINTS, dtype=torch.int64), persistent=False)
        kp, pose = config.keypoint_weight, config.pose_weight
        self.pose_scale = {"m": 1.0, "mm": 1000.0}[config.pose_units]  # the poses and model points are in metres
        self.terms: dict[str, LossTerm] = {
            "loss_ce": LossTerm(self.loss_ce, config.class_weight, "pred_logits"),
            "loss_bbox": LossTerm(self.loss_bbox, config.l1_weight, "pred_boxes"),
            "loss_giou": LossTerm(self.loss_giou, config.giou_weight, "pred_boxes"),
            "loss_kp": LossTerm(self.loss_kp, kp * config.keypoint_l1_weight, "pred_keypoints"),
            "loss_cr": LossTerm(self.loss_cr, kp * config.cross_ratio_weight, "pred_keypoints"),
            "loss_rot": LossTerm(self.loss_rot, pose, "pred_R"),
            "loss_trans": LossTerm(self.loss_trans, pose, "pred_t"),
            "loss_dense": LossTerm(self.loss_dense, config.dense_class_weight, "dense_logits"),
            "loss_dense_pose": LossTerm(self.loss_dense_pose, config.dense_pose_weight, "dense_pose"),
        }
        if not keypoint_layout(keypoints).has_ibb_edges or config.cross_ratio_weight == 0:  # collinear quadruples
            del self.terms["loss_cr"]

    @property
    def weights(self) -> dict[str, float]:
        return {name: term.weight for name, term in self.terms.items()}

    def forward(self, outputs: dict, targets: list[dict]) -> dict[str, Tensor]:
        num_boxes = self._num_boxes(targets, outputs["pred_logits"].device)
        losses = self._layer_losses(outputs, targets, num_boxes)
        total = self._weighted_sum(losses)
        if self.config.aux_loss:
            for i, aux in enumerate(outputs.get("aux_outputs", [])):
                layer = self._layer_losses(aux, targets, num_boxes)
                total = total + self._weighted_sum(layer)
                losses.update({f"{name}_{i}": value for name, value in layer.items()})
        # Denoising queries (ModelConfig.dn_groups): the same terms, matched by construction; suffix _dn (last layer)
        # and _dn_i (layer i).
        dn_layers = outputs.get("dn_outputs", [])
        for i, dn in enumerate(dn_layers if self.config.aux_loss else dn_layers[-1:]):
            layer = self._layer_losses(dn, targets, num_boxes, outputs["dn_indices"])
            total = total + self._weighted_sum(layer)
            suffix = "_dn" if dn is dn_layers[-1] else f"_dn_{i}"
            losses.update({f"{name}{suffix}": value for name, value in layer.items()})
        losses["loss"] = total
        return losses

    def get_loss(self, name: str, outputs: dict, matches: Matches, num_boxes: float) -> Tensor:
        """The unweighted term `name` of one layer's outputs."""
        return self.terms[name].compute(outputs, matches, num_boxes)

    def _layer_losses(
        self, out: dict, targets: list[dict], num_boxes: float, indices: list[tuple[Tensor, Tensor]] | None = None
    ) -> dict[str, Tensor]:
        """One layer's terms, its predictions matched by the matcher or by the given (query, target) `indices`."""
        indices = self.matcher(out, targets) if indices is None else indices
        query = torch.cat([src for src, _ in indices]).to(out["pred_logits"].device)
        image = torch.cat([torch.full_like(src, b) for b, (src, _) in enumerate(indices)]).to(query.device)
        matches = Matches(image, query, targets, indices)
        names = [name for name, term in self.terms.items() if term.output in out]
        return {name: self.get_loss(name, out, matches, num_boxes) for name in names}

    def _weighted_sum(self, losses: dict[str, Tensor]) -> Tensor:
        return sum(self.terms[name].weight * value for name, value in losses.items())

    # --- the terms: one method each, (outputs, matches, num_boxes) -> Tensor --------------------------------------

    def loss_ce(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        """Weighted NLL over all queries (unmatched ones target no-object); DETR's weighted mean, not / num_boxes."""
        logits = out["pred_logits"]
        target = torch.full(logits.shape[:2], self.num_classes, dtype=torch.int64, device=logits.device)
        target[matches.image, matches.query] = matches.target("labels")
        if "query_valid" in out:  # denoising groups padded to the batch's most objects: padding has no target
            valid = out["query_valid"]
            return F.cross_entropy(logits[valid].float(), target[valid], self.class_weights)
        return F.cross_entropy(logits.float().transpose(1, 2), target, self.class_weights)

    def loss_bbox(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        boxes = out["pred_boxes"][matches.image, matches.query].float()
        return F.l1_loss(boxes, matches.target("boxes").float(), reduction="sum") / num_boxes

    def loss_giou(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        boxes = out["pred_boxes"][matches.image, matches.query].float()
        if not len(boxes):
            return boxes.sum()  # torchvision's GIoU loss of an empty batch is NaN
        tgt_boxes = matches.target("boxes").float()
        return generalized_box_iou_loss(_xyxy(boxes), _xyxy(tgt_boxes), reduction="sum") / num_boxes

    def loss_kp(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        keypoints = out["pred_keypoints"][matches.image, matches.query].float()
        tgt_keypoints = matches.target("keypoints").float()
        if tgt_keypoints.shape[1:] != keypoints.shape[1:] and len(tgt_keypoints):
            raise ValueError(
                f"target keypoints have shape {tuple(tgt_keypoints.shape[1:])} per object but the model predicts "
                f"{tuple(keypoints.shape[1:])}: the data loader and ModelConfig.keypoints must use one representation"
            )
        return F.l1_loss(keypoints, tgt_keypoints.view_as(keypoints), reduction="sum") / num_boxes

    def loss_cr(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        keypoints = out["pred_keypoints"][matches.image, matches.query].float()
        edges = keypoints[:, self.edge_points]  # (M, 12, 4, 2): A, B, C, D of every box edge
        ratio = squared_cross_ratio(edges[..., 0, :], edges[..., 1, :], edges[..., 2, :], edges[..., 3, :])
        # Near-coincident predicted points make the ratio and its gradient explode (seen as divergence in the
        # overfit benchmark); past the clamp the term only says "degenerate" and leaves the fix to the L1 term.
        ratio = ratio.clamp(max=self.config.cross_ratio_clamp * IBB_CROSS_RATIO**2)
        per_object = F.smooth_l1_loss(ratio, torch.full_like(ratio, IBB_CROSS_RATIO**2), reduction="none")
        return per_object.mean(-1).sum() / num_boxes

    def loss_rot(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        labels = matches.target("labels")
        rot = rotation_loss(
            out["pred_R"][matches.image, matches.query].float(),
            matches.target("R").float(),
            self.model_points[labels],
            self.symmetric[labels],
        )
        return rot.sum() * self.pose_scale / num_boxes

    def loss_trans(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        t = out["pred_t"][matches.image, matches.query].float()
        return F.l1_loss(t, matches.target("t").float(), reduction="sum") * self.pose_scale / num_boxes

    def loss_dense(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        """Focal loss of the feature-token class head: token (y, x) targets object o iff the box centre of an
        instance of o falls into its cell; summed and divided by the number of target objects (no matching)."""
        logits = out["dense_logits"].float()
        batch, h, w, _ = logits.shape
        target = torch.zeros_like(logits)
        for b, t in enumerate(matches.targets):
            y, x = grid_cells(t["boxes"][:, :2].to(logits.device).float(), (h, w))
            target[b, y, x, t["labels"].to(logits.device)] = 1.0
        return sigmoid_focal_loss(logits, target, reduction="sum") / num_boxes

    def loss_dense_pose(self, out: dict, matches: Matches, num_boxes: float) -> Tensor:
        """L1 of the dense pose head's keypoints, centroid and depth (ModelConfig.dense_pose_head) on every token
        whose cell centre lies inside an object's visible box (the smallest such box where boxes overlap, FCOS's
        rule; an object's centre cell always counts), averaged over each object's tokens, summed over objects and
        divided by the number of target objects: per object the scale of the matched keypoint term. Depth in metres."""
        dense = out["dense_pose"]
        keypoints, centroid, depth = dense["keypoints"].float(), dense["centroid"].float(), dense["depth"].float()
        device = keypoints.device
        h, w = keypoints.shape[1:3]
        cells = cell_centres((h, w), device, torch.float32).flatten(0, 1)  # (S, 2), row-major as the tokens
        total = keypoints.new_zeros(())
        for b, t in enumerate(matches.targets):
            if not len(t["labels"]):
                continue
            boxes = t["boxes"].to(device).float()
            inside = ((cells[:, None] - boxes[None, :, :2]).abs() <= boxes[None, :, 2:] / 2).all(-1)  # (S, n)
            row, column = grid_cells(boxes[:, :2], (h, w))
            inside[row * w + column, torch.arange(len(boxes), device=device)] = True
            area = torch.where(inside, boxes[:, 2] * boxes[:, 3], torch.inf)
            token = torch.nonzero(inside.any(-1)).squeeze(1)
            owner = area[token].argmin(-1)
            share = 1.0 / torch.bincount(owner, minlength=len(boxes)).float()[owner]
            kp = keypoints[b].flatten(0, 1)[token] - t["keypoints"].to(device).float()[owner]
            xy = centroid[b].flatten(0, 1)[token] - t["centroid"].to(device).float()[owner]
            z = depth[b].flatten(0, 1)[token, 0] - t["t"].to(device).float()[owner, 2]
            per_token = kp.abs().flatten(1).sum(-1) + xy.abs().sum(-1) + z.abs()
            total = total + (share * per_token).sum()
        return total / num_boxes

    @staticmethod
    def _num_boxes(targets: list[dict], device: torch.device) -> float:
        """Target objects per process: the batch's count, averaged over processes; at least 1 (empty batches)."""
        count = torch.tensor(float(sum(len(t["labels"]) for t in targets)), device=device)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(count)
            count = count / dist.get_world_size()
        return max(count.item(), 1.0)


def build_criterion(
    config: LossConfig, meta: ObjectSetMeta, keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS
) -> PoseCriterion:
    return PoseCriterion(config, meta, keypoints)


def _xyxy(boxes: Tensor) -> Tensor:
    return box_convert(boxes, "cxcywh", "xyxy")
