"""Egocentric pinhole camera: exact projection and a vectorised ray-casting renderer.

Robot frame: x forward, y left, z up; the camera sits at height `height_m` above the robot's
centre, pitched down by `pitch_rad`. Camera axes: forward f = (cos p, 0, -sin p),
right = (0, -1, 0), down = (-sin p, 0, -cos p). Pixel (row i, column j) covers
[j, j+1) x [i, i+1) in continuous image coordinates (u, v); its ray passes through its centre
(j + 0.5, i + 0.5), so `project` and `render` agree exactly.

Rendering casts every pixel's ray: the ground plane (checkered, fading with distance so motion
is visible), vertical wall quads and, per pedestrian, a vertical cylinder (trousers below,
shirt above) and a spherical head; the nearest hit wins. Each object only tests the pixels of
its conservative screen rectangle (from per-column azimuth and per-row elevation ranges).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np

from n2n.sim.geometry import to_robot_frame

WALL_HEIGHT = 2.5   # m


@dataclass(frozen=True)
class RenderStyle:
    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    floor_a: tuple[int, int, int]
    floor_b: tuple[int, int, int]
    wall: tuple[int, int, int]
    fog: tuple[int, int, int]
    tile_m: float = 1.0
    fog_m: float = 28.0


STYLES: dict[str, RenderStyle] = {
    "outdoor": RenderStyle(sky_top=(110, 160, 225), sky_horizon=(205, 220, 235),
                           floor_a=(150, 150, 142), floor_b=(112, 112, 106),
                           wall=(170, 120, 90), fog=(200, 212, 224)),
    "indoor": RenderStyle(sky_top=(70, 70, 82), sky_horizon=(120, 118, 125),
                          floor_a=(186, 172, 146), floor_b=(140, 126, 104),
                          wall=(214, 206, 178), fog=(130, 128, 132), tile_m=0.8, fog_m=24.0),
}


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics plus mounting. Image size is (height, width) in pixels."""

    height: int = 72
    width: int = 96
    fx: float = 48.0
    fy: float = 48.0
    cx: float = 48.0
    cy: float = 36.0
    height_m: float = 0.55
    pitch_rad: float = 0.1
    far_m: float = 40.0

    @classmethod
    def default(cls, image_size: tuple[int, int] = (72, 96), hfov_deg: float = 90.0,
                height_m: float = 0.55, pitch_rad: float = 0.1) -> CameraModel:
        """Square pixels, principal point at the image centre, the given horizontal FOV."""
        h, w = int(image_size[0]), int(image_size[1])
        if h < 4 or w < 4:
            raise ValueError(f"image size must be at least 4x4, got {h}x{w}")
        f = (w / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(height=h, width=w, fx=float(f), fy=float(f), cx=w / 2.0, cy=h / 2.0,
                   height_m=height_m, pitch_rad=pitch_rad)

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.height, self.width)

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "height_m": self.height_m, "pitch_rad": self.pitch_rad}

    @classmethod
    def from_dict(cls, d: dict[str, Any], image_size: tuple[int, int]) -> CameraModel:
        return cls(height=int(image_size[0]), width=int(image_size[1]), fx=float(d["fx"]),
                   fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                   height_m=float(d["height_m"]), pitch_rad=float(d["pitch_rad"]))

    # -------------------------------------------------------------- projection
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Robot-frame points (N, 2) on the ground or (N, 3) with height to pixels.

        Returns (uv (N, 2) continuous image coordinates, in_front (N,) bool). A point lands in
        pixel (row floor(v), column floor(u)) when 0 <= u < width and 0 <= v < height.
        """
        p = np.asarray(points, dtype=float).reshape(-1, np.shape(points)[-1])
        z = p[:, 2] if p.shape[1] == 3 else np.zeros(len(p))
        sp, cp = np.sin(self.pitch_rad), np.cos(self.pitch_rad)
        rz = z - self.height_m
        depth = p[:, 0] * cp - rz * sp
        safe = np.where(np.abs(depth) > 1e-9, depth, 1e-9)
        a = -p[:, 1] / safe
        b = (-p[:, 0] * sp - rz * cp) / safe
        uv = np.stack([self.cx + self.fx * a, self.cy + self.fy * b], axis=1)
        return uv, depth > 1e-6

    # --------------------------------------------------- per-pixel geometry
    @cached_property
    def _geo(self) -> _PixelGeometry:
        return _PixelGeometry.build(self)


@dataclass(frozen=True)
class _PixelGeometry:
    """Everything about the pixel rays that does not depend on the robot's pose."""

    rx: np.ndarray          # (H, W) robot-frame ray direction, forward
    ry: np.ndarray          # left
    rz: np.ndarray          # up
    hnorm2: np.ndarray      # rx^2 + ry^2
    norm: np.ndarray        # |ray|
    ground: np.ndarray      # bool, ray hits the ground
    t_ground: np.ndarray    # ray parameter of the ground hit (inf otherwise)
    dist_ground: np.ndarray  # metres to the ground hit (0 where none)
    col_az: tuple[np.ndarray, np.ndarray]   # per column min/max azimuth
    row_el: tuple[np.ndarray, np.ndarray]   # per row min/max elevation

    @classmethod
    def build(cls, cam: CameraModel) -> _PixelGeometry:
        j = (np.arange(cam.width) + 0.5 - cam.cx) / cam.fx
        i = (np.arange(cam.height) + 0.5 - cam.cy) / cam.fy
        a, b = np.meshgrid(j, i)
        sp, cp = np.sin(cam.pitch_rad), np.cos(cam.pitch_rad)
        rx = (cp - b * sp).astype(np.float32)
        ry = (-a).astype(np.float32)
        rz = (-sp - b * cp).astype(np.float32)
        hnorm2 = rx * rx + ry * ry
        norm = np.sqrt(hnorm2 + rz * rz)
        ground = rz < -1e-6
        t_ground = np.where(ground, cam.height_m / np.where(ground, -rz, 1.0), np.inf).astype(np.float32)
        dist_ground = np.where(ground, t_ground * norm, 0.0).astype(np.float32)
        az = np.arctan2(ry, rx)
        el = np.arctan2(rz, np.sqrt(hnorm2))
        return cls(rx, ry, rz, hnorm2, norm, ground, t_ground, dist_ground,
                   (az.min(0), az.max(0)), (el.min(1), el.max(1)))


