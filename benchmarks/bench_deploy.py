"""Deployment latency figures: streaming Navigator.step vs recomputing the window, per size.

    .venv/bin/python benchmarks/bench_deploy.py [RUN] [--device cpu|cuda] [--sizes ...] [--json]

The same measurement as ``n2n bench`` (n2n.deploy.bench_sizes); it prints figures and asserts nothing
about time. Without RUN the quickstart size is a random-init Student of experiments/quickstart.yaml.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init only: never wait on a hub


def main(argv: list[str] | None = None) -> int:
    from n2n.deploy.bench_sizes import format_report, run_bench
    from n2n.errors import UserError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="?", default=None)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--sizes", default="quickstart,paper,paper96")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        out = run_bench(args.run, device=args.device, sizes=args.sizes, steps=args.steps, threads=args.threads)
    except UserError as exc:
        print(f"bench_deploy: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2) if args.json else format_report(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
