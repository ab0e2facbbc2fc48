"""Fixed 2D sine positional encoding of feature-map pixels (DETR's normalised variant, Vaswani et al. frequencies)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class PositionEmbeddingSine(nn.Module):
    """Encodes (y, x) of every pixel with sines / cosines: `num_pos_feats` channels each, y first, then x.

    Without padding masks (fixed-size batches) the pixel coordinates are 1..H and 1..W; `normalize` rescales them to
    (0, 2*pi] so the encoding describes relative position in the image and works for any H, W.
    """

    def __init__(
        self, num_pos_feats: int = 128, temperature: float = 10000.0, normalize: bool = True, eps: float = 1e-6
    ) -> None:
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        self.normalize = normalize
        self.eps = eps
        self.scale = 2 * math.pi

    def forward(self, features: Tensor) -> Tensor:
        """Encodings (B, 2 * num_pos_feats, H, W) for features (B, C, H, W); depends on the shape only."""
        batch, _, height, width = features.shape
        device = features.device
        y = torch.arange(1, height + 1, dtype=torch.float32, device=device)
        x = torch.arange(1, width + 1, dtype=torch.float32, device=device)
        if self.normalize:
            y = y / (height + self.eps) * self.scale
            x = x / (width + self.eps) * self.scale
        dim_t = torch.arange(self.num_pos_feats, dtype=torch.float32, device=device)
        dim_t = self.temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.num_pos_feats)
        pos_y = _interleave_sin_cos(y[:, None] / dim_t)[:, None, :].expand(height, width, -1)
        pos_x = _interleave_sin_cos(x[:, None] / dim_t)[None, :, :].expand(height, width, -1)
        pos = torch.cat([pos_y, pos_x], dim=-1).permute(2, 0, 1)
        return pos.unsqueeze(0).expand(batch, -1, -1, -1)


def _interleave_sin_cos(angles: Tensor) -> Tensor:
    """(L, F) angles -> (L, F): sin of the even channels and cos of the odd ones, in channel order."""
    return torch.stack([angles[:, 0::2].sin(), angles[:, 1::2].cos()], dim=-1).flatten(1)
