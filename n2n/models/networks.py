"""The Teacher and the Student as plain nn.Modules (training loops live in n2n.training).

Batch keys are those of a dataset sample (docs/CONTRACTS.md). A batch may also carry cached
frozen features, ``future_feats`` (B, n, D) and ``text_feats`` (B, Dt), which then replace the
frozen encoders' forward passes.
"""
from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch import Tensor, nn

from n2n.models.navnet import NavigationNet, Observation
from n2n.models.tokens import GoalEncoder, WaypointEncoder
from n2n.models.transformer import CrossModalTransformer, TransformerOutput


class Teacher(nn.Module):
    """Future frames + future waypoints (+ narration) -> the same future waypoints."""

    def __init__(self, vision: nn.Module, text: nn.Module | None, fusion: nn.Module, positional: nn.Module,
                 transformer: CrossModalTransformer, decoder: nn.Module, d_model: int, waypoint_dropout: float = 0.0):
        super().__init__()
        self.vision, self.text = vision, text
        # Masking future-waypoint tokens in training makes the embedding carry what frames and text say.
        self.waypoint_dropout = float(waypoint_dropout)
        self.waypoint_mask = nn.Parameter(torch.zeros(d_model)) if waypoint_dropout > 0 else None
        self.obs_proj = nn.Linear(vision.out_dim, d_model)
        self.act_enc = WaypointEncoder(d_model)
        self.text_proj = nn.Linear(text.out_dim, d_model) if text is not None else None
        self.fusion, self.positional, self.transformer, self.decoder = fusion, positional, transformer, decoder

    def vision_features(self, batch: dict[str, Any]) -> Tensor:
        feats = batch.get("future_feats")
        return feats if feats is not None else self.vision(batch["future_frames"])

    def text_features(self, batch: dict[str, Any]) -> Tensor | None:
        if self.text is None:
            return None
        feats = batch.get("text_feats")
        return feats if feats is not None else self.text(list(batch["text"]))

    def encode(self, batch: dict[str, Any]) -> TransformerOutput:
        obs = self.obs_proj(self.vision_features(batch).float())
        act = self.act_enc(batch["future_waypoints"])
        if self.waypoint_mask is not None and self.training:
            drop = torch.rand(act.shape[:2], device=act.device) < self.waypoint_dropout
            act = torch.where(drop[..., None], self.waypoint_mask.to(act.dtype), act)
        states = self.fusion(obs, act)
        text = self.text_features(batch)
        extra = self.text_proj(text.float()) if text is not None else None
        return self.transformer(self.positional(self.transformer.sequence(states, extra)))

    def forward(self, batch: dict[str, Any]) -> Tensor:
        return self.decoder(self.encode(batch).ctx)


class Student(NavigationNet):
    """Past frames + goal (or its mask) -> future waypoints; RGB only.

    ``frame_features`` is per frame, so a streaming policy can cache it and run only ``decode``.
    """

    streaming = True
    needs = ("goal",)

    def __init__(self, vision: nn.Module, fusion: nn.Module, positional: nn.Module,
                 transformer: CrossModalTransformer, decoder: nn.Module, d_model: int, goal_mask_prob: float = 0.5,
                 context: int = 5, horizon: int = 5):
        super().__init__()
        self.vision = vision
        self.obs_proj = nn.Linear(vision.out_dim, d_model)
        self.goal_enc = GoalEncoder(d_model, goal_mask_prob)
        self.fusion, self.positional, self.transformer, self.decoder = fusion, positional, transformer, decoder
        self.context, self.horizon, self.d_model = context, horizon, d_model

    @property
    def feature_dim(self) -> int:
        return self.d_model

    def frame_features(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) -> (B, T, d)."""
        return self.obs_proj(self.vision(frames))

    def head(self, feats: Tensor, goal: Tensor | None, goal_mask: Tensor | None = None) -> TransformerOutput:
        states = self.fusion(feats, None)
        goal_tok = self.goal_enc(goal, feats.shape[0], goal_mask)
        return self.transformer(self.positional(self.transformer.sequence(states, goal_tok)))

    def encode(self, batch: dict[str, Any], goal_mask: Tensor | None = None) -> TransformerOutput:
        return self.head(self.frame_features(batch["past_frames"]), batch.get("goal"), goal_mask)

    def forward(self, batch: dict[str, Any], goal_mask: Tensor | None = None) -> Tensor:
        return self.decoder(self.encode(batch, goal_mask).ctx)

    def decode(self, feats: Tensor, obs: Observation) -> Tensor:
        mask = obs.explore if obs.goal is not None else None
        if mask is None and obs.goal is not None:  # inference: the goal is given, never masked at random
            mask = torch.zeros(feats.shape[0], dtype=torch.bool, device=feats.device)
        return self.decoder(self.head(feats, obs.goal, mask).ctx)

    def gradcam_layer(self) -> nn.Module:
        return self.vision


@contextlib.contextmanager
def on_meta_device() -> Iterator[None]:
    """Modules built inside hold no storage, for counting parameters in a moment and no memory:
    tensors go to the meta device, and ``Module.to`` does nothing (builders such as open_clip's
    move their module to a device, which a meta tensor cannot leave)."""
    from unittest import mock

    with torch.device("meta"), mock.patch.object(nn.Module, "to", lambda self, *args, **kwargs: self):
        yield


def count_parameters(module: nn.Module) -> dict[str, int]:
    params = list(module.parameters())
    return {"total": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad)}