@lru_cache(maxsize=32)
def _background(cam: CameraModel, style_name: str) -> np.ndarray:
    """Sky (or ceiling) gradient by elevation, float32 (H, W, 3)."""
    s = STYLES[style_name]
    g = cam._geo
    el = np.arctan2(g.rz, np.sqrt(g.hnorm2))
    k = np.clip(el / 0.6, 0.0, 1.0)[..., None]
    return (np.array(s.sky_horizon, np.float32) * (1 - k) + np.array(s.sky_top, np.float32) * k)


def _span(lo: np.ndarray, hi: np.ndarray, a: float, b: float) -> slice | None:
    """The index range whose [lo, hi] intervals overlap [a, b]."""
    idx = np.flatnonzero((lo <= b) & (hi >= a))
    return slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) else None


def _fog(col: np.ndarray, dist: np.ndarray, style: RenderStyle) -> np.ndarray:
    f = np.exp(-dist / style.fog_m)[..., None]
    return col * f + np.array(style.fog, np.float32) * (1.0 - f)


def render_view(cam: CameraModel, pose: np.ndarray, walls: np.ndarray, ped_pos: np.ndarray,
                ped_radius: np.ndarray, ped_active: np.ndarray, appearance: Any,
                style_name: str = "outdoor") -> np.ndarray:
    """Render the view from robot pose (x, y, yaw) in world coordinates: uint8 (H, W, 3).

    `appearance` has per-pedestrian `shirt`, `trousers`, `skin` (P, 3) and `height` (P,).
    """
    s = STYLES[style_name]
    g = cam._geo
    x0, y0, yaw = float(pose[0]), float(pose[1]), float(pose[2])
    h = cam.height_m
    c, sn = np.cos(yaw), np.sin(yaw)
    dx = (c * g.rx - sn * g.ry).astype(np.float32)
    dy = (sn * g.rx + c * g.ry).astype(np.float32)
    img = _background(cam, style_name).copy()
    depth = g.t_ground.copy()
    light = np.array([0.6, 0.8], np.float32)

    # ground: world-anchored tiles, contrast fading with distance to avoid aliasing
    gx = x0 + g.t_ground * dx
    gy = y0 + g.t_ground * dy
    with np.errstate(invalid="ignore"):
        tile = (np.floor(gx / s.tile_m) + np.floor(gy / s.tile_m)) % 2.0
    tile = np.nan_to_num(tile)
    contrast = np.clip(1.0 - g.dist_ground / 14.0, 0.0, 1.0)
    fa, fb = np.array(s.floor_a, np.float32), np.array(s.floor_b, np.float32)
    mean = (fa + fb) / 2
    floor = mean + (tile * 2 - 1)[..., None] * contrast[..., None] * (fb - fa) / 2
    img[g.ground] = _fog(floor, g.dist_ground, s)[g.ground]

    # walls: vertical quads of height WALL_HEIGHT
    pose_arr = np.array([x0, y0, yaw])
    for seg in walls:
        pr = to_robot_frame(seg.reshape(2, 2), pose_arr)
        if pr[0, 0] < 1e-3 and pr[1, 0] < 1e-3:
            continue
        clipped = pr.copy()
        for k in (0, 1):   # clip to in front of the camera for the azimuth range
            if clipped[k, 0] < 1e-3:
                o = clipped[1 - k]
                f = (o[0] - 1e-3) / (o[0] - clipped[k, 0])
                clipped[k] = o + f * (clipped[k] - o)
        az = np.arctan2(clipped[:, 1], clipped[:, 0])
        cols = _span(*g.col_az, float(az.min()), float(az.max()))
        if cols is None:
            continue
        p1, p2 = seg[:2], seg[2:]
        e = p2 - p1
        length2 = float(e @ e)
        if length2 < 1e-12:
            continue
        n = np.array([-e[1], e[0]])
        ddx, ddy, ddz = dx[:, cols], dy[:, cols], g.rz[:, cols]
        den = n[0] * ddx + n[1] * ddy
        num = float(n @ (p1 - [x0, y0]))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        hx, hy = x0 + t * ddx, y0 + t * ddy
        u = ((hx - p1[0]) * e[0] + (hy - p1[1]) * e[1]) / length2
        z = h + t * ddz
        dsub = depth[:, cols]
        m = (t > 1e-4) & (u >= 0) & (u <= 1) & (z >= 0) & (z <= WALL_HEIGHT) & (t < dsub)
        if not m.any():
            continue
        facing = abs(float(n @ light)) / np.sqrt(length2)
        shade = 0.72 + 0.28 * facing
        along = u * np.sqrt(length2)
        stripe = np.where((along % 2.0) < 0.12, 0.78, 1.0)          # posts every 2 m
        base = np.where(z < 0.12, 0.6, 1.0)                           # skirting board
        k = (shade * stripe * base)[m][:, None]
        col = np.array(s.wall, np.float32)[None] * k
        sub = img[:, cols]
        sub[m] = _fog(col, (t * g.norm[:, cols])[m], s)
        dsub[m] = t[m]

    # pedestrians: cylinder body + sphere head, nearest first is not needed (z-buffer)
    for i in np.flatnonzero(ped_active):
        cxp, cyp = float(ped_pos[i, 0]), float(ped_pos[i, 1])
        r = float(ped_radius[i])
        height = float(appearance.height[i])
        rel = to_robot_frame(np.array([cxp, cyp]), pose_arr)
        rho = float(np.hypot(rel[0], rel[1]))
        if rel[0] + r < 0 or rho - r > cam.far_m:
            continue
        if rho <= r + 1e-3:
            cols = slice(0, cam.width)
            rows = slice(0, cam.height)
        else:
            phi = float(np.arctan2(rel[1], rel[0]))
            half = float(np.arcsin(min(1.0, r / rho)))
            cols = _span(*g.col_az, phi - half, phi + half)
            near, far = max(rho - r, 1e-3), rho + r
            el_top = np.arctan2(height - h, near if height > h else far)
            el_bot = np.arctan2(-h, near)
            rows = _span(*g.row_el, float(el_bot), float(el_top))
            if cols is None or rows is None:
                continue
        ddx, ddy, ddz = dx[rows, cols], dy[rows, cols], g.rz[rows, cols]
        dsub = depth[rows, cols]
        sub = img[rows, cols]
        ox, oy = x0 - cxp, y0 - cyp
        # body: vertical cylinder up to the shoulders
        A = g.hnorm2[rows, cols]
        B = 2.0 * (ddx * ox + ddy * oy)
        C = ox * ox + oy * oy - r * r
        disc = B * B - 4.0 * A * C
        hitc = disc >= 0
        t = (-B - np.sqrt(np.maximum(disc, 0))) / (2.0 * A)
        z = h + t * ddz
        top = height - 0.26
        m = hitc & (t > 1e-4) & (z >= 0) & (z <= top) & (t < dsub)
        if m.any():
            nx, ny = (ox + t * ddx) / r, (oy + t * ddy) / r
            lam = np.maximum(0, nx * light[0] + ny * light[1])
            head_on = np.maximum(0, -(nx * ddx + ny * ddy) / np.sqrt(A))
            k = (0.35 + 0.3 * lam + 0.35 * head_on)[..., None]
            cloth = np.where((z < 0.47 * height)[..., None], appearance.trousers[i].astype(np.float32),
                             appearance.shirt[i].astype(np.float32))
            col = cloth * k
            sub[m] = _fog(col[m], (t * g.norm[rows, cols])[m], s)
            dsub[m] = t[m]
        # head: sphere above the shoulders
        rh = 0.115
        oz = h - (height - rh)
        A3 = g.norm[rows, cols] ** 2
        B3 = 2.0 * (ddx * ox + ddy * oy + ddz * oz)
        C3 = ox * ox + oy * oy + oz * oz - rh * rh
        disc = B3 * B3 - 4.0 * A3 * C3
        t = (-B3 - np.sqrt(np.maximum(disc, 0))) / (2.0 * A3)
        m = (disc >= 0) & (t > 1e-4) & (t < dsub)
        if m.any():
            nz = (oz + t * ddz) / rh
            k = (0.55 + 0.45 * np.clip(nz, 0, 1))[..., None]
            col = appearance.skin[i].astype(np.float32)[None, None] * k
            sub[m] = _fog(col[m], (t * g.norm[rows, cols])[m], s)
            dsub[m] = t[m]
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
