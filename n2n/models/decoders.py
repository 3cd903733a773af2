"""Decoders from the ctx token to n waypoints."""
from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from n2n.registry import register


@register("decoder", "mlp")
class MLPDecoder(nn.Module):
    """ctx (B, d) -> waypoints (B, n, 2) through a fully connected MLP."""

    def __init__(self, d_model: int, horizon: int = 5, hidden: Sequence[int] = (256, 128), dropout: float = 0.0):
        super().__init__()
        dims = [d_model, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims, dims[1:]):
            layers += [nn.Linear(a, b), nn.GELU(), nn.Dropout(dropout)]
        layers.append(nn.Linear(dims[-1], horizon * 2))
        self.net = nn.Sequential(*layers)
        self.horizon = horizon

    def forward(self, ctx: Tensor) -> Tensor:
        return self.net(ctx).view(ctx.shape[0], self.horizon, 2)
