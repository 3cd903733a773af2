"""Streaming inference for any policy: one vision-encoder forward per new frame where it can.

A policy whose network encodes each frame on its own (``NavigationNet.streaming``: Narrate2Nav's
Student, ViNT, NoMaD) keeps the features of its last n+1 frames in a ring buffer; a step encodes
only the newest frame and runs ``decode`` over the cached window, which equals ``predict`` on the
same window. A policy that stacks frames into one input (GNM) runs ``predict`` on the window of
frames at every step.

While the buffer fills (the first n steps after ``reset``), the missing past frames are copies
of the first frame, as if the robot had stood still before it started: step k (0-based, k < n)
sees the window ``[I_0] * (n + 1 - (k + 1)) + [I_0 .. I_k]``.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from n2n.errors import UserError
from n2n.deploy.spec import NavigatorSpec, navigator_spec
from n2n.models.navnet import NavigationNet, Observation


def prepare_image(image: np.ndarray | Tensor, size: tuple[int, int] | None) -> Tensor:
    """RGB uint8 (H, W, 3) -> uint8 (3, h, w) at the training size (bilinear, antialiased, as
    PIL's resize that the data loader uses)."""
    x = torch.as_tensor(np.asarray(image)) if not isinstance(image, Tensor) else image
    if x.dim() != 3 or x.shape[-1] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {tuple(x.shape)}")
    if x.dtype != torch.uint8:
        raise ValueError(f"expected a uint8 image, got {x.dtype}")
    x = x.permute(2, 0, 1).contiguous()
    if size is not None and tuple(x.shape[-2:]) != tuple(size):
        y = F.interpolate(x[None].float(), size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
        x = y[0].round().clamp_(0, 255).to(torch.uint8)
    return x


def goal_tensor(goal: Sequence[float] | np.ndarray | None, scale: float, device: torch.device) -> Tensor | None:
    """(x, y) metres in the robot frame -> (1, 2) in model units; None stays None (exploration)."""
    if goal is None:
        return None
    g = np.asarray(goal, dtype=np.float32).reshape(-1)
    if g.shape != (2,) or not np.isfinite(g).all():
        raise ValueError(f"goal must be two finite numbers (x, y) in metres, got {goal!r}")
    return torch.from_numpy(g / scale).to(device)[None]


class Navigator:
    """A trained policy as a streaming controller: ``step(image, goal) -> waypoints (n, 2)``.

    Waypoints and goal are metres in the robot frame at the newest frame (x forward, y left).
    ``goal=None`` is the exploration mode. ``goal_image`` (RGB uint8) is the view at the goal, for
    policies that read one (``"goal_image" in net.needs``). ``backend`` (n2n.deploy.export.BACKENDS)
    runs the network as PyTorch (``eager``), as its exported TorchScript or ONNX Runtime graphs,
    or with int8 / channels_last; ``recompute`` always runs the PyTorch network.
    """

    def __init__(self, net: NavigationNet, cfg: dict[str, Any], device: str | torch.device | None = None,
                 metres_per_unit: float | None = None, data_info: dict[str, Any] | None = None,
                 backend: str = "eager"):
        from n2n.deploy.export import GRAPH_BACKENDS, GraphBackend, check_backend, prepare_eager

        self.backend = check_backend(backend)
        if backend not in ("eager", "channels_last") and device is not None and torch.device(device).type != "cpu":
            raise UserError(f"backend {backend!r} runs on the CPU; use backend 'eager' on {device}")
        if device is not None:
            net = net.to(device)
        self.net = net.eval()
        self.cfg = cfg
        self.data_info = dict(data_info or {})  # fps, spacing, camera recorded with the checkpoint
        self.spec = spec = navigator_spec(net, cfg, metres_per_unit, self.data_info)
        # graphs run where a backend compiles the network; the PyTorch one stays for recompute()
        self._graphs = GraphBackend(net, cfg, backend, spec, self.data_info) if backend in GRAPH_BACKENDS else None
        if self._graphs is None:
            self.net = prepare_eager(self.net, backend)
        self.device = next(net.parameters()).device
        n1 = spec.context + 1
        self._feats = torch.zeros(n1, max(1, spec.feature_dim), device=self.device)
        self._frames: deque[Tensor] = deque(maxlen=n1)   # the window's frames (n+1 small frames)
        self._head = 0          # ring slot of the oldest feature (the next one to overwrite)
        self._goal_image: Tensor | None = None
        self._past: Tensor | None = None
        self.frames_seen = 0
        self.last_waypoints: np.ndarray | None = None

    # ------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device | None = None,
                        backend: str = "eager") -> Navigator:
        """From a run folder, a stage folder or a checkpoint file (model.pt or last.ckpt);
        ``backend="onnx"`` is the fastest on a CPU (docs/benchmarks.md)."""
        from n2n.policies import load_policy

        loaded = load_policy(path)
        return cls(loaded.net, loaded.cfg, device, data_info=loaded.artifact.data_info, backend=backend)

    from_run = from_checkpoint

    @property
    def streaming(self) -> bool:
        return bool(self.net.streaming)

    # ------------------------------------------------------------------ state
    @property
    def context(self) -> int:
        return self.spec.context

    @property
    def filling(self) -> bool:
        """True while the window still holds copies of the first frame."""
        return self.frames_seen < self.spec.context + 1

    #: what a copy shares with its original: the frozen network, its graphs and what describes them
    SHARED = frozenset({"net", "_graphs", "cfg", "spec", "data_info", "device", "backend"})

    def __deepcopy__(self, memo: dict) -> Navigator:
        """A copy with its own window (frames, features, goal image, positions) on the same frozen
        network: the closed loop forks an episode at its final approach, and copying the network
        (its traces, an ONNX Runtime session) would only cost time."""
        import copy

        twin = object.__new__(type(self))
        memo[id(self)] = twin
        for key, value in self.__dict__.items():
            setattr(twin, key, value if key in self.SHARED else copy.deepcopy(value, memo))
        return twin

    def reset(self) -> None:
        self._feats.zero_()
        self._frames.clear()
        self._head = 0
        self._goal_image = None
        self._past = None
        self.frames_seen = 0
        self.last_waypoints = None

    def window_features(self) -> Tensor:
        """The cached features, oldest first: (n+1, d)."""
        n1 = self.spec.context + 1
        order = (self._head + torch.arange(n1, device=self.device)) % n1
        return self._feats[order]

    def window_frames(self) -> Tensor:
        """The frames of the current window, oldest first: uint8 (n+1, 3, H, W)."""
        if not self._frames:
            raise RuntimeError("no frame yet: call step() first")
        return torch.stack(list(self._frames))

    # ------------------------------------------------------------------ steps
    @torch.inference_mode()
    def encode(self, image: np.ndarray | Tensor) -> Tensor:
        """One frame -> its feature (d,): the single vision-encoder forward of a streaming step."""
        x = prepare_image(image, self.spec.image_size).to(self.device)
        return self.net.frame_features(x[None, None])[0, 0]

    def _push(self, frame: Tensor, feat: Tensor | None) -> None:
        n1 = self.spec.context + 1
        if self.frames_seen == 0:   # fill the window with the first frame
            if feat is not None:
                self._feats[:] = feat
            self._frames.extend([frame] * n1)
            self._head = 0
        else:
            if feat is not None:
                self._feats[self._head] = feat
            self._head = (self._head + 1) % n1
            self._frames.append(frame)
        self.frames_seen += 1

    @torch.inference_mode()
    def step(self, image: np.ndarray | Tensor, goal: Sequence[float] | np.ndarray | None = None,
             goal_image: np.ndarray | Tensor | None = None,
             past_waypoints: Sequence[Sequence[float]] | np.ndarray | None = None) -> np.ndarray:
        """Add the newest RGB uint8 (H, W, 3) frame and predict the next waypoints (n, 2) metres.

        ``past_waypoints`` (n, 2), metres: the robot's positions at the window's past frames,
        oldest first, in the frame of the newest (odometry), for policies that read them."""
        self.push(image, goal_image, past_waypoints)
        return self._decode(goal)

    @torch.inference_mode()
    def push(self, image: np.ndarray | Tensor, goal_image: np.ndarray | Tensor | None = None,
             past_waypoints: Sequence[Sequence[float]] | np.ndarray | None = None, encode: bool = True) -> None:
        """``step`` without the prediction: the frame joins the window (``predict_batch`` then
        predicts for many Navigators at once). ``encode=False`` leaves a streaming network's
        feature of the frame unset: for a window only ever predicted from whole (``recompute``,
        ``predict_batch``)."""
        frame = prepare_image(image, self.spec.image_size).to(self.device)
        feat = None
        if self.streaming and encode:
            feat = self._graphs.encode(frame) if self._graphs is not None else self.net.frame_features(frame[None, None])[0, 0]
        self._push(frame, feat)
        if goal_image is not None:
            self._goal_image = prepare_image(goal_image, self.spec.image_size).to(self.device)
        if past_waypoints is not None:
            past = np.asarray(past_waypoints, dtype=np.float32).reshape(-1, 2) / self.spec.metres_per_unit
            self._past = torch.from_numpy(past).to(self.device)[None]

    @torch.inference_mode()
    def replan(self, goal: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """Predict again from the cached window with another goal (no new frame, no encoder)."""
        if not self.frames_seen:
            raise RuntimeError("no frame yet: call step() first")
        return self._decode(goal)

    def observation(self, goal: Sequence[float] | np.ndarray | None, frames: Tensor | None = None) -> Observation:
        g = goal_tensor(goal, self.spec.metres_per_unit, self.device)
        if g is not None and "goal_image" in self.net.needs and self._goal_image is None:
            raise UserError("this policy reads a goal image: pass goal_image= to Navigator.step")
        if "past_waypoints" in self.net.needs and self._past is None:
            raise UserError("this policy reads the robot's past positions: pass past_waypoints= to Navigator.step")
        frames = self.window_frames()[None] if frames is None else frames
        return Observation(frames=frames, goal=g, past_waypoints=self._past,
                           goal_image=self._goal_image[None] if self._goal_image is not None and g is not None else None)

    @torch.inference_mode()
    def recompute(self, goal: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """The batch model (``net.predict``) on the current window: every frame re-encoded.
        The reference that a streaming ``step`` must match, and the baseline the bench compares it with."""
        out = self.net.predict(self.observation(goal))[0]
        return (out * self.spec.metres_per_unit).float().cpu().numpy()

    def graph_inputs(self, goal: Sequence[float] | np.ndarray | None) -> dict[str, Tensor]:
        """The current window as the exported graphs' named inputs (n2n.deploy.export), metres."""
        g = goal_tensor(goal, 1.0, self.device)
        newest = self._frames[-1][None]
        inputs = {"feats": self.window_features()[None], "frames": self.window_frames()[None],
                  "goal": g if g is not None else torch.zeros(1, 2),
                  "goal_present": torch.ones(1) if g is not None else torch.zeros(1), "frame": newest,
                  "goal_image": self._goal_image[None] if self._goal_image is not None else torch.zeros_like(newest)}
        if self._past is not None:
            inputs["past_waypoints"] = self._past * self.spec.metres_per_unit
        return inputs

    def _decode(self, goal: Sequence[float] | np.ndarray | None) -> np.ndarray:
        if self._graphs is not None:
            self.observation(goal)   # the same checks of what the policy reads
            self.last_waypoints = np.asarray(self._graphs.waypoints(self.graph_inputs(goal)), dtype=np.float32)
            return self.last_waypoints
        if self.streaming:
            newest = self._frames[-1][None, None]
            out = self.net.decode(self.window_features()[None], self.observation(goal, frames=newest))[0]
        else:
            out = self.net.predict(self.observation(goal))[0]
        self.last_waypoints = (out * self.spec.metres_per_unit).float().cpu().numpy()
        return self.last_waypoints


@torch.inference_mode()
def predict_batch(navigators: Sequence[Navigator], goals: Sequence[Sequence[float] | np.ndarray]) -> list[np.ndarray]:
    """Each Navigator's waypoints (n, 2) metres for its current window and goal, in one forward
    of the network they share (``net.predict`` on the whole windows, as ``recompute``): the batch
    across episodes that a loop driving many episodes at once runs."""
    if not navigators:
        return []
    net = navigators[0].net
    if any(nav.net is not net or nav._graphs is not None for nav in navigators):
        raise ValueError("predict_batch: the Navigators must share one eager (PyTorch) network")
    obs = [nav.observation(goal) for nav, goal in zip(navigators, goals)]

    def cat(name: str) -> Tensor | None:
        parts = [getattr(o, name) for o in obs]
        return None if any(p is None for p in parts) else torch.cat(parts)

    batch = Observation(frames=cat("frames"), goal=cat("goal"), past_waypoints=cat("past_waypoints"),
                        goal_image=cat("goal_image"))
    out = (net.predict(batch) * navigators[0].spec.metres_per_unit).float().cpu().numpy()
    return list(out)
