"""``n2n deploy ros``: a trained policy drives a robot over rosbridge, behind a safety watchdog.

Three parts, each on its own thread of control:

* the link (``ros_bridge.BridgeLink``, roslibpy's thread): its callbacks only put the newest
  camera, odometry and goal message into an ``Inbox`` (and a copy into the recorder's queue);
* the control loop (``RosNode.run``, its own timer at ``control_hz``): every tick the
  ``Controller`` decides a Twist from what the inbox holds; it plans with the Navigator at the
  policy's frame period and tracks the plan with Pure Pursuit in between, as ``n2n sim`` does;
* the recorder (``mcap_recording.NodeRecorder``, its own writer thread), when asked for.

The watchdog (``Controller.tick``) commands zero velocity whenever the camera or the odometry is
older than its limit (by the time it arrived here, so the robot's clock does not matter), there
is no goal, the goal is reached, the plan is older than ``plan_timeout_s``, or a step raised;
the loop also sends zero on a reconnect, on SIGINT/SIGTERM and at exit. Every command is clamped
to ``v_max``/``w_max`` (forward only: the camera looks ahead).
"""
from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from n2n.deploy import ros_messages as rm
from n2n.deploy.ros_config import RosConfig
from n2n.errors import UserError

LOG = logging.getLogger("n2n.ros")


# ----------------------------------------------------------------------------- the inbox

class Inbox:
    """The newest message of each subscribed topic and when it arrived (``time.monotonic``).
    Written by the link's thread, read by the control loop; ``tap`` sees every message (the
    recorder's queue) and must not block."""

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 tap: Callable[[str, dict[str, Any], float], None] | None = None):
        self._lock = threading.Lock()
        self._slots: dict[str, tuple[dict[str, Any], float, int]] = {}
        self.clock, self.tap = clock, tap

    def put(self, topic: str, msg: dict[str, Any]) -> None:
        now = self.clock()
        with self._lock:
            count = self._slots[topic][2] + 1 if topic in self._slots else 1
            self._slots[topic] = (msg, now, count)
        if self.tap is not None:
            self.tap(topic, msg, now)

    def get(self, topic: str) -> tuple[dict[str, Any], float, int] | None:
        """(message, arrival time, how many have arrived) or None before the first."""
        with self._lock:
            return self._slots.get(topic)


# ----------------------------------------------------------------------------- one step

@dataclass
class Step:
    v: float
    w: float
    state: str                          # "driving", "approach", or why it stands still
    plan_ms: float | None = None        # the Navigator's time when this tick planned
    plan_world: np.ndarray | None = None  # (n, 2) the plan in the odometry frame, when it planned
    frame: np.ndarray | None = None     # the camera frame it planned on
    camera_age: float | None = None
    odom_age: float | None = None
    goal_distance: float | None = None

    @property
    def moving(self) -> bool:
        return self.v != 0.0 or self.w != 0.0


