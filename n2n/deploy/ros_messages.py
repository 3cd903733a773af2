"""rosbridge's JSON messages to numbers and back, for ``n2n deploy ros``: the camera, odometry,
goal, Twist and Path, the same way on ROS 1 and ROS 2 robots.

rosbridge sends a message as the JSON object of its fields; ``uint8[]`` data (images) arrive as
a base64 string. ROS 1 and ROS 2 differ in the stamp's field names (``secs``/``nsecs`` against
``sec``/``nanosec``) and in how a type is spelt (``sensor_msgs/Image`` against
``sensor_msgs/msg/Image``): both are read, and what is published follows the robot's own stamps.
"""
from __future__ import annotations

import base64
import io
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from n2n.errors import UserError

from n2n.deploy.ros_config import (CAMERA_TYPES, GOAL_TYPES, ODOM_TYPES, PATH_TYPE, TWIST_TYPE,  # noqa: F401
                                   check_type, short_type)

COMPRESSED_FORMATS = ("jpeg", "jpg", "png")   # what PIL decodes of image_transport's formats


class CameraError(Exception):
    """A camera message that does not decode (truncated, corrupt): that step stops the robot."""


# ----------------------------------------------------------------------------- stamps

def stamp_seconds(header: dict[str, Any] | None) -> float | None:
    """A header's stamp in seconds (ROS 1 or ROS 2 fields), None when it has none."""
    stamp = (header or {}).get("stamp")
    if not isinstance(stamp, dict):
        return None
    if "sec" in stamp:
        return float(stamp["sec"]) + float(stamp.get("nanosec", 0)) * 1e-9
    if "secs" in stamp:
        return float(stamp["secs"]) + float(stamp.get("nsecs", 0)) * 1e-9
    return None


def is_ros2_stamp(header: dict[str, Any] | None) -> bool | None:
    """True for a ROS 2 stamp (``sec``), False for ROS 1 (``secs``), None when it cannot tell."""
    stamp = (header or {}).get("stamp")
    if isinstance(stamp, dict):
        if "sec" in stamp:
            return True
        if "secs" in stamp:
            return False
    return None


def make_header(t: float, frame_id: str, ros2: bool) -> dict[str, Any]:
    sec = int(math.floor(t))
    nsec = min(int(round((t - sec) * 1e9)), 999_999_999)
    stamp = {"sec": sec, "nanosec": nsec} if ros2 else {"secs": sec, "nsecs": nsec}
    header: dict[str, Any] = {"stamp": stamp, "frame_id": frame_id}
    if not ros2:
        header["seq"] = 0
    return header


# ----------------------------------------------------------------------------- camera

def image_bytes(data: Any) -> bytes:
    """A ``uint8[]`` field as rosbridge sends it: base64 text, or a list of numbers."""
    if isinstance(data, str):
        return base64.b64decode(data, validate=False)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    if isinstance(data, list):
        return bytes(np.asarray(data, dtype=np.uint8))
    raise CameraError(f"image data of type {type(data).__name__}, expected base64 text or a list of bytes")


def check_encoding(msg: dict[str, Any], msgtype: str, topic: str) -> None:
    """One line when the camera sends an encoding n2n cannot decode (the user must change the
    camera's output or the topic, so it stops the node)."""
    from n2n.ingest.bags import RAW_ENCODINGS

    if short_type(msgtype) == "sensor_msgs/CompressedImage":
        fmt = str(msg.get("format", "")).lower()
        # image_transport writes e.g. "jpeg", "png" or "rgb8; jpeg compressed bgr8"
        if not any(f in fmt for f in COMPRESSED_FORMATS) or "compresseddepth" in fmt.replace(" ", ""):
            raise UserError(f"camera topic {topic}: CompressedImage format {msg.get('format')!r} cannot be decoded "
                            f"(n2n reads jpeg and png; subscribe to the camera's /compressed jpeg topic or a raw "
                            f"Image topic)")
        return
    enc = str(msg.get("encoding", "")).lower()
    if enc not in RAW_ENCODINGS:
        raise UserError(f"camera topic {topic}: Image encoding {msg.get('encoding')!r} cannot be decoded "
                        f"(valid: {', '.join(RAW_ENCODINGS)})")


