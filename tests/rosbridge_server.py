"""A loopback rosbridge v2 server for the tests: the protocol as ROSBRIDGE_PROTOCOL.md
(RobotWebTools/rosbridge_suite) defines it, with a fake robot behind it.

The server speaks JSON over a WebSocket (the ``websockets`` library) on 127.0.0.1 only, on a free
port. It implements the topic operations (advertise, unadvertise, publish both ways, subscribe
with ``type``/``throttle_rate``/``queue_length``, unsubscribe by id or all) and ``call_service``
/ ``service_response`` for rosapi's ``/rosapi/topic_type``. What the spec says is an error (a
publish on a topic the client did not advertise, an advertise or subscribe with another type
than the topic has, a message that does not conform to its type) is recorded in ``errors``
and the message dropped, so a test fails on any protocol mistake of the client.

Behind it, a robot: a unicycle driven by the last Twist on /cmd_vel, its odometry at
``odom_hz`` (ROS 2 stamps, frame ``odom``), a camera at ``camera_hz`` and a goal sent to every
new subscriber of the goal topic, as a latched topic is. Every loop is bounded and the server
stops with ``stop()`` (or the context manager).
"""
from __future__ import annotations

import asyncio
import base64
import io
import json
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image
from websockets.asyncio.server import serve

TYPES = {"/camera/image_raw/compressed": "sensor_msgs/CompressedImage", "/odom": "nav_msgs/Odometry",
         "/goal_pose": "geometry_msgs/PoseStamped", "/cmd_vel": "geometry_msgs/Twist", "/n2n/plan": "nav_msgs/Path"}


def short(t: str) -> str:
    p = t.split("/")
    return f"{p[0]}/{p[2]}" if len(p) == 3 and p[1] == "msg" else t


def stamp(t: float, ros1: bool = False) -> dict[str, int]:
    if ros1:   # ROS 1's builtin time, as rosbridge on ROS 1 sends it
        return {"secs": int(t), "nsecs": int((t % 1) * 1e9)}
    return {"sec": int(t), "nanosec": int((t % 1) * 1e9)}


def _is_vec(d: Any) -> bool:
    return isinstance(d, dict) and all(isinstance(d.get(k), (int, float)) for k in "xyz")


def conforms(msgtype: str, msg: Any) -> bool:
    """The fields n2n publishes, checked as rosbridge would when it fills the ROS message."""
    t = short(msgtype)
    if t == "geometry_msgs/Twist":
        return isinstance(msg, dict) and _is_vec(msg.get("linear")) and _is_vec(msg.get("angular"))
    if t == "nav_msgs/Path":
        poses = msg.get("poses") if isinstance(msg, dict) else None
        return isinstance(poses, list) and all(_is_vec(p["pose"]["position"]) for p in poses) and "header" in msg
    if t == "sensor_msgs/CompressedImage":
        return isinstance(msg, dict) and isinstance(msg.get("data"), str) and "format" in msg
    return isinstance(msg, dict)


@dataclass
class Received:
    t: float            # time.monotonic() at arrival
    topic: str
    msg: dict[str, Any]
    connection: int


@dataclass
class Robot:
    """What the fake robot publishes and how it moves."""

    camera_hz: float = 10.0
    odom_hz: float = 20.0
    camera_topic: str = "/camera/image_raw/compressed"
    camera_type: str = "sensor_msgs/CompressedImage"
    camera_format: str = "jpeg"        # CompressedImage format, or the raw Image encoding
    corrupt: bool = False              # camera data that do not decode (a truncated transfer)
    goal: tuple[float, float] | None = (6.0, 0.0)
    goal_frame: str = "odom"
    types: dict[str, str] = field(default_factory=dict)   # what rosapi reports (defaults: TYPES)
    rosapi: bool = True
    ros1: bool = False                 # ROS 1 stamps (secs, nsecs) instead of ROS 2's (sec, nanosec)


