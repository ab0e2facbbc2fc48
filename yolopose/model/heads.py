"""Feed-forward prediction heads on the decoder outputs, and their output ranges."""

from __future__ import annotations

from torch import Tensor, nn


class MLP(nn.Module):
    """`num_layers` linear layers with ReLU between them (DETR's MLP; named `layers.i` as in its checkpoint)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int) -> None:
        super().__init__()
        dims = [input_dim] + [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x) if i == len(self.layers) - 1 else layer(x).relu()
        return x


def sigmoid_with_margin(x: Tensor, margin: float) -> Tensor:
    """A sigmoid stretched to (-margin, 1 + margin): normalised image coordinates that may leave the image.

    Keypoints and centroids of truncated objects lie outside the image; a plain sigmoid could not reach them, an
    unbounded output would lose DETR's well-behaved start (every prediction begins near the image centre).
    """
    return x.sigmoid() * (1.0 + 2.0 * margin) - margin
