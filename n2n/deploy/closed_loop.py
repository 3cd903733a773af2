"""Closed-loop evaluation in the simulator: a policy drives the robot among simulated people.

A trained Student runs through ``Navigator`` at the frame rate of its training data (2 Hz):
every 0.5 s of simulated time the robot's camera renders the egocentric frame, the Navigator
predicts n waypoints towards a goal in the robot frame, and Pure Pursuit tracks them at the
simulator's rate (10 Hz), re-expressing them in the robot's current frame at every step. The
simulator's expert goes through the same loop (it plans at 10 Hz itself) as the reference row.

Episodes use seeds ``EVAL_SEED_OFFSET + 1000 * seed + episode``; see ``episode_seed``.

Outcome of an episode (the paper's Table 2 definitions, as the simulator exposes them):

* success: the robot came within the simulator's GOAL_TOLERANCE of the goal within the
  scenario's time limit, without touching a wall (a real robot would have crashed; the episode
  ends there);
* collision: a person had to yield, i.e. the simulator's ``Episode.forced_yields`` (the robot's
  social force on a person exceeded ``SocialForceParams.yield_force`` while the robot drove
  towards them), or a contact: some centre distance <= ``radius`` + robot radius + person radius.
  A collision does not end the episode (reaching the goal may still be possible).

Both, and the social metrics (time to goal, SPL, minimum distance, time in intimate and personal
space, path irregularity, jerk, ...), are computed once, by n2n.sim.social_metrics, from the trace
``run_episode`` records at every step. A driver with a final approach (``NavigatorDriver.capture_m``)
records where its capture took over (``EpisodeResult.capture``); ``run_closed_loop`` adds each
episode's outcome with the capture off (``without_capture``).
"""
from __future__ import annotations

import dataclasses
from collections import deque

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from n2n.analysis.closed_loop_study import BY_COLUMN, Study, build_study, cell_interval, study_json
from n2n.analysis.intervals import Interval
from n2n.config.context import context_of
from n2n.sim.camera import CameraModel
from n2n.sim.expert import expert_action
from n2n.sim.labels import expert_future
from n2n.sim.scenarios import make_episode
from n2n.sim.social_metrics import EpisodeTrace, definitions, evaluate
from n2n.sim.world import DT, SCENARIOS, STEPS_PER_FRAME, Episode
from n2n.sim.geometry import point_on_polyline, point_segment_gap, to_robot_frame, to_world_frame
from n2n.deploy.gif import draw_frame, write_gif
from n2n.deploy.navigator import Navigator
from n2n.deploy.pure_pursuit import PurePursuit, PurePursuitParams
from n2n.errors import UserError, did_you_mean
from n2n.progress import NO_BAR, Bar

# The generator (n2n.sim.synth.episode_seed) hashes (dataset seed, scenario, index) into simulator
# seeds >= synth.TRAIN_SEED_MIN (2**24); evaluation uses small seeds from here on, so no training
# layout is ever an evaluation episode.
EVAL_SEED_OFFSET = 10_000
MAX_EPISODES = 1000
PAPER_SCENARIOS = ("intersection", "frontal_approach", "human_following", "narrow_passageway")
TITLES = {"crowd": "Crowd", "frontal_approach": "Frontal Approach", "human_following": "Human Following",
          "narrow_passageway": "Narrow Passageway", "intersection": "Intersection", "all": "All"}


def episode_seed(seed: int, episode: int) -> int:
    """The simulator seed of evaluation episode `episode` (0-based) under `seed`."""
    from n2n.sim.synth import TRAIN_SEED_MIN

    if not 0 <= episode < MAX_EPISODES:
        raise UserError(f"--episodes: at most {MAX_EPISODES} episodes per scenario")
    s = EVAL_SEED_OFFSET + MAX_EPISODES * int(seed) + int(episode)
    if int(seed) < 0 or s >= TRAIN_SEED_MIN:
        limit = (TRAIN_SEED_MIN - EVAL_SEED_OFFSET) // MAX_EPISODES
        raise UserError(f"--seed {seed}: must lie in [0, {limit}) so evaluation seeds stay below the "
                        f"generator's training seeds ({TRAIN_SEED_MIN})")
    return s


# ----------------------------------------------------------------------------- policies

class Driver(Protocol):
    name: str

    def reset(self, ep: Episode) -> None: ...

    def act(self, ep: Episode) -> tuple[float, float]: ...


class ExpertDriver:
    """The simulator's socially aware planner, every step."""

    name = "expert"

    def __init__(self) -> None:
        self.step_ms: list[float] = []

    def reset(self, ep: Episode) -> None:
        self.step_ms = []

    def act(self, ep: Episode) -> tuple[float, float]:
        t0 = time.perf_counter()
        out = expert_action(ep)
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        return out


