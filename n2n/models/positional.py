"""Positional encodings added to the transformer input [reg, z..., text|goal, ctx]."""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from n2n.registry import register


@register("positional", "learned")
class LearnedPositional(nn.Module):
    """A learned P in R^{L x d} (the paper's choice)."""

    def __init__(self, d_model: int, max_len: int = 64):
        super().__init__()
        self.table = nn.Parameter(torch.randn(max_len, d_model) * 0.02)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[1] > self.table.shape[0]:
            raise ValueError(f"sequence of {x.shape[1]} tokens exceeds positional max_len {self.table.shape[0]}")
        return x + self.table[: x.shape[1]]


@register("positional", "sinusoidal")
class SinusoidalPositional(nn.Module):
    """Fixed sine/cosine encodings (Vaswani et al.), as ViNT uses."""

    def __init__(self, d_model: int, max_len: int = 64):
        super().__init__()
        pos = torch.arange(max_len).unsqueeze(1)
        freq = torch.exp(torch.arange(0, d_model, 2) * (-math.log(10000.0) / d_model))
        table = torch.zeros(max_len, d_model)
        table[:, 0::2] = torch.sin(pos * freq)
        table[:, 1::2] = torch.cos(pos * freq)[:, : d_model // 2]
        self.register_buffer("table", table, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.table[: x.shape[1]]