class Controller:
    """The watchdog, planner and tracker of one robot: ``tick(now) -> Step``, no network.

    Reads the inbox's newest camera (``cfg.camera_topic``), odometry and goal. The goal is a
    PoseStamped in the odometry frame; one in another frame is refused with one log line and the
    robot keeps (or starts) standing still.
    """

    def __init__(self, navigator: Any, cfg: RosConfig, inbox: Inbox):
        from n2n.config.context import context_of
        from n2n.deploy.closed_loop import goal_distance, nearest_goal_distance
        from n2n.deploy.pure_pursuit import PurePursuit, PurePursuitParams

        self.nav, self.cfg, self.inbox = navigator, cfg, inbox
        self.period = float(navigator.spec.frame_period_s)
        self.plan_timeout = cfg.plan_timeout_s or 2.0 * self.period
        self.subgoal_m = cfg.subgoal_m or goal_distance(navigator.cfg, navigator.data_info)
        self.capture_m = (nearest_goal_distance(navigator.cfg, navigator.data_info)
                          if cfg.capture_m is None else cfg.capture_m)
        self.horizon = context_of(navigator.cfg)
        self.tracker = PurePursuit(PurePursuitParams(waypoint_dt=self.period, v_max=cfg.v_max, w_max=cfg.w_max))
        self.poses: deque[np.ndarray] = deque(maxlen=max(int(navigator.context), self.horizon) + 1)
        self.goal: rm.Goal | None = None
        self._goal_count = 0
        self._camera_used = 0           # the camera message count the last plan used
        self.waypoints: np.ndarray | None = None   # robot frame at _pose0
        self._pose0 = np.zeros(3)
        self._t_plan = -math.inf
        self.odom: rm.Odom | None = None
        self.camera_checked = False

    # -------------------------------------------------------------- inputs
    def _fresh(self, topic: str, limit: float, now: float) -> tuple[dict[str, Any], float, int] | None:
        got = self.inbox.get(topic)
        if got is None or now - got[1] > limit:
            return None
        return got

    def _age(self, topic: str, now: float) -> float | None:
        got = self.inbox.get(topic)
        return None if got is None else now - got[1]

    def odom_frame(self) -> str:
        return self.cfg.odom_frame or (self.odom.frame_id if self.odom is not None else "")

    def update_goal(self) -> None:
        got = self.inbox.get(self.cfg.goal_topic)
        if got is None or got[2] == self._goal_count:
            return
        self._goal_count = got[2]
        try:
            goal = rm.read_goal(got[0])
        except ValueError as exc:
            LOG.warning("goal on %s ignored: %s", self.cfg.goal_topic, exc)
            return
        frame = self.odom_frame()
        if goal.frame_id not in ("", frame):
            # no tf over rosbridge: a goal must come in the odometry frame
            LOG.warning("goal on %s is in frame %r, which this node does not know (goals must be in the "
                        "odometry frame %r): ignored, the robot %s", self.cfg.goal_topic, goal.frame_id, frame,
                        "keeps its previous goal" if self.goal is not None else "stands still")
            return
        self.goal = goal
        LOG.info("goal (%.2f, %.2f) in %r", goal.position[0], goal.position[1], frame)

    # -------------------------------------------------------------- the step
    def stop(self, state: str, **info: Any) -> Step:
        return Step(0.0, 0.0, state, **info)

    def tick(self, now: float) -> Step:
        cfg = self.cfg
        odom_age, camera_age = self._age(cfg.odom_topic, now), self._age(cfg.camera_topic, now)
        ages = {"odom_age": odom_age, "camera_age": camera_age}
        odom_msg = self._fresh(cfg.odom_topic, cfg.odom_timeout_s, now)
        if odom_msg is None:
            return self._halt("no odometry" if odom_age is None else "stale odometry", ages)
        self.odom = rm.read_odometry(odom_msg[0])
        camera = self._fresh(cfg.camera_topic, cfg.camera_timeout_s, now)
        if camera is None:
            return self._halt("no camera" if camera_age is None else "stale camera", ages)
        self.update_goal()
        pose = self.odom.pose
        goal_robot = None
        if self.goal is not None:
            from n2n.sim.geometry import to_robot_frame

            goal_robot = to_robot_frame(self.goal.position, pose)
            ages["goal_distance"] = dist = float(np.linalg.norm(goal_robot))
            if dist <= cfg.goal_tolerance_m:
                self.waypoints = None
                return self.stop("arrived", **ages)
            if self.capture_m > 0 and dist < self.capture_m:
                return self._track(self._approach(goal_robot, pose, now), pose, now, "approach", ages)
        elif not cfg.explore:
            return self.stop("waiting for goal", **ages)
        planned: dict[str, Any] = {}
        if now - self._t_plan >= self.period - 1e-6 and camera[2] != self._camera_used:
            planned = self._plan(camera, goal_robot, pose, now)
        if self.waypoints is None or now - self._t_plan > self.plan_timeout:
            return self.stop("no fresh plan", **ages, **planned)
        return self._track(self.waypoints, pose, now, "driving", {**ages, **planned})

    def _halt(self, state: str, ages: dict[str, Any]) -> Step:
        # the window's frames would jump over the gap: start a fresh window when data come back
        self.nav.reset()
        self.poses.clear()
        self.waypoints, self._camera_used, self._t_plan = None, 0, -math.inf
        return self.stop(state, **ages)

    def _plan(self, camera: tuple[dict[str, Any], float, int], goal_robot: np.ndarray | None, pose: np.ndarray,
              now: float) -> dict[str, Any]:
        from n2n.sim.geometry import to_robot_frame

        if not self.camera_checked:
            rm.check_encoding(camera[0], self.cfg.camera_type, self.cfg.camera_topic)
            self.camera_checked = True
        frame = rm.decode_camera(camera[0], self.cfg.camera_type)
        goal = None
        if goal_robot is not None:
            d = float(np.linalg.norm(goal_robot))
            goal = goal_robot * (min(d, self.subgoal_m) / d) if d > 0 else goal_robot
        if not self.poses:
            self.poses.extend([pose.copy()] * self.poses.maxlen)
        else:
            self.poses.append(pose.copy())
        past = to_robot_frame(np.array([p[:2] for p in list(self.poses)[:-1]]), pose)
        t0 = time.perf_counter()
        wps = np.asarray(self.nav.step(frame, goal, past_waypoints=past), dtype=float)
        plan_ms = (time.perf_counter() - t0) * 1e3
        if not np.isfinite(wps).all():
            raise ValueError("the policy returned NaN or inf waypoints")
        self.waypoints, self._pose0, self._t_plan, self._camera_used = wps, pose.copy(), now, camera[2]
        from n2n.sim.geometry import to_world_frame

        return {"plan_ms": plan_ms, "plan_world": to_world_frame(wps, pose), "frame": frame}

    def _approach(self, goal_robot: np.ndarray, pose: np.ndarray, now: float) -> np.ndarray:
        """The last metres: n points on the straight line to the goal, as the simulator's final approach."""
        n = self.horizon
        self.waypoints = goal_robot[None, :] * (np.arange(1, n + 1, dtype=float)[:, None] / n)
        self._pose0, self._t_plan = pose.copy(), now
        return self.waypoints

    def _track(self, waypoints: np.ndarray, pose: np.ndarray, now: float, state: str,
               info: dict[str, Any]) -> Step:
        from n2n.sim.geometry import to_robot_frame, to_world_frame

        current = to_robot_frame(to_world_frame(waypoints, self._pose0), pose)
        origin = to_robot_frame(self._pose0[:2], pose)
        v, w = self.tracker(current, speed=self.odom.v if self.odom else None, elapsed=now - self._t_plan,
                            origin=origin)
        v, w = clamp(v, w, self.cfg.v_max, self.cfg.w_max)
        return Step(v, w, state, **info)


