"""Losses: Barlow Twins for distillation, MSE for waypoints."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.registry import register


@register("loss", "barlow_twins")
class BarlowTwinsLoss(nn.Module):
    """sum_i (1 - C_ii)^2 + lambd * sum_{i != j} C_ij^2, C the cross-correlation of batch-standardised z1, z2.

    No parameters: the projector belongs to the pretraining module. Standardisation follows VANP,
    (z - mean) / (std + eps), which keeps the loss scale independent of the embedding's scale.
    """

    def __init__(self, lambd: float = 0.0051, eps: float = 1e-5, scale: float = 1.0):
        super().__init__()
        self.lambd, self.eps, self.scale = lambd, eps, scale

    def cross_correlation(self, z1: Tensor, z2: Tensor) -> Tensor:
        if z1.shape != z2.shape or z1.dim() != 2:
            raise ValueError(f"Barlow Twins needs two (batch, dim) embeddings of one shape, got {tuple(z1.shape)} and {tuple(z2.shape)}")
        if z1.shape[0] < 2:
            raise ValueError("Barlow Twins needs a batch of at least 2 samples")
        z1 = (z1 - z1.mean(0)) / (z1.std(0, correction=0) + self.eps)
        z2 = (z2 - z2.mean(0)) / (z2.std(0, correction=0) + self.eps)
        return z1.T @ z2 / z1.shape[0]

    def forward(self, z1: Tensor, z2: Tensor) -> Tensor:
        c = self.cross_correlation(z1.float(), z2.float())
        on_diag = (torch.diagonal(c) - 1).pow(2).sum()
        off_diag = c.pow(2).sum() - torch.diagonal(c).pow(2).sum()
        return self.scale * (on_diag + self.lambd * off_diag)


@register("loss", "mse")
class MSELoss(nn.Module):
    """Mean squared error between predicted and true waypoints."""

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        return F.mse_loss(pred, target)
