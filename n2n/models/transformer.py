"""The cross-modal transformer over [reg, z..., extra, ctx] + P."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class TransformerOutput:
    ctx: Tensor      # (B, d): the ctx token, the state embedding
    tokens: Tensor   # (B, L, d): every token's output state


class CrossModalTransformer(nn.Module):
    """Pre-norm transformer encoder with a register token in front and a ctx token at the end."""

    def __init__(self, d_model: int = 256, layers: int = 6, heads: int = 8, ff_mult: int = 4, dropout: float = 0.1):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"transformer d_model {d_model} must be divisible by heads {heads}")
        self.reg = nn.Parameter(torch.randn(d_model) * 0.02)
        self.ctx = nn.Parameter(torch.randn(d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, heads, ff_mult * d_model, dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        # nested tensors only help padded batches; ours are dense, and the fast path warns otherwise
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)

    def sequence(self, tokens: Tensor, extra: Tensor | None) -> Tensor:
        b = tokens.shape[0]
        parts = [self.reg.expand(b, 1, -1), tokens]
        if extra is not None:
            parts.append(extra[:, None])
        parts.append(self.ctx.expand(b, 1, -1))
        return torch.cat(parts, dim=1)

    def forward(self, seq: Tensor) -> TransformerOutput:
        out = self.norm(self.encoder(seq))
        return TransformerOutput(ctx=out[:, -1], tokens=out)

    @staticmethod
    def length(n_state_tokens: int, has_extra: bool) -> int:
        return 1 + n_state_tokens + int(has_extra) + 1