def clamp(v: float, w: float, v_max: float, w_max: float) -> tuple[float, float]:
    """Forward speed in [0, v_max], turn rate in [-w_max, w_max]; NaN is zero."""
    v = 0.0 if not math.isfinite(v) else min(max(float(v), 0.0), v_max)
    w = 0.0 if not math.isfinite(w) else min(max(float(w), -w_max), w_max)
    return v, w


# ----------------------------------------------------------------------------- the loop

@dataclass
class Summary:
    ticks: int = 0
    plans: int = 0
    plan_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    stopped: dict[str, int] = field(default_factory=dict)   # ticks at zero velocity, by reason
    errors: int = 0
    published: int = 0
    dropped: int = 0          # commands not sent: the link was down
    connections: int = 0
    disconnects: int = 0

    def to_json(self) -> dict[str, Any]:
        def stats(xs: list[float]) -> dict[str, float] | None:
            return {"median": float(np.median(xs)), "p95": float(np.percentile(xs, 95))} if xs else None

        return {"ticks": self.ticks, "plans": self.plans, "plan_ms": stats(self.plan_ms),
                "step_ms": stats(self.step_ms), "stopped": dict(self.stopped), "errors": self.errors,
                "published": self.published, "dropped": self.dropped, "connections": self.connections,
                "disconnects": self.disconnects}