@dataclass(frozen=True)
class LoopParams:
    subgoal_m: float | None = None  # goal fed to the model: this far ahead along the route; None: as in training
    subgoal_steps: float | None = None  # (set from the run) training's mean goal offset in steps
    tracker: PurePursuitParams = field(default_factory=PurePursuitParams)
    # final approach: within this many metres of the final goal the tracker drives straight to it;
    # None: the nearest goal training ever gave (closer goals are out of the policy's training
    # distribution); 0: the policy drives all the way
    capture_m: float | None = None


class NavigatorDriver:
    """A Navigator replanning every frame period; Pure Pursuit tracks at every simulator step.

    The goal given to the model is a sub-goal ahead of the robot's progress along the scenario's
    reference route (what a global planner provides), clipped at the final goal. By default it
    lies as far ahead as training's goals did on average (``goal_distance``): the mean goal offset
    of the run's ``data.goal`` protocol times the training data's metres per step, so the closed
    loop asks the question the policy was trained on. A policy that reads a goal image gets the
    view rendered at the sub-goal, facing along the route.
    """

    def __init__(self, navigator: Navigator, camera: CameraModel, name: str = "navigator",
                 params: LoopParams | None = None):
        self.nav, self.camera, self.name = navigator, camera, name
        self.params = params or LoopParams()
        self.subgoal_m = self.params.subgoal_m or goal_distance(navigator.cfg, navigator.data_info)
        capture = self.params.capture_m
        self.capture_m = nearest_goal_distance(navigator.cfg, navigator.data_info) if capture is None else capture
        if self.capture_m < 0:
            raise UserError(f"--capture must be >= 0 m, got {self.capture_m}")
        self.wants_goal_image = "goal_image" in navigator.net.needs
        # the robot at the window's frames: as many past positions as training's samples carried
        # (data.context), which may exceed the frames the network reads (a constant-velocity policy reads none)
        self.horizon = context_of(navigator.cfg)   # n: the waypoints a plan holds
        past = max(int(navigator.context), self.horizon)
        self.poses: deque[np.ndarray] = deque(maxlen=past + 1)
        period = navigator.spec.frame_period_s
        # the waypoints are one training frame period apart (2 Hz unless the data's stride says otherwise)
        self.tracker = PurePursuit(dataclasses.replace(self.params.tracker, waypoint_dt=period))
        self.replan_every = max(1, int(round(period / DT)))
        self.capture_event: dict[str, float] | None = None   # where the final approach took over
        self.capture_steps = 0
        self.waypoints: np.ndarray | None = None     # robot frame at the planning pose
        self.frame: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self._pose0 = np.zeros(3)
        self._t0 = 0.0
        self.step_ms: list[float] = []

    def reset(self, ep: Episode) -> None:
        self.nav.reset()
        self.poses.clear()
        self.waypoints, self.frame, self.goal, self.step_ms = None, None, None, []
        self.capture_event, self.capture_steps = None, 0

    def subgoal_pose(self, ep: Episode) -> np.ndarray:
        """(x, y, yaw) of the sub-goal in the world: on the route, facing along it.

        Near the end the sub-goal runs on past the final goal along the route's last heading (a
        carrot beyond the goal), so the policy is never asked about a goal closer than any it was
        trained on; the episode succeeds when the robot comes within tolerance of the real goal.
        Clipping it at the goal made policies (and the oracle) slow to a stop just short of it.
        """
        s = ep.route_progress + self.subgoal_m
        end = ep.route_length
        target = point_on_polyline(ep.scene.route, ep.route_cum, min(s, end))
        ahead = point_on_polyline(ep.scene.route, ep.route_cum, min(s, end) + 0.5) - point_on_polyline(
            ep.scene.route, ep.route_cum, min(s, end) - 0.5)
        if s > end:
            last = ep.scene.route[-1] - ep.scene.route[-2]
            last = last / max(float(np.linalg.norm(last)), 1e-9)
            target = np.asarray(ep.goal, dtype=float) + (s - end) * last
            ahead = last
        return np.array([target[0], target[1], float(np.arctan2(ahead[1], ahead[0]))])

    def subgoal(self, ep: Episode) -> np.ndarray:
        return to_robot_frame(self.subgoal_pose(ep)[:2], ep.robot.pose)

    def act(self, ep: Episode) -> tuple[float, float]:
        if self.capture_m > 0 and ep.distance_to_goal() < self.capture_m:
            return self.final_approach(ep)
        if self.replans(ep):
            seen = self.observe(ep)
            t0 = time.perf_counter()
            waypoints = self.plan(ep, *seen)
            self.step_ms.append((time.perf_counter() - t0) * 1e3)
            self.set_plan(ep, waypoints)
        return self.track(ep)

    # act's parts, for a loop that plans many episodes' states in one batch (n2n.deploy.dagger_rollout)
    def replans(self, ep: Episode) -> bool:
        """This step makes a new plan (the frame period has come round, or there is none yet)."""
        return self.waypoints is None or ep.steps % self.replan_every == 0

    def observe(self, ep: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """What the policy is given now: the frame, the sub-goal (robot frame), the view at the
        sub-goal (for policies that read one) and the past positions (odometry)."""
        self.frame = ep.render(self.camera)
        sub = self.subgoal_pose(ep)
        self.goal = to_robot_frame(sub[:2], ep.robot.pose)
        goal_image = ep.render(self.camera, sub) if self.wants_goal_image else None
        return self.frame, self.goal, goal_image, self.past_positions(ep)

    def set_plan(self, ep: Episode, waypoints: np.ndarray) -> None:
        """Take ``waypoints`` (robot frame now) as the plan Pure Pursuit tracks until the next."""
        self.waypoints = waypoints
        self._pose0, self._t0 = ep.robot.pose.copy(), ep.time

    def track(self, ep: Episode) -> tuple[float, float]:
        """Pure Pursuit's command for the current plan, from where the robot is now."""
        pose = ep.robot.pose
        # the plan was made in the frame of pose0; the robot has moved since
        current = to_robot_frame(to_world_frame(self.waypoints, self._pose0), pose)
        origin = to_robot_frame(self._pose0[:2], pose)
        return self.tracker(current, speed=ep.robot.v, elapsed=ep.time - self._t0, origin=origin)

    def final_approach(self, ep: Episode) -> tuple[float, float]:
        """The last metres, as a navigation stack's goal capture drives them: Pure Pursuit along the
        straight line to the final goal, its n points one frame period apart, so the robot slows as
        the goal nears. The policy is trained on goals no closer than ``capture_m``; asked about a
        nearer one it would be outside its training distribution."""
        if self.capture_event is None:   # the first step the capture drives: recorded in the episode's result
            self.capture_event = {"step": int(ep.steps), "time": float(ep.time), "x": float(ep.robot.x),
                                  "y": float(ep.robot.y), "distance_to_goal": float(ep.distance_to_goal())}
        self.capture_steps += 1
        goal = to_robot_frame(np.asarray(ep.goal, dtype=float), ep.robot.pose)
        n = self.horizon
        line = goal[None, :] * (np.arange(1, n + 1, dtype=float)[:, None] / n)
        self.waypoints, self._pose0, self._t0 = line, ep.robot.pose.copy(), ep.time
        return self.tracker(line, speed=ep.robot.v)

    def plan(self, ep: Episode, frame: np.ndarray, goal: np.ndarray, goal_image: np.ndarray | None,
             past: np.ndarray) -> np.ndarray:
        """The n waypoints (robot frame now) the policy predicts from what its camera and odometry give."""
        return self.nav.step(frame, goal, goal_image=goal_image, past_waypoints=past)

    def past_positions(self, ep: Episode) -> np.ndarray:
        """The robot's positions at the window's n past frames, oldest first, in its frame now
        (odometry); before the window fills, the first pose repeats, as the first frame does."""
        if not self.poses:
            self.poses.extend([ep.robot.pose.copy()] * self.poses.maxlen)
        else:
            self.poses.append(ep.robot.pose.copy())
        past = np.array([p[:2] for p in list(self.poses)[:-1]])
        return to_robot_frame(past, ep.robot.pose)

    def waypoints_now(self, ep: Episode) -> np.ndarray | None:
        if self.waypoints is None:
            return None
        return to_robot_frame(to_world_frame(self.waypoints, self._pose0), ep.robot.pose)


class OracleDriver(NavigatorDriver):
    """The loop's own check: at each plan, the waypoints the expert *will* drive over the next n
    frame periods (rolled out on a copy of the episode), in place of a network's prediction.

    Everything else is the learned policies' path, inherited unchanged: the same sub-goal
    schedule, frame rendering, plan rate, frame transforms and Pure Pursuit. If the oracle does not
    reach the expert's success, the loop (not the policy) loses episodes.
    """

    def __init__(self, navigator: Navigator, camera: CameraModel, name: str = "oracle",
                 params: LoopParams | None = None):
        super().__init__(navigator, camera, name, params)

    def plan(self, ep: Episode, frame: np.ndarray, goal: np.ndarray, goal_image: np.ndarray | None,
             past: np.ndarray) -> np.ndarray:
        return to_robot_frame(expert_future(ep, self.horizon, self.replan_every).positions, ep.robot.pose)


def _goal_offsets(cfg: dict[str, Any], data_info: dict[str, Any] | None) -> tuple[int, int, float]:
    """The run's ``data.goal`` protocol as (nearest, farthest) goal offsets in steps (beyond: n+1 ..
    goal_max_offset; horizon: n; random: 1 .. max) and the training data's metres per step
    (spacing x stride; 0.5 m, a 1 m/s walk at 2 Hz, when unrecorded)."""
    from n2n.data.windows import default_goal_max_offset

    data = cfg.get("data") or {}
    info = data_info or {}
    n = context_of(cfg)
    mode = data.get("goal", "beyond")
    top = int(data.get("goal_max_offset") or default_goal_max_offset(mode, n))
    low, high = {"horizon": (n, n), "random": (1, top)}.get(mode, (n + 1, top))
    spacing = info.get("metric_waypoint_spacing") or data.get("metric_waypoint_spacing")
    stride = int(info.get("stride") or data.get("stride") or 1)
    return low, high, float(spacing) * stride if spacing else 0.5


def goal_distance(cfg: dict[str, Any], data_info: dict[str, Any] | None = None) -> float:
    """Metres ahead that training's goals lay on average: the mean goal offset times the metres per step."""
    low, high, per_step = _goal_offsets(cfg, data_info)
    return float((low + high) / 2 * per_step)


def nearest_goal_distance(cfg: dict[str, Any], data_info: dict[str, Any] | None = None) -> float:
    """Metres ahead of the nearest goal training gave: the smallest goal offset times the metres per step."""
    low, _, per_step = _goal_offsets(cfg, data_info)
    return float(low * per_step)


# ----------------------------------------------------------------------------- results

#: why an episode failed, in order of precedence: it hit a wall or strayed over ROUTE_TOLERANCE
#: from the route (left_route), a person had to yield or was touched (collision), it ran out of
#: time while still moving (timeout) or having barely moved in its last STUCK_WINDOW_S (stuck)
FAILURES = ("left_route", "collision", "stuck", "timeout")
ROUTE_TOLERANCE = 1.5   # m
STUCK_WINDOW_S, STUCK_DISTANCE = 10.0, 0.5   # s, m


def route_deviation(trajectory: np.ndarray, route: np.ndarray) -> float:
    """The largest distance (m) from a robot position to the route polyline."""
    if len(route) < 2:
        return float(np.linalg.norm(trajectory[:, :2] - route[0], axis=1).max())
    segments = np.concatenate([route[:-1], route[1:]], axis=1)
    return float(point_segment_gap(trajectory[:, :2], segments).min(axis=1).max())


def classify_failure(success: bool, wall: bool, deviation: float, collision: bool, trajectory: np.ndarray) -> str | None:
    if success:
        return None
    if wall or deviation > ROUTE_TOLERANCE:
        return "left_route"
    if collision:
        return "collision"
    window = max(1, int(round(STUCK_WINDOW_S / DT)))
    recent = trajectory[-window - 1:, :2]
    moved = float(np.linalg.norm(np.diff(recent, axis=0), axis=1).sum()) if len(recent) > 1 else 0.0
    return "stuck" if moved < STUCK_DISTANCE else "timeout"


@dataclass
class EpisodeResult:
    policy: str
    scenario: str
    seed: int
    success: bool
    collision: bool
    contact: bool             # a gap to a person <= radius (surface to surface)
    forced_yields: int        # people who had to yield (simulator)
    wall_contact: bool        # the episode ended against a wall
    min_clearance: float      # m, smallest robot-person gap seen
    time: float               # s simulated
    time_limit: float
    path_length: float        # m driven
    policy_ms: float          # median wall-clock ms of one policy call (Navigator.step / expert)
    trajectory: np.ndarray    # (steps+1, 3) robot poses x, y, yaw (world frame)
    video: str | None = None
    route_deviation: float = 0.0   # m, the farthest the robot got from the reference route
    failure: str | None = None     # a failed episode's class (FAILURES); None on success
    variant: str | None = None     # the study's row (a run's variant); None: the policy's name
    train_seed: str = "0"          # the training seed of the run that drove it
    run: str | None = None         # the run's folder name
    capture_m: float = 0.0         # the final approach's distance (0: none; the policy drove to the end)
    capture: dict[str, float] | None = None   # where the capture took over: step, time, x, y, distance_to_goal
    capture_steps: int = 0         # steps the capture drove
    # under the policy, the robot came within capture_m of the goal (None without a capture)
    reached_capture_zone: bool | None = None
    # the same episode with the capture off: {"success", "failure", "time", "source"}; source "shared
    # prefix" (forked where the capture took over), "rerun" (driven whole again: with a video or a
    # recording) or "identical" (the capture never took over: the same episode either way)
    without_capture: dict[str, Any] | None = None
    metrics: dict[str, float] = field(default_factory=dict)   # n2n.sim.social_metrics, by name

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("trajectory")
        d["variant"] = self.variant or self.policy
        d["min_clearance"] = None if math.isinf(self.min_clearance) else self.min_clearance
        d["metrics"] = {k: (None if not math.isfinite(v) else v) for k, v in self.metrics.items()}
        return d


@dataclass
class ClosedLoopResults:
    episodes: list[EpisodeResult]

    def __add__(self, other: ClosedLoopResults) -> ClosedLoopResults:
        return ClosedLoopResults(self.episodes + other.episodes)

    @property
    def policies(self) -> list[str]:
        return list(dict.fromkeys(e.policy for e in self.episodes))

    @property
    def variants(self) -> list[str]:
        return list(dict.fromkeys(e.variant or e.policy for e in self.episodes))

    @property
    def scenarios(self) -> list[str]:
        """In the paper's column order, then the crowd scenario."""
        seen = {e.scenario for e in self.episodes}
        return [s for s in dict.fromkeys((*PAPER_SCENARIOS, *SCENARIOS)) if s in seen]

    def counts(self, policy: str, scenario: str) -> dict[str, float]:
        """collision / success / trials for one cell; scenario 'all' averages the scenarios per
        trial count, as the paper's 'All' column does (3.25/10)."""
        if scenario == "all":
            cells = [self.counts(policy, s) for s in self.scenarios]
            cells = [c for c in cells if c["trials"]]
            if not cells:
                return {"collision": 0.0, "success": 0.0, "trials": 0}
            n = max(c["trials"] for c in cells)
            return {"collision": float(np.mean([c["collision"] / c["trials"] for c in cells]) * n),
                    "success": float(np.mean([c["success"] / c["trials"] for c in cells]) * n), "trials": n}
        eps = [e for e in self.episodes if e.policy == policy and e.scenario == scenario]
        return {"collision": float(sum(e.collision for e in eps)), "success": float(sum(e.success for e in eps)),
                "trials": len(eps)}

    def table(self) -> dict[str, dict[str, dict[str, float]]]:
        return {p: {s: self.counts(p, s) for s in [*self.scenarios, "all"]} for p in self.policies}

    def records(self) -> list[dict[str, Any]]:
        return [e.to_json() for e in self.episodes]

    def study(self) -> Study:
        """Each variant over its training seeds and the shared episodes (n2n.analysis.closed_loop_study)."""
        return build_study(self.records())

    def pooled(self, policy: str) -> dict[str, Any]:
        """Every scenario's episodes of one policy (row) together: counts, 95% intervals over its
        seeds and episodes (``proportion_interval``; Wilson for one seed), failure classes, and the
        final approach: its distance, success without it, and how often the policy reached its zone."""
        eps = [e for e in self.episodes if e.policy == policy]
        n = len(eps)
        mine = [e.to_json() | {"variant": policy} for e in eps]
        ci = lambda col: _pair(cell_interval(mine, BY_COLUMN[col]))  # noqa: E731
        without = [e.without_capture for e in eps if e.without_capture is not None]
        zone = [e.reached_capture_zone for e in eps if e.reached_capture_zone is not None]
        return {"trials": n, "success": sum(e.success for e in eps), "collision": sum(e.collision for e in eps),
                "success_ci95": ci("success"), "collision_ci95": ci("collision"),
                "capture_m": sorted({e.capture_m for e in eps}),
                "success_without_capture": sum(bool(w["success"]) for w in without) if len(without) == n else None,
                "success_without_capture_ci95": ci("success_without_capture") if len(without) == n else None,
                "reached_capture_zone": sum(zone) if len(zone) == n else None,
                "captured": sum(e.capture is not None for e in eps),
                "failures": {f: sum(e.failure == f for e in eps) for f in FAILURES}}

    def to_json(self) -> dict[str, Any]:
        """The Table 2 counts, the pooled rows, the study (intervals over seeds and episodes), the
        metric definitions, and every episode."""
        return {"table": self.table(), "pooled": {p: self.pooled(p) for p in self.policies},
                "capture_m": {p: sorted({e.capture_m for e in self.episodes if e.policy == p}) for p in self.policies},
                "metrics": definitions(), "study": study_json(self.study()),
                "episodes": self.records()}

    def format_summary(self) -> str:
        """Per policy over all scenarios: success with and without the final approach, collisions
        (95% intervals: Wilson for one seed), the capture distance, and why failed episodes failed."""
        head = ["Method", "capture (m)", "↑Success [95%]", "↑Success w/o capture [95%]", "↑Reached capture zone",
                "↓Collision [95%]", *(f"fail: {f}" for f in FAILURES)]
        rows = []
        for p in self.policies:
            c = self.pooled(p)
            n = c["trials"]
            rows.append([p, ", ".join(f"{m:g}" for m in c["capture_m"]), _interval_text(c["success"], n, c["success_ci95"]),
                         _interval_text(c["success_without_capture"], n, c["success_without_capture_ci95"]),
                         "-" if c["reached_capture_zone"] is None else f"{c['reached_capture_zone']}/{n}",
                         _interval_text(c["collision"], n, c["collision_ci95"]),
                         *(str(c["failures"][f]) for f in FAILURES)])
        return _markdown(head, rows)

    def format_table(self) -> str:
        """Markdown in the layout of the paper's Table 2: per scenario and All, collisions and
        successes per N trials, one row per policy, and the capture distance it ran with."""
        cols = [*self.scenarios, "all"]
        head = ["Method", "capture (m)"] + [f"{TITLES.get(s, s)} {k}" for s in cols for k in ("↓Collision", "↑Success")]
        rows = []
        for p in self.policies:
            cells = [p, ", ".join(f"{m:g}" for m in sorted({e.capture_m for e in self.episodes if e.policy == p}))]
            for s in cols:
                c = self.counts(p, s)
                cells += [_frac(c["collision"], c["trials"]), _frac(c["success"], c["trials"])]
            rows.append(cells)
        return _markdown(head, rows)


def _markdown(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    line = lambda r: "| " + " | ".join(v.ljust(w) for v, w in zip(r, widths)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)])


