"""`n2n deploy ros` against a loopback rosbridge v2 server (tests/rosbridge_server.py) with a fake
robot behind it: the protocol, the planning and command rates, the watchdog, reconnects, SIGTERM,
the bad inputs the issue names and the recording."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("roslibpy")
pytest.importorskip("websockets")

from rosbridge_server import FakeRosbridge, Robot  # noqa: E402
from fixtures import fake_run  # noqa: E402
from test_navigator import _student, tiny_cfg  # noqa: E402

from n2n.cli import main  # noqa: E402
from n2n.deploy import Navigator  # noqa: E402
from n2n.deploy.ros_node import Controller, Inbox, RosConfig, clamp, run_ros  # noqa: E402
from n2n.errors import UserError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STEP_M = 0.4   # the tiny policy's plan: waypoints every 0.4 m straight ahead (0.8 m/s at 2 Hz)


def forward_student(cfg):
    """A random-init tiny Student whose output layer is set so it plans straight ahead: the
    node's behaviour (does it drive, does it stop) is then visible in the Twists."""
    student = _student(cfg)
    last = student.decoder.net[-1]
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.copy_(torch.tensor([[STEP_M * k, 0.0] for k in range(1, 6)]).reshape(-1))
    return student


def navigator() -> Navigator:
    cfg = tiny_cfg()
    return Navigator(forward_student(cfg), cfg)


def settings(server: FakeRosbridge, **kw) -> RosConfig:
    return RosConfig(url=server.url, reconnect_initial_s=0.1, reconnect_max_s=0.5, connect_timeout_s=3.0,
                     **kw).check()


class Background:
    """run_ros on a thread, bounded by max_ticks; stop() ends it early."""

    def __init__(self, nav, cfg, max_ticks, **kw):
        self.stop_event, self.summary, self.error = threading.Event(), None, None
        self.thread = threading.Thread(target=self._run, args=(nav, cfg, max_ticks, kw), daemon=True)
        self.thread.start()

    def _run(self, nav, cfg, max_ticks, kw):
        try:
            self.summary = run_ros(nav, cfg, stop=self.stop_event, max_ticks=max_ticks, **kw)
        except BaseException as exc:   # handed to the test
            self.error = exc

    def join(self, timeout=30):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the node did not stop"
        if self.error is not None:
            raise self.error
        return self.summary


