"""MCAP recordings of closed-loop episodes (``n2n sim --record DIR``) and deployments
(``n2n deploy ros --record PATH``), in standard ROS 2 message types.

A recording is a rosbag2 bag with MCAP storage: a folder holding ``metadata.yaml`` and
``<name>.mcap``, what ``ros2 bag record -s mcap`` writes. Foxglove and ``ros2 bag play`` open
it; ``n2n data convert-bags`` reads it back. The schemas are the ROS 2 (Humble) message
definitions (``ros2msg``), the messages CDR, written by rosbags' rosbag2 writer: rosbags is
already n2n's bag reader, so no second MCAP library is needed.

Topics (the odometry frame is ``odom``, the robot's ``base_link``):

| topic | type | sim | deploy |
|---|---|---|---|
| /camera/image/compressed | sensor_msgs/msg/CompressedImage (jpeg) | each frame period | every frame received |
| /odom | nav_msgs/msg/Odometry | every 0.1 s step | every message received |
| /cmd_vel | geometry_msgs/msg/Twist | every step | every command sent |
| /n2n/plan | nav_msgs/msg/Path | each plan | each plan |
| /goal_pose | geometry_msgs/msg/PoseStamped | at the start | every goal received |
| /pedestrians | visualization_msgs/msg/MarkerArray (cylinders) | every step | — |
| /walls | visualization_msgs/msg/MarkerArray (a line list) | at the start | — |

A recording is written under a temporary name beside its target and renamed into place when
it is closed, so a target that exists is always a whole recording.
"""
from __future__ import annotations

import math
import os
import queue
import shutil
import threading
from pathlib import Path
from typing import Any

import numpy as np

from n2n.errors import UserError

CAMERA, ODOM, CMD_VEL, PLAN, GOAL = "/camera/image/compressed", "/odom", "/cmd_vel", "/n2n/plan", "/goal_pose"
PEDESTRIANS, WALLS = "/pedestrians", "/walls"
ODOM_FRAME, BASE_FRAME, CAMERA_FRAME = "odom", "base_link", "camera"
JPEG_QUALITY = 95    # as n2n data convert-bags writes its frames


def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class McapBag:
    """A rosbag2 MCAP bag being written: ``write(topic, msgtype, t_ns, message)``; ``close()``
    renames it into place. Message objects are built with ``msgs`` (below)."""

    def __init__(self, path: str | Path):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise UserError(f"--record {self.path}: exists already; give a new path (a recording is never overwritten)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # rosbags names the storage file after the folder: the temporary folder keeps the final name
        self._tmp = self.path.parent / f".tmp-{os.getpid()}-{self.path.name}" / self.path.name
        if self._tmp.parent.exists():
            shutil.rmtree(self._tmp.parent)
        self._tmp.parent.mkdir(parents=True)
        self.ts = _store()
        self.msgs = Msgs(self.ts)
        self._writer = Writer(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.count = 0

    def write(self, topic: str, msgtype: str, t_ns: int, message: Any) -> None:
        data = self.ts.serialize_cdr(message, msgtype)
        with self._lock:
            conn = self._conns.get(topic)
            if conn is None:
                conn = self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.ts)
            self._writer.write(conn, int(t_ns), data)
            self.count += 1

    def close(self) -> Path:
        with self._lock:
            self._writer.close()
            os.replace(self._tmp, self.path)
            shutil.rmtree(self._tmp.parent, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        with self._lock:
            try:
                self._writer.close()
            except Exception:   # a half-written bag is thrown away anyway
                pass
            shutil.rmtree(self._tmp.parent, ignore_errors=True)


class Msgs:
    """ROS 2 message objects from numbers (rosbags' typestore classes)."""

    def __init__(self, ts: Any):
        self.T = ts.types

    def header(self, t_ns: int, frame_id: str) -> Any:
        T = self.T
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000),
                                                                               nanosec=int(t_ns % 1_000_000_000)),
                                        frame_id=frame_id)

    def pose(self, x: float, y: float, yaw: float) -> Any:
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

    def vector(self, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def twist(self, v: float, w: float) -> Any:
        return self.T["geometry_msgs/msg/Twist"](linear=self.vector(v), angular=self.vector(z=w))

    def compressed(self, t_ns: int, jpeg: bytes, frame_id: str = CAMERA_FRAME, fmt: str = "jpeg") -> Any:
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t_ns, frame_id), format=fmt,
                                                          data=np.frombuffer(jpeg, np.uint8))

    def odometry(self, t_ns: int, pose: np.ndarray, v: float, w: float, frame_id: str = ODOM_FRAME,
                 child: str = BASE_FRAME) -> Any:
        T = self.T
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t_ns, frame_id), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(*pose[:3]), covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=self.twist(v, w), covariance=np.zeros(36)))

    def pose_stamped(self, t_ns: int, x: float, y: float, yaw: float, frame_id: str = ODOM_FRAME) -> Any:
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns, frame_id), pose=self.pose(x, y, yaw))

    def path(self, t_ns: int, points: np.ndarray, frame_id: str = ODOM_FRAME) -> Any:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        poses = []
        for i, (x, y) in enumerate(pts):
            step = pts[i + 1] - pts[i] if i + 1 < len(pts) else (pts[i] - pts[i - 1] if i else np.zeros(2))
            poses.append(self.pose_stamped(t_ns, x, y, math.atan2(step[1], step[0]) if step.any() else 0.0, frame_id))
        return self.T["nav_msgs/msg/Path"](header=self.header(t_ns, frame_id), poses=poses)

    def _marker(self, t_ns: int, ns: str, i: int, kind: int, frame_id: str, **kw: Any) -> Any:
        T = self.T
        fields = dict(header=self.header(t_ns, frame_id), ns=ns, id=i, type=kind, action=0,
                      pose=self.pose(0.0, 0.0, 0.0), scale=self.vector(1.0, 1.0, 1.0),
                      color=T["std_msgs/msg/ColorRGBA"](r=1.0, g=1.0, b=1.0, a=1.0),
                      lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
                      points=[], colors=[], texture_resource="",
                      texture=T["sensor_msgs/msg/CompressedImage"](header=self.header(0, ""), format="",
                                                                    data=np.zeros(0, np.uint8)),
                      uv_coordinates=[], text="", mesh_resource="",
                      mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                      mesh_use_embedded_materials=False)
        fields.update(kw)
        return T["visualization_msgs/msg/Marker"](**fields)

    def people(self, t_ns: int, positions: np.ndarray, radii: np.ndarray, heights: np.ndarray,
               frame_id: str = ODOM_FRAME) -> Any:
        """One cylinder per person present (NaN positions are absent: deleted), ids = person index."""
        T = self.T
        markers = [self._marker(t_ns, "people", -1, 0, frame_id, action=3)]   # DELETEALL, then the present ones
        for i, (p, r, h) in enumerate(zip(positions, radii, heights)):
            if not np.isfinite(p).all():
                continue
            pose = self.pose(p[0], p[1], 0.0)
            pose.position.z = float(h) / 2
            markers.append(self._marker(t_ns, "people", i, 3, frame_id, pose=pose,
                                        scale=self.vector(2 * r, 2 * r, h),
                                        color=T["std_msgs/msg/ColorRGBA"](r=0.9, g=0.4, b=0.2, a=0.9)))
        return T["visualization_msgs/msg/MarkerArray"](markers=markers)

    def walls(self, t_ns: int, segments: np.ndarray, frame_id: str = ODOM_FRAME) -> Any:
        T = self.T
        pts = [T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
               for seg in np.asarray(segments, dtype=float).reshape(-1, 4) for x, y in (seg[:2], seg[2:])]
        m = self._marker(t_ns, "walls", 0, 5, frame_id, points=pts, scale=self.vector(0.05, 0.0, 0.0),
                         color=T["std_msgs/msg/ColorRGBA"](r=0.3, g=0.3, b=0.3, a=1.0))
        return T["visualization_msgs/msg/MarkerArray"](markers=[m])


