"""YOLOPose: DETR (ResNet + Transformer) with keypoint, translation and RotEst heads; variants base, A, B, C.

Output contract (docs/model.md): per decoder layer a dict of
  pred_logits (B, N, O+1), pred_boxes (B, N, 4) normalised cx, cy, w, h; with pose heads also
  pred_keypoints (B, N, K, 2) normalised, pred_centroid (B, N, 2) normalised, pred_depth (B, N, 1) metres,
  pred_rot6d (B, N, 6), pred_R (B, N, 3, 3), pred_t (B, N, 3) metres.
The last layer's dict is the output, with `aux_outputs` the dicts of the earlier layers.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, field_validator, model_validator
from torch import Tensor, nn
from torchvision.ops import box_convert

from datagen.format.config import StrictConfig
from datagen.format.objects import DEFAULT_KEYPOINTS, KeypointRepresentation, ObjectSetMeta, keypoint_layout
from yolopose.detections import ImageDetections
from yolopose.model.backbone import BackboneFeatures, build_backbone, check_backbone_name
from yolopose.model.geometry import cell_centres, grid_cells, translation_from_centroid
from yolopose.model.heads import MLP, sigmoid_with_margin
from yolopose.model.rotest import RotEst, pose_ffn
from yolopose.model.transformer import Transformer

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ModelConfig(StrictConfig):
    """Architecture hyperparameters; defaults are the paper's (ResNet50, 6 + 6 layers, d = 256, N = 20, IBB-32)."""

    # resnet18 / 34 / 50 / 101 (torchvision), efficientnet_lite0 (timm, ImageNet weights packaged), or timm:NAME.
    backbone: str = "resnet50"
    # The backbone's starting weights for a fresh run (yolopose.model.pretrained.load_backbone_weights): None, the
    # packaged ImageNet weights where a pinned package ships them (efficientnet_lite0) and none elsewhere (ResNets
    # start from `pretrained`, a DETR or torchvision checkpoint); 'none', random; else a local weights file.
    backbone_weights: str | None = None
    train_backbone: bool = True
    # Random weights: train every backbone layer with ordinary batch norm (DETR freezes batch norm and the stem,
    # which only makes sense over pretrained statistics and filters).
    backbone_from_scratch: bool = False
    # Pretrained backbones: the stem and this many first stages stay frozen (DETR: 1, ResNet's layer1).
    backbone_frozen_stages: int = Field(1, ge=0)
    # 16: layer4 at stride 16 (DETR's DC5), 4x the encoder tokens; 8: 16x; for small inputs (yolopose.model.backbone).
    backbone_stride: Literal[8, 16, 32] = 32
    hidden_dim: int = Field(256, gt=0)
    nheads: int = Field(8, gt=0)
    enc_layers: int = Field(6, ge=1)
    dec_layers: int = Field(6, ge=1)
    dim_feedforward: int = Field(2048, gt=0)
    dropout: float = Field(0.1, ge=0.0, lt=1.0)
    num_queries: int = Field(20, ge=1)
    head_layers: int = Field(3, ge=1)
    with_pose_heads: bool = True  # False: plain DETR (class + box), for comparisons
    # The one keypoint setting of a run: the loader, the loss and predict take it from here.
    keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS
    # The image size (H, W) the model sees: the loaders resize to it, and validation, evaluate, predict and export
    # read it from the checkpoint's config.
    input_size: tuple[int, int] = (480, 640)
    variant: Literal["base", "A", "B", "C"] = "base"
    rotest_hidden_dim: int = Field(1024, gt=0)
    rotest_layers: int = Field(6, ge=1)
    rotest_dropout: float = Field(0.5, ge=0.0, lt=1.0)
    # Keypoints and centroids are predicted in (-margin, 1 + margin) of the image size (truncated objects).
    coordinate_margin: float = Field(0.5, ge=0.0)
    # 'image': keypoints regressed in normalised image coordinates (the paper's head). 'box': as offsets from the
    # predicted box's centre in units of its size, so the keypoint head learns the object's projected shape and the
    # box head, which learns fastest, carries the position; RotEst then reads the offsets and the box (the same
    # pixel coordinates, re-parametrised: translation- and scale-free inputs). docs/model.md.
    keypoint_frame: Literal["image", "box"] = "image"
    # True: GroupNorm (32 groups) after the 1x1 input projection, as Deformable DETR: each image's features enter the
    # encoder normalised, so a from-scratch backbone's large image-independent component cannot swamp them.
    input_norm: bool = False
    # True: a linear class head on every encoder output token, trained (loss_dense) to say which objects' box
    # centres fall into its cell: a direct signal for a from-scratch backbone and encoder (Co-DETR's auxiliary
    # dense supervision; docs/model.md).
    dense_class_head: bool = False
    # True: the decoder's N queries start from the N encoder tokens the dense class head scores highest, their
    # content and position (two-stage DETR: Deformable DETR, DINO), so every query starts on the image's content.
    query_selection: bool = False
    # True (needs query_selection): each selected query's box centre and projected centroid are predicted as
    # offsets from the centre of its token's cell (Deformable DETR's reference points), so localisation starts where
    # the object's token is instead of being decoded from positional encodings.
    reference_points: bool = False
    # True (needs query_selection): tokens that are the maximum of their 3 x 3 neighbourhood on the dense score map
    # are selected before all others (CenterNet's peak picking), so one object's neighbouring tokens do not fill
    # several queries with near-copies of one proposal.
    query_peaks: bool = False
    # True (needs dense_class_head): a dense pose head on every encoder token, trained (loss_dense_pose) where the
    # token's cell centre lies inside an object's visible box to regress that object's keypoints, projected centroid
    # and depth: one-to-many supervision of the tokens the queries start from (FCOS / CenterNet's dense regression
    # beside DETR's one-to-one matching, as Co-DETR's auxiliary heads). A training signal only, like dense_logits.
    dense_pose_head: bool = False
    # Denoising query groups in training (DN-DETR; needs reference_points): each group holds one query per
    # ground-truth object, started at the token under its box centre shifted by up to `dn_box_noise` of half its
    # size, with its class (flipped with probability `dn_label_noise`) embedded in the content; it must reconstruct
    # the object, matched to it by construction. Matching queries cannot attend to them, nor groups to each other.
    dn_groups: int = Field(0, ge=0)
    dn_box_noise: float = Field(0.4, ge=0.0)
    dn_label_noise: float = Field(0.2, ge=0.0, le=1.0)

    @field_validator("backbone")
    @classmethod
    def _known_backbone(cls, value: str) -> str:
        return check_backbone_name(value)

    @field_validator("input_size")
    @classmethod
    def _positive_size(cls, value: tuple[int, int]) -> tuple[int, int]:
        if min(value) < 1:
            raise ValueError(f"input_size must be a positive (H, W), got {value}")
        return value

    @model_validator(mode="after")
    def _check_dims(self) -> ModelConfig:
        if self.hidden_dim % self.nheads:
            raise ValueError(f"hidden_dim {self.hidden_dim} must be divisible by nheads {self.nheads}")
        for option in ("reference_points", "query_peaks"):
            if getattr(self, option) and not self.query_selection:
                raise ValueError(f"{option} needs query_selection: it acts on the selected encoder tokens")
        if self.dn_groups and not self.reference_points:
            raise ValueError("dn_groups needs reference_points: a denoising query starts at its noised box centre")
        if self.dense_pose_head and not (self.dense_class_head and self.with_pose_heads):
            raise ValueError("dense_pose_head needs dense_class_head and the pose heads: it extends the dense head")
        if self.query_selection and not self.dense_class_head:
            raise ValueError("query_selection needs dense_class_head: its scores select the encoder tokens")
        if self.input_norm and self.hidden_dim % 32:
            raise ValueError(f"input_norm needs hidden_dim divisible by 32 (GroupNorm's groups), got {self.hidden_dim}")
        if self.hidden_dim % 4:
            raise ValueError(f"hidden_dim {self.hidden_dim} must be divisible by 4 (sine encoding of y and x)")
        return self

    @property
    def num_keypoints(self) -> int:
        return keypoint_layout(self.keypoints).count


