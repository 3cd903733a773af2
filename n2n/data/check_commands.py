"""The ``n2n data check`` subcommand; ``add_commands`` joins it to the ``data`` subparsers."""
from __future__ import annotations

import argparse

from n2n.errors import UserError


def _check(args: argparse.Namespace) -> int:
    from n2n.data.check import run_check  # imported on use: keeps `n2n --help` fast

    if args.context < 1 or args.stride < 1:
        raise UserError(f"--context and --stride must be at least 1, got {args.context} and {args.stride}")
    return run_check(args.dir, split_dir=args.split_dir, context=args.context, stride=args.stride)


def add_commands(data_subparsers: argparse._SubParsersAction) -> None:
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