def wait_for(cond, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def rate(times) -> float:
    return (len(times) - 1) / (times[-1] - times[0])


# ----------------------------------------------------------------------------- the protocol and rates

def test_camera_at_10hz_with_a_goal_plans_at_the_policy_rate_and_commands_at_the_control_rate(tmp_path):
    nav = navigator()
    with FakeRosbridge(Robot(camera_hz=10.0, goal=(8.0, 0.0))) as srv:
        cfg = settings(srv)
        summary = run_ros(nav, cfg, max_ticks=32, record=tmp_path / "run-rec", log_file=tmp_path / "steps.jsonl")
        assert srv.errors == []
        # the protocol: advertised before publishing, subscribed with the types n2n reads
        ops = [o for _, o in srv.ops]
        adv = {o["topic"]: o["type"] for o in ops if o["op"] == "advertise"}
        assert adv == {"/cmd_vel": "geometry_msgs/Twist", "/n2n/plan": "nav_msgs/Path"}
        first_publish = next(i for i, o in enumerate(ops) if o["op"] == "publish")
        assert all(o["op"] != "advertise" for o in ops[first_publish:])
        subs = {o["topic"]: o for o in ops if o["op"] == "subscribe"}
        assert {t: o["type"] for t, o in subs.items()} == {
            "/camera/image_raw/compressed": "sensor_msgs/CompressedImage", "/odom": "nav_msgs/Odometry",
            "/goal_pose": "geometry_msgs/PoseStamped"}
        assert all(o["queue_length"] == 1 for o in subs.values())   # only the newest frame waits for us
        # the rates: a plan every frame period (0.5 s), a Twist every control tick (0.1 s)
        plans = [r.t for r in srv.messages("/n2n/plan")]
        twists = srv.twists()
        driving = [t for t, v, _ in twists if v > 0]
    assert len(plans) >= 4 and abs(rate(plans) - 2.0) < 0.4, plans
    assert abs(rate(driving) - 10.0) < 2.0
    assert summary.plans == len(plans) and summary.ticks == 32 and summary.errors == 0
    # towards the goal straight ahead, clamped to v_max, the last command zero
    assert max(v for _, v, _ in twists) == pytest.approx(cfg.v_max)
    assert all(abs(w) <= cfg.w_max for _, _, w in twists)
    assert twists[-1][1:] == (0.0, 0.0)
    plan = srv.messages("/n2n/plan")[-1].msg
    assert plan["header"]["frame_id"] == "odom" and "sec" in plan["header"]["stamp"]   # ROS 2 stamps, as the robot's
    assert len(plan["poses"]) == 5
    lines = [json.loads(x) for x in (tmp_path / "steps.jsonl").read_text().splitlines()]
    assert len(lines) == 32 and sum(x["plan_ms"] is not None for x in lines) == summary.plans
    # the recording: what the node received and sent, in standard ROS 2 types
    from rosbags.highlevel import AnyReader

    with AnyReader([tmp_path / "run-rec"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == {"/camera/image/compressed": "sensor_msgs/msg/CompressedImage", "/odom": "nav_msgs/msg/Odometry",
                     "/goal_pose": "geometry_msgs/msg/PoseStamped", "/cmd_vel": "geometry_msgs/msg/Twist",
                     "/n2n/plan": "nav_msgs/msg/Path"}
    assert counts["/cmd_vel"] == summary.published and counts["/n2n/plan"] == summary.plans
    assert counts["/camera/image/compressed"] >= 25   # 10 Hz over ~3 s


def test_a_ros1_robot_gets_ros1_stamps():
    with FakeRosbridge(Robot(ros1=True, goal=(9.0, 0.0))) as srv:
        summary = run_ros(navigator(), settings(srv), max_ticks=8)
        plans = srv.messages("/n2n/plan")
    assert summary.plans >= 1 and plans
    header = plans[-1].msg["header"]
    assert set(header["stamp"]) == {"secs", "nsecs"} and "seq" in header and header["frame_id"] == "odom"
    assert abs(header["stamp"]["secs"] - time.time()) < 30   # the odometry's stamp, the robot's clock


def test_a_stale_camera_stops_the_robot_within_the_limit():
    limit = 0.3
    with FakeRosbridge(Robot(goal=(20.0, 0.0))) as srv:
        node = Background(navigator(), settings(srv, camera_timeout_s=limit), max_ticks=60)
        wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), what="the robot to drive")
        srv.camera_on.clear()
        paused = time.monotonic()
        wait_for(lambda: any(t > paused and v == 0 for t, v, _ in srv.twists()), what="a zero Twist")
        time.sleep(0.4)
        node.stop_event.set()
        summary = node.join()
        after = [(t - paused, v, w) for t, v, w in srv.twists() if t > paused]
    first_zero = next(dt for dt, v, w in after if v == 0 and w == 0)
    # the newest frame came at most one camera period (0.1 s) before the pause; one tick (0.1 s) to notice
    assert first_zero <= limit + 0.1 + 0.15, after
    assert all(v == 0 and w == 0 for dt, v, w in after if dt > limit + 0.25)
    assert summary.stopped.get("stale camera", 0) >= 3


def test_the_watchdog_limits_are_the_configured_ones():
    """The ages at which the controller stops, the clamp, and the plan's age, with a fake clock."""
    now = [100.0]
    inbox = Inbox(clock=lambda: now[0])
    cfg = RosConfig(camera_timeout_s=0.5, odom_timeout_s=0.25, v_max=0.3, w_max=0.7).check()
    ctl = Controller(navigator(), cfg, inbox)
    with FakeRosbridge(Robot()) as srv:
        cam = srv.camera_msg()
    odom = {"header": {"frame_id": "odom"}, "pose": {"pose": {"position": {"x": 0, "y": 0},
                                                              "orientation": {"z": 0.0, "w": 1.0}}}}
    inbox.put(cfg.odom_topic, odom)
    inbox.put(cfg.camera_topic, cam)
    inbox.put(cfg.goal_topic, {"header": {"frame_id": "odom"}, "pose": {"position": {"x": 9.0, "y": 0.0}}})
    step = ctl.tick(now[0])
    assert step.state == "driving" and step.v == pytest.approx(0.3)
    now[0] += 0.24
    assert ctl.tick(now[0]).state == "driving"            # odometry 0.24 s old: within 0.25
    now[0] += 0.02
    assert ctl.tick(now[0]).state == "stale odometry"     # 0.26 s
    now[0] += 0.23                                        # camera 0.49 s old
    inbox.put(cfg.odom_topic, odom)
    assert ctl.tick(now[0]).state == "driving"
    now[0] += 0.02                                        # camera 0.51 s old
    inbox.put(cfg.odom_topic, odom)
    step = ctl.tick(now[0])
    assert (step.state, step.v, step.w) == ("stale camera", 0.0, 0.0)
    assert clamp(2.0, -3.0, 0.3, 0.7) == (0.3, -0.7) and clamp(-1.0, float("nan"), 0.3, 0.7) == (0.0, 0.0)


def test_a_plan_older_than_its_timeout_is_not_tracked():
    now = [0.0]
    inbox = Inbox(clock=lambda: now[0])
    cfg = RosConfig(plan_timeout_s=0.8, camera_timeout_s=5.0, odom_timeout_s=5.0).check()
    ctl = Controller(navigator(), cfg, inbox)
    with FakeRosbridge(Robot()) as srv:
        cam = srv.camera_msg()
    odom = {"header": {"frame_id": "odom"}, "pose": {"pose": {"position": {"x": 0, "y": 0},
                                                              "orientation": {"z": 0.0, "w": 1.0}}}}
    for msg, topic in ((odom, cfg.odom_topic), (cam, cfg.camera_topic),
                       ({"header": {"frame_id": "odom"}, "pose": {"position": {"x": 9.0, "y": 0.0}}}, cfg.goal_topic)):
        inbox.put(topic, msg)
    assert ctl.tick(0.0).plan_ms is not None
    now[0] = 0.79   # no new frame: no new plan; the old one is still young enough
    inbox.put(cfg.odom_topic, odom)
    assert ctl.tick(0.79).state == "driving"
    now[0] = 0.81
    inbox.put(cfg.odom_topic, odom)
    assert ctl.tick(0.81).state == "no fresh plan"


@pytest.mark.parametrize("limits", [{}, {"camera_timeout_s": 5.0, "odom_timeout_s": 5.0, "plan_timeout_s": 5.0}],
                         ids=["default", "data-still-fresh"])
def test_a_server_restart_reconnects_and_says_zero_first(limits):
    """With the default limits the data go stale while the link is down; with long ones they do
    not, and only the node's own zero on every new connection makes the first command zero."""
    with FakeRosbridge(Robot(goal=(20.0, 0.0))) as srv:
        node = Background(navigator(), settings(srv, **limits), max_ticks=120)
        wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), what="the robot to drive")
        srv.restart(down_s=0.5)
        wait_for(lambda: any(r.connection == 2 and r.msg["linear"]["x"] > 0 for r in srv.messages("/cmd_vel")),
                 timeout=15, what="driving again after the reconnect")
        node.stop_event.set()
        summary = node.join()
        assert srv.errors == []
        second = [r.msg["linear"]["x"] for r in srv.messages("/cmd_vel") if r.connection == 2]
        resubscribed = {o["topic"] for c, o in srv.client_ops("subscribe") if c == 2}
    assert srv.connections == 2 and summary.disconnects == 1 and summary.connections == 2
    assert second[0] == 0.0   # the first command on the new link is zero
    assert resubscribed == {"/camera/image_raw/compressed", "/odom", "/goal_pose"}