class DenoisingQueries(NamedTuple):
    """The denoising queries of a batch (ModelConfig.dn_groups): G groups of n, n the batch's most objects."""

    pos: Tensor  # (B, G * n, d)
    content: Tensor  # (B, G * n, d)
    reference: Tensor  # (B, G * n, 2) the noised box centres
    indices: list[tuple[Tensor, Tensor]]  # per image (query, target) pairs, as the matcher's
    padding: Tensor  # (B, G * n) True for the queries of images with fewer objects


class YOLOPose(nn.Module):
    """Module names mirror DETR's (backbone, input_proj, transformer, query_embed, class_embed, bbox_embed)."""

    def __init__(self, config: ModelConfig, meta: ObjectSetMeta) -> None:
        super().__init__()
        self.config = config
        self.meta = meta
        d, num_classes = config.hidden_dim, meta.num_objects
        self.backbone = build_backbone(
            config.backbone,
            d,
            config.train_backbone,
            config.backbone_from_scratch,
            config.backbone_stride,
            config.backbone_frozen_stages,
        )
        self.input_proj = nn.Conv2d(self.backbone.num_channels, d, kernel_size=1)
        # A module of its own, not a Sequential with input_proj: DETR checkpoints keep mapping key for key.
        self.input_norm = nn.GroupNorm(32, d) if config.input_norm else nn.Identity()
        self.transformer = Transformer(
            d, config.nheads, config.enc_layers, config.dec_layers, config.dim_feedforward, config.dropout
        )
        self.query_embed = nn.Embedding(config.num_queries, d)
        if config.dense_class_head:
            self.dense_class_embed = nn.Linear(d, num_classes)
        self.class_embed = nn.Linear(d, num_classes + 1)
        self.bbox_embed = MLP(d, d, 4, config.head_layers)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if config.with_pose_heads:
            self._add_pose_heads(config, meta)

    def _add_pose_heads(self, config: ModelConfig, meta: ObjectSetMeta) -> None:
        d, k = config.hidden_dim, config.num_keypoints
        self.keypoint_embed = MLP(d, d, 2 * k, config.head_layers)
        pose_input = rotest_input_dim(config, meta.num_objects)
        # PoseCNN's decoupled translation: projected centroid (2) and depth t_z (1). The base model's is a prediction
        # head on the embedding; the variants' "pose estimation FFNs" (the paper's Fig. 5: rotation and translation)
        # are two networks of RotEst's shape on the variant's inputs, the reading that gives Table 4's parameter
        # counts (docs/model.md, "Variants").
        if config.variant == "base":
            self.translation_embed = MLP(d, d, 3, config.head_layers)
        else:
            self.translation_embed = pose_ffn(
                pose_input, config.rotest_hidden_dim, config.rotest_layers, config.rotest_dropout, 3
            )
        self.rotest = RotEst(pose_input, config.rotest_hidden_dim, config.rotest_layers, config.rotest_dropout)
        if config.dense_pose_head:
            self.dense_pose_embed = MLP(d, d, 2 * k + 3, config.head_layers)  # keypoints, centroid, depth
        if config.dn_groups:
            self.dn_label_embed = nn.Embedding(meta.num_objects, d)
        if config.variant == "B":
            # Derived from meta, so not saved: checkpoints stay DETR-shaped and meta travels with them anyway.
            table = torch.as_tensor(meta.keypoints(config.keypoints), dtype=torch.float32).flatten(1)
            self.register_buffer("canonical_keypoints", table, persistent=False)

    def forward(
        self,
        images: Tensor | BackboneFeatures,
        K: Tensor | None = None,
        with_aux: bool | None = None,
        targets: list[dict] | None = None,
    ) -> dict:
        """images (B, 3, H, W) uint8, or float in [0, 1], or their precomputed `BackboneFeatures` (a frozen
        backbone's cache, yolopose.train.feature_cache); K (B, 3, 3) for the resized images (needed with pose heads).

        `aux_outputs` (the earlier decoder layers, for the auxiliary losses) are computed in training mode only unless
        `with_aux` says otherwise: inference needs the last layer alone, and running RotEst on all six layers would
        cost more than all the other heads together. `targets` (the loader's, in training) feed the denoising
        queries of `dn_groups`, whose outputs are `dn_outputs` (a list over decoder layers, the last one last) with
        `dn_indices`, per image the (query, target) pairs they are matched by, as the matcher's.
        """
        if not isinstance(images, BackboneFeatures):
            images = BackboneFeatures(self.backbone_features(images), tuple(images.shape[-2:]))
        with_aux = self.training if with_aux is None else with_aux
        features = images.features
        grid = features.shape[-2:]
        memory, pos = self.transformer(self.input_norm(self.input_proj(features)), self.backbone.positions(features))
        dense_logits = self.dense_class_embed(memory) if self.config.dense_class_head else None
        query_pos, content, reference = self._queries(memory, pos, dense_logits, grid)
        denoising = self.training and self.config.dn_groups > 0 and targets is not None
        denoising = denoising and any(len(t["labels"]) for t in targets)
        self_attn_mask = None
        if denoising:
            dn = self._denoising_queries(memory, pos, targets, grid)
            self_attn_mask = denoising_attention_mask(
                query_pos.shape[1], dn.padding, self.config.dn_groups, self.config.nheads
            )
            query_pos, content = torch.cat([query_pos, dn.pos], 1), torch.cat([content, dn.content], 1)
            reference = torch.cat([reference, dn.reference], 1)
        hs = self.transformer.decode(memory, pos, query_pos, content, self_attn_mask)
        per_layer = self._heads(hs if with_aux else hs[-1:], K, images.image_hw, reference)
        if denoising:
            matching = self.config.num_queries
            dn_layers = {name: value[:, :, matching:] for name, value in per_layer.items()}
            per_layer = {name: value[:, :, :matching] for name, value in per_layer.items()}
        outputs = {name: value[-1] for name, value in per_layer.items()}
        if with_aux:
            outputs["aux_outputs"] = [{name: value[i] for name, value in per_layer.items()} for i in range(len(hs) - 1)]
            if dense_logits is not None:
                outputs["dense_logits"] = dense_logits.unflatten(1, grid)  # (B, h, w, O)
            if self.config.dense_pose_head:
                outputs["dense_pose"] = self._dense_pose(memory, grid)
        if denoising:
            layers = range(len(dn_layers["pred_logits"]))  # every decoder layer, or with_aux=False the last
            outputs["dn_outputs"] = [
                {**{name: value[i] for name, value in dn_layers.items()}, "query_valid": ~dn.padding} for i in layers
            ]
            outputs["dn_indices"] = dn.indices
        return outputs

    def _dense_pose(self, memory: Tensor, grid: torch.Size) -> dict[str, Tensor]:
        """Every token's keypoints (B, h, w, K, 2) and projected centroid (B, h, w, 2), normalised image coordinates
        as offsets from the centre of its cell, and depth (B, h, w, 1) in metres."""
        raw = self.dense_pose_embed(memory).unflatten(1, tuple(grid))
        centres = cell_centres(grid, memory.device, memory.dtype)[..., None, :]  # (h, w, 1, 2)
        keypoints = centres + raw[..., :-3].unflatten(-1, (-1, 2))
        return {
            "keypoints": keypoints,
            "centroid": centres[..., 0, :] + raw[..., -3:-1],
            "depth": F.softplus(raw[..., -1:]),
        }

    def _denoising_queries(
        self, memory: Tensor, pos: Tensor, targets: list[dict], grid: torch.Size
    ) -> DenoisingQueries:
        """`dn_groups` groups of one query per target object, padded to the batch's most objects.

        A query starts at the token whose cell holds its noised box centre, with that token's position and content
        plus its (noised) class's embedding; its reference point is the noised centre itself."""
        config, device = self.config, memory.device
        groups, most = config.dn_groups, max(len(t["labels"]) for t in targets)
        batch, w = len(targets), grid[1]
        centre = torch.full((batch, most, 2), 0.5, device=device)
        size = torch.zeros(batch, most, 2, device=device)
        labels = torch.zeros(batch, most, dtype=torch.int64, device=device)
        padding = torch.ones(batch, most, dtype=torch.bool, device=device)
        indices = []
        for b, t in enumerate(targets):
            n = len(t["labels"])
            centre[b, :n], size[b, :n] = t["boxes"][:, :2].to(device).float(), t["boxes"][:, 2:].to(device).float()
            labels[b, :n], padding[b, :n] = t["labels"].to(device), False
            query = (torch.arange(groups)[:, None] * most + torch.arange(n)).flatten()
            indices.append((query, torch.arange(n).repeat(groups)))
        centre, size = centre.repeat(1, groups, 1), size.repeat(1, groups, 1)
        labels, padding = labels.repeat(1, groups), padding.repeat(1, groups)
        shift = (torch.rand_like(centre) * 2 - 1) * config.dn_box_noise * size / 2
        reference = (centre + shift).clamp(1e-4, 1 - 1e-4)
        flip = torch.rand(labels.shape, device=device) < config.dn_label_noise
        labels = torch.where(flip, torch.randint_like(labels, self.meta.num_objects), labels)
        row, column = grid_cells(reference, grid)
        token = row * w + column
        content = gather_tokens(memory, token) + self.dn_label_embed(labels)
        return DenoisingQueries(gather_tokens(pos, token), content, reference.to(memory.dtype), indices, padding)

    def backbone_features(self, images: Tensor) -> Tensor:
        """The backbone's output (B, C, H/s, W/s) for images (B, 3, H, W), uint8 or float in [0, 1]."""
        if images.dtype == torch.uint8:  # the loader's images: converted here, on the device, not in its workers
            images = images.float().div_(255.0)
        return self.backbone.features((images - self.pixel_mean) / self.pixel_std)

    def _queries(
        self, memory: Tensor, pos: Tensor, dense_logits: Tensor | None, grid: torch.Size
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """The decoder's query positions (B, N, d), starting content (None: zeros, DETR's learned queries) and, with
        `reference_points`, each query's reference point (B, N, 2): the normalised centre of its token's cell."""
        learned = self.query_embed.weight.unsqueeze(0).expand(
            memory.shape[0], -1, -1
        )  # shape[0]: ONNX keeps it dynamic
        if not self.config.query_selection:
            return learned, None, None
        num_queries, tokens = learned.shape[1], memory.shape[1]
        if tokens < num_queries:
            raise ValueError(
                f"query_selection picks {num_queries} queries from {tokens} feature tokens: use fewer queries, "
                f"a larger input or backbone_stride 16"
            )
        # Sorted by score, so query i is the i-th most confident token; its learned embedding tells the ranks apart.
        scores = dense_logits.detach().amax(-1)
        if self.config.query_peaks:
            scores = peaks_first(scores, grid)
        top = scores.topk(num_queries, dim=1).indices
        reference = None
        if self.config.reference_points:
            reference = cell_centres(grid, memory.device, memory.dtype).flatten(0, 1)[top]
        return gather_tokens(pos, top) + learned, gather_tokens(memory, top), reference

    def _heads(
        self, hs: Tensor, K: Tensor | None, image_hw: torch.Size, reference: Tensor | None = None
    ) -> dict[str, Tensor]:
        """All heads on all decoder layers at once: hs (L, B, N, d) -> dict of (L, B, N, ...).

        With reference points (B, N, 2), box centres are offsets from them in inverse-sigmoid space (Deformable
        DETR) and projected centroids offsets in image coordinates: every prediction starts on its token's cell."""
        logits = self.class_embed(hs)
        boxes = self.bbox_embed(hs)
        if reference is not None:
            boxes = torch.cat([boxes[..., :2] + torch.logit(reference, eps=1e-5), boxes[..., 2:]], dim=-1)
        out = {"pred_logits": logits, "pred_boxes": boxes.sigmoid()}
        if not self.config.with_pose_heads:
            return out
        if K is None:
            raise ValueError("a model with pose heads needs the camera matrices K (B, 3, 3) to recover translations")
        margin = self.config.coordinate_margin
        raw_keypoints = self.keypoint_embed(hs).unflatten(-1, (-1, 2))  # (L, B, N, K, 2)
        if self.config.keypoint_frame == "box":
            boxes = out["pred_boxes"]
            keypoints = boxes[..., None, :2] + boxes[..., None, 2:] * raw_keypoints
            # RotEst sees the offsets and the box: the same pixel coordinates, without their position and scale.
            rotest_keypoints = torch.cat([raw_keypoints.flatten(-2), boxes], dim=-1)
        else:
            keypoints = sigmoid_with_margin(raw_keypoints, margin)
            rotest_keypoints = keypoints.flatten(-2)
        pose_input = self._rotest_input(rotest_keypoints, hs, logits)
        translation = self.translation_embed(hs if self.config.variant == "base" else pose_input)
        if reference is not None:
            centroid = reference + translation[..., :2]
        else:
            centroid = sigmoid_with_margin(translation[..., :2], margin)
        # softplus: positive depths in metres, linear (not exploding like exp) for large raw outputs.
        depth = F.softplus(translation[..., 2:])
        rot6d, rotation = self.rotest(pose_input)
        image_size = torch.tensor(tuple(image_hw), device=hs.device)
        # float32 even under autocast: K^-1 and its product in bfloat16 would cost ~0.4% of the depth (4 mm at 1 m).
        with torch.autocast(hs.device.type, enabled=False):
            t = translation_from_centroid(centroid.float(), depth.float(), K.float()[:, None], image_size)
        out.update(
            pred_keypoints=keypoints,
            pred_centroid=centroid,
            pred_depth=depth,
            pred_rot6d=rot6d,
            pred_R=rotation,
            pred_t=t,
        )
        return out

    def _rotest_input(self, keypoints: Tensor, hs: Tensor, logits: Tensor) -> Tensor:
        """Variant inputs: keypoints; A + embedding; B + embedding + canonical 3D keypoints; C + class probabilities.

        `keypoints` are the normalised image coordinates, or with `keypoint_frame: box` the box offsets and the box.
        Nothing is detached: the paper trains end to end, so the pose loss also shapes keypoints and embeddings.
        B takes the class-probability-weighted mean of the object classes' 3D keypoints (softmax over the O object
        classes only): differentiable, and equal to the predicted class's points once the classifier is confident.
        """
        parts = [keypoints]
        variant = self.config.variant
        if variant in ("A", "B"):
            parts.append(hs)
        if variant == "B":
            parts.append(logits[..., :-1].softmax(-1) @ self.canonical_keypoints)
        if variant == "C":
            parts.append(logits.softmax(-1))
        return torch.cat(parts, dim=-1)


def peaks_first(scores: Tensor, grid: torch.Size) -> Tensor:
    """Token scores (B, S) of an h x w grid, lowered by 1e4 where a token is not the maximum of its 3 x 3
    neighbourhood: sorted, the local peaks come first, in their own order, then the rest in theirs."""
    grid_scores = scores.unflatten(1, tuple(grid)).unsqueeze(1)
    peak = grid_scores == F.max_pool2d(grid_scores, 3, stride=1, padding=1)
    return scores - 1e4 * (~peak).flatten(1).to(scores.dtype)


def denoising_attention_mask(matching: int, padding: Tensor, groups: int, nheads: int) -> Tensor:
    """The decoder's self-attention mask (B * nheads, L, L), True where attention is blocked, for `matching` queries
    followed by `groups` equal denoising groups with `padding` (B, L - matching): matching queries see no denoising
    query (at inference there are none), a group sees no other group, and no query sees a padding query but itself."""
    batch, dn = padding.shape
    device = padding.device
    group = torch.cat([torch.full((matching,), -1, device=device), torch.arange(dn, device=device) // (dn // groups)])
    blocked = (group[:, None] != group[None, :]) & (group[None, :] >= 0)  # (L, L): others' denoising groups
    pad = torch.cat([torch.zeros(batch, matching, dtype=torch.bool, device=device), padding], 1)
    blocked = blocked[None] | pad[:, None, :]
    blocked = blocked & ~torch.eye(matching + dn, dtype=torch.bool, device=device)  # a query always sees itself
    return blocked.repeat_interleave(nheads, dim=0)


def gather_tokens(tokens: Tensor, index: Tensor) -> Tensor:
    """tokens (B, S, d), index (B, N) -> (B, N, d)."""
    return tokens.gather(1, index.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))


def rotest_input_dim(config: ModelConfig, num_classes: int) -> int:
    k = config.num_keypoints
    extra = {"base": 0, "A": config.hidden_dim, "B": config.hidden_dim + 3 * k, "C": num_classes + 1}
    box = 4 if config.keypoint_frame == "box" else 0
    return 2 * k + box + extra[config.variant]


def build_model(config: ModelConfig, meta: ObjectSetMeta) -> YOLOPose:
    return YOLOPose(config, meta)


def postprocess(
    outputs: dict,
    K: Tensor,
    image_sizes: Tensor,
    obj_ids: np.ndarray,
    score_threshold: float = 0.5,
    scene_ids: list[int] | None = None,
    im_ids: list[int] | None = None,
) -> list[ImageDetections]:
    """Model outputs -> ImageDetections per image, sorted by score, at image_sizes (B, 2) (h, w) with cameras K.

    The class is the most probable object class (no-object excluded), named by `obj_ids` (class index -> BOP obj id:
    the model's `meta.obj_ids`), and the score its probability. Boxes and
    keypoints are scaled to image_sizes and t is recomputed with K, so the caller may pass the original image
    size and camera instead of the resized ones. scene_id / im_id default to 0; time_s is left to the one
    inference loop (yolopose.evaluate.inference), which times forward and postprocess together.
    """
    if "pred_R" not in outputs:
        raise ValueError("postprocess needs a model with pose heads (ModelConfig.with_pose_heads=True)")
    scores, labels = outputs["pred_logits"].softmax(-1)[..., :-1].max(-1)
    batch = len(scores)
    scene_ids = [0] * batch if scene_ids is None else scene_ids
    im_ids = [0] * batch if im_ids is None else im_ids
    obj_ids = torch.as_tensor(np.asarray(obj_ids, np.int64), device=labels.device)
    detections = []
    for b in range(batch):
        keep = torch.nonzero(scores[b] >= score_threshold).squeeze(1)
        keep = keep[scores[b, keep].argsort(descending=True)]
        size = image_sizes[b].to(torch.float32)
        wh = size.flip(-1)
        boxes = box_convert(outputs["pred_boxes"][b, keep].float() * wh.repeat(2), "cxcywh", "xywh")
        t = translation_from_centroid(
            outputs["pred_centroid"][b, keep].float(), outputs["pred_depth"][b, keep].float(), K[b].float(), size
        )
        detections.append(
            ImageDetections(
                scene_id=int(scene_ids[b]),
                im_id=int(im_ids[b]),
                obj_id=_numpy(obj_ids[labels[b, keep]], np.int32),
                score=_numpy(scores[b, keep], np.float32),
                bbox=_numpy(boxes, np.float32),
                R=_numpy(outputs["pred_R"][b, keep], np.float32),
                t=_numpy(t, np.float32),
                keypoints_2d=_numpy(outputs["pred_keypoints"][b, keep] * wh, np.float32),
            )
        )
    return detections


def _numpy(x: Tensor, dtype: type) -> np.ndarray:
    # via float64: exact for ids and scores, and works for half / bfloat16 outputs numpy cannot hold.
    return x.detach().cpu().double().numpy().astype(dtype)
