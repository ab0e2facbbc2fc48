"""DETR's encoder-decoder Transformer: post-norm layers, positional encodings added to queries and keys in every layer.

Parameter names (`encoder.layers.0.self_attn.in_proj_weight`, `decoder.norm.weight`, ...) are DETR's, so its COCO
checkpoint loads key for key. Tensors are batch-first: (B, S, d).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn


class Transformer(nn.Module):
    def __init__(
        self,
        d_model: int = 256,
        nhead: int = 8,
        num_encoder_layers: int = 6,
        num_decoder_layers: int = 6,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        enc_layer = TransformerEncoderLayer(d_model, nhead, dim_feedforward, dropout)
        dec_layer = TransformerDecoderLayer(d_model, nhead, dim_feedforward, dropout)
        self.encoder = TransformerEncoder(enc_layer, num_encoder_layers)
        self.decoder = TransformerDecoder(dec_layer, num_decoder_layers, nn.LayerNorm(d_model))
        self.d_model = d_model
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src: Tensor, pos: Tensor) -> tuple[Tensor, Tensor]:
        """The encoder: features src (B, d, h, w) and their positions (same shape) -> memory and positions as tokens
        (B, h*w, d). `decode` then runs the queries over the memory (the detector chooses the queries in between)."""
        src, pos = flatten_tokens(src), flatten_tokens(pos)
        return self.encoder(src, pos), pos

    def decode(
        self,
        memory: Tensor,
        pos: Tensor,
        query_pos: Tensor,
        tgt: Tensor | None = None,
        self_attn_mask: Tensor | None = None,
    ) -> Tensor:
        """Decoder outputs of every layer (L, B, N, d) for queries query_pos (B, N, d) over memory (B, S, d).

        Object queries enter as positional embeddings; the decoder's content `tgt` starts at zero as in DETR
        unless given (queries selected from the encoder's tokens start from their content). `self_attn_mask`
        (B * heads, N, N), True where blocked, keeps query groups apart (denoising queries).
        """
        tgt = query_pos.new_zeros(query_pos.shape) if tgt is None else tgt
        return self.decoder(tgt, memory, pos, query_pos, self_attn_mask)


def flatten_tokens(features: Tensor) -> Tensor:
    """(B, d, h, w) feature maps -> (B, h * w, d) tokens, row-major."""
    return features.flatten(2).transpose(1, 2)


class TransformerEncoder(nn.Module):
    def __init__(self, layer: TransformerEncoderLayer, num_layers: int) -> None:
        super().__init__()
        self.layers = _clones(layer, num_layers)

    def forward(self, src: Tensor, pos: Tensor) -> Tensor:
        for layer in self.layers:
            src = layer(src, pos)
        return src


class TransformerDecoder(nn.Module):
    """Returns the normed output of every layer: the heads predict on each for the auxiliary losses."""

    def __init__(self, layer: TransformerDecoderLayer, num_layers: int, norm: nn.LayerNorm) -> None:
        super().__init__()
        self.layers = _clones(layer, num_layers)
        self.norm = norm

    def forward(
        self, tgt: Tensor, memory: Tensor, pos: Tensor, query_pos: Tensor, self_attn_mask: Tensor | None = None
    ) -> Tensor:
        outputs = []
        for layer in self.layers:
            tgt = layer(tgt, memory, pos, query_pos, self_attn_mask)
            outputs.append(self.norm(tgt))
        return torch.stack(outputs)


class TransformerEncoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, src: Tensor, pos: Tensor) -> Tensor:
        q = k = src + pos
        src = self.norm1(src + self.dropout1(self.self_attn(q, k, src, need_weights=False)[0]))
        ffn = self.linear2(self.dropout(self.linear1(src).relu()))
        return self.norm2(src + self.dropout2(ffn))


class TransformerDecoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(
        self, tgt: Tensor, memory: Tensor, pos: Tensor, query_pos: Tensor, self_attn_mask: Tensor | None = None
    ) -> Tensor:
        q = k = tgt + query_pos
        attended = self.self_attn(q, k, tgt, attn_mask=self_attn_mask, need_weights=False)[0]
        tgt = self.norm1(tgt + self.dropout1(attended))
        attended = self.multihead_attn(tgt + query_pos, memory + pos, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.dropout2(attended))
        ffn = self.linear2(self.dropout(self.linear1(tgt).relu()))
        return self.norm3(tgt + self.dropout3(ffn))


def _clones(module: nn.Module, n: int) -> nn.ModuleList:
    return nn.ModuleList(copy.deepcopy(module) for _ in range(n))


@contextmanager
def recorded_cross_attention(transformer: Transformer) -> Iterator[list[Tensor]]:
    """Within the block, every forward of `transformer` appends to the yielded list the last decoder layer's
    cross-attention weights (B, N, h, w): per object query, its attention over the feature map, averaged over heads.

    Opt-in through hooks, so training never pays for it: the layers call their attention with need_weights=False
    (no weights are computed); inside the block a pre-hook asks the last layer's cross-attention for its weights.
    """
    attention = transformer.decoder.layers[-1].multihead_attn
    recorded: list[Tensor] = []
    feature_hw: list[tuple[int, int]] = []

    def remember_feature_size(_module: nn.Module, args: tuple) -> None:
        feature_hw.append(tuple(args[0].shape[-2:]))

    def ask_for_weights(_module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        return args, {**kwargs, "need_weights": True, "average_attn_weights": True}

    def keep_weights(_module: nn.Module, _args: tuple, output: tuple[Tensor, Tensor]) -> None:
        h, w = feature_hw.pop()
        weights = output[1].detach()
        recorded.append(weights.reshape(*weights.shape[:2], h, w))

    handles = [
        transformer.register_forward_pre_hook(remember_feature_size),
        attention.register_forward_pre_hook(ask_for_weights, with_kwargs=True),
        attention.register_forward_hook(keep_weights),
    ]
    try:
        yield recorded
    finally:
        for handle in handles:
            handle.remove()
