"""The expert's answer for a state it did not drive into: roll the expert forward from it in a
copy of the world, at the data's frame rate, and read off where it goes (DAgger's labels).

The copy is a deep copy of the episode (people, their RNG, the robot), so the label is what the
expert would do from exactly that state, and the episode the learner drives is left as it was.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from n2n.sim.camera import CameraModel
from n2n.sim.expert import expert_decision
from n2n.sim.recording import FrameState, snapshot
from n2n.sim.world import STEPS_PER_FRAME, Episode


@dataclass
class ExpertFuture:
    """The expert's next ``len(states)`` frames from a state: each frame's record, and its view."""

    states: list[FrameState]
    frames: list[np.ndarray] = field(default_factory=list)   # empty without a camera
    steps: int = 0                                          # simulator steps the rollout took

    @property
    def poses(self) -> np.ndarray:
        """(F, 3) world x, y, yaw."""
        return np.array([s.pose for s in self.states]).reshape(-1, 3)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :2]


def expert_future(ep: Episode, frames: int, steps_per_frame: int = STEPS_PER_FRAME,
                  camera: CameraModel | None = None) -> ExpertFuture:
    """The expert driven on from ``ep``'s state (in a copy) for ``frames`` frame periods of
    ``steps_per_frame`` simulator steps: its pose (and view, with ``camera``) after each. It drives
    on through the goal tolerance (its own approach, not a halt at the edge); at the scenario's
    time limit it holds still, so every label has ``frames`` points."""
    future = copy.deepcopy(ep)
    out = ExpertFuture([])
    mode, leader = "", -1
    for _ in range(frames):
        for _ in range(steps_per_frame):
            if future.time >= future.scene.max_time - 1e-9:
                break
            d = expert_decision(future)
            mode, leader = d.mode, (-1 if d.leader is None else d.leader)
            future.step(d.v, d.w)
            out.steps += 1
        out.states.append(snapshot(future, mode, leader))
        if camera is not None:
            out.frames.append(future.render(camera))
    return out