def test_a_link_that_goes_silent_is_dropped_by_its_pings_and_reconnected():
    with FakeRosbridge(Robot(goal=(30.0, 0.0))) as srv:
        node = Background(navigator(), settings(srv, ping_s=0.5), max_ticks=200)
        wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), what="the robot to drive")
        srv.freeze(2.5)   # longer than the 1 s ping timeout
        time.sleep(2.6)
        wait_for(lambda: any(r.connection >= 2 and r.msg["linear"]["x"] > 0 for r in srv.messages("/cmd_vel")),
                 timeout=15, what="driving again on a new link")
        node.stop_event.set()
        summary = node.join()
    assert summary.disconnects >= 1 and summary.stopped.get("stale camera", 0) + summary.stopped.get(
        "stale odometry", 0) >= 5   # while silent the watchdog stopped the robot


@pytest.mark.slow
def test_sigterm_sends_a_last_zero_twist(tmp_path):
    cfg = tiny_cfg()
    run = fake_run(tmp_path / "run", cfg, forward_student(cfg).state_dict())
    with FakeRosbridge(Robot(goal=(30.0, 0.0))) as srv:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([sys.executable, "-m", "n2n.cli", "deploy", "ros", str(run), "--url", srv.url,
                                 "--threads", "1", "--max-ticks", "3000"], env=env, cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), timeout=60, what="the robot to drive")
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        time.sleep(0.2)
        twists = srv.twists()
    assert proc.returncode == 0, err
    assert twists[-1][1:] == (0.0, 0.0) and any(v > 0 for _, v, _ in twists)
    assert "n2n deploy ros:" in out