def _pair(iv: Interval | None) -> tuple[float, float] | None:
    return None if iv is None or iv.low is None or iv.high is None else (float(iv.low), float(iv.high))


def _interval_text(k: float | None, n: int, ci: tuple[float, float] | None) -> str:
    if k is None or n == 0:
        return "-"
    return f"{int(k)}/{n}" + ("" if ci is None else f" [{ci[0]:.2f}, {ci[1]:.2f}]")


def _frac(k: float, n: int) -> str:
    return f"{k:g}/{n}" if float(k).is_integer() else f"{k:.2f}/{n}"


# ----------------------------------------------------------------------------- the loop

def camera_for(navigator: Navigator | None, cfg: dict[str, Any] | None = None) -> CameraModel:
    """The camera of the training data: the dataset's recorded intrinsics when its dataset.yaml
    can be found, else the simulator's default camera at the training image size."""
    size = navigator.spec.image_size if navigator is not None else None
    size = size or (72, 96)
    meta = dict(navigator.data_info) if navigator is not None and navigator.data_info.get("camera") else {}
    if not meta and cfg is not None:  # older checkpoints: look for the dataset on this machine
        meta = _dataset_meta(cfg)
    cam = meta.get("camera") if isinstance(meta, dict) else None
    if isinstance(cam, dict) and {"fx", "fy", "cx", "cy", "height_m", "pitch_rad"} <= set(cam):
        stored = meta.get("image_size") or size
        if tuple(stored) == tuple(size):
            return CameraModel.from_dict(cam, tuple(size))
    return CameraModel.default(tuple(size))


