"""`n2n data synth` (added to the `n2n data` sub-parser group)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from n2n.progress import add_progress_flag
from n2n.sim.defaults import EPISODES_PER_SCENARIO, IMAGE_SIZE


def add_commands(data_subparsers: Any) -> None:
    """Add `synth` to the `n2n data` sub-parser group."""
    p = data_subparsers.add_parser(
        "synth", help="generate the embedded procedural social-navigation dataset",
        description="Simulate the five social scenarios with a socially aware expert and write "
                    "a GNM-format dataset with per-frame narrations.")
    p.add_argument("--out", type=Path, required=True, help="output directory (resumable)")
    p.add_argument("--episodes-per-scenario", type=int, default=EPISODES_PER_SCENARIO, metavar="N")
    p.add_argument("--seed", type=int, default=0, metavar="S")
    p.add_argument("--image-size", type=int, nargs=2, default=list(IMAGE_SIZE), metavar=("H", "W"))
    p.add_argument("--workers", type=int, default=1, metavar="K")
    p.add_argument("--noise", type=float, default=0.0, metavar="P",
                   help="narration error rate (left/right swaps, distances, dropped sentences)")
    p.add_argument("--test-fraction", type=float, default=0.25, metavar="F")
    p.add_argument("--max-seconds", type=float, default=None, metavar="T",
                   help="cap each episode at T simulated seconds (quick tests)")
    add_progress_flag(p)
    p.set_defaults(func=run_synth)


def run_synth(args: argparse.Namespace) -> int:
    from n2n.sim.synth import synthesize
    s = synthesize(args.out, episodes_per_scenario=args.episodes_per_scenario, seed=args.seed,
                   image_size=tuple(args.image_size), workers=args.workers, noise=args.noise,
                   test_fraction=args.test_fraction, progress=not args.no_progress,
                   max_seconds=args.max_seconds)
    print(f"{s.out}: {s.trajectories} trajectories ({s.generated} generated, {s.skipped} already "
          f"complete), {s.frames} frames, train {s.train} / test {s.test}, "
          f"metric_waypoint_spacing {s.metric_waypoint_spacing:.3f} m, {s.seconds:.1f} s")
    return 0
