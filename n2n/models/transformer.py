"""The cross-modal transformer over [reg, z..., extra, ctx] + P."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.models.dropout import dropout


@dataclass
class TransformerOutput:
    ctx: Tensor      # (B, d): the ctx token, the state embedding
    tokens: Tensor   # (B, L, d): every token's output state


class PreNormEncoderLayer(nn.TransformerEncoderLayer):
    """``nn.TransformerEncoderLayer`` (pre-norm, GELU, batch first) whose training forward is
    written out: one packed QKV projection read in place as (B, H, L, d_h) views, attention as
    two batched matmuls, and the CPU-cheap dropout of ``n2n.models.dropout``. torch's own
    training path transposes to sequence-first and copies Q, K and V apart, and its dropout masks
    cost more than the layer's matmuls at quickstart size. The same parameters and state dict;
    inference takes torch's path (its fused fast path included), equal to this one to float
    rounding."""

    def __init__(self, d_model: int, heads: int, d_ff: int, p: float):
        super().__init__(d_model, heads, d_ff, p, activation="gelu", batch_first=True, norm_first=True)
        self.p = float(p)

    def forward(self, src: Tensor, src_mask: Tensor | None = None, src_key_padding_mask: Tensor | None = None,
                is_causal: bool = False) -> Tensor:
        if not (self.training and torch.is_grad_enabled()) or src_mask is not None or src_key_padding_mask is not None:
            return super().forward(src, src_mask, src_key_padding_mask, is_causal)
        x = src + self._attend(self.norm1(src))
        h = dropout(F.gelu(self.linear1(self.norm2(x))), self.p)
        return x + dropout(self.linear2(h), self.p)

    def _attend(self, x: Tensor) -> Tensor:
        attn = self.self_attn
        b, n, d = x.shape
        heads = attn.num_heads
        qkv = F.linear(x, attn.in_proj_weight, attn.in_proj_bias).view(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]                               # (B, H, L, d_h), views
        weights = dropout(torch.softmax((q * (d // heads) ** -0.5) @ k.transpose(-2, -1), dim=-1), self.p)
        out = (weights @ v).transpose(1, 2).reshape(b, n, d)
        return dropout(attn.out_proj(out), self.p)


class CrossModalTransformer(nn.Module):
    """Pre-norm transformer encoder with a register token in front and a ctx token at the end."""

    def __init__(self, d_model: int = 256, layers: int = 6, heads: int = 8, ff_mult: int = 4, dropout: float = 0.1):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"transformer d_model {d_model} must be divisible by heads {heads}")
        self.reg = nn.Parameter(torch.randn(d_model) * 0.02)
        self.ctx = nn.Parameter(torch.randn(d_model) * 0.02)
        layer = PreNormEncoderLayer(d_model, heads, ff_mult * d_model, dropout)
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