def _dataset_meta(cfg: dict[str, Any]) -> dict[str, Any]:
    """dataset.yaml of the run's training data, if it is on this machine ({} otherwise)."""
    try:
        from n2n import registry
        from n2n.ingest import gnm

        data = dict(cfg.get("data") or {})
        ds = registry.build_slot("dataset", data)
        root = ds.target() if hasattr(ds, "target") else Path(str(data.get("root") or ""))
        return gnm.read_meta(root) if (Path(root) / gnm.META).is_file() else {}
    except Exception:  # best effort: the default camera is what the generator uses
        return {}


def _people(ep: Episode) -> np.ndarray:
    """(P, 2) every person's centre now; NaN for those not (or no longer) in the scene."""
    pos = np.array(ep.crowd.pos, dtype=float, copy=True).reshape(-1, 2)
    pos[~ep.crowd.active] = np.nan
    return pos


@dataclass
class _Rollout:
    """An episode being driven, and what it has recorded so far (copied whole to fork it)."""

    ep: Episode
    poses: list[np.ndarray]
    people: list[np.ndarray]
    wall: bool = False
    frames: list[np.ndarray] = field(default_factory=list)


def _begin(driver: Driver, scenario: str, seed: int, max_time: float | None) -> _Rollout:
    ep = make_episode(scenario, seed, max_time=max_time)
    driver.reset(ep)
    return _Rollout(ep, [ep.robot.pose], [_people(ep)])


