"""NoMaD's CPU recipes side by side: the training step of each (batch size, noise draws a sample)
at quickstart size, interleaved over rounds in one process, and what a run of it costs.

    .venv/bin/python benchmarks/bench_nomad_recipe.py [--recipes 64x1,64x4,32x8] [--steps 6 --rounds 3]
        [--threads 1] [--run-steps 64x1=1280,32x8=1026]

``--recipes``: BATCHxDRAWS (``train.batch_size`` x ``train.noise_samples``); the first is the
reference. Each round times ``--steps`` optimiser steps of every recipe (after a warm-up), in a
shuffled order, on a fresh module; the figure is the median over rounds. ``--run-steps`` gives the
optimiser steps a run of that recipe took (from a sweep's results.csv): its step time times those
steps is the run's training work, printed as a ratio to the reference's. One thread by default:
the demo runs two runs at a time on 2 cores. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import random
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_train import Step, experiment, machine, stage_batches, time_steps  # noqa: E402


def parse_recipes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        batch, _, draws = part.partition("x")
        out.append((int(batch), int(draws or 1)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default="64x1,64x4,32x8")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--run-steps", default="", help="RECIPE=STEPS,... the steps a run of each recipe took")
    args = ap.parse_args(argv)
    recipes = parse_recipes(args.recipes)
    run_steps = {parse_recipes(k)[0]: int(v) for k, v in (p.split("=") for p in args.run_steps.split(",") if p)}

    import torch

    from n2n import registry
    from n2n.runner.eval_stage import build_dataset

    torch.set_num_threads(args.threads)
    registry.discover()
    cfgs = {}
    for batch, draws in recipes:
        cfg = experiment("quickstart", "nomad", batch)
        cfg["train"] = {**cfg["train"], "noise_samples": draws}
        cfgs[(batch, draws)] = cfg
    dataset = build_dataset(next(iter(cfgs.values())))
    times: dict[tuple[int, int], list[float]] = {r: [] for r in recipes}
    rng = random.Random(0)
    for _ in range(args.rounds):
        order = list(recipes)
        rng.shuffle(order)
        for r in order:
            step = Step(*stage_batches(cfgs[r], "train", False, dataset))
            times[r].append(time_steps(step, args.steps)["step_ms"])
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"{machine()}, {args.threads} thread(s); load average {' '.join(load)} at the end; "
          f"{args.rounds} rounds x {args.steps} steps, median over rounds")
    print("| recipe (batch x draws) | ms a step | samples/s | vs first, a step | run's steps | run's work vs first |")
    print("|---|---|---|---|---|---|")
    ref = recipes[0]
    ref_ms = statistics.median(times[ref])
    for r in recipes:
        ms = statistics.median(times[r])
        steps = run_steps.get(r)
        work = "—"
        if steps and ref in run_steps:
            work = f"{ms * steps / (ref_ms * run_steps[ref]):.2f}x"
        print(f"| {r[0]} x {r[1]} | {ms:.0f} ({min(times[r]):.0f}-{max(times[r]):.0f}) | {r[0] / ms * 1e3:.0f} | "
              f"{ms / ref_ms:.2f}x | {steps or '—'} | {work} |")
    return 0


if __name__ == "__main__":
    t0 = time.time()
    rc = main()
    print(f"({time.time() - t0:.0f} s)", file=sys.stderr)
    raise SystemExit(rc)
