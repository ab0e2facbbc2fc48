"""RotEst: the fully connected network that regresses an object's rotation from its predicted 2D keypoints."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from yolopose.model.geometry import rot6d_to_matrix

IDENTITY_6D = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


class RotEst(nn.Module):
    """`num_layers` linear layers (hidden `hidden_dim`, ReLU and dropout between) -> 6D rotation (Zhou et al.).

    The input is the per-query feature vector the model's variant assembles (keypoints, plus embedding / canonical
    3D keypoints / class probabilities); see yolopose.model.detector.
    """

    def __init__(self, input_dim: int, hidden_dim: int = 1024, num_layers: int = 6, dropout: float = 0.5) -> None:
        super().__init__()
        self.layers = pose_ffn(input_dim, hidden_dim, num_layers, dropout, 6)
        # Start every prediction near the identity: Gram-Schmidt of two small random vectors would be ill-conditioned.
        # The weights stay small but non-zero so gradients reach the earlier layers from the first step.
        with torch.no_grad():
            self.layers[-1].weight.mul_(0.01)
            self.layers[-1].bias.copy_(IDENTITY_6D)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(6D rotation (..., 6), rotation matrix (..., 3, 3)) for features (..., input_dim)."""
        rot6d = self.layers(features)
        # Gram-Schmidt in float32: under autocast the linear layers give bfloat16 / float16, far from orthonormal.
        return rot6d, rot6d_to_matrix(rot6d.float())


def pose_ffn(input_dim: int, hidden_dim: int, num_layers: int, dropout: float, output_dim: int) -> nn.Sequential:
    """RotEst's network: `num_layers` linear layers (hidden `hidden_dim`, ReLU and dropout between) -> output_dim.
    The variants A, B and C estimate translation with one of these too (yolopose.model.detector)."""
    dims = [input_dim] + [hidden_dim] * (num_layers - 1)
    blocks: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        blocks += [nn.Linear(a, b), nn.ReLU(inplace=True), nn.Dropout(dropout)]
    blocks.append(nn.Linear(dims[-1], output_dim))
    return nn.Sequential(*blocks)
