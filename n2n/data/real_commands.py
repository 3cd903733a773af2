"""`n2n data convert-bags` and `n2n data narrate`: real robot data in (added to `n2n data`)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.progress import add_progress_flag


def add_commands(data_subparsers: Any) -> None:
    p = data_subparsers.add_parser(
        "convert-bags", help="convert ROS1/ROS2 bags into a GNM-format dataset",
        description="Read image and odometry topics with rosbags (no ROS install), sample pairs at "
                    "--rate, cut at backwards motion and write <bag>_<k>/{i}.jpg + traj_data.pkl, "
                    "dataset.yaml and train/test splits by bag. Resumable: converted bags are skipped.")
    p.add_argument("src", type=Path, help="a .bag file, a ROS2 bag folder, or a folder searched recursively")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to write (resumable)")
    p.add_argument("--preset", choices=["scand", "scand-spot", "scand-jackal"], default=None,
                   help="SCAND's topics (scand: whichever robot's topics a bag has)")
    p.add_argument("--image-topic", default=None, help="image topic (CompressedImage or Image)")
    p.add_argument("--odom-topic", default=None, help="odometry topic (nav_msgs/Odometry)")
    p.add_argument("--rate", type=float, default=4.0, help="samples per second (default 4, as GNM)")
    p.add_argument("--image-size", type=int, nargs=2, default=[120, 160], metavar=("H", "W"),
                   help="output frame size after the 4:3 centre crop (default 120 160)")
    p.add_argument("--min-frames", type=int, default=11, help="drop forward pieces shorter than this")
    p.add_argument("--max-gap", type=float, default=0.25, metavar="S",
                   help="pair an image only with odometry at most S seconds away (default 0.25)")
    p.add_argument("--intrinsics", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                   help="camera intrinsics in source-image pixels (else --hfov is assumed)")
    p.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view, degrees, when "
                   "--intrinsics is not given (default 90)")
    p.add_argument("--camera-height", type=float, default=0.5, metavar="M", help="camera height above ground")
    p.add_argument("--camera-pitch", type=float, default=0.0, metavar="RAD", help="downward camera pitch")
    p.add_argument("--test-fraction", type=float, default=0.2, metavar="F", help="bags for the test split")
    p.add_argument("--workers", type=int, default=1, metavar="K", help="bags converted in parallel")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="convert only the first N bags")
    p.add_argument("--strict", action="store_true", help="stop with exit 2 at the first bad bag")
    add_progress_flag(p)
    p.set_defaults(func=run_convert)

    n = data_subparsers.add_parser(
        "narrate", help="narrate every frame of a GNM folder with a VLM (or the templates)",
        description="Draw each frame's next 2.5 s of waypoints onto it, ask the narrator, and write "
                    "narrations.jsonl. Resumable: a rerun sends only frames with no narration yet. "
                    "The API key is read from the environment variable --api-key-env names.")
    n.add_argument("dir", type=Path, help="dataset folder")
    n.add_argument("--narrator", default="openai", help="narrator plugin (openai, template, ...)")
    n.add_argument("--base-url", default=None, help="OpenAI-compatible server, e.g. http://127.0.0.1:8000/v1")
    n.add_argument("--model", default=None, help="model name the server knows")
    n.add_argument("--api-key-env", default=None, metavar="VAR",
                   help="environment variable holding the API key (default OPENAI_API_KEY)")
    n.add_argument("--prompt", default=None, metavar="FILE", help="prompt file (default: the registry's)")
    n.add_argument("--timeout", type=float, default=None, metavar="S", help="per-request timeout")
    n.add_argument("--retries", type=int, default=None, help="retries on timeouts, 429 and 5xx")
    n.add_argument("--concurrency", type=int, default=4, metavar="N", help="requests in flight")
    n.add_argument("--every", type=int, default=1, metavar="K",
                   help="narrate every K-th frame; the others reuse the nearest narrated one")
    n.add_argument("--limit", type=int, default=None, metavar="N", help="send at most N requests")
    n.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any other narrator parameter (see registry/narrator/<name>.yaml)")
    add_progress_flag(n)
    n.set_defaults(func=run_narrate)


def run_convert(args: argparse.Namespace) -> int:
    from n2n.data.bags import BagsFailed, Camera, convert_bags, options_for
    camera = Camera(intrinsics=tuple(args.intrinsics) if args.intrinsics else None, hfov_deg=args.hfov,
                    height_m=args.camera_height, pitch_rad=args.camera_pitch)
    opts = options_for(args.preset, args.image_topic, args.odom_topic, rate=args.rate,
                       image_size=tuple(args.image_size), min_frames=args.min_frames,
                       max_gap=args.max_gap, camera=camera)
    try:
        s = convert_bags(args.src, args.out, opts, workers=args.workers, limit=args.limit,
                         strict=args.strict, test_fraction=args.test_fraction, progress=not args.no_progress)
    except BagsFailed as exc:  # every bad bag by name, then the one-line error
        for r in exc.failed:
            print(f"skipped {r.path}: {r.error}")
        raise
    for r in s.failed:
        print(f"skipped {r.path}: {r.error}")
    print(f"{s.out}: {s.bags} bag(s): {s.converted} converted, {s.skipped} already converted, "
          f"{len(s.failed)} skipped; {s.trajectories} trajectories, {s.frames} frames, "
          f"train {s.train} / test {s.test}, metric_waypoint_spacing {s.metric_waypoint_spacing:.3f} m, "
          f"{s.seconds:.1f} s")
    return 0


def _narrator_params(args: argparse.Namespace) -> dict[str, Any]:
    import yaml
    params: dict[str, Any] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set {item!r}: expected KEY=VALUE")
        params[key] = yaml.safe_load(value)
    for key, value in (("base_url", args.base_url), ("model", args.model), ("api_key_env", args.api_key_env),
                       ("prompt", args.prompt), ("timeout", args.timeout), ("retries", args.retries)):
        if value is not None:
            params[key] = value
    return params


def run_narrate(args: argparse.Namespace) -> int:
    from n2n import registry
    from n2n.data.narrate import FAILED, narrate_dataset
    params = _narrator_params(args)
    accepted = registry.signature_params("narrator", args.narrator)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise UserError(f"narrator {args.narrator} takes no parameter {unknown[0]!r}; "
                        f"valid: {', '.join(sorted(accepted))}")
    s = narrate_dataset(args.dir, args.narrator, params, concurrency=args.concurrency, every=args.every,
                        limit=args.limit, progress=not args.no_progress)
    print(f"{s.root}: {s.requested} frame(s) narrated now, {s.resumed} from earlier runs, "
          f"{len(s.failed)} failed; narrations.jsonl has {s.written} of {s.frames} frames "
          f"({s.narrator}), {s.seconds:.1f} s")
    if s.failed:
        first = s.failed[0]
        print(f"failed frames are listed in {s.root / FAILED} (first: {first['traj']} frame "
              f"{first['frame']}: {first['error']}); rerun to retry them")
    return 0
