"""Losses: Barlow Twins for distillation, MSE for waypoints."""
from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.registry import register


def gather_batch(z: Tensor) -> Tensor:
    """The global batch under DDP: every process's rows, in rank order, with gradients flowing back
    to each process's own rows (ranks may hold different batch sizes). One process: ``z``."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return z
    from torch.distributed.nn.functional import all_gather

    size = torch.tensor([z.shape[0]], device=z.device)
    sizes = [torch.zeros_like(size) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, size)
    rows = [int(n) for n in sizes]
    padded = F.pad(z, (0, 0, 0, max(rows) - z.shape[0]))  # all_gather needs one shape on every rank
    return torch.cat([part[:n] for part, n in zip(all_gather(padded), rows)])


@register("loss", "barlow_twins")
class BarlowTwinsLoss(nn.Module):
    """sum_i (1 - C_ii)^2 + lambd * sum_{i != j} C_ij^2, C the cross-correlation of batch-standardised z1, z2.

    No parameters: the projector belongs to the pretraining module. Standardisation follows VANP,
    (z - mean) / (std + eps), which keeps the loss scale independent of the embedding's scale.

    Under DDP the statistics and C are over the global batch (the embeddings are gathered with
    gradients, as facebookresearch/barlowtwins all-reduces C), so the loss is the one-process loss
    on the concatenated batch. Every rank then holds that same loss; the gather's backward sums
    the ranks' gradients (``world_size`` x the global-loss gradient of a rank's own rows) and DDP's
    gradient averaging divides by ``world_size`` again, so parameters get the global gradient.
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
        c = self.cross_correlation(gather_batch(z1.float()), gather_batch(z2.float()))
        on_diag = (torch.diagonal(c) - 1).pow(2).sum()
        off_diag = c.pow(2).sum() - torch.diagonal(c).pow(2).sum()
        return self.scale * (on_diag + self.lambd * off_diag)


@register("loss", "mse")
class MSELoss(nn.Module):
    """Mean squared error between predicted and true waypoints."""

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        return F.mse_loss(pred, target)
