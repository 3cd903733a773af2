"""The one inference contract every policy's deployable network follows.

Every consumer (evaluation, the streaming Navigator, closed loop, attention maps, export, bench)
talks to a ``NavigationNet`` through ``predict`` (and, where a policy has a per-frame encoder,
``frame_features`` + ``decode``), never through a policy's own classes.

Units: waypoints and the goal position are in the dataset's units (metres in the robot frame at
the newest frame, x forward, y left; divided by the spacing when the dataset has ``normalize``).
A policy that normalises actions its own way (GNM, NoMaD) does so inside its network.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping

import torch
from torch import Tensor, nn

#: Observation fields a network may read besides ``frames``.
NEEDS = ("goal", "goal_image", "past_waypoints")


@dataclass
class Observation:
    """What a policy sees at one step; a policy reads what it needs.

    ``frames``: (B, T, 3, H, W) uint8 (or float in [0, 1]), oldest first, the newest last.
    ``goal``: (B, 2) goal position, or None for exploration everywhere.
    ``goal_image``: (B, 3, H, W) the frame at the goal step.
    ``explore``: (B,) bool, True where the goal is withheld (exploration mode).
    ``past_waypoints``: (B, n, 2) the robot's past positions t-n .. t-1 in the frame at t.
    """

    frames: Tensor
    goal: Tensor | None = None
    goal_image: Tensor | None = None
    explore: Tensor | None = None
    past_waypoints: Tensor | None = None

    @classmethod
    def from_batch(cls, batch: Mapping[str, Any], device: torch.device | str | None = None) -> "Observation":
        """From a dataset batch (docs/CONTRACTS.md): past frames, goal, goal image, past waypoints."""
        def get(key: str) -> Tensor | None:
            value = batch.get(key)
            return value.to(device) if isinstance(value, Tensor) and device is not None else value

        return cls(frames=get("past_frames"), goal=get("goal"), goal_image=get("goal_image"),
                   past_waypoints=get("past_waypoints"))

    @property
    def batch_size(self) -> int:
        return int(self.frames.shape[0])

    def last(self, frames: int) -> "Observation":
        """The same observation with only the newest ``frames`` frames (a shorter-context policy)."""
        return replace(self, frames=self.frames[:, -frames:])

    def explore_mask(self) -> Tensor | None:
        """(B,) bool or None: where the goal is withheld (no goal at all counts as everywhere)."""
        if self.goal is None:
            return torch.ones(self.batch_size, dtype=torch.bool, device=self.frames.device)
        return self.explore


def require_fields(net: "NavigationNet", batch: Mapping[str, Any], data: str, policy: str,
                   loss: Any = None) -> None:
    """A dataset whose samples lack what a network reads (a goal image, future frames) is the
    user's mismatch of data and policy: one line naming both, not a KeyError deep in a model."""
    # Observation fields are sample keys; a training loss's ``batch_needs``: what only it reads
    wanted = (*getattr(net, "needs", ()), *getattr(loss, "batch_needs", ()))
    missing = [f for f in wanted if batch.get(f) is None]
    if missing:
        from n2n.errors import UserError

        raise UserError(f"data.name={data}: its samples carry no {', '.join(missing)}, which policy '{policy}' "
                        f"reads; use a dataset that yields {', '.join(missing)} (gnm and synthetic do) or another policy")


def as_float_images(x: Tensor) -> Tensor:
    """uint8 [0, 255] or float [0, 1] images -> float [0, 1]."""
    return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()


class NavigationNet(nn.Module):
    """Base class of a policy's deployable network.

    Subclasses set ``context`` (frames read beyond the newest: they use the last ``context + 1``
    of ``obs.frames``), ``horizon`` (waypoints ``predict`` returns) and ``needs`` (the
    Observation fields they read), and implement ``predict``. A network with a per-frame encoder
    sets ``streaming = True`` and implements ``frame_features`` and ``decode``; then ``predict``
    must equal ``decode(frame_features(frames), obs)``.
    """

    context: int = 0
    horizon: int = 5
    streaming: bool = False
    needs: tuple[str, ...] = ("goal",)

    def predict(self, obs: Observation) -> Tensor:
        """(B, horizon, 2) waypoints in the dataset's units. Differentiable (attention maps use it)."""
        if not self.streaming:
            raise NotImplementedError(f"{type(self).__name__} must implement predict")
        frames = obs.frames[:, -(self.context + 1):]
        return self.decode(self.frame_features(frames), obs)

    def for_inference(self) -> NavigationNet:
        """The network a deployed step runs (the Navigator's ``eager`` backend): the same outputs
        to float rounding, faster where a subclass knows how (GNM folds its BatchNorms into the
        convolutions). A copy where it differs, so this network keeps training unchanged."""
        return self

    def frame_features(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) -> (B, T, d): each frame encoded on its own (streaming networks)."""
        raise NotImplementedError(f"{type(self).__name__} has no per-frame encoder")

    def decode(self, feats: Tensor, obs: Observation) -> Tensor:
        """Cached per-frame features (B, context+1, d) of the window + the observation -> waypoints.
        ``obs.frames`` holds at least the newest frame (some goal encoders read it)."""
        raise NotImplementedError(f"{type(self).__name__} has no per-frame encoder")

    def gradcam_layer(self) -> nn.Module:
        """The vision module whose output map (B or B*T, C, h, w) attention maps are taken from."""
        raise NotImplementedError(f"{type(self).__name__} names no layer for attention maps")

    @property
    def feature_dim(self) -> int:
        """d of ``frame_features`` (streaming networks). An AttributeError where there is none, so
        ``hasattr`` (the TorchScript tracer's probe of every submodule) answers False."""
        raise AttributeError(f"{type(self).__name__} has no per-frame encoder, so no feature_dim")