def _drive(r: _Rollout, driver: Driver, *, radius: float = 0.0, video: str | Path | None = None,
           cam: CameraModel | None = None, recorder: Any = None,
           until: Callable[[Episode], bool] | None = None) -> bool:
    """Step ``r`` until the episode ends (time, goal, a wall), or until ``until(ep)`` holds before a
    step: then True, the rollout as it stands (nothing acted on that step yet)."""
    ep = r.ep
    while not ep.done:
        if until is not None and until(ep):
            return True
        v, w = driver.act(ep)
        if video is not None and ep.steps % STEPS_PER_FRAME == 0:
            r.frames.append(_video_frame(ep, driver, cam, ep.min_clearance_seen <= radius))
        if recorder is not None:
            recorder.step(ep, driver, v, w)
        ep.step(v, w)
        r.poses.append(ep.robot.pose)
        r.people.append(_people(ep))
        if ep.wall_clearance() < 0.0:
            r.wall = True
            break
    return False


def _finish(r: _Rollout, driver: Driver, scenario: str, seed: int, *, radius: float = 0.0,
            video: str | Path | None = None, cam: CameraModel | None = None, recorder: Any = None) -> EpisodeResult:
    ep, wall = r.ep, r.wall
    if video is not None:
        r.frames.append(_video_frame(ep, driver, cam, ep.min_clearance_seen <= radius))
        write_gif(video, r.frames)
    if recorder is not None:
        recorder.finish(ep)
    traj = np.array(r.poses)
    trace = EpisodeTrace(dt=DT, poses=traj, people=np.stack(r.people),
                         people_radius=np.asarray(ep.crowd.radius, dtype=float), robot_radius=float(ep.robot.radius),
                         goal=np.asarray(ep.goal, dtype=float), route=np.asarray(ep.scene.route, dtype=float),
                         route_progress=float(ep.route_progress), reached_goal=bool(ep.reached_goal),
                         wall_contact=wall, forced_yields=int(ep.forced_yields), contact_radius=float(radius))
    metrics = evaluate(trace)
    success, collision = bool(metrics["success"]), bool(metrics["collision"])
    deviation = route_deviation(traj, np.asarray(ep.scene.route, dtype=float))
    capture_m = float(getattr(driver, "capture_m", 0.0) or 0.0)
    event = getattr(driver, "capture_event", None)
    min_gap = float(trace.gaps.min())
    return EpisodeResult(
        policy=driver.name, scenario=scenario, seed=int(seed),
        success=success, collision=collision,
        route_deviation=deviation, failure=classify_failure(success, wall, deviation, collision, traj),
        contact=bool(metrics["contact"]), forced_yields=int(ep.forced_yields), wall_contact=wall,
        min_clearance=min_gap, time=float(ep.time), time_limit=float(ep.scene.max_time),
        path_length=float(metrics["path_length"]),
        policy_ms=float(np.median(driver.step_ms)) if getattr(driver, "step_ms", None) else 0.0,
        trajectory=traj, video=str(video) if video is not None else None,
        capture_m=capture_m, capture=dict(event) if event else None,
        capture_steps=int(getattr(driver, "capture_steps", 0)),
        reached_capture_zone=(event is not None) if capture_m > 0 else None, metrics=metrics)