# ----------------------------------------------------------------------------- bad inputs

def test_an_unknown_topic_type_is_one_line_before_anything_loads(capsys):
    assert main(["deploy", "ros", "no-such-run", "--camera-type", "sensor_msgs/LaserScan"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "sensor_msgs/LaserScan" in err and "sensor_msgs/CompressedImage" in err


def test_a_topic_of_another_type_on_the_robot_is_one_line():
    with FakeRosbridge(Robot(types={"/odom": "geometry_msgs/msg/PoseStamped"})) as srv:
        with pytest.raises(UserError, match=r"topic /odom has type geometry_msgs/msg/PoseStamped on the robot"):
            run_ros(navigator(), settings(srv), max_ticks=5)
        assert srv.messages("/cmd_vel") == []


@pytest.mark.parametrize("camera_type, fmt", [("sensor_msgs/CompressedImage", "h264"),
                                              ("sensor_msgs/Image", "16UC1")])
def test_a_camera_encoding_it_cannot_decode_is_one_line_and_the_robot_stops(camera_type, fmt):
    with FakeRosbridge(Robot(camera_type=camera_type, camera_format=fmt)) as srv:
        with pytest.raises(UserError, match=rf"camera topic .* {fmt!r} cannot be decoded"):
            run_ros(navigator(), settings(srv, camera_type=camera_type), max_ticks=40)
        twists = srv.twists()
    assert twists and all(v == 0 and w == 0 for _, v, w in twists)


@pytest.mark.parametrize("camera_type, fmt", [("sensor_msgs/CompressedImage", "png"), ("sensor_msgs/Image", "bgr8")])
def test_the_encodings_it_reads_drive_and_the_overlay_shows_the_plan(camera_type, fmt, capsys):
    import base64
    import io

    from PIL import Image

    with FakeRosbridge(Robot(camera_type=camera_type, camera_format=fmt, goal=(9.0, 0.0))) as srv:
        summary = run_ros(navigator(), settings(srv, camera_type=camera_type, overlay_topic="/n2n/overlay"),
                          max_ticks=12, progress=True)
        overlays = srv.messages("/n2n/overlay")
        assert srv.errors == []
    assert summary.plans >= 2 and any(v > 0 for _, v, _ in srv.twists())
    assert len(overlays) == summary.plans
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(overlays[-1].msg["data"]))).convert("RGB")).astype(int)
    assert img.shape == (48, 64, 3)
    green = (img[..., 1] > 180) & (img[..., 0] < 120) & (img[..., 2] < 140)   # the fake camera has no green
    assert green.sum() >= 10
    status = capsys.readouterr().err
    assert "\rconnected | camera " in status and "| driving" in status


def test_an_exported_backend_drives_the_robot_too():
    cfg = tiny_cfg()
    nav = Navigator(forward_student(cfg), cfg, backend="torchscript")
    with FakeRosbridge(Robot(goal=(9.0, 0.0))) as srv:
        summary = run_ros(nav, settings(srv), max_ticks=12)
    assert summary.plans >= 2 and summary.errors == 0 and any(v > 0 for _, v, _ in srv.twists())


