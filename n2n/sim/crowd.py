"""Vectorised Helbing-style social-force crowd.

Each pedestrian follows a route of waypoints (dwelling at some of them: that is how people stop,
or stand in a group), is attracted to its desired velocity with a relaxation time, and is pushed
by exponential, anisotropic repulsion from other people, walls and the robot. Group members are
held together by a cohesion force. Written here instead of using pysocialforce: that package is
unmaintained, sets the root logger to DEBUG on import and needs numba (seconds of JIT per run).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from n2n.sim.geometry import point_segment_distance

INTENTIONS = ("crossing", "approaching", "walking_ahead", "stopping", "standing")


@dataclass(frozen=True)
class SocialForceParams:
    tau: float = 0.5            # s, relaxation towards the desired velocity
    a_ped: float = 2.1          # m/s^2, person-person repulsion strength
    b_ped: float = 0.3          # m, its range
    a_group: float = 0.6        # weaker repulsion inside a group (people walk close together)
    anisotropy: float = 0.35    # weight of interactions behind a person (1 = isotropic)
    a_wall: float = 6.0
    b_wall: float = 0.15
    a_robot: float = 4.0        # people give a moving machine more room than each other
    b_robot: float = 0.45
    a_anticipate: float = 2.5   # reaction to the robot's predicted closest approach
    b_anticipate: float = 0.5
    anticipation: float = 2.0   # s ahead people look for the robot
    cohesion: float = 1.2       # m/s^2 per metre beyond the comfortable group radius
    keep_right: float = 0.5     # m/s^2 sidestep to the right when the robot comes head-on
    speed_factor: float = 1.3   # max speed as a multiple of the preferred speed
    min_dodge_speed: float = 0.8  # standing people can still step aside this fast
    yield_force: float = 2.2    # m/s^2 of robot push that counts as "had to yield" (calibrated:
                                # ~1 % of expert episodes register one, half of a blind driver's)


@dataclass
class PedestrianSpec:
    """How one pedestrian is set up by a scenario builder."""

    route: np.ndarray                 # (L, 2) waypoints; route[0] is the start position
    speed: float                      # preferred walking speed, m/s
    intention: str
    radius: float = 0.25
    dwell: np.ndarray | None = None   # (L,) seconds to wait at each waypoint (inf = stay)
    group: int = -1
    t_enter: float = 0.0              # absent (NaN in the recordings) before this time
    exit_at_end: bool = True          # leave the scene at the last waypoint

    def __post_init__(self) -> None:
        self.route = np.asarray(self.route, dtype=float).reshape(-1, 2)
        if self.dwell is None:
            self.dwell = np.zeros(len(self.route))
        self.dwell = np.asarray(self.dwell, dtype=float)
        if self.intention not in INTENTIONS:
            raise ValueError(f"unknown intention {self.intention!r}; valid: {INTENTIONS}")


@dataclass
class Pedestrians:
    """A snapshot of the crowd (world frame). Inactive people have no meaningful position."""

    positions: np.ndarray     # (P, 2)
    velocities: np.ndarray    # (P, 2)
    radii: np.ndarray         # (P,)
    intentions: list[str]
    groups: np.ndarray        # (P,) int, -1 = alone
    active: np.ndarray        # (P,) bool

    def __len__(self) -> int:
        return len(self.radii)


@dataclass
class Crowd:
    """The crowd state plus its dynamics. Arrays are (P, ...)."""

    specs: list[PedestrianSpec]
    params: SocialForceParams = field(default_factory=SocialForceParams)

    def __post_init__(self) -> None:
        n = len(self.specs)
        lmax = max([len(s.route) for s in self.specs], default=1)
        self.routes = np.zeros((n, lmax, 2))
        self.dwell = np.zeros((n, lmax))
        self.route_len = np.zeros(n, dtype=int)
        for i, s in enumerate(self.specs):
            k = len(s.route)
            self.routes[i, :k] = s.route
            self.routes[i, k:] = s.route[-1]
            self.dwell[i, :k] = s.dwell
            self.route_len[i] = k
        self.pos = self.routes[:, 0].copy() if n else np.zeros((0, 2))
        self.vel = np.zeros((n, 2))
        self.speed = np.array([s.speed for s in self.specs], float)
        self.radius = np.array([s.radius for s in self.specs], float)
        self.group = np.array([s.group for s in self.specs], int)
        self.intention = [s.intention for s in self.specs]
        self.t_enter = np.array([s.t_enter for s in self.specs], float)
        self.exit_at_end = np.array([s.exit_at_end for s in self.specs], bool)
        self.wp = np.minimum(1, self.route_len - 1)   # index of the waypoint being walked to
        self.dwell_left = np.full(n, np.nan)          # NaN = not dwelling
        # a person whose start is a dwell point (standing) begins by dwelling there
        starts_dwelling = self.dwell[:, 0] > 0 if n else np.zeros(0, bool)
        self.wp = np.where(starts_dwelling | (self.route_len == 1), 0, self.wp)
        self.dwell_left[starts_dwelling] = self.dwell[starts_dwelling, 0]
        self.entered = self.t_enter <= 0.0
        self.exited = np.zeros(n, bool)
        # initial velocity: already walking towards the first target
        d = self.routes[np.arange(n), self.wp] - self.pos
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        walking = (dist[:, 0] > 1e-6) & np.isnan(self.dwell_left)
        self.vel[walking] = d[walking] / dist[walking] * self.speed[walking, None]
        self.robot_push = np.zeros(n)   # |robot force| felt at the last step
        g, counts = np.unique(self.group[self.group >= 0], return_counts=True)
        self.group_ids = [int(x) for x in g[counts >= 2]]   # groups of two or more

    # ------------------------------------------------------------------ views
    @property
    def active(self) -> np.ndarray:
        return self.entered & ~self.exited

    def snapshot(self) -> Pedestrians:
        return Pedestrians(self.pos.copy(), self.vel.copy(), self.radius.copy(),
                           list(self.intention), self.group.copy(), self.active.copy())

    # --------------------------------------------------------------- dynamics
    def _desired_velocity(self) -> np.ndarray:
        n = len(self.speed)
        target = self.routes[np.arange(n), self.wp]
        d = target - self.pos
        dist = np.hypot(d[:, 0], d[:, 1])
        unit = d / np.maximum(dist, 1e-9)[:, None]
        last = self.wp == self.route_len - 1
        # slow down when arriving where one will stop (dwell point or final stand)
        stops_here = (self.dwell[np.arange(n), self.wp] > 0) | (last & ~self.exit_at_end)
        scale = np.where(stops_here, np.minimum(dist, 1.0), 1.0)
        v = unit * (self.speed * scale)[:, None]
        v[~np.isnan(self.dwell_left)] = 0.0
        # a dwelling person pushed away returns to the spot
        dwelling = ~np.isnan(self.dwell_left) & (dist > 0.3)
        v[dwelling] = unit[dwelling] * np.minimum(0.5, dist[dwelling])[:, None]
        return v

    def _advance_waypoints(self, dt: float) -> None:
        n = len(self.speed)
        idx = np.arange(n)
        dwelling = ~np.isnan(self.dwell_left)
        self.dwell_left[dwelling] -= dt
        done = dwelling & (self.dwell_left <= 0)
        self.dwell_left[done] = np.nan
        self.wp[done] = np.minimum(self.wp[done] + 1, self.route_len[done] - 1)
        target = self.routes[idx, self.wp]
        dist = np.hypot(target[:, 0] - self.pos[:, 0], target[:, 1] - self.pos[:, 1])
        has_dwell = self.dwell[idx, self.wp] > 0
        reach = np.where(has_dwell, 0.3, 0.6)
        arrived = ~dwelling & ~done & (dist < reach) & self.active
        last = self.wp == self.route_len - 1
        start_dwell = arrived & has_dwell
        self.dwell_left[start_dwell] = self.dwell[idx[start_dwell], self.wp[start_dwell]]
        move_on = arrived & ~has_dwell & ~last
        self.wp[move_on] += 1
        self.exited |= arrived & ~has_dwell & last & self.exit_at_end

    def step(self, dt: float, time: float, walls: np.ndarray, robot_pos: np.ndarray,
             robot_vel: np.ndarray, robot_radius: float) -> None:
        """Advance dt seconds. `time` is the time at the end of the step (for entries)."""
        p = self.params
        n = len(self.speed)
        if n == 0:
            return
        self.entered |= self.t_enter <= time + 1e-9
        act = self.active
        v_des = self._desired_velocity()
        force = (v_des - self.vel) / p.tau
        moving = np.hypot(self.vel[:, 0], self.vel[:, 1])[:, None] > 0.1
        heading = np.where(moving, self.vel, v_des)
        heading = heading / np.maximum(np.hypot(heading[:, 0], heading[:, 1]), 1e-9)[:, None]

        # person-person repulsion, anisotropic (what is ahead matters more)
        dx = self.pos[:, None, 0] - self.pos[None, :, 0]               # i minus j
        dy = self.pos[:, None, 1] - self.pos[None, :, 1]
        dist = np.hypot(dx, dy)
        np.fill_diagonal(dist, np.inf)
        nx, ny = dx / np.maximum(dist, 1e-9), dy / np.maximum(dist, 1e-9)
        same_group = (self.group[:, None] == self.group[None, :]) & (self.group[:, None] >= 0)
        strength = np.where(same_group, p.a_group, p.a_ped)
        rsum = self.radius[:, None] + self.radius[None, :]
        mag = strength * np.exp((rsum - dist) / p.b_ped)
        cos_phi = -(nx * heading[:, None, 0] + ny * heading[:, None, 1])
        w = p.anisotropy + (1.0 - p.anisotropy) * (1.0 + cos_phi) / 2.0
        f = mag * w * (act[:, None] & act[None, :])
        force[:, 0] += (f * nx).sum(axis=1)
        force[:, 1] += (f * ny).sum(axis=1)

        # group cohesion: pulled back towards the group centre when drifting apart
        for g in self.group_ids:
            m = (self.group == g) & act
            if m.sum() < 2:
                continue
            centre = self.pos[m].mean(axis=0)
            d = centre - self.pos[m]
            dn = np.hypot(d[:, 0], d[:, 1])[:, None]
            comfy = 0.45 + 0.2 * m.sum()
            force[m] += p.cohesion * d / np.maximum(dn, 1e-9) * np.maximum(dn - comfy, 0.0)

        # walls
        if len(walls):
            wd, closest = point_segment_distance(self.pos, walls)
            wn = (self.pos[:, None, :] - closest) / np.maximum(wd, 1e-9)[..., None]
            wmag = p.a_wall * np.exp((self.radius[:, None] - wd) / p.b_wall)
            force += (wmag[..., None] * wn).sum(axis=1)

        # the robot: people step out of its way, and keep right when it comes head-on
        rd_vec = self.pos - robot_pos
        rd = np.hypot(rd_vec[:, 0], rd_vec[:, 1])
        rn = rd_vec / np.maximum(rd, 1e-9)[:, None]
        rmag = p.a_robot * np.exp((self.radius + robot_radius - rd) / p.b_robot)
        cos_r = -(rn * heading).sum(-1)
        rw = p.anisotropy + (1.0 - p.anisotropy) * (1.0 + cos_r) / 2.0
        f_robot = (rmag * rw)[:, None] * rn
        # anticipation: people steer away from where the robot will be closest to them
        rel_v = self.vel - robot_vel
        rv2 = (rel_v * rel_v).sum(-1)
        t_ca = np.minimum(np.maximum(-(rd_vec * rel_v).sum(-1) / np.maximum(rv2, 1e-9), 0.0),
                          p.anticipation)
        ca = rd_vec + rel_v * t_ca[:, None]
        d_ca = np.hypot(ca[:, 0], ca[:, 1])
        ca_n = np.where(d_ca[:, None] > 1e-6, ca / np.maximum(d_ca, 1e-9)[:, None],
                        np.stack([-heading[:, 1], heading[:, 0]], axis=1))
        amag = p.a_anticipate * np.exp((self.radius + robot_radius - d_ca) / p.b_anticipate)
        f_robot += (amag / (1.0 + t_ca))[:, None] * ca_n * (t_ca > 0)[:, None]
        rspeed = float(np.hypot(robot_vel[0], robot_vel[1]))
        if rspeed > 0.2:
            r_head = robot_vel / rspeed
            head_on = ((heading @ r_head) < -0.7) & (cos_r > 0.8) & (rd < 6.0)
            right = np.stack([heading[:, 1], -heading[:, 0]], axis=1)
            f_robot += (p.keep_right * head_on)[:, None] * right
        force += f_robot
        self.robot_push = np.where(act, np.hypot(f_robot[:, 0], f_robot[:, 1]), 0.0)

        vel = self.vel + force * dt
        vmax = np.maximum(self.speed * p.speed_factor, p.min_dodge_speed)
        sp = np.hypot(vel[:, 0], vel[:, 1])
        vel *= (np.minimum(sp, vmax) / np.maximum(sp, 1e-9))[:, None]
        vel[~act] = 0.0
        pos = self.pos + vel * dt
        # hard constraint: never through a wall (the exponential force alone can tunnel)
        if len(walls):
            wd, closest = point_segment_distance(pos, walls)
            k = np.argmin(wd, axis=1)
            dmin = wd[np.arange(n), k]
            inside = dmin < self.radius
            if inside.any():
                c = closest[np.arange(n), k]
                nrm = (pos - c) / np.maximum(dmin, 1e-9)[:, None]
                pos[inside] = c[inside] + nrm[inside] * self.radius[inside, None]
        self.pos = np.where(act[:, None], pos, self.pos)
        self.vel = vel
        self._advance_waypoints(dt)
