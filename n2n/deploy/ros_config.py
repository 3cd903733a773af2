"""The settings of ``n2n deploy ros`` and the message types it reads and writes: standard library
only, so a mistake in them is one line before numpy, torch or roslibpy load."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from n2n.errors import UserError, did_you_mean

CAMERA_TYPES = ("sensor_msgs/CompressedImage", "sensor_msgs/Image")
ODOM_TYPES = ("nav_msgs/Odometry",)
GOAL_TYPES = ("geometry_msgs/PoseStamped",)
TWIST_TYPE = "geometry_msgs/Twist"
PATH_TYPE = "nav_msgs/Path"


def short_type(msgtype: str) -> str:
    """``pkg/msg/Name`` (ROS 2) -> ``pkg/Name`` (ROS 1), the spelling compared here."""
    parts = str(msgtype).strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return str(msgtype).strip()


def check_type(role: str, msgtype: str, allowed: tuple[str, ...], flag: str) -> str:
    """The type of a topic n2n reads, or one line naming the types it can read."""
    t = short_type(msgtype)
    if t not in allowed:
        raise UserError(f"{flag} {msgtype!r}: the {role} topic must be of type {' or '.join(allowed)} "
                        f"(ROS 2 spelling pkg/msg/Name works too)")
    return t


# ----------------------------------------------------------------------------- settings

@dataclass(frozen=True)
class RosConfig:
    """Everything ``n2n deploy ros`` takes: CLI flags, or the ``ros:`` section of ``--config``."""

    url: str = "ws://localhost:9090"
    camera_topic: str = "/camera/image_raw/compressed"
    camera_type: str = "sensor_msgs/CompressedImage"
    odom_topic: str = "/odom"
    goal_topic: str = "/goal_pose"
    cmd_vel_topic: str = "/cmd_vel"
    plan_topic: str = "/n2n/plan"
    overlay_topic: str | None = None      # an image with the plan drawn on it; None: not published
    odom_frame: str | None = None         # frame goals must be in; None: the odometry's header.frame_id
    v_max: float = 0.5                    # m/s: a first run's speed, below Pure Pursuit's 1.6
    w_max: float = 1.0                    # rad/s
    camera_timeout_s: float = 0.5         # zero velocity when the newest frame is older than this
    odom_timeout_s: float = 0.25
    plan_timeout_s: float | None = None   # None: two frame periods of the policy
    control_hz: float = 10.0              # the tracker's rate (the simulator's)
    goal_tolerance_m: float = 0.4         # arrived: stop (the simulator's GOAL_TOLERANCE)
    subgoal_m: float | None = None        # goals farther away are fed this far along the line; None: as trained
    capture_m: float | None = None        # final approach: Pure Pursuit straight to the goal; None: as trained
    explore: bool = False                 # with no goal, drive in the policy's exploration mode
    connect_timeout_s: float = 5.0
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 5.0
    ping_s: float = 1.0                   # WebSocket ping period; no answer in twice this drops the link
    backend: str = "eager"
    device: str = "cpu"

    def check(self) -> RosConfig:
        from n2n.deploy.ros_bridge import check_url

        check_url(self.url)
        for name in ("camera_type", "backend", "device", "odom_frame"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                raise UserError(f"--{flag_of(name)} must be text, got {value!r}")
        if not isinstance(self.explore, bool):
            raise UserError(f"explore must be true or false, got {self.explore!r}")
        check_type("camera", self.camera_type, CAMERA_TYPES, "--camera-type")
        for name in ("camera_topic", "odom_topic", "goal_topic", "cmd_vel_topic", "plan_topic", "overlay_topic"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value.startswith("/")):
                raise UserError(f"--{flag_of(name)} {value!r}: a topic name starts with '/'")
        positive = ("v_max", "w_max", "camera_timeout_s", "odom_timeout_s", "control_hz", "goal_tolerance_m",
                    "connect_timeout_s", "reconnect_initial_s", "reconnect_max_s", "plan_timeout_s", "subgoal_m",
                    "ping_s")
        for name in positive:
            value = getattr(self, name)
            if value is not None and not (_number(value) and value > 0):
                raise UserError(f"--{flag_of(name)} must be a number > 0, got {value!r}")
        if self.capture_m is not None and not (_number(self.capture_m) and self.capture_m >= 0):
            raise UserError(f"--capture must be a distance >= 0 m, got {self.capture_m!r}")
        return dataclasses.replace(self, camera_type=short_type(self.camera_type))

    @classmethod
    def from_yaml(cls, path: str | Path, section: str = "ros") -> dict[str, Any]:
        """The ``ros:`` section of a YAML file as RosConfig fields (unknown keys are one line)."""
        import yaml

        p = Path(path)
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise UserError(f"--config {p}: cannot read it ({type(exc).__name__}: {exc})") from None
        values = data.get(section, data) if isinstance(data, dict) else None
        if not isinstance(values, dict):
            raise UserError(f"--config {p}: expected a mapping under '{section}:'")
        fields = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in fields:
                raise UserError(f"--config {p}: unknown key {section}.{key}; {did_you_mean(str(key), fields)}")
        return dict(values)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def flag_of(name: str) -> str:
    """The CLI flag of a RosConfig field: camera_timeout_s -> camera-timeout."""
    return name.removesuffix("_s").removesuffix("_m").replace("_", "-")