def test_an_unreachable_server_names_the_url_and_what_to_check(tmp_path, capsys):
    cfg = tiny_cfg()
    run = fake_run(tmp_path / "run", cfg, forward_student(cfg).state_dict())
    srv = FakeRosbridge().start()
    url = srv.url
    srv.stop()   # a port nobody listens on
    t0 = time.monotonic()
    assert main(["deploy", "ros", str(run), "--url", url, "--connect-timeout", "1",
                 "--record", str(tmp_path / "rec")]) == 2
    assert time.monotonic() - t0 < 15
    err = capsys.readouterr().err.strip().splitlines()
    line = [x for x in err if x.startswith("n2n: error")]
    assert len(line) == 1 and url in line[0] and "rosbridge_server" in line[0] and "firewall" in line[0]
    assert not (tmp_path / "rec").exists()


def test_a_goal_in_a_frame_it_does_not_know_is_one_line_and_the_loop_goes_on(caplog):
    caplog.set_level(logging.WARNING, logger="n2n.ros")
    with FakeRosbridge(Robot(goal=(5.0, 0.0), goal_frame="map")) as srv:
        node = Background(navigator(), settings(srv), max_ticks=30)
        wait_for(lambda: len(srv.twists()) >= 10, what="ten Twists")
        assert all(v == 0 for _, v, _ in srv.twists())
        srv.publish_goal(5.0, 0.0, frame="odom")
        wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), what="driving to the goal in the odometry frame")
        summary = node.join()
    warned = [r.getMessage() for r in caplog.records if "frame 'map'" in r.getMessage()]
    assert len(warned) == 1 and "odometry frame 'odom'" in warned[0]
    assert summary.errors == 0 and summary.stopped["waiting for goal"] >= 5 and summary.ticks == 30


def test_a_failing_step_sends_zero_and_the_loop_goes_on(monkeypatch):
    nav = navigator()
    real, calls = nav.step, []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("the GPU fell off")
        return real(*a, **k)

    monkeypatch.setattr(nav, "step", flaky)
    with FakeRosbridge(Robot(goal=(20.0, 0.0))) as srv:
        summary = run_ros(nav, settings(srv), max_ticks=25)
        twists = srv.twists()
    assert summary.errors == 1 and summary.stopped["error: RuntimeError"] == 1 and len(calls) >= 3
    i = next(k for k, (_, v, _) in enumerate(twists) if v > 0)
    assert any(v == 0 for _, v, _ in twists[i:]) and twists[-2][1] > 0   # stopped once, then drove on


def test_frames_that_do_not_decode_stop_the_robot_and_the_loop_goes_on(caplog):
    caplog.set_level(logging.ERROR, logger="n2n.ros")
    with FakeRosbridge(Robot(corrupt=True)) as srv:
        summary = run_ros(navigator(), settings(srv), max_ticks=15)
        twists = srv.twists()
    assert summary.ticks == 15 and summary.errors >= 5 and summary.plans == 0
    assert all(v == 0 and w == 0 for _, v, w in twists) and len(twists) >= 15
    assert any("CameraError" in r.getMessage() and "does not decode" in r.getMessage() for r in caplog.records)


def test_settings_from_yaml_and_their_mistakes(tmp_path):
    good = tmp_path / "robot.yaml"
    good.write_text("ros:\n  camera_topic: /cam/compressed\n  v_max: 0.3\n")
    assert RosConfig(**RosConfig.from_yaml(good)).check().v_max == 0.3
    bad = tmp_path / "bad.yaml"
    bad.write_text("ros:\n  camera_timout_s: 0.2\n")
    with pytest.raises(UserError, match="unknown key ros.camera_timout_s; did you mean 'camera_timeout_s'"):
        RosConfig.from_yaml(bad)
    with pytest.raises(UserError, match="--camera-timeout must be a number > 0"):
        RosConfig(camera_timeout_s=0).check()
    for url in ("localhost:9090", "ws://robot:port", "http://robot:9090", 9090):
        with pytest.raises(UserError, match="ws://HOST:PORT"):
            RosConfig(url=url).check()
    with pytest.raises(UserError, match="--v-max must be a number > 0, got True"):
        RosConfig(v_max=True).check()
    with pytest.raises(UserError, match="explore must be true or false"):
        RosConfig(explore="yes").check()
    with pytest.raises(UserError, match="starts with '/'"):
        RosConfig(odom_topic="odom").check()
