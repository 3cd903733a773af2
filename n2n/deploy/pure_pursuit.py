"""Pure Pursuit over predicted waypoints, with a speed-dependent lookahead (the paper's tracker).

Waypoints are (n, 2) metres in the robot's current frame (x forward, y left), spaced
``waypoint_dt`` seconds apart, starting after the pose they were predicted from (``origin``, the
robot itself unless the robot has moved since the prediction). The target is
where the path crosses the lookahead circle L = max(min_lookahead, k * v); the command follows
the arc through it, curvature 2 y / L^2, at the speed the waypoints imply.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

V_MAX = 1.6   # m/s, the paper's robot (SCAND's ranges); the simulator uses the same limits
W_MAX = 1.5   # rad/s


@dataclass(frozen=True)
class PurePursuitParams:
    min_lookahead: float = 0.2    # m, the paper's floor
    k_lookahead: float = 0.6      # s: L grows as k * v
    waypoint_dt: float = 0.5      # s between waypoints (2 Hz)
    v_max: float = V_MAX          # SCAND's ranges
    w_max: float = W_MAX
    behind_v: float = 0.0         # m/s while turning towards a target behind the robot
    stop_distance: float = 0.05   # m: a path shorter than this means "stop"


@dataclass(frozen=True)
class Command:
    v: float                  # m/s
    w: float                  # rad/s
    target: np.ndarray        # (2,) the pursued point, robot frame
    lookahead: float          # m
    curvature: float          # 1/m


class PurePursuit:
    def __init__(self, params: PurePursuitParams | None = None):
        self.params = params or PurePursuitParams()

    def lookahead(self, speed: float) -> float:
        p = self.params
        return max(p.min_lookahead, p.k_lookahead * abs(float(speed)))

    def path_speed(self, waypoints: np.ndarray, elapsed: float = 0.0, origin: np.ndarray | None = None) -> float:
        """The speed the waypoints imply `elapsed` seconds after they were predicted: the length of
        the segment being driven, over waypoint_dt."""
        p = self.params
        pts = _path(waypoints, origin)
        k = int(np.clip(math.floor(max(elapsed, 0.0) / p.waypoint_dt), 0, len(pts) - 2))
        return float(np.linalg.norm(pts[k + 1] - pts[k]) / p.waypoint_dt)

    def target(self, waypoints: np.ndarray, lookahead: float, origin: np.ndarray | None = None) -> np.ndarray:
        """Where the path leaves the lookahead circle, past the robot's projection on it; the path's
        end when the whole path lies inside the circle. The sparse waypoints (0.5 s apart) are
        joined by a Catmull-Rom spline first: on straight chords the target of a curved path would
        sit off the curve and bias the curvature."""
        pts = _smooth(_path(waypoints, origin), start_along_x=origin is None)
        seg0 = _closest_segment(pts)
        for i in range(seg0, len(pts) - 1):
            a, b = pts[i], pts[i + 1]
            if np.linalg.norm(b) < lookahead:
                continue
            d = b - a   # solve |a + t d| = L for the exit point of the circle on this segment
            qa, qb, qc = d @ d, 2.0 * (a @ d), a @ a - lookahead ** 2
            if qa < 1e-12:
                return b.copy()
            t = (-qb + math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
            return a + float(np.clip(t, 0.0, 1.0)) * d
        return pts[-1].copy()

    def command(self, waypoints: np.ndarray, speed: float | None = None, elapsed: float = 0.0,
                origin: np.ndarray | None = None) -> Command:
        """(v, w) to track the waypoints. `speed` (the robot's current speed) sets the lookahead;
        without it the path's own speed does. `elapsed`: seconds since the prediction; `origin`:
        where the path started, in the current robot frame (default: the robot)."""
        p = self.params
        wps = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        pts = _path(wps, origin)
        v_ref = float(np.clip(self.path_speed(wps, elapsed, origin), 0.0, p.v_max))
        L = self.lookahead(v_ref if speed is None else speed)
        tgt = self.target(wps, L, origin)
        dist = float(np.linalg.norm(tgt))
        if dist < p.stop_distance or np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() < p.stop_distance:
            return Command(0.0, 0.0, tgt, L, 0.0)   # the model says: stay
        if tgt[0] <= 0.0:
            # behind (or beside) the robot: the arc formula would barely turn; turn in place
            w = p.w_max if tgt[1] >= 0 else -p.w_max
            return Command(min(p.behind_v, v_ref), w, tgt, L, float(np.sign(w) / max(dist, 1e-6)))
        kappa = 2.0 * float(tgt[1]) / (dist * dist)
        v = v_ref
        if abs(kappa) * v > p.w_max:   # slow down rather than leave the arc when w saturates
            v = p.w_max / abs(kappa)
        w = float(np.clip(kappa * v, -p.w_max, p.w_max))
        return Command(float(np.clip(v, 0.0, p.v_max)), w, tgt, L, kappa)

    def __call__(self, waypoints: np.ndarray, speed: float | None = None, elapsed: float = 0.0,
                 origin: np.ndarray | None = None) -> tuple[float, float]:
        c = self.command(waypoints, speed, elapsed, origin)
        return c.v, c.w


def _path(waypoints: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    wps = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    start = np.zeros((1, 2)) if origin is None else np.asarray(origin, dtype=float).reshape(1, 2)
    return np.concatenate([start, wps], axis=0)


def _smooth(pts: np.ndarray, k: int = 8, start_along_x: bool = False) -> np.ndarray:
    """A uniform Catmull-Rom spline through the points, k samples per segment (the last segment's
    outer neighbour is a reflection, so it stays straight). With ``start_along_x`` the path starts
    at the robot and leaves along its heading (+x), as a unicycle must: otherwise the first
    segment would follow the chord to the first waypoint and over-steer from a standstill."""
    if len(pts) < 3:
        return pts
    if start_along_x:
        step = np.linalg.norm(pts[1] - pts[0])
        before = pts[1] - np.array([2.0 * step, 0.0])  # tangent at the start = step * (1, 0)
    else:
        before = 2 * pts[0] - pts[1]
    ext = np.concatenate([before[None], pts, 2 * pts[-1:] - pts[-2:-1]])
    t = np.linspace(0.0, 1.0, k, endpoint=False)[:, None]
    basis = 0.5 * np.concatenate([-t ** 3 + 2 * t ** 2 - t, 3 * t ** 3 - 5 * t ** 2 + 2,
                                  -3 * t ** 3 + 4 * t ** 2 + t, t ** 3 - t ** 2], axis=1)   # (k, 4)
    quads = np.stack([ext[i:i + 4] for i in range(len(pts) - 1)])                       # (S, 4, 2)
    dense = np.einsum("kj,sjd->skd", basis, quads).reshape(-1, 2)
    return np.concatenate([dense, pts[-1:]])


def _closest_segment(pts: np.ndarray) -> int:
    """Index of the path segment nearest the robot (origin), so the part already driven past is
    skipped when the waypoints are re-expressed in a later frame."""
    a, d = pts[:-1], np.diff(pts, axis=0)
    t = np.clip(-(a * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * d, axis=1)
    return int(np.argmin(dist))
