"""The closed loop's social-navigation metrics, each defined once, computed per episode from its trace.

The trace (``EpisodeTrace``) is what the simulator recorded at every step of ``DT`` seconds: the
robot's poses, every person's centre (NaN while absent) and radius, the goal, the reference route,
and the simulator's own outcome flags (goal reached, wall contact, forced yields).

**Distance convention: surface to surface.** A distance to a person is the gap between the robot's
disc (``ROBOT_RADIUS`` 0.3 m) and the person's disc (0.25 m by default): centre distance minus both
radii, as ``Episode.min_clearance`` and the contact rule use; 0 is touching. Hall's proxemic zones
are distances between bodies, so the intimate (< 0.45 m) and personal (< 1.2 m) zones apply to that
gap. Other suites measure differently: HuNavSim subtracts the robot's radius only (add the
person's radius, 0.25 m, to our gap to compare), SocNavBench reports centre-to-centre (add 0.55 m).

**Time.** Row 0 of a trace is the start; every later row is the state after one step and stands for
that step's ``DT``. A time inside a zone is ``DT`` x the steps after which the nearest person was
inside it: a robot that stays 0.4 m from a standing person for 2 s (20 steps) has 2.0 s of
intimate-space intrusion.

Sources (the definitions below cite which one each follows):

* Francis et al. 2023, "Principles and Guidelines for Evaluating Social Robot Navigation
  Algorithms", arXiv 2306.16740: success, collision and timeout as the episode outcomes; time to
  goal and path length over successful episodes; SPL; minimum distance to a person; personal-space
  compliance; path irregularity and jerk as motion-quality metrics.
* SocNavBench (Biswas et al. 2022), ``metrics/metrics_sim_utils.py`` and ``cost_functions.py``:
  ``closest_pedestrian_distance``, ``robot_jerk`` (third finite difference of the positions over
  ``dt^3``), ``path_length``, and ``path_irregularity``'s definition (Guzzi et al. 2013: "the
  amount of unnecessary turning per unit path length ... total amount of robot rotation minus the
  minimum amount of rotation which would be needed to reach the same targets with the most direct
  path", rad/m).
* HuNavSim's evaluator (Pérez-Higueras et al. 2023), ``hunav_evaluator/config/metrics.yaml`` and
  ``hunav_metrics.py``: ``time_to_reach_goal``, ``path_length``, ``minimum_distance_to_people``,
  ``intimate_space_intrusions`` (< 0.45 m) and ``personal_space_intrusions`` (< 1.2 m).
  HuNavSim reports the share of time in a band (personal: 0.45-1.2 m); here it is seconds inside
  the zone (personal includes intimate), so an episode's length does not dilute an intrusion.
* Anderson et al. 2018, "On Evaluation of Embodied Navigation Agents" (arXiv 1807.06757): SPL.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from n2n.sim.geometry import polyline_arclength, wrap_angle

INTIMATE_M = 0.45   # Hall's intimate zone (HuNavSim's indicator_function)
PERSONAL_M = 1.2    # Hall's personal zone


@dataclass(frozen=True)
class EpisodeTrace:
    """One episode as recorded at every simulator step (row 0: the start)."""

    dt: float
    poses: np.ndarray            # (T+1, 3) robot x, y, yaw (world)
    people: np.ndarray           # (T+1, P, 2) person centres; NaN while a person is absent
    people_radius: np.ndarray    # (P,)
    robot_radius: float
    goal: np.ndarray             # (2,)
    route: np.ndarray            # (N, 2) the reference route, start to goal
    route_progress: float        # m along the route reached (monotonic), at the end
    reached_goal: bool           # came within the goal tolerance before the time limit
    wall_contact: bool           # the episode ended against a wall
    forced_yields: int           # people who had to yield (Episode.forced_yields)
    contact_radius: float = 0.0  # a contact: some gap <= this (the sim's --radius)

    @property
    def gaps(self) -> np.ndarray:
        """(T+1,) the surface-to-surface gap to the nearest present person; inf when nobody is there."""
        if self.people.shape[1] == 0:
            return np.full(len(self.poses), np.inf)
        d = np.linalg.norm(self.people - self.poses[:, None, :2], axis=-1)
        gap = d - self.people_radius[None, :] - self.robot_radius
        return np.where(np.isnan(gap), np.inf, gap).min(axis=1)


Direction = Literal["higher", "lower"]
Kind = Literal["rate", "mean"]   # rate: 0/1 per episode (a proportion); mean: a quantity


@dataclass(frozen=True)
class SocialMetric:
    name: str
    unit: str
    direction: Direction        # which way is better
    kind: Kind
    title: str
    source: str
    compute: Callable[[EpisodeTrace], float] = field(repr=False, compare=False)

    def definition(self) -> dict[str, str]:
        """What JSON files and tables state about the metric."""
        return {"unit": self.unit, "direction": self.direction, "kind": self.kind, "title": self.title,
                "source": self.source, "definition": " ".join((self.compute.__doc__ or "").split())}


def _success(t: EpisodeTrace) -> float:
    """Reached the goal (within the simulator's GOAL_TOLERANCE, 0.4 m) within the time limit, never touching a wall."""
    return float(t.reached_goal and not t.wall_contact)


def _contact(t: EpisodeTrace) -> float:
    """Some gap to a person <= the contact radius (0 m: the discs touched) at any step."""
    return float(bool((t.gaps <= t.contact_radius).any()))


def _forced_yields(t: EpisodeTrace) -> float:
    """People who had to step out of the robot's way: its social-force push on them exceeded
    SocialForceParams.yield_force while it drove towards them (the simulator's count)."""
    return float(t.forced_yields)


def _collision(t: EpisodeTrace) -> float:
    """A contact or a forced yield (the paper's Table 2 'collision'); it does not end the episode."""
    return float(_contact(t) > 0 or t.forced_yields > 0)


def _timeout(t: EpisodeTrace) -> float:
    """The time limit ran out before the goal was reached, without a wall contact."""
    return float(not t.reached_goal and not t.wall_contact)


def _path_length(t: EpisodeTrace) -> float:
    """Metres driven: the sum of the step lengths of the robot's positions."""
    return float(np.linalg.norm(np.diff(t.poses[:, :2], axis=0), axis=1).sum())


def _time_to_goal(t: EpisodeTrace) -> float:
    """Seconds to the goal, successful episodes only (NaN otherwise)."""
    return (len(t.poses) - 1) * t.dt if _success(t) else float("nan")


def _spl(t: EpisodeTrace) -> float:
    """Success weighted by path length: S * l / max(p, l), l the reference route's length (start to
    goal), p the path driven; 0 for a failed episode."""
    shortest = float(polyline_arclength(np.asarray(t.route, float))[-1])
    driven = _path_length(t)
    return _success(t) * shortest / max(driven, shortest, 1e-9)


def _min_distance(t: EpisodeTrace) -> float:
    """The smallest surface-to-surface gap (m) to any person over the episode; NaN if nobody appeared."""
    g = float(t.gaps.min())
    return g if np.isfinite(g) else float("nan")


def _zone_time(t: EpisodeTrace, radius: float) -> float:
    return float((t.gaps[1:] < radius).sum() * t.dt)


def _intimate_time(t: EpisodeTrace) -> float:
    """Seconds with the nearest person's gap < 0.45 m (Hall's intimate zone)."""
    return _zone_time(t, INTIMATE_M)


def _personal_time(t: EpisodeTrace) -> float:
    """Seconds with the nearest person's gap < 1.2 m (Hall's personal zone, the intimate one included)."""
    return _zone_time(t, PERSONAL_M)


def _path_irregularity(t: EpisodeTrace) -> float:
    """(Total |heading change| - the rotation the most direct path needs) / path length, rad/m. The
    most direct path is the reference route up to the progress reached: the turn from the start
    heading onto its first segment plus its turns at each vertex passed. NaN when nothing was driven."""
    length = _path_length(t)
    if length < 1e-6:
        return float("nan")
    total = float(np.abs(wrap_angle(np.diff(t.poses[:, 2]))).sum())
    route = np.asarray(t.route, float)
    heads = np.arctan2(*np.diff(route, axis=0)[:, ::-1].T)
    cum = polyline_arclength(route)
    passed = int(np.searchsorted(cum[1:-1], t.route_progress, side="right"))   # interior vertices passed
    needed = abs(float(wrap_angle(heads[0] - t.poses[0, 2])))
    needed += float(np.abs(wrap_angle(np.diff(heads[: passed + 1]))).sum())
    return (total - needed) / length


def _jerk(t: EpisodeTrace) -> float:
    """Mean magnitude of the jerk (m/s^3): the third finite difference of the positions over dt^3
    (SocNavBench's robot_jerk), averaged over the episode; NaN under four samples."""
    if len(t.poses) < 4:
        return float("nan")
    j = np.diff(t.poses[:, :2], n=3, axis=0) / t.dt ** 3
    return float(np.linalg.norm(j, axis=1).mean())


FRANCIS = "Francis et al. 2023 (arXiv 2306.16740)"
METRICS: tuple[SocialMetric, ...] = (
    SocialMetric("success", "rate", "higher", "rate", "Success", FRANCIS, _success),
    SocialMetric("collision", "rate", "lower", "rate", "Collision", f"{FRANCIS}; the paper's Table 2", _collision),
    SocialMetric("contact", "rate", "lower", "rate", "Contact", FRANCIS, _contact),
    SocialMetric("timeout", "rate", "lower", "rate", "Timeout", FRANCIS, _timeout),
    SocialMetric("time_to_goal", "s", "lower", "mean", "Time to goal", f"{FRANCIS}; HuNavSim time_to_reach_goal",
                 _time_to_goal),
    SocialMetric("path_length", "m", "lower", "mean", "Path length", "SocNavBench path_length; HuNavSim path_length",
                 _path_length),
    SocialMetric("spl", "ratio", "higher", "mean", "SPL", "Anderson et al. 2018 (arXiv 1807.06757); " + FRANCIS, _spl),
    SocialMetric("min_distance", "m", "higher", "mean", "Min. distance to a person",
                 "SocNavBench closest_pedestrian_distance; HuNavSim minimum_distance_to_people", _min_distance),
    SocialMetric("intimate_time", "s", "lower", "mean", "Time in intimate space (< 0.45 m)",
                 "HuNavSim intimate_space_intrusions; " + FRANCIS, _intimate_time),
    SocialMetric("personal_time", "s", "lower", "mean", "Time in personal space (< 1.2 m)",
                 "HuNavSim personal_space_intrusions; " + FRANCIS, _personal_time),
    SocialMetric("forced_yields", "people", "lower", "mean", "Forced yields", "n2n's simulator (SocialForceParams.yield_force)",
                 _forced_yields),
    SocialMetric("path_irregularity", "rad/m", "lower", "mean", "Path irregularity",
                 "Guzzi et al. 2013 via SocNavBench path_irregularity; " + FRANCIS, _path_irregularity),
    SocialMetric("jerk", "m/s^3", "lower", "mean", "Jerk", "SocNavBench robot_jerk; " + FRANCIS, _jerk),
)
BY_NAME = {m.name: m for m in METRICS}


def evaluate(trace: EpisodeTrace) -> dict[str, float]:
    """Every metric of one episode, by name (NaN where it is undefined for the episode)."""
    return {m.name: float(m.compute(trace)) for m in METRICS}


def definitions() -> dict[str, dict[str, str]]:
    """Name -> unit, direction, kind, title, source and definition, for JSON files and docs."""
    return {m.name: m.definition() for m in METRICS}
