"""Vectorised 2-D geometry. Walls are line segments stored as rows [x1, y1, x2, y2]."""
from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Map angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_robot_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) into the frame of pose (x, y, yaw): x forward, y left."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(points, dtype=float) - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_world_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (..., 2) in the frame of pose (x, y, yaw) into the world frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    p = np.asarray(points, dtype=float)
    return np.stack([pose[0] + c * p[..., 0] - s * p[..., 1],
                     pose[1] + s * p[..., 0] + c * p[..., 1]], axis=-1)


def point_segment_distance(points: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points (..., 2) to segments (K, 4).

    Returns (dist (..., K), closest point on each segment (..., K, 2)).
    """
    cx, cy, dist = _closest(points, segs)
    return dist, np.stack([cx, cy], axis=-1)


def point_segment_gap(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Like point_segment_distance, distances only (..., K); the hot path of the expert."""
    return _closest(points, segs)[2]


def _closest(points: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # component-wise: numpy reductions over a length-2 axis are slow
    p = np.asarray(points, dtype=float)
    px, py = p[..., 0, None], p[..., 1, None]
    ax, ay = segs[:, 0], segs[:, 1]
    bx, by = segs[:, 2] - ax, segs[:, 3] - ay
    denom = np.maximum(bx * bx + by * by, 1e-12)
    s = np.minimum(np.maximum(((px - ax) * bx + (py - ay) * by) / denom, 0.0), 1.0)
    cx, cy = ax + s * bx, ay + s * by
    dx, dy = px - cx, py - cy
    return cx, cy, np.sqrt(dx * dx + dy * dy)


def polyline_arclength(route: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex of a polyline (N, 2)."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_on_polyline(point: np.ndarray, route: np.ndarray, cum: np.ndarray,
                        s_min: float = -np.inf, s_max: float = np.inf) -> tuple[float, float]:
    """Arc length of the closest point of the polyline to `point`, restricted to segments
    that overlap [s_min, s_max] (keeps progress monotonic at corners). Returns (s, dist)."""
    segs = np.concatenate([route[:-1], route[1:]], axis=1)
    dist, closest = point_segment_distance(point, segs)
    ok = (cum[1:] >= s_min) & (cum[:-1] <= s_max)
    if not ok.any():
        ok[:] = True
    dist = np.where(ok, dist, np.inf)
    k = int(np.argmin(dist))
    s = cum[k] + np.linalg.norm(closest[k] - route[k])
    return float(s), float(dist[k])


def point_on_polyline(route: np.ndarray, cum: np.ndarray, s: float) -> np.ndarray:
    """The point at arc length s (clipped to the ends)."""
    s = min(max(float(s), 0.0), float(cum[-1]))
    k = min(max(int(np.searchsorted(cum, s, side="right")) - 1, 0), len(route) - 2)
    seg = cum[k + 1] - cum[k]
    f = 0.0 if seg <= 0 else (s - cum[k]) / seg
    return route[k] + f * (route[k + 1] - route[k])


def box_segments(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """The four sides of an axis-aligned box as segments (4, 4)."""
    return np.array([[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]], float)


def transform_segments(segs: np.ndarray, rot: np.ndarray, shift: np.ndarray) -> np.ndarray:
    a = segs[:, :2] @ rot.T + shift
    b = segs[:, 2:] @ rot.T + shift
    return np.concatenate([a, b], axis=1)
