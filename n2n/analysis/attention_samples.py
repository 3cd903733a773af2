"""Which samples an attention figure shows: the closest encounters between a person in view and
the robot's path, taken in turn from each scenario (n2n.analysis.attention_figure draws them)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from n2n.analysis.metrics import SCENARIO_ORDER
from n2n.errors import UserError

@dataclass(frozen=True)
class Candidate:
    index: int
    traj: str
    frame: int
    scenario: str
    score: float       # metres from the nearest visible person to the robot's path (inf: none)


def windows_of(samples: Any) -> list[tuple[int, str, int, str]]:
    """(sample index, traj, frame, scenario) of every sample of a split, without decoding frames."""
    index = getattr(samples, "index", None)
    if index is not None and hasattr(index, "windows") and hasattr(index, "trajectories"):
        trajs = index.trajectories
        return [(i, trajs[int(k)].name, int(t), trajs[int(k)].scenario) for i, (k, t) in enumerate(index.windows)]
    light = samples.with_load_frames("none") if hasattr(samples, "with_load_frames") else samples
    out = []
    for i in range(len(light)):
        s = light[i]
        out.append((i, str(s["traj"]), int(s["frame"]), str(s.get("scenario", "unlabeled"))))
    return out


def future_offsets(samples: Any) -> np.ndarray:
    """Frame offsets of the future steps from t (stride * 1..n)."""
    context, stride = getattr(samples, "context", None), getattr(samples, "stride", None)
    if context is not None and stride is not None:
        return stride * np.arange(1, int(context) + 1)
    s = samples[0]
    return (s["future_frame_ids"] - s["past_frame_ids"][-1]).numpy()


def person_path_distance(path: np.ndarray, people: np.ndarray, now: np.ndarray) -> float:
    """Closest approach (metres) of a person in view at t to the robot's path; inf when none.

    Robot frame at t: ``path`` (k, 2) the robot's positions, ``people`` (k', P, 2) the pedestrians'
    positions over the same window (NaN: absent), ``now`` (P, 2) where they are at t. "In view":
    at least 0.5 m ahead and within about 45 degrees of the heading.
    """
    now = np.asarray(now, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        seen = np.isfinite(now).all(-1) & (now[:, 0] > 0.5) & (np.abs(now[:, 1]) < now[:, 0])
    if not seen.any():
        return math.inf
    people = np.asarray(people, dtype=np.float64)[:, seen]
    d = np.linalg.norm(people[:, None] - np.asarray(path, dtype=np.float64)[None, :, None], axis=-1)
    return float(np.nanmin(d)) if np.isfinite(d).any() else math.inf


def score_candidates(samples: Any, scenes: Any) -> list[Candidate]:
    """How close a person in view at t comes to the robot's true path over t..t+n, per sample;
    ``scenes``: the dataset's scene source (``dataset.scenes()``)."""
    from n2n.analysis.evaluate import robot_frame

    offsets = future_offsets(samples)
    out = []
    for i, traj, t, scen in windows_of(samples):
        score = math.inf
        peds = scenes.pedestrians(traj)
        if peds is not None:
            pos, yaw = scenes.poses(traj)
            steps = t + np.concatenate([[0], offsets])
            steps = steps[steps < len(pos)]
            to_robot = lambda q: robot_frame(q, pos[t], float(yaw[t]))
            score = person_path_distance(to_robot(pos[steps]), to_robot(peds.positions[steps]),
                                         to_robot(peds.positions[t]))
        out.append(Candidate(i, traj, t, scen, score))
    return out


def prediction_candidates(data: Any) -> list[Candidate]:
    """``score_candidates`` from a ``Predictions`` alone (its true paths and pedestrians)."""
    out = []
    for i in range(len(data)):
        score = math.inf
        if data.has_peds[i]:
            path = np.concatenate([np.zeros((1, 2)), data.gt[i]])
            people = np.concatenate([data.ped_now[i][None], data.ped_future[i]])
            score = person_path_distance(path, people, data.ped_now[i])
        out.append(Candidate(i, str(data.traj[i]), int(data.frame[i]), str(data.scenario[i]), score))
    return out


def choose_samples(candidates: Sequence[Candidate], count: int) -> list[Candidate]:
    """``count`` interesting samples: the closest encounters, taken in turn from each scenario
    (best scenario first), one per trajectory while others remain."""
    if count < 1:
        raise UserError(f"--samples must be >= 1, got {count}")
    groups: dict[str, list[Candidate]] = {}
    for c in sorted(candidates, key=lambda c: (c.score, c.traj, c.frame)):
        groups.setdefault(c.scenario, []).append(c)
    for scen, group in groups.items():
        if all(math.isinf(c.score) for c in group):  # no people: spread over the split instead
            step = max(1, len(group) // 8)
            groups[scen] = group[::step] + [c for k, c in enumerate(group) if k % step]
    order = sorted(groups, key=lambda s: (groups[s][0].score, SCENARIO_ORDER.index(s) if s in SCENARIO_ORDER else 99, s))
    chosen: list[Candidate] = []
    used: set[str] = set()
    while len(chosen) < count and any(groups.values()):
        for scen in order:
            group = groups[scen]
            if not group or len(chosen) >= count:
                continue
            pick = next((c for c in group if c.traj not in used), group[0])
            group.remove(pick)
            chosen.append(pick)
            used.add(pick.traj)
    return chosen


def sample_key_lookup(samples: Any) -> dict[tuple[str, int], int]:
    return {(traj, t): i for i, traj, t, _ in windows_of(samples)}


def check_sample(samples: Any, traj: str, frame: int) -> int:
    """The index of sample (traj, frame); a UserError saying what is valid otherwise."""
    windows = windows_of(samples)
    frames = sorted(t for _, name, t, _ in windows if name == traj)
    if not frames:
        names = sorted({name for _, name, _, _ in windows})
        from n2n.errors import did_you_mean

        shown = names if len(names) <= 12 else names[:12] + ["..."]
        hint = did_you_mean(traj, names).split("valid:")[0]
        raise UserError(f"--traj {traj}: not a trajectory of this split; {hint}valid: {', '.join(shown)}")
    for i, name, t, _ in windows:
        if name == traj and t == frame:
            return i
    raise UserError(f"--frame {frame}: not a sample of {traj} (frames with a full window: {frames[0]}..{frames[-1]})")
