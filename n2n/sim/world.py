"""The world: a unicycle robot, a social-force crowd and walls, stepped at DT seconds."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from n2n.sim.crowd import Crowd, Pedestrians
from n2n.sim.geometry import point_segment_distance, polyline_arclength, project_on_polyline

if TYPE_CHECKING:
    from n2n.sim.camera import CameraModel

SCENARIOS = ("crowd", "frontal_approach", "human_following", "narrow_passageway", "intersection")
DT = 0.1                 # s, simulation step
STEPS_PER_FRAME = 5      # frames are recorded at 2 Hz
FPS = 1.0 / (DT * STEPS_PER_FRAME)
V_MAX = 1.6              # m/s (SCAND's range)
W_MAX = 1.5              # rad/s
ROBOT_RADIUS = 0.3       # m
GOAL_TOLERANCE = 0.4     # m


@dataclass
class RobotState:
    x: float
    y: float
    yaw: float
    v: float = 0.0       # last applied command
    w: float = 0.0
    radius: float = ROBOT_RADIUS

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def velocity(self) -> np.ndarray:
        return self.v * np.array([np.cos(self.yaw), np.sin(self.yaw)])


@dataclass(frozen=True)
class Bottleneck:
    """A narrow opening the robot passes through (the expert waits in front of it)."""

    center: np.ndarray      # (2,) world
    axis: np.ndarray        # (2,) unit, the robot's direction of travel through it
    half_length: float      # m along the axis
    half_width: float       # m across (the free gap is 2 * half_width)
    wait_point: np.ndarray  # (2,) where the robot waits, off to the right, for people coming through


@dataclass(frozen=True)
class Appearance:
    """How each pedestrian looks on camera."""

    shirt: np.ndarray       # (P, 3) uint8
    trousers: np.ndarray    # (P, 3) uint8
    skin: np.ndarray        # (P, 3) uint8
    height: np.ndarray      # (P,) m


@dataclass(frozen=True)
class Scene:
    """Everything static about an episode (world frame)."""

    scenario: str
    seed: int
    walls: np.ndarray                 # (K, 4) segments
    goal: np.ndarray                  # (2,)
    route: np.ndarray                 # (N, 2) the robot's reference path, start to goal
    max_time: float                   # s
    cruise_speed: float               # m/s the expert prefers
    place: str                        # words: "an open plaza", "a hallway", ...
    corridor_width: float | None      # m, None in open space
    bottlenecks: tuple[Bottleneck, ...] = ()
    style: str = "outdoor"            # render style name (see camera.STYLES)


@dataclass
class Episode:
    """One simulated episode. Step it with (v, w); read robot, pedestrians, clearances."""

    scene: Scene
    robot: RobotState
    crowd: Crowd
    appearance: Appearance
    time: float = 0.0
    steps: int = 0
    route_progress: float = 0.0       # m along scene.route, monotonic
    min_clearance_seen: float = np.inf
    min_wall_clearance_seen: float = np.inf
    forced_yield_ids: set[int] = field(default_factory=set)
    _reached: bool = False

    def __post_init__(self) -> None:
        self._route_cum = polyline_arclength(self.scene.route)
        self._update_progress()
        self._update_metrics()

    # ----------------------------------------------------------------- access
    @property
    def goal(self) -> np.ndarray:
        return self.scene.goal

    @property
    def walls(self) -> np.ndarray:
        return self.scene.walls

    @property
    def scenario(self) -> str:
        return self.scene.scenario

    @property
    def pedestrians(self) -> Pedestrians:
        return self.crowd.snapshot()

    @property
    def route_length(self) -> float:
        return float(self._route_cum[-1])

    @property
    def route_cum(self) -> np.ndarray:
        return self._route_cum

    @property
    def reached_goal(self) -> bool:
        return self._reached

    @property
    def done(self) -> bool:
        return self._reached or self.time >= self.scene.max_time - 1e-9

    @property
    def collided(self) -> bool:
        """Touched a person or a wall at any time so far."""
        return self.min_clearance_seen < 0.0 or self.min_wall_clearance_seen < 0.0

    @property
    def forced_yields(self) -> int:
        """People who so far had to step out of the robot's way (the paper's 'collision')."""
        return len(self.forced_yield_ids)

    def min_clearance(self) -> float:
        """Current gap (m) between the robot's and the nearest person's discs; inf if none."""
        act = self.crowd.active
        if not act.any():
            return float("inf")
        d = np.linalg.norm(self.crowd.pos[act] - self.robot.position, axis=1)
        return float((d - self.crowd.radius[act] - self.robot.radius).min())

    def wall_clearance(self) -> float:
        """Current gap (m) between the robot's disc and the nearest wall; inf if no walls."""
        if not len(self.walls):
            return float("inf")
        d, _ = point_segment_distance(self.robot.position, self.walls)
        return float(d.min() - self.robot.radius)

    def distance_to_goal(self) -> float:
        return float(np.hypot(self.goal[0] - self.robot.x, self.goal[1] - self.robot.y))

    # --------------------------------------------------------------- dynamics
    def step(self, v: float, w: float) -> None:
        """Apply (v, w) for DT seconds; commands are clipped to the robot's limits."""
        v = min(max(float(v), 0.0), V_MAX)
        w = min(max(float(w), -W_MAX), W_MAX)
        r = self.robot
        # exact unicycle arc for a constant command
        if abs(w) > 1e-9:
            yaw1 = r.yaw + w * DT
            r.x += v / w * (np.sin(yaw1) - np.sin(r.yaw))
            r.y -= v / w * (np.cos(yaw1) - np.cos(r.yaw))
        else:
            yaw1 = r.yaw
            r.x += v * DT * np.cos(r.yaw)
            r.y += v * DT * np.sin(r.yaw)
        r.yaw = float((yaw1 + np.pi) % (2 * np.pi) - np.pi)
        r.v, r.w = v, w
        self.steps += 1
        self.time = self.steps * DT
        self.crowd.step(DT, self.time, self.walls, r.position, r.velocity, r.radius)
        self._update_progress()
        self._update_metrics()

    def _update_progress(self) -> None:
        s, _ = project_on_polyline(self.robot.position, self.scene.route, self._route_cum,
                                   self.route_progress - 1.0, self.route_progress + 2.0)
        self.route_progress = max(self.route_progress, s)
        if self.distance_to_goal() < GOAL_TOLERANCE:
            self._reached = True

    def _update_metrics(self) -> None:
        self.min_clearance_seen = min(self.min_clearance_seen, self.min_clearance())
        self.min_wall_clearance_seen = min(self.min_wall_clearance_seen, self.wall_clearance())
        # a person "had to yield" when the robot, moving towards them, pushed them hard
        push = self.crowd.robot_push
        if self.robot.v > 0.3 and push.max(initial=0.0) > self.crowd.params.yield_force:
            toward = ((self.crowd.pos - self.robot.position) @ self.robot.velocity) > 0
            for i in np.flatnonzero((push > self.crowd.params.yield_force) & toward):
                self.forced_yield_ids.add(int(i))

    # ----------------------------------------------------------------- camera
    def render(self, camera: CameraModel, pose: np.ndarray | None = None) -> np.ndarray:
        """The egocentric RGB view, uint8 (H, W, 3), from the robot (or from ``pose`` (x, y, yaw):
        the view at a goal, for image-goal policies)."""
        from n2n.sim.camera import render_view
        return render_view(camera, self.robot.pose if pose is None else pose, self.walls, self.crowd.pos,
                           self.crowd.radius, self.crowd.active, self.appearance, self.scene.style)