class RosNode:
    """The control loop around a Controller and a BridgeLink (or anything with ``publish``,
    ``subscribe``, ``advertise``, ``connected``, ``connections``, ``on_connect``)."""

    def __init__(self, navigator: Any, cfg: RosConfig, link: Any, *, recorder: Any = None,
                 log_file: str | Path | None = None, progress: bool = False,
                 clock: Callable[[], float] = time.monotonic):
        self.cfg, self.link, self.recorder, self.clock = cfg, link, recorder, clock
        self.inbox = Inbox(clock, tap=recorder.tap if recorder is not None else None)
        self.controller = Controller(navigator, cfg, self.inbox)
        self.summary = Summary()
        self.progress = progress
        self._log = open(log_file, "a", buffering=1) if log_file else None
        self._zero_pending = threading.Event()   # a (re)connection: say zero before anything else
        self._ros2: bool | None = None
        self._fatal: BaseException | None = None
        self._last_state = ""

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        """Subscribe and advertise on a connected link."""
        from n2n.deploy.ros_bridge import TopicSpec

        cfg = self.cfg
        self.link.on_connect = self._zero_pending.set
        self._zero_pending.set()
        self.link.advertise(TopicSpec(cfg.cmd_vel_topic, rm.TWIST_TYPE))
        self.link.advertise(TopicSpec(cfg.plan_topic, rm.PATH_TYPE))
        if cfg.overlay_topic:
            self.link.advertise(TopicSpec(cfg.overlay_topic, "sensor_msgs/CompressedImage"))
        for name, msgtype in ((cfg.camera_topic, cfg.camera_type), (cfg.odom_topic, rm.ODOM_TYPES[0]),
                              (cfg.goal_topic, rm.GOAL_TYPES[0])):
            self.link.subscribe(TopicSpec(name, msgtype), self.inbox.put)

    def check_topic_types(self) -> None:
        """One line when the robot's rosapi reports another type for a topic this node reads."""
        cfg = self.cfg
        for name, want in ((cfg.camera_topic, cfg.camera_type), (cfg.odom_topic, rm.ODOM_TYPES[0]),
                           (cfg.goal_topic, rm.GOAL_TYPES[0])):
            have = self.link.topic_type(name)
            if not have:   # no rosapi, or nobody publishes it yet: the watchdog waits for it
                continue
            if rm.short_type(have) != want:
                flag = "--camera-type" if name == cfg.camera_topic else "the topic"
                raise UserError(f"topic {name} has type {have} on the robot, but n2n reads it as {want}: "
                                f"remap the topic or change {flag} (camera: {' or '.join(rm.CAMERA_TYPES)}; "
                                f"odometry: {rm.ODOM_TYPES[0]}; goal: {rm.GOAL_TYPES[0]})")

    # ------------------------------------------------------------------ running
    def run(self, stop: threading.Event, max_ticks: int | None = None) -> Summary:
        """Tick at ``control_hz`` until ``stop`` is set (SIGINT/SIGTERM) or ``max_ticks``; the
        last message on cmd_vel is always zero."""
        dt = 1.0 / self.cfg.control_hz
        next_t = self.clock()
        try:
            while not stop.is_set() and (max_ticks is None or self.summary.ticks < max_ticks):
                self.tick()
                if self._fatal is not None:
                    raise self._fatal
                next_t += dt
                wait = next_t - self.clock()
                if wait < -dt:   # a slow step: do not try to catch up with a burst of ticks
                    next_t, wait = self.clock(), 0.0
                stop.wait(max(wait, 0.0))
        finally:
            self.send_zero()
            if self.progress:
                print(file=sys.stderr)
            if self._log is not None:
                self._log.close()
            self.summary.connections = getattr(self.link, "connections", 0)
            self.summary.disconnects = getattr(self.link, "disconnects", 0)
        return self.summary

    def send_zero(self) -> None:
        if self.link.publish(self.cfg.cmd_vel_topic, rm.twist_msg(0.0, 0.0)):
            self.summary.published += 1
            self._record_twist(0.0, 0.0)

    def tick(self) -> Step:
        t0 = time.perf_counter()
        now = self.clock()
        try:
            step = self.controller.tick(now)
        except UserError as exc:    # e.g. the camera's encoding: the user must change something
            self._fatal = exc
            step = Step(0.0, 0.0, "error")
        except Exception as exc:    # any other failure of a step: stop the robot, keep the loop
            self.summary.errors += 1
            if self.summary.errors <= 3 or self.summary.errors % 100 == 0:
                LOG.error("step failed (%s: %s): zero velocity", type(exc).__name__, exc)
            step = Step(0.0, 0.0, f"error: {type(exc).__name__}")
        if self._zero_pending.is_set() and self.link.connected:
            self._zero_pending.clear()
            self.send_zero()
        if self.link.publish(self.cfg.cmd_vel_topic, rm.twist_msg(step.v, step.w)):
            self.summary.published += 1
            self._record_twist(step.v, step.w)
        else:
            self.summary.dropped += 1
        if step.plan_world is not None:
            self._publish_plan(step)
        s = self.summary
        s.ticks += 1
        s.step_ms.append((time.perf_counter() - t0) * 1e3)
        if step.plan_ms is not None:
            s.plans += 1
            s.plan_ms.append(step.plan_ms)
        if not step.moving:
            s.stopped[step.state] = s.stopped.get(step.state, 0) + 1
        if step.state != self._last_state:
            LOG.info("state: %s", step.state)
            self._last_state = step.state
        LOG.debug("tick %d: %s v %.3f w %.3f, %.2f ms%s", s.ticks, step.state, step.v, step.w, s.step_ms[-1],
                  "" if step.plan_ms is None else f" (plan {step.plan_ms:.2f} ms)")
        self._report(step, now, s.step_ms[-1])
        return step

    def _stamp_style(self) -> bool:
        odom = self.controller.odom
        if odom is not None and odom.ros2 is not None:
            self._ros2 = odom.ros2
        return True if self._ros2 is None else self._ros2

    def _publish_plan(self, step: Step) -> None:
        t = self.controller.odom.stamp if self.controller.odom and self.controller.odom.stamp else time.time()
        frame = self.controller.odom_frame() or "odom"
        ros2 = self._stamp_style()
        self.link.publish(self.cfg.plan_topic, rm.path_msg(step.plan_world, t, frame, ros2))
        if self.recorder is not None:
            self.recorder.plan(step.plan_world, frame)
        if self.cfg.overlay_topic and step.frame is not None:
            from n2n.deploy.ros_overlay import draw_plan

            camera = self.inbox.get(self.cfg.camera_topic)
            frame_id = str(((camera[0] if camera else {}).get("header") or {}).get("frame_id") or "camera")
            image = draw_plan(step.frame, self.controller.waypoints, self.controller.nav)
            self.link.publish(self.cfg.overlay_topic, rm.compressed_image_msg(image, t, frame_id, ros2))

    def _record_twist(self, v: float, w: float) -> None:
        if self.recorder is not None:
            self.recorder.twist(v, w)

    def _report(self, step: Step, now: float, step_ms: float) -> None:
        def age(a: float | None) -> str:
            return "-" if a is None else f"{a:.2f}s"

        if self._log is not None:
            self._log.write(json.dumps({
                "t": round(now, 4), "state": step.state, "v": round(step.v, 4), "w": round(step.w, 4),
                "step_ms": round(step_ms, 3), "plan_ms": None if step.plan_ms is None else round(step.plan_ms, 3),
                "camera_age": step.camera_age, "odom_age": step.odom_age, "goal_m": step.goal_distance}) + "\n")
        if self.progress:
            link = "connected" if self.link.connected else "DISCONNECTED"
            goal = "-" if step.goal_distance is None else f"{step.goal_distance:.1f}m"
            plan = self.summary.plan_ms[-1] if self.summary.plan_ms else float("nan")
            line = (f"{link} | camera {age(step.camera_age)} odom {age(step.odom_age)} | goal {goal} | "
                    f"plan {plan:.1f}ms | v {step.v:+.2f} w {step.w:+.2f} | {step.state}")
            print("\r" + line[:150].ljust(150), end="", file=sys.stderr, flush=True)


