"""Token embeddings: waypoints (linear, as in the paper) and the masked goal."""
from __future__ import annotations

import torch
from torch import Tensor, nn


class WaypointEncoder(nn.Module):
    """g(a_k) = W_a [X_k, Y_k] + b_a."""

    def __init__(self, d_model: int):
        super().__init__()
        self.proj = nn.Linear(2, d_model)

    def forward(self, waypoints: Tensor) -> Tensor:
        return self.proj(waypoints)


class GoalEncoder(nn.Module):
    """A linear goal embedding, replaced by a learned mask embedding with ``mask_prob`` in training.

    ``goal=None`` (or a True entry in ``mask``) selects the mask embedding: the exploration mode.
    """

    def __init__(self, d_model: int, mask_prob: float = 0.5):
        super().__init__()  # mask_prob's range is checked by the schema (model.goal_mask_prob)
        self.mask_prob = mask_prob
        self.proj = nn.Linear(2, d_model)
        self.mask_embedding = nn.Parameter(torch.randn(d_model) * 0.02)

    def sample_mask(self, batch: int, device: torch.device) -> Tensor:
        if not self.training or self.mask_prob == 0.0:
            return torch.zeros(batch, dtype=torch.bool, device=device)
        return torch.rand(batch, device=device) < self.mask_prob

    def forward(self, goal: Tensor | None, batch: int, mask: Tensor | None = None) -> Tensor:
        masked = self.mask_embedding.expand(batch, -1)
        if goal is None:
            return masked
        if mask is None:
            mask = self.sample_mask(batch, goal.device)
        return torch.where(mask[:, None], masked, self.proj(goal))
