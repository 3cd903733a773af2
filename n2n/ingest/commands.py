"""`n2n data check` and `n2n data convert-bags`: datasets and robot data in (added to `n2n data`)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.progress import add_progress_flag


def add_commands(data_subparsers: Any) -> None:
    p = data_subparsers.add_parser(
        "check", help="check a GNM-format dataset folder and summarise it",
        description="Report every problem of a dataset folder (corrupt or missing images, missing, "
                    "truncated or refused traj_data.pkl, NaN/inf poses, pose/image count mismatches, "
                    "split names without a folder) with its file, and exit 2; with none, print a summary.")
    p.add_argument("dir", help="dataset folder (holds <traj>/traj_data.pkl and data_splits/)")
    p.add_argument("--split-dir", default=None,
                   help="folder holding <split>/traj_names.txt (default: DIR/data_splits[/<name>])")
    p.add_argument("--context", type=int, default=5, help="context n for the sample count (default 5)")
    p.add_argument("--stride", type=int, default=1, help="frame stride for the sample count (default 1)")
    p.set_defaults(func=_check)

    p = data_subparsers.add_parser(
        "convert-bags", help="convert ROS1/ROS2 bags into a GNM-format dataset",
        description="Read image and odometry topics with rosbags (no ROS install), sample pairs at "
                    "--rate, cut at backwards motion and write <bag>_<k>/{i}.jpg + traj_data.pkl, "
                    "dataset.yaml and train/test splits by bag. Resumable: converted bags are skipped.")
    p.add_argument("src", type=Path, help="a .bag file, a ROS2 bag folder (sqlite3 or MCAP storage; a .mcap file "
                                          "inside one names its folder), or a folder searched recursively")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to write (resumable)")
    p.add_argument("--preset", choices=["scand", "scand-spot", "scand-jackal", "n2n"], default=None,
                   help="SCAND's topics (scand: whichever robot's topics a bag has); n2n: the topics of "
                        "n2n sim --record and n2n deploy ros --record")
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


def _check(args: argparse.Namespace) -> int:
    from n2n.ingest.check import run_check  # imported on use: keeps `n2n --help` fast

    if args.context < 1 or args.stride < 1:
        raise UserError(f"--context and --stride must be at least 1, got {args.context} and {args.stride}")
    return run_check(args.dir, split_dir=args.split_dir, context=args.context, stride=args.stride)


def run_convert(args: argparse.Namespace) -> int:
    from n2n.ingest.bags import BagsFailed, Camera, convert_bags, options_for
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