# ----------------------------------------------------------------------------- the simulator

class EpisodeRecorder:
    """``run_episode``'s recorder: ``step(ep, driver, v, w)`` before each simulator step,
    ``finish(ep)`` after the last. Timestamps are the episode's simulated time (from 0 s).

    The camera is the training camera the loop renders with, at every frame period (steps
    divisible by STEPS_PER_FRAME), as the generator records its frames; odometry is the robot's
    true pose and speed."""

    def __init__(self, path: str | Path, camera: Any):
        self.bag = McapBag(path)
        self.camera = camera
        self.path = self.bag.path

    def step(self, ep: Any, driver: Any, v: float, w: float) -> None:
        from n2n.deploy.ros_messages import encode_jpeg
        from n2n.sim.world import STEPS_PER_FRAME

        b, m = self.bag, self.bag.msgs
        t = int(round(ep.time * 1e9))
        if ep.steps == 0:
            self._scene(ep, t)
        b.write(ODOM, "nav_msgs/msg/Odometry", t, m.odometry(t, ep.robot.pose, ep.robot.v, ep.robot.w))
        if ep.steps % STEPS_PER_FRAME == 0:
            frame = ep.render(self.camera)
            b.write(CAMERA, "sensor_msgs/msg/CompressedImage", t, m.compressed(t, encode_jpeg(frame, JPEG_QUALITY)))
        wps = driver.waypoints_now(ep) if hasattr(driver, "waypoints_now") else None
        if wps is not None and getattr(driver, "replan_every", 0) and ep.steps % driver.replan_every == 0:
            from n2n.sim.geometry import to_world_frame

            b.write(PLAN, "nav_msgs/msg/Path", t, m.path(t, to_world_frame(np.asarray(wps), ep.robot.pose)))
        c = ep.crowd
        present = np.where(c.active[:, None], c.pos, np.nan)
        b.write(PEDESTRIANS, "visualization_msgs/msg/MarkerArray", t, m.people(t, present, c.radius, ep.appearance.height))
        b.write(CMD_VEL, "geometry_msgs/msg/Twist", t, m.twist(v, w))

    def _scene(self, ep: Any, t: int) -> None:
        b, m = self.bag, self.bag.msgs
        goal, route = np.asarray(ep.goal, dtype=float), np.asarray(ep.scene.route, dtype=float)
        last = route[-1] - route[-2] if len(route) > 1 else np.array([1.0, 0.0])
        b.write(GOAL, "geometry_msgs/msg/PoseStamped", t, m.pose_stamped(t, goal[0], goal[1], math.atan2(last[1], last[0])))
        b.write(WALLS, "visualization_msgs/msg/MarkerArray", t, m.walls(t, ep.scene.walls))

    def finish(self, ep: Any) -> Path:
        """The final pose (and frame, on a frame period), then the bag closed into place."""
        from n2n.deploy.ros_messages import encode_jpeg
        from n2n.sim.world import STEPS_PER_FRAME

        b, m = self.bag, self.bag.msgs
        t = int(round(ep.time * 1e9))
        b.write(ODOM, "nav_msgs/msg/Odometry", t, m.odometry(t, ep.robot.pose, ep.robot.v, ep.robot.w))
        if ep.steps % STEPS_PER_FRAME == 0:
            frame = ep.render(self.camera)
            b.write(CAMERA, "sensor_msgs/msg/CompressedImage", t, m.compressed(t, encode_jpeg(frame, JPEG_QUALITY)))
        return self.bag.close()

    def abort(self) -> None:
        self.bag.abort()