def run_episode(driver: Driver, scenario: str, seed: int, *, radius: float = 0.0,
                max_time: float | None = None, video: str | Path | None = None,
                camera: CameraModel | None = None, recorder: Any = None) -> EpisodeResult:
    """One episode of `scenario` from simulator seed `seed`, driven by `driver`: its outcome, the
    social metrics of its trace (n2n.sim.social_metrics) and where a final approach took over.
    `recorder` (n2n.deploy.mcap_recording.EpisodeRecorder) sees every step: ``step(ep, driver, v, w)``,
    ``finish(ep)``."""
    cam = camera or getattr(driver, "camera", None) or CameraModel.default()
    r = _begin(driver, scenario, seed, max_time)
    _drive(r, driver, radius=radius, video=video, cam=cam, recorder=recorder)
    return _finish(r, driver, scenario, seed, radius=radius, video=video, cam=cam, recorder=recorder)


def run_episode_pair(driver: NavigatorDriver, free: NavigatorDriver, scenario: str, seed: int, *,
                     radius: float = 0.0, max_time: float | None = None) -> EpisodeResult:
    """The episode with ``driver``'s final approach, and (as ``without_capture``) with it off, each
    exactly what ``run_episode`` gives, sharing their common prefix: ``free`` (the same loop with
    ``capture_m = 0``) drives until the robot first comes within ``driver.capture_m`` of the goal;
    there the rollout and the driver (its Navigator's frame buffer included) are copied, the copy
    finishes with the capture on, ``free`` without it. Where the robot never comes that close, the
    two are the same episode."""
    import copy

    r = _begin(free, scenario, seed, max_time)
    zone = driver.capture_m
    entered = _drive(r, free, radius=radius, until=lambda ep: ep.distance_to_goal() < zone)
    if not entered:
        res = _finish(r, free, scenario, seed, radius=radius)
        res.capture_m, res.reached_capture_zone = zone, False
        res.without_capture = _outcome(res, "identical")
        return res
    on_r, on = copy.deepcopy((r, free))
    on.capture_m = zone
    _drive(r, free, radius=radius)
    off = _finish(r, free, scenario, seed, radius=radius)
    _drive(on_r, on, radius=radius)
    res = _finish(on_r, on, scenario, seed, radius=radius)
    res.without_capture = _outcome(off, "shared prefix")
    return res


