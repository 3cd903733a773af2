"""The closed-loop episode GIFs: the robot's camera view with its plan drawn on the ground, and a
top-down map of walls, route, pedestrians (and where they head) and goal in the corner."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from n2n.sim.camera import CameraModel
from n2n.sim.world import Episode
from n2n.sim.geometry import to_robot_frame
from n2n.io import atomic_file

SCALE = 4           # egocentric frame upscaling in the GIF
INSET = 160         # px, top-down inset side
INSET_M = 12.0      # m shown across the inset, robot at the centre, heading up


def draw_frame(ep: Episode, frame: np.ndarray, wps: np.ndarray | None, cam: CameraModel,
               contact: bool) -> np.ndarray:
    """One GIF frame: the camera image ``frame`` (upscaled, the plan ``wps`` drawn on the ground)
    with a top-down map of the scene in its corner."""
    img = np.repeat(np.repeat(frame, SCALE, axis=0), SCALE, axis=1)
    if wps is not None:   # the plan on the ground, in the camera image
        uv, front = cam.project(wps)
        for (u, v), ok in zip(uv * (SCALE * frame.shape[1] / cam.width), front):
            if ok:
                _disc(img, u, v, 3.0, (40, 230, 60))
    inset = _top_down(ep, wps, contact)
    h, w = inset.shape[:2]
    x0 = img.shape[1] - w - 4
    if img.shape[0] >= h + 8 and x0 >= 0:
        img[4:4 + h, x0:x0 + w] = inset
    else:   # a small camera image: put the map beside it
        pad = np.zeros((max(img.shape[0], h), img.shape[1] + w, 3), np.uint8)
        pad[:img.shape[0], :img.shape[1]] = img
        pad[:h, img.shape[1]:] = inset
        img = pad
    return img


def _top_down(ep: Episode, wps: np.ndarray | None, contact: bool) -> np.ndarray:
    img = np.full((INSET, INSET, 3), 245, np.uint8)
    img[[0, -1], :] = img[:, [0, -1]] = 60
    pose = ep.robot.pose
    ppm = INSET / INSET_M

    def px(points_world: np.ndarray) -> np.ndarray:
        rel = to_robot_frame(points_world, pose)   # x forward -> up, y left -> left
        return np.stack([INSET / 2 - rel[..., 1] * ppm, INSET / 2 - rel[..., 0] * ppm], axis=-1)

    route = px(ep.scene.route)
    for a, b in zip(route[:-1], route[1:]):
        _line(img, a, b, (200, 200, 215))
    for seg in ep.walls:
        a, b = px(seg.reshape(2, 2))
        _line(img, a, b, (40, 40, 40))
    g = px(ep.goal) - INSET / 2   # the goal, or its direction at the border when it is farther
    g = INSET / 2 + g * min(1.0, (INSET / 2 - 5) / max(np.abs(g).max(), 1e-9))
    _disc(img, g[0], g[1], 4, (230, 160, 0))
    c = ep.crowd
    for i in np.flatnonzero(c.active):
        p0 = px(c.pos[i])
        _line(img, p0, px(c.pos[i] + 0.8 * c.vel[i]), (150, 150, 190))   # where they head, 0.8 s on
        _disc(img, p0[0], p0[1], c.radius[i] * ppm, (220, 50, 50) if i in ep.forced_yield_ids else (90, 90, 200))
    if wps is not None:
        for x, y in np.stack([INSET / 2 - wps[:, 1] * ppm, INSET / 2 - wps[:, 0] * ppm], axis=1):
            _disc(img, x, y, 1.5, (40, 180, 60))
    _disc(img, INSET / 2, INSET / 2, ep.robot.radius * ppm, (230, 40, 40) if contact else (30, 30, 30))
    _line(img, (INSET / 2, INSET / 2), (INSET / 2, INSET / 2 - 0.6 * ppm), (255, 255, 255))
    return img


def _disc(img: np.ndarray, x: float, y: float, r: float, color: tuple[int, int, int]) -> None:
    r = max(float(r), 1.0)
    y0, y1 = max(int(y - r), 0), min(int(y + r) + 1, img.shape[0])
    x0, x1 = max(int(x - r), 0), min(int(x + r) + 1, img.shape[1])
    if y0 >= y1 or x0 >= x1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    m = (yy + 0.5 - y) ** 2 + (xx + 0.5 - x) ** 2 <= r * r
    img[y0:y1, x0:x1][m] = color


def _line(img: np.ndarray, a: Sequence[float], b: Sequence[float], color: tuple[int, int, int]) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(np.ceil(np.abs(b - a).max())) + 1
    if n > 20 * img.shape[0]:   # far outside: clip the sampling, not the geometry
        n = 20 * img.shape[0]
    p = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    x, y = p[:, 0].astype(int), p[:, 1].astype(int)
    ok = (x >= 0) & (x < img.shape[1]) & (y >= 0) & (y < img.shape[0])
    img[y[ok], x[ok]] = color


def write_gif(path: str | Path, frames: list[np.ndarray]) -> Path:
    """The episode's GIF, written atomically (a killed sim leaves no truncated GIF)."""
    import imageio.v3 as iio

    path = Path(path)
    with atomic_file(path, suffix=".gif") as tmp:
        # 2 Hz frames shown at 4 fps: twice real time
        iio.imwrite(tmp, np.stack(frames), duration=250, loop=0)
    return path
