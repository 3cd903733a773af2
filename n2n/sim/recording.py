"""Run an episode and record it at 2 Hz: robot poses, people, the expert's mode, frames."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from n2n.sim.camera import CameraModel
from n2n.sim.expert import ExpertDecision, expert_decision
from n2n.sim.world import FPS, STEPS_PER_FRAME, Episode

Policy = Callable[[Episode], "tuple[float, float] | ExpertDecision"]


@dataclass
class EpisodeRecord:
    """An episode sampled at the frame rate (T frames, P people), world frame."""

    scenario: str
    seed: int
    place: str
    corridor_width: float | None
    walls: np.ndarray            # (K, 4)
    goal: np.ndarray             # (2,)
    route: np.ndarray            # (N, 2)
    bottlenecks: list[dict[str, Any]]
    position: np.ndarray         # (T, 2)
    yaw: np.ndarray              # (T,)
    v: np.ndarray                # (T,) last command before the frame
    w: np.ndarray                # (T,)
    ped_pos: np.ndarray          # (T, P, 2), NaN while absent
    ped_vel: np.ndarray          # (T, P, 2), NaN while absent
    radius: np.ndarray           # (P,)
    height: np.ndarray           # (P,)
    intention: list[str]         # (P,)
    group: np.ndarray            # (P,) int
    mode: list[str]              # (T,) the expert's mode at the frame ("" for other policies)
    leader: np.ndarray           # (T,) int, the person followed, -1 = none
    reached_goal: bool
    min_clearance: float
    forced_yields: int
    duration: float              # s simulated
    fps: float = FPS

    @property
    def num_frames(self) -> int:
        return len(self.yaw)

    @property
    def poses(self) -> np.ndarray:
        return np.concatenate([self.position, self.yaw[:, None]], axis=1)


@dataclass(frozen=True)
class FrameState:
    """What a record keeps of one frame: the robot, the people, the last command and the
    driving policy's mode (the expert's; "" for others)."""

    pose: np.ndarray             # (3,) x, y, yaw
    cmd: tuple[float, float]     # (v, w) the robot is moving with
    ped_pos: np.ndarray          # (P, 2), NaN while absent
    ped_vel: np.ndarray          # (P, 2), NaN while absent
    mode: str = ""
    leader: int = -1


def snapshot(ep: Episode, mode: str = "", leader: int = -1) -> FrameState:
    """The frame ``ep`` is at now (a copy: stepping ``ep`` on leaves it as it was)."""
    c = ep.crowd
    act = c.active[:, None]
    return FrameState(ep.robot.pose, (float(ep.robot.v), float(ep.robot.w)), np.where(act, c.pos, np.nan),
                      np.where(act, c.vel, np.nan), mode, int(leader))


def record_of(ep: Episode, states: list[FrameState]) -> EpisodeRecord:
    """An EpisodeRecord of frames ``states`` of episode ``ep`` (its scene and its people; the
    outcome fields as ``ep`` stands)."""
    s = ep.scene
    poses = np.array([f.pose for f in states])
    return EpisodeRecord(
        scenario=s.scenario, seed=s.seed, place=s.place, corridor_width=s.corridor_width,
        walls=s.walls.copy(), goal=s.goal.copy(), route=s.route.copy(),
        bottlenecks=[{"center": b.center.tolist(), "axis": b.axis.tolist(),
                      "half_length": b.half_length, "half_width": b.half_width}
                     for b in s.bottlenecks],
        position=poses[:, :2].copy(), yaw=poses[:, 2].copy(),
        v=np.array([f.cmd[0] for f in states]), w=np.array([f.cmd[1] for f in states]),
        ped_pos=np.array([f.ped_pos for f in states]).reshape(len(states), -1, 2),
        ped_vel=np.array([f.ped_vel for f in states]).reshape(len(states), -1, 2),
        radius=ep.crowd.radius.copy(), height=ep.appearance.height.copy(),
        intention=list(ep.crowd.intention), group=ep.crowd.group.copy(), mode=[f.mode for f in states],
        leader=np.array([f.leader for f in states], int), reached_goal=ep.reached_goal,
        min_clearance=float(ep.min_clearance_seen), forced_yields=ep.forced_yields,
        duration=float(ep.time))


def record_episode(ep: Episode, camera: CameraModel | None = None, policy: Policy | None = None,
                   *, max_time: float | None = None, min_frames: int = 11
                   ) -> tuple[EpisodeRecord, list[np.ndarray]]:
    """Drive `ep` with `policy` (default: the expert) until it is done (or max_time seconds),
    recording every STEPS_PER_FRAME steps. Returns the record and the rendered frames (empty
    without a camera). At least `min_frames` frames are recorded: after the goal the robot
    holds still."""
    policy = policy or expert_decision
    states: list[FrameState] = []
    frames: list[np.ndarray] = []
    while True:
        if ep.done:
            v, w, mode, leader = 0.0, 0.0, "arrived" if ep.reached_goal else "timeout", -1
        else:
            out = policy(ep)
            if isinstance(out, ExpertDecision):
                v, w = out.v, out.w
                mode, leader = out.mode, (-1 if out.leader is None else out.leader)
            else:
                (v, w), mode, leader = out, "", -1
        if ep.steps % STEPS_PER_FRAME == 0:
            states.append(snapshot(ep, mode, leader))
            if camera is not None:
                frames.append(ep.render(camera))
            over = ep.done or (max_time is not None and ep.time >= max_time - 1e-9)
            if over and len(states) >= min_frames:
                break
        ep.step(v, w)
    return record_of(ep, states), frames