class FakeRosbridge:
    def __init__(self, robot: Robot | None = None):
        self.robot = robot or Robot()
        self.types = {**TYPES, self.robot.camera_topic: self.robot.camera_type, **self.robot.types}
        self.received: list[Received] = []
        self.ops: list[tuple[int, dict[str, Any]]] = []      # every client op, with its connection
        self.errors: list[str] = []
        self.connections = 0
        self.camera_on = threading.Event()
        self.camera_on.set()
        self.pose = np.zeros(3)
        self.cmd = (0.0, 0.0)
        self._subs: dict[int, dict[str, dict[str, Any]]] = {}   # connection -> sub id -> subscription
        self._adv: dict[int, dict[str, str]] = {}                # connection -> topic -> type
        self._clients: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self.port = 0
        self._frame = 0

    # ------------------------------------------------------------------ life cycle
    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> FakeRosbridge:
        self._ready.clear()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True, name="fake-rosbridge")
        self._thread.start()
        assert self._ready.wait(10), "the fake rosbridge did not start"
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self._loop = None

    def restart(self, down_s: float = 0.3) -> None:
        """Drop every connection and stop listening for ``down_s``, then listen on the same port."""
        self.stop()
        time.sleep(down_s)
        self.start()

    def freeze(self, seconds: float) -> None:
        """The server's loop stops for ``seconds``: no data, no pong, the socket still open, as
        when a cable comes loose (returns at once)."""
        assert self._loop is not None
        self._loop.call_soon_threadsafe(time.sleep, seconds)

    def __enter__(self) -> FakeRosbridge:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    async def _main(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._client, "127.0.0.1", self.port, close_timeout=1) as server:
            self.port = server.sockets[0].getsockname()[1]
            tasks = [asyncio.create_task(self._odometry()), asyncio.create_task(self._camera())]
            self._ready.set()
            await self._stop.wait()
            for t in tasks:
                t.cancel()
            server.close(close_connections=True)

    # ------------------------------------------------------------------ the protocol
    async def _client(self, ws: Any) -> None:
        with self._lock:
            self.connections += 1
            cid = self.connections
            self._subs[cid], self._adv[cid], self._clients[cid] = {}, {}, ws
        try:
            async for text in ws:
                try:
                    op = json.loads(text)
                except ValueError:
                    self.errors.append(f"not JSON: {text[:80]!r}")
                    continue
                self.ops.append((cid, op))
                await self._handle(cid, ws, op)
        except Exception:   # a client that went away: its subscriptions go with it
            pass
        finally:
            with self._lock:
                self._subs.pop(cid, None)
                self._adv.pop(cid, None)
                self._clients.pop(cid, None)

    async def _handle(self, cid: int, ws: Any, op: dict[str, Any]) -> None:
        kind, topic = op.get("op"), op.get("topic")
        if not isinstance(kind, str):
            self.errors.append(f"a message without 'op': {op}")
        elif kind == "advertise":
            if not isinstance(topic, str) or not isinstance(op.get("type"), str):
                self.errors.append(f"advertise without topic and type: {op}")
            elif topic in self.types and short(self.types[topic]) != short(op["type"]):
                self.errors.append(f"advertise {topic} as {op['type']}, the topic is {self.types[topic]}")
            else:
                self._adv[cid][topic] = op["type"]
        elif kind == "unadvertise":
            if self._adv[cid].pop(topic, None) is None:
                self.errors.append(f"unadvertise of {topic}, not advertised")
        elif kind == "publish":
            msgtype = self._adv[cid].get(topic)
            if msgtype is None:
                self.errors.append(f"publish on {topic} before advertising it")
            elif not conforms(msgtype, op.get("msg")):
                self.errors.append(f"publish on {topic}: msg does not conform to {msgtype}: {op.get('msg')}")
            else:
                self.received.append(Received(time.monotonic(), topic, op["msg"], cid))
                if topic == "/cmd_vel":
                    self.cmd = (float(op["msg"]["linear"]["x"]), float(op["msg"]["angular"]["z"]))
        elif kind == "subscribe":
            if not isinstance(topic, str):
                self.errors.append(f"subscribe without topic: {op}")
                return
            if op.get("type") and topic in self.types and short(self.types[topic]) != short(op["type"]):
                self.errors.append(f"subscribe {topic} as {op['type']}, the topic is {self.types[topic]}")
                return
            sid = str(op.get("id", topic))
            self._subs[cid][sid] = {"topic": topic, "throttle_ms": int(op.get("throttle_rate", 0) or 0),
                                    "queue_length": op.get("queue_length"), "last": -math.inf}
            if topic == "/goal_pose" and self.robot.goal is not None:   # latched: the newest goal at once
                await self._send(ws, topic, self.goal_msg())
        elif kind == "unsubscribe":
            subs = self._subs[cid]
            for sid in [s for s, v in subs.items() if v["topic"] == topic and op.get("id") in (None, s)]:
                del subs[sid]
        elif kind == "call_service":
            await self._service(ws, op)
        else:
            self.errors.append(f"unknown op {kind!r}")

    async def _service(self, ws: Any, op: dict[str, Any]) -> None:
        reply: dict[str, Any] = {"op": "service_response", "service": op.get("service")}
        if "id" in op:
            reply["id"] = op["id"]
        if op.get("service") == "/rosapi/topic_type" and self.robot.rosapi:
            reply.update(values={"type": self.types.get((op.get("args") or {}).get("topic"), "")}, result=True)
        else:
            reply.update(values=f"Service {op.get('service')} does not exist", result=False)
        await ws.send(json.dumps(reply))

    async def _send(self, ws: Any, topic: str, msg: dict[str, Any]) -> None:
        try:
            await ws.send(json.dumps({"op": "publish", "topic": topic, "msg": msg}))
        except Exception:   # closed meanwhile
            pass

    async def _publish(self, topic: str, msg: dict[str, Any]) -> None:
        now = time.monotonic()
        with self._lock:
            targets = []
            for cid, subs in self._subs.items():
                for sub in subs.values():
                    if sub["topic"] == topic and (now - sub["last"]) * 1e3 >= sub["throttle_ms"]:
                        sub["last"] = now
                        targets.append(self._clients[cid])
                        break
        for ws in targets:
            await self._send(ws, topic, msg)

    # ------------------------------------------------------------------ the robot
    def publish_goal(self, x: float, y: float, frame: str = "odom") -> None:
        self.robot.goal, self.robot.goal_frame = (x, y), frame
        if self._loop is not None:
            asyncio.run_coroutine_threadsafe(self._publish("/goal_pose", self.goal_msg()), self._loop).result(5)

    def goal_msg(self) -> dict[str, Any]:
        x, y = self.robot.goal
        return {"header": {"stamp": stamp(time.time(), self.robot.ros1), "frame_id": self.robot.goal_frame},
                "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}

    async def _odometry(self) -> None:
        dt = 1.0 / self.robot.odom_hz
        while True:
            v, w = self.cmd
            x, y, yaw = self.pose
            self.pose = np.array([x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw + w * dt])
            x, y, yaw = self.pose
            msg = {"header": {"stamp": stamp(time.time(), self.robot.ros1), "frame_id": "odom"},
                   "child_frame_id": "base_link",
                   "pose": {"pose": {"position": {"x": x, "y": y, "z": 0.0},
                                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
                            "covariance": [0.0] * 36},
                   "twist": {"twist": {"linear": {"x": v, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": w}},
                             "covariance": [0.0] * 36}}
            await self._publish("/odom", msg)
            await asyncio.sleep(dt)

    def camera_msg(self) -> dict[str, Any]:
        self._frame += 1
        rgb = np.full((48, 64, 3), 40 + self._frame % 200, np.uint8)
        rgb[:, : 8 + self._frame % 40] = (200, 30, 30)
        header = {"stamp": stamp(time.time(), self.robot.ros1), "frame_id": "camera"}
        r = self.robot
        if short(r.camera_type) == "sensor_msgs/CompressedImage":
            buf = io.BytesIO()
            Image.fromarray(rgb).save(buf, format="PNG" if r.camera_format == "png" else "JPEG")
            data = buf.getvalue()[:40] if r.corrupt else buf.getvalue()
            return {"header": header, "format": r.camera_format, "data": base64.b64encode(data).decode()}
        data = rgb[:, :, ::-1] if r.camera_format == "bgr8" else rgb
        return {"header": header, "height": 48, "width": 64, "encoding": r.camera_format, "is_bigendian": 0,
                "step": 64 * 3, "data": base64.b64encode(np.ascontiguousarray(data).tobytes()).decode()}

    async def _camera(self) -> None:
        while True:
            if self.camera_on.is_set():
                await self._publish(self.robot.camera_topic, self.camera_msg())
            await asyncio.sleep(1.0 / self.robot.camera_hz)

    # ------------------------------------------------------------------ what the tests read
    def messages(self, topic: str) -> list[Received]:
        return [r for r in self.received if r.topic == topic]

    def twists(self) -> list[tuple[float, float, float]]:
        """(arrival, v, w) of every Twist on /cmd_vel."""
        return [(r.t, r.msg["linear"]["x"], r.msg["angular"]["z"]) for r in self.messages("/cmd_vel")]

    def client_ops(self, kind: str) -> list[tuple[int, dict[str, Any]]]:
        return [(c, o) for c, o in self.ops if o.get("op") == kind]
