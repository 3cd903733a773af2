"""Sweep cost against the number of variants: stage reuse in numbers.

    python benchmarks/bench_sweep.py [--ks 1,2,4]

A sweep of k Student-only variants (they differ only in fine-tuning) shares one Teacher and one
pretraining stage. For each k it runs the sweep into a fresh store and reports the wall time, the
stages trained, and the time the same runs would take without sharing (k x a single run, measured
in the same session). Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")

BASE = Path(__file__).resolve().parent.parent / "experiments" / "narrate2nav.yaml"
SMALL = ["data.episodes_per_scenario=3", "teacher.epochs=4", "pretrain.epochs=3", "finetune.epochs=3"]


def sweep_file(folder: Path, k: int) -> Path:
    import yaml

    variants = {f"lr{i}": [f"finetune.lr={1e-3 * (i + 1):g}"] for i in range(k)}
    path = folder / f"sweep{k}.yaml"
    path.write_text(yaml.safe_dump({"name": f"bench{k}", "base": str(BASE), "seeds": [0],
                                    "overrides": SMALL, "variants": variants}))
    return path


def run(path: Path, out: Path) -> tuple[float, dict[str, int]]:
    import contextlib
    import io

    from n2n.runner.sweep import load_sweep, run_sweep

    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        run_sweep(load_sweep(path, out=out))
    trained: dict[str, int] = {}
    for folder in (out / "stages").iterdir():
        if folder.is_dir():
            stage = folder.name.split("-")[0]
            trained[stage] = trained.get(stage, 0) + 1
    return time.perf_counter() - start, trained


def main() -> None:
    import warnings

    warnings.filterwarnings("ignore")
    parser = argparse.ArgumentParser()
    parser.add_argument("--ks", default="1,2,4")
    args = parser.parse_args()
    ks = [int(k) for k in args.ks.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="n2n-bench-sweep-"))
    # the dataset is generated once, outside the timings
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    build_dataset(load_experiment(BASE, SMALL).cfg).split("train", load_frames="none")
    single, _ = run(sweep_file(tmp, 1), tmp / "single")
    print(f"{'k variants':>10} {'wall s':>8} {'teachers':>9} {'pretrains':>10} {'finetunes':>10} "
          f"{'no-sharing s':>13} {'saved':>6}")
    for k in ks:
        wall, trained = run(sweep_file(tmp, k), tmp / f"k{k}")
        print(f"{k:>10} {wall:8.1f} {trained.get('teacher', 0):>9} {trained.get('pretrain', 0):>10} "
              f"{trained.get('finetune', 0):>10} {k * single:13.1f} {1 - wall / (k * single):6.0%}", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
