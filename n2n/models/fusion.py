"""How action and observation embeddings become state tokens.

The Teacher has both streams (future waypoints a_k and future frames o_k). The Student has no
action input; there ``early`` applies f_s to the observation alone and ``interleaved`` /
``grouped`` reduce to the observation tokens in order (a per-frame linear map), so the three
differ for the Student only through f_s.
"""
from __future__ import annotations

from abc import abstractmethod

import torch
from torch import Tensor, nn

from n2n.registry import register


class Fusion(nn.Module):
    def __init__(self, d_model: int, has_actions: bool):
        super().__init__()
        self.d_model = d_model
        self.has_actions = has_actions

    @abstractmethod  # the mark the registry's contract check reads (n2n.contracts)
    def num_tokens(self, n_states: int) -> int:
        raise NotImplementedError

    @abstractmethod
    def forward(self, obs: Tensor, act: Tensor | None) -> Tensor:
        raise NotImplementedError

    def _check(self, obs: Tensor, act: Tensor | None) -> None:
        if self.has_actions and (act is None or act.shape != obs.shape):
            raise ValueError(f"{type(self).__name__} expects actions shaped like observations {tuple(obs.shape)}")


@register("fusion", "early")
class EarlyFusion(Fusion):
    """One token per state: z_k = f_s(a_k, o_k), an MLP into a shared latent space."""

    def __init__(self, d_model: int, has_actions: bool = True, hidden_mult: int = 2):
        super().__init__(d_model, has_actions)
        d_in = 2 * d_model if has_actions else d_model
        self.f_s = nn.Sequential(nn.Linear(d_in, hidden_mult * d_model), nn.GELU(),
                                 nn.Linear(hidden_mult * d_model, d_model), nn.LayerNorm(d_model))

    def num_tokens(self, n_states: int) -> int:
        return n_states

    def forward(self, obs: Tensor, act: Tensor | None) -> Tensor:
        self._check(obs, act)
        return self.f_s(torch.cat([act, obs], dim=-1) if self.has_actions else obs)


@register("fusion", "interleaved")
class InterleavedFusion(Fusion):
    """Separate tokens in time order: a_1, o_1, a_2, o_2, ..."""

    def num_tokens(self, n_states: int) -> int:
        return 2 * n_states if self.has_actions else n_states

    def forward(self, obs: Tensor, act: Tensor | None) -> Tensor:
        self._check(obs, act)
        if not self.has_actions:
            return obs
        return torch.stack([act, obs], dim=2).flatten(1, 2)


@register("fusion", "grouped")
class GroupedFusion(Fusion):
    """All actions, then all observations: a_1..a_n, o_1..o_n."""

    def num_tokens(self, n_states: int) -> int:
        return 2 * n_states if self.has_actions else n_states

    def forward(self, obs: Tensor, act: Tensor | None) -> Tensor:
        self._check(obs, act)
        return torch.cat([act, obs], dim=1) if self.has_actions else obs
