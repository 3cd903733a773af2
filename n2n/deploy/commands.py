"""``n2n export``, ``n2n sim`` and ``n2n bench``."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from n2n.deploy.ros_config import flag_of
from n2n.device import resolve_device
from n2n.progress import add_progress_flag, progress_bar


def _export(args: argparse.Namespace) -> int:
    from n2n.deploy.export import export_policy, require_onnx
    from n2n.policies import load_policy

    if args.format == "onnx":
        require_onnx()   # before loading anything
    loaded = load_policy(args.run)
    cfg, art = loaded.cfg, loaded.artifact
    res = export_policy(loaded.net, cfg, args.format, args.out, check=not args.no_check, image_size=args.image_size,
                         data_info=art.data_info)
    if args.json:
        print(json.dumps({"format": res.format, "files": {k: str(v) for k, v in res.files.items()},
                          "max_abs_diff": res.max_abs_diff, "spec": res.spec.to_json(),
                          "checkpoint": str(art.path.resolve())}))
        return 0
    print(f"exported {art.path.resolve()} as {res.format}:")
    for k, v in res.files.items():
        print(f"  {k:<8} {v}")
    if res.max_abs_diff:
        print("largest |exported - PyTorch| on random inputs: "
              + ", ".join(f"{k} {v:.3g}" for k, v in res.max_abs_diff.items()))
    return 0


def _sim(args: argparse.Namespace) -> int:
    from n2n.errors import UserError

    if not args.runs and not args.expert:
        raise UserError("sim: give at least one RUN, or --expert for the simulator's expert alone "
                        "(a RUN: a sweep folder, run folder, stage folder or model.pt)")
    if args.oracle and not args.runs:
        raise UserError("sim --oracle: give a RUN; the oracle drives through that run's loop (its sub-goal "
                        "schedule, plan rate and horizon) with the expert's future waypoints")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be >= 1, got {args.threads}")
    if args.parallel < 1:
        raise UserError(f"--parallel must be >= 1, got {args.parallel}")
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.capture is not None and not (math.isfinite(args.capture) and args.capture >= 0):
        raise UserError(f"--capture must be a distance >= 0 m (0: the policy drives to the goal), got {args.capture}")
    # the checks above need no torch: they answer at once
    from n2n.analysis.closed_loop_table import SIM_RESULTS, SimResults, metrics_markdown
    from n2n.deploy.closed_loop import ClosedLoopResults, check_scenarios, episode_seed, run_closed_loop
    from n2n.deploy.sim_sweep import SimJob, checkpoint_record, expand_runs, run_job, write_results
    from n2n.parallel import run_jobs

    scenarios = check_scenarios(args.scenario)
    episode_seed(args.seed, args.episodes - 1)   # validates the range before any work
    resolve_device(args.device, "--device")  # before any work: a missing GPU is one line
    runs, sweeps = expand_runs(args.runs)
    out = Path(args.out) if args.out else (sweeps[0] / SIM_RESULTS if len(sweeps) == 1 else None)
    if out is None and len(sweeps) > 1:
        raise UserError(f"sim: {len(sweeps)} sweep folders given; name the one result file with --out FILE")
    loop = dict(radius=args.radius, max_time=args.max_time, video_dir=args.video, progress=args.verbose,
                record_dir=args.record)
    common = dict(scenarios=tuple(scenarios), episodes=args.episodes, seed=args.seed, loop=loop,
                  capture_m=args.capture, device=args.device, threads=args.threads)
    jobs = [SimJob(path, variant, seed, name, **common) for path, variant, seed, name in runs]
    if args.oracle:
        path, _, seed, name = runs[0]
        jobs.append(SimJob(path, "oracle", seed, name, oracle=True, **common))
    results = ClosedLoopResults([])
    per_job = len(scenarios) * args.episodes
    if args.parallel == 1 or len(jobs) <= 1:
        with progress_bar("sim", (len(jobs) + bool(args.expert)) * per_job, not args.no_progress) as bar:
            for job in jobs:
                results += ClosedLoopResults(run_job(job, bar))
            if args.expert:
                results += run_closed_loop("expert", scenarios, args.episodes, args.seed, bar=bar, **loop)
    else:
        done = dict(run_jobs(_indexed_job, list(enumerate(jobs)), args.parallel, not args.no_progress, "sim"))
        for i in range(len(jobs)):   # in the order given, whichever finished first
            results += ClosedLoopResults(done[i])
        if args.expert:
            results += run_closed_loop("expert", scenarios, args.episodes, args.seed, **loop)
    first, last = episode_seed(args.seed, 0), episode_seed(args.seed, args.episodes - 1)
    conditions = {"episodes_per_scenario": args.episodes, "eval_seed": args.seed, "first_seed": first,
                  "last_seed": last, "scenarios": scenarios, "radius": args.radius, "max_time": args.max_time,
                  "capture_m_option": args.capture,
                  "runs": [{"path": p, "variant": v, "train_seed": s, "run": n, **checkpoint_record(p)}
                           for p, v, s, n in runs]}
    written = write_results(results, out, conditions) if out is not None else None
    if args.json:
        print(json.dumps(results.to_json()))
        return 0
    captures = "; ".join(f"{p} {', '.join(f'{m:g}' for m in c)} m" for p, c in results.to_json()["capture_m"].items())
    print(f"closed loop: {args.episodes} episode(s) per scenario, simulator seeds {first}..{last} (the same for "
          f"every training seed), contact radius +{args.radius:g} m")
    print(f"final approach (capture): within this distance of the goal Pure Pursuit drives straight to it, the "
          f"policy is no longer asked (0: none): {captures}")
    print(results.format_table())
    print()
    print(results.format_summary())
    print()
    print("All scenarios, estimate [95% interval] over training seeds x episodes:")
    print(metrics_markdown(SimResults(results.records()).study()))
    if args.video:
        print(f"videos: {args.video}/")
    if args.record:
        print(f"MCAP recordings: {args.record}/ (one ROS 2 bag per episode)")
    if written is not None:
        print(f"wrote {written} (n2n compare {sweeps[0] if sweeps else '<folder>'} tabulates it)")
    return 0


# flags of `n2n deploy ros`: RosConfig's fields (n2n.deploy.ros_config), named without their unit (_s, _m)
ROS_FLAGS: dict[str, tuple[type, str]] = {
    "url": (str, "rosbridge WebSocket, ws://HOST:PORT (default ws://localhost:9090)"),
    "camera_topic": (str, "camera topic (default /camera/image_raw/compressed)"),
    "camera_type": (str, "sensor_msgs/CompressedImage (jpeg or png; default) or sensor_msgs/Image "
                         "(rgb8, bgr8, rgba8, bgra8, mono8)"),
    "odom_topic": (str, "nav_msgs/Odometry topic (default /odom)"),
    "goal_topic": (str, "geometry_msgs/PoseStamped goal in the odometry frame (default /goal_pose)"),
    "cmd_vel_topic": (str, "geometry_msgs/Twist commands (default /cmd_vel)"),
    "plan_topic": (str, "nav_msgs/Path of the plan, odometry frame (default /n2n/plan)"),
    "overlay_topic": (str, "also publish the camera frame with the plan drawn on it (CompressedImage); default: none"),
    "odom_frame": (str, "the frame goals must be in (default: the odometry's header.frame_id)"),
    "v_max": (float, "clamp the forward speed, m/s (default 0.5)"),
    "w_max": (float, "clamp the turn rate, rad/s (default 1.0)"),
    "camera_timeout_s": (float, "zero velocity when the newest frame is older than this, s (default 0.5)"),
    "odom_timeout_s": (float, "zero velocity when the newest odometry is older than this, s (default 0.25)"),
    "plan_timeout_s": (float, "zero velocity when the plan is older than this, s (default: two frame periods)"),
    "control_hz": (float, "tracker and watchdog rate, Hz (default 10)"),
    "goal_tolerance_m": (float, "stop within this distance of the goal, m (default 0.4)"),
    "subgoal_m": (float, "a farther goal is given to the policy this far along the line, m (default: as trained)"),
    "capture_m": (float, "final approach: within M metres Pure Pursuit drives straight to the goal (default: "
                         "the nearest goal training gave; 0: never)"),
    "connect_timeout_s": (float, "give up connecting at start after this long, s (default 5)"),
    "reconnect_initial_s": (float, "first reconnection delay after a lost link, s (default 0.5; x2.7 a try)"),
    "reconnect_max_s": (float, "longest reconnection delay, s (default 5)"),
    "ping_s": (float, "WebSocket ping period, s: a link silent for twice this is dropped and reconnected (default 1)"),
    "backend": (str, "the Navigator's backend: eager (default), torchscript, onnx, onnx-int8, int8, channels_last"),
    "device": (str, "torch device for the policy (default cpu)"),
}


def _deploy_ros(args: argparse.Namespace) -> int:
    from n2n.deploy.ros_config import RosConfig

    values = RosConfig.from_yaml(args.config) if args.config else {}
    values.update({k: getattr(args, k) for k in ROS_FLAGS if getattr(args, k) is not None})
    if args.explore:
        values["explore"] = True
    cfg = RosConfig(**values).check()   # the settings first: a typo answers before anything loads
    from n2n.errors import UserError

    if args.record and Path(args.record).exists():
        raise UserError(f"--record {args.record}: exists already; give a new path (a recording is never overwritten)")
    from n2n.deploy.ros_bridge import require_roslibpy

    require_roslibpy()
    import logging
    import signal
    import threading

    from n2n.deploy.navigator import Navigator

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s n2n.ros %(levelname)s %(message)s", stream=sys.stderr)
    resolve_device(cfg.device, "--device")
    if args.threads is not None:
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    nav = Navigator.from_checkpoint(args.run, device=cfg.device, backend=cfg.backend)
    stop = threading.Event()

    def on_signal(signum, _frame):   # the loop sends a last zero Twist and closes
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    from n2n.deploy.ros_node import run_ros

    summary = run_ros(nav, cfg, record=args.record, log_file=args.log, progress=args.progress, stop=stop,
                      max_ticks=args.max_ticks)
    out = summary.to_json()
    if args.json:
        print(json.dumps(out))
        return 0
    plan = out["plan_ms"] or {"median": float("nan"), "p95": float("nan")}
    print(f"n2n deploy ros: {out['ticks']} ticks, {out['plans']} plans (median {plan['median']:.1f} ms, p95 "
          f"{plan['p95']:.1f} ms), stopped {sum(out['stopped'].values())} ticks "
          f"({', '.join(f'{k} {v}' for k, v in out['stopped'].items()) or 'never'}), {out['errors']} failed steps, "
          f"{out['disconnects']} disconnects")
    if args.record:
        print(f"recording: {args.record}/ (open the .mcap inside in Foxglove)")
    return 0


def _indexed_job(item: tuple[int, object]) -> tuple[int, list]:
    """A pool job: (its index, its episodes), so the rows keep the order given."""
    from n2n.deploy.sim_sweep import run_job

    index, job = item
    return index, run_job(job)  # type: ignore[arg-type]


def _bench(args: argparse.Namespace) -> int:
    from n2n.deploy.bench_policies import format_policies, run_policies
    from n2n.deploy.bench_sizes import format_report, run_bench
    from n2n.policies import DEFAULT_POLICY

    # steady: the bar redraws only between timed steps, never from a thread during one
    with progress_bar("bench", enabled=not args.no_progress, steady=True) as bar:
        if args.policies is not None or args.backend is not None or args.image_size is not None:
            out = run_policies(args.policies or DEFAULT_POLICY, image_size=args.image_size, backends=args.backend,
                               steps=args.steps, threads=args.threads, bar=bar)
            text = json.dumps(out) if args.json else format_policies(out)
        else:
            out = run_bench(args.run, device=args.device, sizes=args.sizes, steps=args.steps, threads=args.threads,
                            bar=bar)
            text = json.dumps(out) if args.json else format_report(out)
    print(text)
    return 0


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a policy's network as graphs (TorchScript or ONNX): encoder + head where it streams")
    p.add_argument("run", help="run folder, stage folder or model.pt")
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript")
    p.add_argument("--out", required=True, help="encoder graph file; the head graph is <stem>.head<suffix>, "
                                                "metadata <stem>.json beside it")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help="encoder input size when the run's config has no data.image_size")
    p.add_argument("--no-check", action="store_true", help="skip the comparison against PyTorch")
    p.add_argument("--json", action="store_true", help="print files and differences as JSON")
    p.set_defaults(func=_export)

    p = subparsers.add_parser("sim", help="closed-loop evaluation among simulated pedestrians (paper Table 2)")
    p.add_argument("runs", nargs="*", metavar="RUN",
                   help="sweep folders (every seed run of every variant, written to SWEEP/sim/closed_loop.json), "
                        "run folders, stage folders or model.pt files; a variant's seed runs form one row")
    p.add_argument("--scenario", default="all", help="comma-separated scenarios, or 'all' (default)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per scenario (default 10, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed; episodes use simulator seeds "
                                                       "10000 + 1000*seed + episode")
    p.add_argument("--radius", type=float, default=0.0,
                   help="extra contact distance in metres (collision: centre distance <= radius + radii)")
    p.add_argument("--expert", action="store_true", help="add the simulator's expert as the reference row")
    p.add_argument("--oracle", action="store_true",
                   help="add an 'oracle' row: the expert's own future waypoints fed through the first RUN's loop "
                        "(sub-goals, plan rate, Pure Pursuit), which tells loop failures from policy failures")
    p.add_argument("--capture", type=float, default=None, metavar="M",
                   help="final approach: within M metres of the goal Pure Pursuit drives straight to it (default: "
                        "the nearest goal the run trained on; 0: the policy drives all the way)")
    p.add_argument("--video", metavar="DIR", help="write an animated GIF per episode into DIR")
    p.add_argument("--record", metavar="DIR", help="write an MCAP recording per episode into DIR (ROS 2 bags: camera, "
                                                   "odometry, cmd_vel, plan, pedestrians; open in Foxglove)")
    p.add_argument("--max-time", type=float, default=None, help="cap each episode (s); default: the scenario's limit")
    p.add_argument("--device", default="cpu", help="torch device for the policies (default cpu)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (CPU-sized Students run best on 1 when the machine is busy)")
    p.add_argument("--json", action="store_true", help="print the table and every episode as JSON")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="write the study (conditions, intervals, every episode) as JSON; default for one sweep "
                        "folder: SWEEP/sim/closed_loop.json, which n2n compare reads")
    p.add_argument("--parallel", type=int, default=1, help="runs driven at once, one process each (default 1)")
    p.add_argument("-v", "--verbose", action="store_true", help="a line per episode")
    add_progress_flag(p)
    p.set_defaults(func=_sim)

    p = subparsers.add_parser("deploy", help="run a policy on a robot")
    deploy = p.add_subparsers(dest="deploy_command", metavar="TARGET", required=True)
    p = deploy.add_parser("ros", help="drive a ROS 1 or ROS 2 robot over rosbridge, behind a safety watchdog",
                          description="Subscribe to the robot's camera, odometry and goal over rosbridge_server, plan "
                                      "with the policy at its frame rate, track with Pure Pursuit and publish "
                                      "cmd_vel and the plan. Zero velocity when the camera or odometry is stale, "
                                      "on a lost link, on SIGINT/SIGTERM and on any failed step (docs/deployment.md).")
    p.add_argument("run", help="run folder, stage folder or model.pt")
    p.add_argument("--config", metavar="YAML", help="settings from the 'ros:' section of a YAML file (keys as the "
                                                    "fields of n2n.deploy.ros_config.RosConfig, e.g. camera_timeout_s); flags override it")
    for name, (kind, text) in ROS_FLAGS.items():
        p.add_argument("--" + flag_of(name), dest=name, type=kind, default=None, help=text)
    p.add_argument("--explore", action="store_true", default=None,
                   help="with no goal, drive in the policy's exploration mode (default: stand still until a goal)")
    p.add_argument("--record", metavar="PATH", help="write an MCAP recording (a ROS 2 bag folder) of what the node "
                                                    "received and sent")
    p.add_argument("--log", metavar="FILE", help="append a JSON line per control step (state, v, w, latency, ages)")
    p.add_argument("--progress", action="store_true", help="a one-line status on stderr, redrawn every step")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (CPU-sized Students run best on 1 when the machine is busy)")
    p.add_argument("--max-ticks", type=int, default=None, help=argparse.SUPPRESS)   # tests: stop by itself
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=_deploy_ros)

    p = subparsers.add_parser("bench", help="per-step latency: streaming Navigator vs recomputing the window")
    p.add_argument("run", nargs="?", default=None,
                   help="run whose network is the 'quickstart' size (default: random init at the policy's CPU size)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--sizes", default="quickstart,paper,paper96", help="comma-separated: quickstart, paper, paper96")
    p.add_argument("--policies", default=None,
                   help="compare policies side by side instead: registered policy names (default: narrate2nav,gnm,"
                        "nomad,vint; nomad adds nomad-1sample), bench cases or experiment files, comma-separated, "
                        "each at its published size, random weights")
    p.add_argument("--image-size", nargs=2, metavar=("H", "W"), default=None,
                   help="with --policies: every policy at this input size instead of its published one")
    p.add_argument("--backend", default=None,
                   help="with --policies: comma-separated backends measured side by side "
                        "(eager, torchscript, onnx, onnx-int8, int8, channels_last)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per size (recompute uses half)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2, as the reference figures)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_progress_flag(p)
    p.set_defaults(func=_bench)
