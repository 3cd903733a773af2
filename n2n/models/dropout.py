"""Dropout whose mask costs a quarter of torch's on the CPU.

torch's CPU ``bernoulli_`` (what ``F.dropout`` draws its mask with) took 6-12 ns an element on
the project's AMD EPYC: a serial draw per element, where MKL's vectorised path is taken only on
Intel processors. A quickstart Teacher step spent 2.5-3 of its ~22 ms there
(benchmarks/bench_train.py). Here each 64-bit draw of the same generator gives four 16-bit
uniforms, each compared with a threshold: one draw for four elements, 3.7x faster for a
(64, 8, 128) activation. ``torch.manual_seed`` still makes it reproducible. On a GPU, whose
Philox dropout is already fast, it is ``F.dropout``.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

_LEVELS = 1 << 16   # a 16-bit uniform's levels: p is rounded to a multiple of 1/65536


def drop_rate(p: float) -> float:
    """The rate the CPU mask drops at for a requested ``p`` (0.1 becomes 0.1000061)."""
    return round(p * _LEVELS) / _LEVELS


def keep_mask(shape: torch.Size | tuple[int, ...], p: float, device: torch.device | None = None) -> Tensor:
    """A bool mask of ``shape``, each element True with probability ``1 - drop_rate(p)``."""
    n = math.prod(shape)
    # from int64's minimum with no upper bound: every 64-bit value, no modulo (a fifth faster)
    bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-2**63, None)
    uniform16 = bits.view(torch.int16)[:n].view(shape)   # each in [-32768, 32767], uniform
    return uniform16 >= round(p * _LEVELS) - _LEVELS // 2


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """``F.dropout(x, p, training)``: the kept elements scaled by ``1 / (1 - rate)``."""
    if not training or p <= 0.0:
        return x
    if x.device.type != "cpu" or p >= 1.0:
        return F.dropout(x, p, training)
    scale = torch.where(keep_mask(x.shape, p, x.device), 1.0 / (1.0 - drop_rate(p)), 0.0)
    return x * scale.to(x.dtype)

