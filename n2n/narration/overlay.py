"""The frame a narrator looks at: the current image with the robot's next waypoints drawn on it.

The paper prompts its VLM with the frame and the next 2.5 s of waypoints projected onto it; the
same picture is what ``n2n data show`` writes, so what a user inspects is what the VLM saw.
"""
from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from n2n.ingest import gnm
from n2n.sim.camera import CameraModel
from n2n.sim.geometry import to_robot_frame

HORIZON_S = 2.5          # seconds of future drawn (the paper's 5 waypoints at 2 Hz)
DEFAULT_FPS = 2.0        # datasets without dataset.yaml: the embedded generator's rate


@dataclass(frozen=True)
class Frame:
    """One sample of a GNM folder, ready to draw: the image and the future path in its frame."""

    traj: str
    index: int
    image_path: Path
    waypoints: np.ndarray        # (K, 2) robot frame at this frame, metres, x forward, y left
    camera: CameraModel


def horizon_frames(fps: float | None) -> int:
    """How many future frames cover HORIZON_S at the dataset's rate."""
    return max(1, int(round(HORIZON_S * float(fps or DEFAULT_FPS))))


def dataset_camera(data_dir: Path, traj_dir: Path, image_size: tuple[int, int]) -> CameraModel:
    """The camera from dataset.yaml, else the trajectory's scene.json, else the default pinhole."""
    meta = gnm.read_meta(data_dir)
    if "camera" in meta:
        return CameraModel.from_dict(meta["camera"], image_size)
    scene_path = traj_dir / "scene.json"
    if scene_path.is_file():
        scene = json.loads(scene_path.read_text())
        if "camera" in scene:
            return CameraModel.from_dict(scene["camera"], image_size)
    return CameraModel.default(image_size)


def future_waypoints(position: np.ndarray, yaw: np.ndarray, index: int, count: int) -> np.ndarray:
    """The next ``count`` positions after ``index`` in the robot frame at ``index``."""
    pose = np.array([position[index, 0], position[index, 1], yaw[index]])
    future = position[index + 1: index + 1 + count]
    return to_robot_frame(future, pose) if len(future) else np.zeros((0, 2))


def draw_overlay(img: Any, waypoints: np.ndarray, camera: CameraModel, scale: int = 1,
                 label: str | None = None) -> Any:
    """A PIL image ``scale`` times larger with the path (red line) and waypoints (red to yellow
    dots, nearest first) projected onto the ground; points behind the camera are left out."""
    from PIL import Image, ImageDraw
    w0, h0 = img.size
    k = int(scale)
    big = img.convert("RGB").resize((w0 * k, h0 * k), Image.NEAREST)
    draw = ImageDraw.Draw(big)
    if len(waypoints):
        # start the path a little ahead of the robot (its own footprint is below the image)
        path = np.concatenate([[[0.35, 0.0]], np.asarray(waypoints, float)])
        uv, ok = camera.project(path)
        ok &= path[:, 0] > 0.05
        pts = [(float(u * k), float(v * k)) for (u, v), good in zip(uv, ok) if good]
        if len(pts) >= 2:
            draw.line(pts, fill=(255, 40, 40), width=max(2, k // 2))
        r = max(3, k)
        for j, ((u, v), good) in enumerate(zip(uv[1:], ok[1:])):
            if good:
                c = (255, int(220 * j / max(len(waypoints) - 1, 1)), 40)
                draw.ellipse([u * k - r, v * k - r, u * k + r, v * k + r], fill=c, outline=(0, 0, 0))
    if label:
        draw.text((4, 4), label, fill=(255, 255, 255))
    return big


def scale_for(width: int, target: int) -> int:
    """The integer upscaling that brings ``width`` to at least ``target`` pixels."""
    return max(1, math.ceil(target / max(1, width)))


def overlay_jpeg(frame: Frame, target_width: int = 480, quality: int = 90) -> bytes:
    """The overlay of ``frame`` as JPEG bytes (what a VLM is sent); deterministic for a frame."""
    from PIL import Image
    with Image.open(frame.image_path) as img:
        img.load()
        big = draw_overlay(img, frame.waypoints, frame.camera, scale_for(img.size[0], target_width))
    buf = io.BytesIO()
    big.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