def without_capture_driver(driver: Driver) -> NavigatorDriver | None:
    """The same policy and loop with the final approach off (``capture_m = 0``); None for a driver
    without one (the expert plans to the goal itself)."""
    if not isinstance(driver, NavigatorDriver) or driver.capture_m <= 0:
        return None
    params = dataclasses.replace(driver.params, capture_m=0.0)
    return type(driver)(driver.nav, driver.camera, driver.name, params)


def _outcome(res: EpisodeResult, source: str) -> dict[str, Any]:
    return {"success": res.success, "failure": res.failure, "time": res.time, "source": source}


def check_scenarios(scenarios: Sequence[str] | str | None) -> list[str]:
    if scenarios is None or scenarios == "all":
        return list(SCENARIOS)
    names = [s.strip() for s in scenarios.split(",")] if isinstance(scenarios, str) else list(scenarios)
    for s in names:
        if s not in SCENARIOS:
            raise UserError(f"--scenario {s!r}: {did_you_mean(s, SCENARIOS)} (or 'all')")
    return list(dict.fromkeys(names))


def run_closed_loop(policy: Navigator | ExpertDriver | NavigatorDriver | str, scenarios: Sequence[str] | str | None = None,
                    episodes: int = 10, seed: int = 0, *, radius: float = 0.0, max_time: float | None = None,
                    video_dir: str | Path | None = None, name: str | None = None,
                    camera: CameraModel | None = None, params: LoopParams | None = None,
                    progress: bool = False, bar: Bar = NO_BAR, variant: str | None = None,
                    train_seed: str | int = 0, run: str | None = None,
                    without_capture: bool = True, record_dir: str | Path | None = None) -> ClosedLoopResults:
    """Run `episodes` episodes per scenario. `policy`: a Navigator (wrapped with Pure Pursuit at
    its training frame rate), a ready driver, or "expert". `progress`: a line per episode; `bar`
    advances by one per episode. `variant`, `train_seed`, `run`: the study's row, the run's
    training seed and folder name, recorded with every episode. `record_dir`: an MCAP recording
    per episode (n2n.deploy.mcap_recording), named as the videos (by `run`, else the policy's name).

    With a final approach (``capture_m > 0``) every episode also gets its outcome with the capture
    off (``without_capture``), exactly (the two loops act identically until the first capture step,
    and the policies are deterministic): ``run_episode_pair`` forks the capture off the capture-off
    episode at that step; with a video or a recording the episode is driven whole twice instead.
    ``without_capture=False`` skips the reruns (``without_capture`` stays None)."""
    names = check_scenarios(scenarios)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise UserError(f"--episodes must be an int >= 1, got {episodes!r}")
    if radius < 0:
        raise UserError(f"--radius must be >= 0 m, got {radius}")
    if isinstance(policy, str):
        if policy != "expert":
            raise UserError(f"policy {policy!r}: give a Navigator or 'expert'")
        policy = ExpertDriver()
    if isinstance(policy, Navigator):
        policy = NavigatorDriver(policy, camera or camera_for(policy, policy.cfg), name or "navigator", params)
    elif name is not None:
        policy.name = name
    out: list[EpisodeResult] = []
    free = without_capture_driver(policy) if without_capture else None
    label = run or policy.name   # files per run: a variant's seeds drive the same episodes
    bar.describe(f"sim {policy.name}")
    for scenario in names:
        for i in range(episodes):
            s = episode_seed(seed, i)
            video = None
            if video_dir is not None:
                video = Path(video_dir) / f"{_slug(label)}_{scenario}_{s}.gif"
            recorder = None
            if record_dir is not None:
                from n2n.deploy.mcap_recording import EpisodeRecorder

                recorder = EpisodeRecorder(Path(record_dir) / f"{_slug(label)}_{scenario}_{s}",
                                           camera or getattr(policy, "camera", None) or CameraModel.default())
            if free is not None and video is None and recorder is None:   # both outcomes, one prefix
                res = run_episode_pair(policy, free, scenario, s, radius=radius, max_time=max_time)
            else:
                res = run_episode(policy, scenario, s, radius=radius, max_time=max_time, video=video, camera=camera,
                                  recorder=recorder)
                if res.capture is not None and free is not None:   # the rerun is neither filmed nor recorded
                    res.without_capture = _outcome(run_episode(free, scenario, s, radius=radius, max_time=max_time,
                                                               camera=camera), "rerun")
                elif res.capture is None:
                    res.without_capture = _outcome(res, "identical")
            res.variant, res.train_seed, res.run = variant or policy.name, str(train_seed), run
            out.append(res)
            bar.advance()
            if progress:
                took = "" if res.capture is None else f", capture at {res.capture['distance_to_goal']:.2f} m"
                alone = "" if free is None or res.without_capture is None else \
                    f", without capture {'success' if res.without_capture['success'] else 'fail'}"
                print(f"  {policy.name} {scenario} seed {s}: {'success' if res.success else 'fail'}"
                      f"{', collision' if res.collision else ''} ({res.time:.1f} s{took}{alone})", flush=True)
    return ClosedLoopResults(out)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text).strip("_.") or "policy"


# ----------------------------------------------------------------------------- video

def _video_frame(ep: Episode, driver: Driver, cam: CameraModel, contact: bool) -> np.ndarray:
    frame = getattr(driver, "frame", None)
    if frame is None or not isinstance(driver, NavigatorDriver) or ep.steps % driver.replan_every:
        frame = ep.render(cam)
    wps = driver.waypoints_now(ep) if isinstance(driver, NavigatorDriver) else None
    return draw_frame(ep, frame, wps, cam, contact)
