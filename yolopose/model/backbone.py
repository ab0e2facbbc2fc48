"""ResNet backbone with frozen batch norm, and the Joiner that adds positional encodings (after DETR).

Module names mirror DETR's (`backbone.0.body.layer1.0.conv1.weight`, ...) so a DETR or torchvision ResNet checkpoint
maps onto them key for key (yolopose.model.pretrained).
"""

from __future__ import annotations

from collections import OrderedDict

import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d

from yolopose.model.position_encoding import PositionEmbeddingSine

RESNET_CHANNELS: dict[str, int] = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "resnet101": 2048}
# DETR trains layer2..layer4 only: the stem and layer1 keep their ImageNet features (and save memory).
TRAINABLE_LAYERS = ("layer2", "layer3", "layer4")


class Backbone(nn.Module):
    """A torchvision ResNet up to layer4 (stride 32, or 16 with `stride=16`).

    DETR's setting (the default) starts from pretrained weights: batch norm frozen everywhere, stem and layer1 frozen.
    `from_scratch` is for runs without pretrained weights (offline CPU runs): frozen batch norm would then be an
    identity over random statistics and the frozen stem random filters, so every layer trains, with ordinary batch norm.
    `stride=16` keeps layer4 at layer3's resolution, 4x the tokens for small inputs (a 72 x 96 image gives 5 x 6
    features instead of 3 x 3): DETR's DC5 by dilation where torchvision has it (ResNet50/101), else (the
    BasicBlock ResNets 18/34, which torchvision cannot dilate) by dropping the stride of layer4's first block. The
    parameters are the same either way, so pretrained checkpoints still load.
    """

    def __init__(self, name: str, train_backbone: bool = True, from_scratch: bool = False, stride: int = 32) -> None:
        super().__init__()
        if name not in RESNET_CHANNELS:
            raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(RESNET_CHANNELS)}")
        # weights=None always: pretrained weights come from a local checkpoint via yolopose.model.pretrained.
        norm_layer = nn.BatchNorm2d if from_scratch else FrozenBatchNorm2d
        if stride not in (16, 32):
            raise ValueError(f"backbone stride must be 16 or 32, got {stride}")
        bottleneck = RESNET_CHANNELS[name] == 2048
        dilate = [False, False, stride == 16] if bottleneck else None
        resnet = getattr(torchvision.models, name)(
            weights=None, norm_layer=norm_layer, replace_stride_with_dilation=dilate
        )
        if stride == 16 and not bottleneck:
            first = resnet.layer4[0]
            first.conv1.stride = (1, 1)
            first.downsample[0].stride = (1, 1)
        names = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")
        self.body = nn.Sequential(OrderedDict((n, getattr(resnet, n)) for n in names))
        for param_name, param in self.body.named_parameters():
            trainable = from_scratch or param_name.startswith(TRAINABLE_LAYERS)
            if not train_backbone or not trainable:
                param.requires_grad_(False)
        self.num_channels = RESNET_CHANNELS[name]

    def forward(self, images: Tensor) -> Tensor:
        return self.body(images)


class Joiner(nn.Sequential):
    """(backbone, position encoding): features (B, C, H/s, W/s) and their encodings (B, d, H/s, W/s), s the stride."""

    def __init__(self, backbone: Backbone, position_embedding: PositionEmbeddingSine) -> None:
        super().__init__(backbone, position_embedding)
        self.num_channels = backbone.num_channels

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        features = self[0](images)
        return features, self[1](features).to(features.dtype)


def build_backbone(
    name: str, hidden_dim: int, train_backbone: bool = True, from_scratch: bool = False, stride: int = 32
) -> Joiner:
    backbone = Backbone(name, train_backbone, from_scratch, stride)
    return Joiner(backbone, PositionEmbeddingSine(hidden_dim // 2, normalize=True))