def decode_camera(msg: dict[str, Any], msgtype: str) -> np.ndarray:
    """An RGB uint8 (H, W, 3) frame from a CompressedImage or Image message (its encoding checked
    before with ``check_encoding``); CameraError when the bytes do not decode."""
    from n2n.ingest.bags import BagProblem, decode_image

    data = image_bytes(msg.get("data", ""))
    if short_type(msgtype) == "sensor_msgs/CompressedImage":
        raw = SimpleNamespace(data=data)
        kind = "sensor_msgs/msg/CompressedImage"
    else:
        try:
            raw = SimpleNamespace(data=data, encoding=msg["encoding"], height=int(msg["height"]),
                                  width=int(msg["width"]), step=int(msg["step"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(f"an Image message without a valid {exc} field") from None
        kind = "sensor_msgs/msg/Image"
    try:
        return np.array(decode_image(raw, kind))   # a writable copy: torch reads it without a warning
    except BagProblem as exc:
        raise CameraError(str(exc)) from None


def encode_jpeg(frame: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def compressed_image_msg(frame: np.ndarray, t: float, frame_id: str, ros2: bool) -> dict[str, Any]:
    return {"header": make_header(t, frame_id, ros2), "format": "jpeg",
            "data": base64.b64encode(encode_jpeg(frame)).decode("ascii")}


# ----------------------------------------------------------------------------- poses

@dataclass(frozen=True)
class Odom:
    pose: np.ndarray     # (3,) x, y, yaw in the odometry frame
    v: float             # m/s forward (twist.linear.x, the child frame)
    w: float             # rad/s
    frame_id: str
    stamp: float | None  # s, the robot's clock
    ros2: bool | None


@dataclass(frozen=True)
class Goal:
    position: np.ndarray  # (2,) in the goal's frame
    frame_id: str


def yaw_of(q: dict[str, Any]) -> float:
    from n2n.ingest.bags import yaw_from_quaternion

    return yaw_from_quaternion(float(q.get("x", 0.0)), float(q.get("y", 0.0)), float(q.get("z", 0.0)),
                               float(q.get("w", 1.0)))


def read_odometry(msg: dict[str, Any]) -> Odom:
    """nav_msgs/Odometry -> pose and speed; ValueError when a field is missing or not finite."""
    try:
        p, q = msg["pose"]["pose"]["position"], msg["pose"]["pose"]["orientation"]
        tw = (msg.get("twist") or {}).get("twist") or {}
        pose = np.array([float(p["x"]), float(p["y"]), yaw_of(q)])
        v = float((tw.get("linear") or {}).get("x", 0.0))
        w = float((tw.get("angular") or {}).get("z", 0.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"odometry message without a valid {exc} field") from None
    if not (np.isfinite(pose).all() and math.isfinite(v) and math.isfinite(w)):
        raise ValueError("odometry holds NaN or inf")
    header = msg.get("header") or {}
    return Odom(pose, v, w, str(header.get("frame_id", "")), stamp_seconds(header), is_ros2_stamp(header))


def read_goal(msg: dict[str, Any]) -> Goal:
    """geometry_msgs/PoseStamped -> position and frame; ValueError when it is not a pose."""
    try:
        p = msg["pose"]["position"]
        xy = np.array([float(p["x"]), float(p["y"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"goal message without a valid {exc} field") from None
    if not np.isfinite(xy).all():
        raise ValueError("goal holds NaN or inf")
    return Goal(xy, str((msg.get("header") or {}).get("frame_id", "")))


def quaternion(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def twist_msg(v: float, w: float) -> dict[str, Any]:
    return {"linear": {"x": float(v), "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": float(w)}}


def path_msg(points: np.ndarray, t: float, frame_id: str, ros2: bool) -> dict[str, Any]:
    """nav_msgs/Path through (n, 2) points of the odometry frame, each pose facing the next."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    header = make_header(t, frame_id, ros2)
    poses = []
    for i, (x, y) in enumerate(pts):
        step = pts[i + 1] - pts[i] if i + 1 < len(pts) else (pts[i] - pts[i - 1] if i else np.zeros(2))
        yaw = math.atan2(step[1], step[0]) if np.linalg.norm(step) > 1e-9 else 0.0
        poses.append({"header": header, "pose": {"position": {"x": float(x), "y": float(y), "z": 0.0},
                                                 "orientation": quaternion(yaw)}})
    return {"header": header, "poses": poses}