# ----------------------------------------------------------------------------- the robot

class NodeRecorder:
    """``n2n deploy ros --record``: every camera, odometry and goal message the node receives,
    every command it sends and every plan, stamped with this computer's clock when they passed
    (the messages keep the robot's header stamps). The node's threads only queue; a writer
    thread converts and writes, and a full queue drops (counted in ``dropped``) rather than wait."""

    def __init__(self, path: str | Path, cfg: Any, max_queue: int = 256):
        from n2n.deploy import ros_messages as rm

        self.rm, self.cfg = rm, cfg
        self.bag = McapBag(path)
        self.path = self.bag.path
        self.dropped = 0
        self._q: queue.Queue = queue.Queue(maxsize=max_queue)
        self._thread = threading.Thread(target=self._drain, name="n2n-record", daemon=True)
        self._thread.start()

    @staticmethod
    def _now_ns() -> int:
        import time

        return time.time_ns()

    def _put(self, item: tuple) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def tap(self, topic: str, msg: dict[str, Any], _arrived: float) -> None:
        self._put(("in", topic, msg, self._now_ns()))

    def twist(self, v: float, w: float) -> None:
        self._put(("twist", v, w, self._now_ns()))

    def plan(self, points: np.ndarray, frame_id: str) -> None:
        self._put(("plan", np.array(points, dtype=float), frame_id, self._now_ns()))

    def _drain(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            try:
                self._write(item)
            except Exception as exc:   # one bad message must not end the recording
                import logging

                logging.getLogger("n2n.ros").warning("recording: a message was not written (%s: %s)",
                                                     type(exc).__name__, exc)

    def _stamp_ns(self, msg: dict[str, Any], fallback: int) -> int:
        s = self.rm.stamp_seconds(msg.get("header"))
        return int(round(s * 1e9)) if s is not None else fallback

    def _write(self, item: tuple) -> None:
        rm, cfg, b, m = self.rm, self.cfg, self.bag, self.bag.msgs
        kind = item[0]
        if kind == "twist":
            _, v, w, t = item
            b.write(CMD_VEL, "geometry_msgs/msg/Twist", t, m.twist(v, w))
            return
        if kind == "plan":
            _, pts, frame, t = item
            b.write(PLAN, "nav_msgs/msg/Path", t, m.path(t, pts, frame))
            return
        _, topic, msg, t = item
        stamp = self._stamp_ns(msg, t)
        frame_id = str((msg.get("header") or {}).get("frame_id", ""))
        if topic == cfg.camera_topic:
            if rm.short_type(cfg.camera_type) == "sensor_msgs/CompressedImage":
                data, fmt = rm.image_bytes(msg.get("data", "")), str(msg.get("format", "jpeg"))
            else:
                data, fmt = rm.encode_jpeg(rm.decode_camera(msg, cfg.camera_type), JPEG_QUALITY), "jpeg"
            b.write(CAMERA, "sensor_msgs/msg/CompressedImage", t, m.compressed(stamp, data, frame_id or CAMERA_FRAME, fmt))
        elif topic == cfg.odom_topic:
            o = rm.read_odometry(msg)
            b.write(ODOM, "nav_msgs/msg/Odometry", t, m.odometry(stamp, o.pose, o.v, o.w, o.frame_id or ODOM_FRAME,
                                                                 str(msg.get("child_frame_id") or BASE_FRAME)))
        elif topic == cfg.goal_topic:
            g = rm.read_goal(msg)
            q = (msg.get("pose") or {}).get("orientation") or {}
            b.write(GOAL, "geometry_msgs/msg/PoseStamped", t,
                    m.pose_stamped(stamp, g.position[0], g.position[1], rm.yaw_of(q), g.frame_id or ODOM_FRAME))

    def close(self) -> Path:
        self._q.put(None)
        self._thread.join(timeout=30)
        return self.bag.close()
