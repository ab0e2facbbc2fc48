"""The backbones (torchvision ResNets, timm models), frozen batch norm, and the Joiner that adds positional encodings.

ResNet module names mirror DETR's (`backbone.0.body.layer1.0.conv1.weight`, ...) so a DETR or torchvision ResNet
checkpoint maps onto them key for key (yolopose.model.pretrained). A timm backbone's body is timm's `features_only`
model, whose keys are the classifier's without its head (`backbone.0.body.blocks.0.0.conv_dw.weight`), so a timm
checkpoint of the classifier loads too. `efficientnet_lite0` is the one backbone whose ImageNet weights ship inside a
pinned PyPI package (yolopose.model.pretrained.backbone_state_dict); any other timm model is `timm:NAME`.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass

import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d

from yolopose.model.position_encoding import PositionEmbeddingSine

RESNET_CHANNELS: dict[str, int] = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "resnet101": 2048}
RESNET_STAGES = ("layer1", "layer2", "layer3", "layer4")
PACKAGED_TIMM_BACKBONES = ("efficientnet_lite0",)
BACKBONE_STRIDES = (8, 16, 32)
TIMM_PREFIX = "timm:"


def timm_model_name(backbone: str) -> str | None:
    """The timm model name of a backbone setting ('efficientnet_lite0', 'timm:NAME'); None for a ResNet."""
    if backbone in RESNET_CHANNELS:
        return None
    return backbone.removeprefix(TIMM_PREFIX)


def check_backbone_name(backbone: str) -> str:
    """The setting itself if it names a backbone this module builds; else ValueError with the choices."""
    if backbone in RESNET_CHANNELS or backbone in PACKAGED_TIMM_BACKBONES:
        return backbone
    if backbone.startswith(TIMM_PREFIX):
        import timm  # here, not at module level: a ResNet run never needs it

        if timm.is_model(backbone.removeprefix(TIMM_PREFIX)):
            return backbone
    raise ValueError(
        f"unknown backbone {backbone!r}; choose one of {sorted(RESNET_CHANNELS) + list(PACKAGED_TIMM_BACKBONES)} "
        f"or timm:NAME with a model name timm knows (timm.list_models())"
    )


class Backbone(nn.Module):
    """A torchvision ResNet up to layer4 or a timm model's feature extractor, at stride 32 (or 16, 8 with `stride`).

    DETR's setting (the default) starts from pretrained weights: batch norm frozen everywhere, the stem and the first
    `frozen_stages` stages frozen (DETR: 1, layer1). `from_scratch` is for runs without pretrained weights: frozen
    batch norm would then be an identity over random statistics and the frozen stem random filters, so every layer
    trains, with ordinary batch norm. `stride=16` keeps the last stage at the previous stage's resolution, 4x the
    tokens for small inputs: DETR's DC5 by dilation (ResNet50/101, timm's `output_stride`), or, for the BasicBlock
    ResNets 18/34 that torchvision cannot dilate, by dropping the stride of layer4's first block; `stride=8` does the
    same to the last two stages, 16x the tokens of stride 32. The parameters are the same either way, so pretrained
    checkpoints still load.
    """

    def __init__(
        self,
        name: str,
        train_backbone: bool = True,
        from_scratch: bool = False,
        stride: int = 32,
        frozen_stages: int = 1,
    ) -> None:
        super().__init__()
        check_backbone_name(name)
        if stride not in BACKBONE_STRIDES:
            raise ValueError(f"backbone stride must be one of {BACKBONE_STRIDES}, got {stride}")
        timm_name = timm_model_name(name)
        if timm_name is None:
            self.body, self.num_channels, stages = _resnet_body(name, from_scratch, stride)
        else:
            self.body, self.num_channels, stages = _timm_body(timm_name, from_scratch, stride)
        # The stem, then the first `frozen_stages` stages.
        frozen = () if from_scratch else tuple(prefix for group in stages[: frozen_stages + 1] for prefix in group)
        for param_name, param in self.body.named_parameters():
            if not train_backbone or param_name.startswith(frozen):
                param.requires_grad_(False)

    def forward(self, images: Tensor) -> Tensor:
        features = self.body(images)
        return features[-1] if isinstance(features, list) else features  # timm's feature extractors return a list


# A body, its output channels, and the parameter-name prefixes of its stem and of each stage, in order.
Body = tuple[nn.Module, int, tuple[tuple[str, ...], ...]]


def _resnet_body(name: str, from_scratch: bool, stride: int) -> Body:
    # weights=None always: pretrained weights come from a local checkpoint via yolopose.model.pretrained.
    norm_layer = nn.BatchNorm2d if from_scratch else FrozenBatchNorm2d
    bottleneck = RESNET_CHANNELS[name] == 2048
    # The last stages that keep the previous stage's resolution: layer4 at stride 16, layer3 and layer4 at 8.
    undivided = ("layer3", "layer4")[{32: 2, 16: 1, 8: 0}[stride] :]
    dilate = [False, "layer3" in undivided, "layer4" in undivided] if bottleneck else None
    resnet = getattr(torchvision.models, name)(weights=None, norm_layer=norm_layer, replace_stride_with_dilation=dilate)
    if not bottleneck:
        for stage in undivided:
            first = getattr(resnet, stage)[0]
            first.conv1.stride = (1, 1)
            first.downsample[0].stride = (1, 1)
    names = ("conv1", "bn1", "relu", "maxpool", *RESNET_STAGES)
    body = nn.Sequential(OrderedDict((n, getattr(resnet, n)) for n in names))
    return body, RESNET_CHANNELS[name], (("conv1.", "bn1."), *((f"{s}.",) for s in RESNET_STAGES))


def _timm_body(name: str, from_scratch: bool, stride: int) -> Body:
    import timm
    from timm.layers import freeze_batch_norm_2d

    model = timm.create_model(name, pretrained=False, features_only=True, out_indices=(-1,), output_stride=stride)
    if not from_scratch:
        model = freeze_batch_norm_2d(model)
    return model, model.feature_info.channels()[-1], _timm_stages(model)


def _timm_stages(model: nn.Module) -> tuple[tuple[str, ...], ...]:
    """The stem's and the stages' prefixes: the children of a `blocks` / `stages` container (EfficientNet, ConvNeXt,
    ...) or the children named layerN / stageN (timm's ResNets); the other children are the stem."""
    children = dict(model.named_children())
    container = next((n for n in ("blocks", "stages") if n in children), None)
    if container is not None:
        stem = tuple(f"{n}." for n in children if n != container)
        return (stem, *((f"{container}.{i}.",) for i in range(len(children[container]))))
    stages = [n for n in children if re.fullmatch(r"(layer|stage)\d+", n)]
    return (tuple(f"{n}." for n in children if n not in stages), *((f"{n}.",) for n in stages))


class Joiner(nn.Sequential):
    """(backbone, position encoding): features (B, C, H/s, W/s) and their encodings (B, d, H/s, W/s), s the stride."""

    def __init__(self, backbone: Backbone, position_embedding: PositionEmbeddingSine) -> None:
        super().__init__(backbone, position_embedding)
        self.num_channels = backbone.num_channels

    def features(self, images: Tensor) -> Tensor:
        return self[0](images)

    def positions(self, features: Tensor) -> Tensor:
        return self[1](features).to(features.dtype)


@dataclass(frozen=True)
class BackboneFeatures:
    """A batch's backbone output (B, C, H/s, W/s) standing in for its images (B, 3, H, W), image_hw = (H, W): what a
    frozen backbone's feature cache feeds the model (yolopose.train.feature_cache)."""

    features: Tensor
    image_hw: tuple[int, int]

    def __len__(self) -> int:
        return len(self.features)

    def to(self, device: torch.device, non_blocking: bool = False) -> BackboneFeatures:
        return BackboneFeatures(self.features.to(device, non_blocking=non_blocking), self.image_hw)


def build_backbone(
    name: str,
    hidden_dim: int,
    train_backbone: bool = True,
    from_scratch: bool = False,
    stride: int = 32,
    frozen_stages: int = 1,
) -> Joiner:
    backbone = Backbone(name, train_backbone, from_scratch, stride, frozen_stages)
    return Joiner(backbone, PositionEmbeddingSine(hidden_dim // 2, normalize=True))
