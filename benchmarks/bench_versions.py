"""This version's training throughput against an earlier one, side by side in one run.

    .venv/bin/python benchmarks/bench_versions.py [--old REV] [--stages nomad,gnm,...] [--rounds 3]
        [--batches 10] [--threads 1] [--json FILE]

REV (default: the commit before this branch's first change to the training step, ``43d75c2``)
is checked out into a temporary git worktree. Each round times every stage once in each tree, in
fresh processes that alternate old, new, old, new (so the machine's drift falls on both alike):
samples/s of the median of ``--batches`` optimiser steps after 3 warm-up steps, each step the
stage's own model set-up (``configure_model``), optimiser (``configure_optimizers``, without its
schedule) and after-step hook (NoMaD's EMA), the loader in-process. Prints, per stage, the median over rounds of each tree and
their ratio; asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OLD = "43d75c2"

# Runs with one tree's n2n (and its experiments) first on the path, timing with this checkout's
# bench_train: it uses only the API both versions share (experiment files, policies, datamodules).
# Which file and stage a key means is read in this checkout (an older tree's policies may not say).
DRIVER = r'''
import json, os, sys
from pathlib import Path
tree, bench, case, batches, threads = sys.argv[1:6]
sys.path[:0] = [tree, bench]
os.environ["HF_HUB_OFFLINE"] = "1"
import torch
torch.set_num_threads(int(threads))
import bench_train as bt
from n2n import registry
try:
    from n2n.runner.eval_stage import build_dataset
except ImportError:  # a tree from before the eval stage module had its own name
    from n2n.runner.stages import build_dataset
registry.discover()
case = json.loads(case)
cfg = bt.stage_config(Path(tree) / "experiments" / case["file"], case["overrides"], [], None)
step = bt.Step(*bt.stage_batches(cfg, case["stage"], True, build_dataset(cfg)))
print(json.dumps({"samples_per_s": bt.time_steps(step, int(batches))["samples_per_s"]}))
'''


def stage_cases() -> dict[str, dict]:
    """Each bench_train key (every registered policy's stages) with its quickstart file and stage."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_train as bt

    out = {}
    for key, (policy, stage) in bt.case_keys().items():
        rel, over = bt.experiment_file("quickstart", policy)
        out[key] = {"file": rel, "overrides": over, "stage": stage}
    return out


def measure(tree: Path, case: dict, batches: int, threads: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline"}
    out = subprocess.run([sys.executable, "-c", DRIVER, str(tree), str(REPO / "benchmarks"), json.dumps(case),
                          str(batches), str(threads)],
                         capture_output=True, text=True, env=env, cwd=tree)
    if out.returncode != 0:
        raise RuntimeError(f"{case['stage']} of {case['file']} in {tree}: {out.stderr.strip().splitlines()[-1:]}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["samples_per_s"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", default=DEFAULT_OLD, help="the earlier version (a git revision)")
    p.add_argument("--stages", default=None, help="bench_train's keys (default: all)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    known = stage_cases()
    stages = [s for s in args.stages.split(",") if s] if args.stages is not None else list(known)
    if any(s not in known for s in stages) or args.rounds < 1 or args.batches < 1:
        print(f"bench_versions: error: --stages takes {', '.join(known)}; --rounds and --batches >= 1",
              file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(old), args.old],
                       check=True, capture_output=True)
        try:
            for stage in stages:
                got: dict[str, list[float]] = {"old": [], "new": []}
                for _ in range(args.rounds):
                    for label, tree in (("old", old), ("new", REPO)):
                        got[label].append(measure(tree, known[stage], args.batches, args.threads))
                row = {"stage": stage, **{k: statistics.median(v) for k, v in got.items()}, "runs": got}
                row["ratio"] = row["new"] / row["old"]
                rows.append(row)
                print(f"{stage:<11} old {row['old']:8.1f}  new {row['new']:8.1f} samples/s  new/old "
                      f"{row['ratio']:.2f}x", flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(old)], capture_output=True)
    if args.json:
        from n2n.io import atomic_write_json

        atomic_write_json(Path(args.json), {"old": args.old, "threads": args.threads, "rows": rows,
                                            "load_average": os.getloadavg()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
