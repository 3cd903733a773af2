"""How fast `n2n deploy ros` reacts, against the tests' loopback rosbridge server (127.0.0.1):
the time from the camera's last frame to the first zero Twist the robot receives, and from a
restarted rosbridge to the first command on the new link; the tiny policy's plan and tick times.

    .venv/bin/python benchmarks/bench_ros_watchdog.py [--repeats 5]

Prints one JSON object (docs/deployment.md quotes it, with the load average it ran under)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from rosbridge_server import FakeRosbridge, Robot  # noqa: E402
from test_ros_node import Background, navigator, settings, wait_for  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--camera-timeout", type=float, default=0.5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    stale, reconnect, plan_ms, step_ms = [], [], [], []
    for _ in range(args.repeats):
        with FakeRosbridge(Robot(goal=(50.0, 0.0))) as srv:
            node = Background(navigator(), settings(srv, camera_timeout_s=args.camera_timeout), max_ticks=400)
            wait_for(lambda: any(v > 0 for _, v, _ in srv.twists()), what="driving")
            last_frame = time.monotonic()
            srv.camera_on.clear()
            wait_for(lambda: any(t > last_frame and v == 0 for t, v, _ in srv.twists()), what="zero")
            stale.append(next(t for t, v, _ in srv.twists() if t > last_frame and v == 0) - last_frame)
            srv.camera_on.set()
            wait_for(lambda: srv.twists()[-1][1] > 0, what="driving again")
            srv.stop()
            time.sleep(0.5)
            srv.start()
            up = time.monotonic()
            wait_for(lambda: any(r.connection == 2 for r in srv.messages("/cmd_vel")), timeout=20, what="reconnect")
            reconnect.append(next(r.t for r in srv.messages("/cmd_vel") if r.connection == 2) - up)
            node.stop_event.set()
            s = node.join()
            plan_ms += s.plan_ms
            step_ms += s.step_ms

    def stats(xs):
        return {"median": round(float(np.median(xs)), 3), "max": round(float(np.max(xs)), 3)}

    print(json.dumps({"camera_timeout_s": args.camera_timeout, "stale_to_zero_s": stats(stale),
                      "restart_to_command_s": stats(reconnect), "plan_ms": stats(plan_ms), "tick_ms": stats(step_ms),
                      "loadavg": open("/proc/loadavg").read().split()[:3]}))


if __name__ == "__main__":
    main()