def run_ros(navigator: Any, cfg: RosConfig, *, record: str | Path | None = None, log_file: str | Path | None = None,
            progress: bool = False, stop: threading.Event | None = None, max_ticks: int | None = None,
            check_types: bool = True) -> Summary:
    """Connect, check the topics, run until ``stop`` (or ``max_ticks``), send zero, close."""
    from n2n.deploy.ros_bridge import BridgeLink

    if "goal_image" in getattr(navigator.net, "needs", ()):
        raise UserError("n2n deploy ros gives the policy a goal pose; this policy reads a goal image "
                        "(image-goal navigation), which the node has no topic for: use a pose-goal policy")
    link = BridgeLink(cfg.url, connect_timeout_s=cfg.connect_timeout_s, reconnect_initial_s=cfg.reconnect_initial_s,
                      reconnect_max_s=cfg.reconnect_max_s, ping_s=cfg.ping_s)
    recorder = None
    try:
        link.connect()
        if record is not None:   # after the connection: an unreachable robot leaves no empty recording
            from n2n.deploy.mcap_recording import NodeRecorder

            recorder = NodeRecorder(record, cfg)
        node = RosNode(navigator, cfg, link, recorder=recorder, log_file=log_file, progress=progress)
        if check_types:
            node.check_topic_types()
        node.start()
        return node.run(stop or threading.Event(), max_ticks=max_ticks)
    finally:
        link.close()
        if recorder is not None:
            recorder.close()
