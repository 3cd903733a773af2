"""Windowed samples over the trajectories of one split: the frame math, goals and actions.

A sample at source frame ``t`` (context ``n``, stride ``s``) holds the frames ``t-n*s .. t`` and
``t+s .. t+n*s``, the matching waypoints in the robot frame at ``t`` (``R(-yaw_t) (p_k - p_t)``),
a goal (pose and frame), the future actions, the narration of ``(traj, t)`` and the global frame
ids the caches are indexed by. See docs/CONTRACTS.md for the sample dict and docs/data_format.md
for the math.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from n2n.data.frames import FrameStore
from n2n.ingest.gnm import Problem, Trajectory
from n2n.errors import UserError

LOAD_FRAMES = ("both", "past", "future", "none")
GOALS = ("beyond", "horizon", "random")
STEP_HZ = 2.0  # the paper's step rate: one sample step is 0.5 s
BEYOND_FACTOR = 4  # goal: beyond reaches up to 4n steps by default (20 at the paper's n = 5, as GNM)


# ----------------------------------------------------------------------------- shapes

@dataclass(frozen=True)
class DatasetInfo:
    fps: float | None                       # source frame rate (dataset.yaml)
    sample_fps: float | None                # after the stride
    metric_waypoint_spacing: float | None   # metres per source frame
    scenarios: tuple[str, ...]
    splits: tuple[str, ...]
    context: int
    stride: int
    meta: dict = field(default_factory=dict)  # dataset.yaml as read (camera, image_size, ...)

    @property
    def horizon(self) -> int:
        return self.context


@dataclass
class SplitIndex:
    """The usable trajectories of one split and the windows over them."""

    split: str
    trajectories: list[Trajectory]
    offsets: np.ndarray        # int64 (K+1,): frame id of each trajectory's frame 0, then the total
    windows: np.ndarray        # int64 (S, 2): (trajectory index, t)
    problems: list[Problem]
    listed: int                # trajectories named in the split file
    frame_size: tuple[int, int]  # (H, W) as loaded
    frames_key: str            # identity of the frames table (poses, frames, loaded size)
    texts_key: str             # frames_key plus the narrations

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])


@dataclass(frozen=True)
class Sampling:
    """How samples are cut from a split (everything but the frames)."""

    context: int
    stride: int
    scale: float = 1.0
    goal: str = "beyond"
    goal_max_offset: int | None = None  # steps from t; None: default_goal_max_offset
    action_horizon: int | None = None   # None: context
    seed: int = 0

    @property
    def max_offset(self) -> int:
        return self.goal_max_offset or default_goal_max_offset(self.goal, self.context)

    @property
    def actions(self) -> int:
        return self.action_horizon or self.context


def default_goal_max_offset(goal: str, context: int) -> int:
    """``beyond``: 4n steps (GNM draws goals up to 20 steps at n = 5); otherwise n."""
    return BEYOND_FACTOR * context if goal == "beyond" else context


def check_goal(goal: str, context: int, goal_max_offset: int | None, kind: str) -> None:
    """Config checks that need no data."""
    if goal not in GOALS:
        raise UserError(f"dataset {kind}: goal must be one of {', '.join(GOALS)}, got {goal!r}")
    if goal_max_offset is not None and (isinstance(goal_max_offset, bool) or not isinstance(goal_max_offset, int)
                                        or goal_max_offset < 1):
        raise UserError(f"dataset {kind}: goal_max_offset must be an int >= 1 or null, got {goal_max_offset!r}")
    if goal == "beyond" and goal_max_offset is not None and goal_max_offset <= context:
        raise UserError(f"dataset {kind}: goal: beyond draws goals n+1..goal_max_offset steps ahead, so "
                        f"goal_max_offset must be > context ({context}), got {goal_max_offset}; "
                        f"use null for {BEYOND_FACTOR}*context")


def stride_for_fps(fps: float | None, where: str) -> tuple[int, str | None]:
    """The stride that turns ``fps`` into the paper's 2 Hz, and a note when it had to be assumed.

    Unknown fps (no ``fps`` in dataset.yaml, as in plain GNM folders) is taken as 2 Hz (stride 1),
    with a note; a rate that is not a whole multiple of 2 Hz is refused.
    """
    if fps is None:
        return 1, (f"{where}: dataset.yaml gives no fps; assuming {STEP_HZ:g} Hz data (stride 1). Set fps in "
                   f"dataset.yaml or the dataset option stride to silence this")
    ratio = float(fps) / STEP_HZ
    stride = int(round(ratio))
    if stride < 1 or not math.isclose(ratio, stride, rel_tol=1e-6, abs_tol=1e-6):
        raise UserError(f"{where}: fps {fps:g} cannot give the {STEP_HZ:g} Hz step rate with a whole stride "
                        f"(fps must be a multiple of {STEP_HZ:g}); resample the data or set the dataset option "
                        f"stride explicitly")
    return stride, None


def window_starts(lengths: Sequence[int], context: int, stride: int, goal: str) -> np.ndarray:
    """(trajectory index, t) of every window: n past and n future steps exist; with ``goal: beyond``
    also at least one step past the horizon (samples without one are dropped)."""
    past = context * stride
    future = (context + (goal == "beyond")) * stride
    windows = [(k, t) for k, T in enumerate(lengths) for t in range(past, int(T) - future)]
    return np.array(windows, dtype=np.int64).reshape(-1, 2)


def goal_steps(sampling: Sampling, steps_left: int, epoch: int, i: int) -> int:
    """Strided steps from t to the goal. Seeded by (seed, epoch, sample): evaluation (epoch 0) is
    reproducible and training draws a fresh goal each epoch."""
    n = sampling.context
    if sampling.goal == "horizon":
        return n
    low = n + 1 if sampling.goal == "beyond" else 1
    high = max(low, min(sampling.max_offset, steps_left))  # clamped so the goal pose exists
    return int(np.random.default_rng((sampling.seed, epoch, i)).integers(low, high + 1))


# ----------------------------------------------------------------------------- samples

class WindowDataset(Dataset):
    """Samples of one split; ``dataset[i]`` or ``dataset[(i, epoch)]`` is the sample dict.

    The epoch only matters for drawn goals (``beyond``, ``random``): a fresh goal each epoch, the
    same one for a given (seed, epoch, index); ``EpochSampler`` in ``n2n.data.datamodule`` passes it.
    """

    def __init__(self, index: SplitIndex, frames: FrameStore, sampling: Sampling, load_frames: str = "both"):
        if load_frames not in LOAD_FRAMES:
            raise ValueError(f"load_frames must be one of {LOAD_FRAMES}, got {load_frames!r}")
        self.index = index
        self.frame_store = frames
        self.sampling = sampling
        self.load_frames = load_frames
        n, s = sampling.context, sampling.stride
        self._past = s * np.arange(-n, 1, dtype=np.int64)
        self._future = s * np.arange(1, n + 1, dtype=np.int64)
        self._actions = s * np.arange(1, sampling.actions + 1, dtype=np.int64)

    # --- the sampling, by name (older callers read these)
    @property
    def context(self) -> int:
        return self.sampling.context

    @property
    def stride(self) -> int:
        return self.sampling.stride

    @property
    def scale(self) -> float:
        return self.sampling.scale

    @property
    def goal(self) -> str:
        return self.sampling.goal

    # --- split-level views, for the caches
    @property
    def split(self) -> str:
        return self.index.split

    @property
    def num_frames(self) -> int:
        return self.index.num_frames

    @property
    def image_size(self) -> tuple[int, int]:
        return self.index.frame_size

    @property
    def trajectories(self) -> list[Trajectory]:
        return self.index.trajectories

    def frames(self, ids: Sequence[int] | np.ndarray) -> torch.Tensor:
        """uint8 (k, 3, H, W) frames by global frame id."""
        return torch.from_numpy(self.frame_store.get(np.asarray(ids, dtype=np.int64)))

    def frame_texts(self) -> list[str | None]:
        """The narration of every frame, in frame-id order (None where there is none)."""
        return [traj.texts.get(f) for traj in self.index.trajectories for f in range(len(traj))]

    def locate(self, frame_id: int) -> tuple[str, int]:
        """(trajectory name, frame index) of a global frame id."""
        k = int(np.searchsorted(self.index.offsets, frame_id, side="right") - 1)
        return self.index.trajectories[k].name, int(frame_id - self.index.offsets[k])

    def with_load_frames(self, load_frames: str) -> "WindowDataset":
        """The same samples, decoding only the frames ``load_frames`` names."""
        return WindowDataset(self.index, self.frame_store, self.sampling, load_frames=load_frames)

    # --- samples
    def __len__(self) -> int:
        return len(self.index.windows)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        if isinstance(key, (tuple, list)):
            return self.sample(int(key[0]), int(key[1]))
        return self.sample(int(key))

    def __getitems__(self, keys: Sequence[Any]) -> dict[str, Any]:
        """A whole batch in one pass, already collated (``DataLoader`` fetches a batch's keys with
        this): one frame read for the batch, the waypoint math vectorised. Equal to collating
        ``self[key]`` for each key (``collate_samples``)."""
        keys = [(int(k[0]), int(k[1])) if isinstance(k, (tuple, list)) else (int(k), 0) for k in keys]
        idx = np.array([i for i, _ in keys], dtype=np.int64)
        if len(idx) and not (0 <= idx.min() and idx.max() < len(self)):
            bad = int(idx[(idx < 0) | (idx >= len(self))][0])
            raise IndexError(f"sample {bad} out of range for split '{self.split}' ({len(self)} samples)")
        k, t = self.index.windows[idx, 0], self.index.windows[idx, 1]
        offset = self.index.offsets[k]
        last = self.index.offsets[k + 1] - offset - 1
        past, future = t[:, None] + self._past, t[:, None] + self._future
        actions = np.minimum(t[:, None] + self._actions, last[:, None])  # edge-padded with the last pose, as visualnav-transformer
        steps = np.array([goal_steps(self.sampling, int((last[j] - t[j]) // self.stride), e, i)
                          for j, (i, e) in enumerate(keys)], dtype=np.int64)
        goal_t = t + steps * self.stride
        pos, yaw = self._poses()
        here = pos[offset + t][:, None]                                    # (B, 1, 2)
        c, s = np.cos(yaw[offset + t]), np.sin(yaw[offset + t])
        rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)   # (B, 2, 2): R(-yaw_t)

        def local(q: np.ndarray) -> torch.Tensor:   # (B, m) frame indices -> (B, m, 2) robot frame at t
            d = pos[offset[:, None] + q] - here
            return torch.from_numpy((np.matmul(d, rot.transpose(0, 2, 1)) * self.sampling.scale).astype(np.float32))

        out: dict[str, Any] = {}
        want_past = self.load_frames in ("both", "past")
        want_future = self.load_frames in ("both", "future")
        if want_past or want_future:
            parts = ([past, goal_t[:, None]] if want_past else []) + ([future] if want_future else [])
            ids = offset[:, None] + np.concatenate(parts, axis=1)
            flat = self.frames(ids.reshape(-1))
            frames = flat.view(len(keys), ids.shape[1], *flat.shape[1:])
            n_past = past.shape[1]
            if want_past:
                out["past_frames"] = frames[:, :n_past].contiguous()
                out["goal_image"] = frames[:, n_past].contiguous()
            if want_future:
                out["future_frames"] = frames[:, ids.shape[1] - future.shape[1]:].contiguous()
        trajs = [self.index.trajectories[j] for j in k]
        out.update({
            "past_frame_ids": torch.from_numpy(offset[:, None] + past),
            "future_frame_ids": torch.from_numpy(offset[:, None] + future),
            "future_waypoints": local(future),
            "past_waypoints": local(past[:, :-1]),
            "future_actions": local(actions),
            "goal": local(goal_t[:, None])[:, 0],
            "goal_offset": torch.from_numpy(steps),
            "goal_frame_id": torch.from_numpy(offset + goal_t),
            "text": [traj.texts.get(int(tj)) for traj, tj in zip(trajs, t)],
            "scenario": [traj.scenario for traj in trajs],
            "traj": [traj.name for traj in trajs],
            "frame": torch.from_numpy(t.copy()),
            "index": torch.from_numpy(idx),
        })
        return out

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Every trajectory's positions and yaw, concatenated in frame-id order (built once)."""
        if getattr(self, "_all_poses", None) is None:
            trajs = self.index.trajectories
            self._all_poses = (np.concatenate([tr.positions for tr in trajs]).reshape(-1, 2),
                               np.concatenate([tr.yaw for tr in trajs]).reshape(-1))
        return self._all_poses

    def sample(self, i: int, epoch: int = 0) -> dict[str, Any]:
        """One sample: the batch of one, unstacked (one code path for the frame math)."""
        batch = self.__getitems__([(i, epoch)])
        return {key: (int(value[0]) if key in ("frame", "index") else value[0]) for key, value in batch.items()}
