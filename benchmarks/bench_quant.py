"""Speed options against their accuracy cost: each Navigator backend's step latency and its ADE
on the test split, against eager PyTorch, measured side by side (interleaved per sample).

    .venv/bin/python benchmarks/bench_quant.py [RUN] [--samples 150] [--json FILE]

Without RUN it trains a CPU-size Narrate2Nav first (experiments/quickstart.yaml, fine-tuning
only, a few epochs: about a minute on 2 cores), so the weights are trained ones. Each test sample
is streamed frame by frame through a fresh window (its n+1 past frames), as a robot would; the
last step's waypoints are scored. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
REPO = Path(__file__).resolve().parents[1]
BACKENDS = ("eager", "torchscript", "onnx", "onnx-int8", "int8", "channels_last")


def train_quick(out: Path, epochs: int) -> Path:
    from n2n.cli import main

    # the Student alone (no Teacher, no pretraining): trained weights in about a minute
    rc = main(["run", str(REPO / "experiments" / "quickstart.yaml"), "stages=[finetune]", f"finetune.epochs={epochs}",
               "--out", str(out), "--name", "quant"])
    if rc:
        raise SystemExit(f"bench_quant: training failed (exit {rc})")
    return out / "runs" / "quant"   # the run record the runner writes under --out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="?", default=None)
    p.add_argument("--samples", type=int, default=150)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    import numpy as np
    import torch

    from n2n.analysis.metrics import ade
    from n2n.data.datamodule import N2NDataModule
    from n2n.deploy import Navigator
    from n2n.policies import load_policy
    from n2n.runner.eval_stage import build_dataset

    torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory(prefix="n2n-quant-")
    run = Path(args.run) if args.run else train_quick(Path(tmp.name), args.epochs)
    loaded = load_policy(run)
    navs = {b: Navigator(loaded.net, loaded.cfg, backend=b, data_info=loaded.artifact.data_info) for b in BACKENDS}
    scale = navs["eager"].spec.metres_per_unit
    dm = N2NDataModule(build_dataset(loaded.cfg), batch_size=1, load_frames="past", num_workers=0)
    dm.setup("test")
    preds = {b: [] for b in BACKENDS}
    times = {b: [] for b in BACKENDS}
    gts = []
    for i, batch in enumerate(dm.test_dataloader()):
        if i >= args.samples:
            break
        frames = [f.permute(1, 2, 0).numpy() for f in batch["past_frames"][0]]
        goal = (batch["goal"][0] * scale).numpy()
        gts.append(batch["future_waypoints"][0].numpy() * scale)
        for b in BACKENDS[i % len(BACKENDS):] + BACKENDS[: i % len(BACKENDS)]:
            nav = navs[b]
            nav.reset()
            for frame in frames[:-1]:
                nav.step(frame, goal)
            t0 = time.perf_counter()
            preds[b].append(nav.step(frames[-1], goal))
            times[b].append((time.perf_counter() - t0) * 1e3)
    gt = np.stack(gts)
    rows = {}
    for b in BACKENDS:
        pred = np.stack(preds[b])
        rows[b] = {"step_ms": float(np.median(times[b])), "ade_m": float(np.mean(ade(pred, gt))),
                   "max_abs_diff_vs_eager_m": float(np.abs(pred - np.stack(preds["eager"])).max())}
    for b, r in rows.items():
        r["vs_eager"] = r["step_ms"] / rows["eager"]["step_ms"]
        r["ade_diff_vs_eager_m"] = r["ade_m"] - rows["eager"]["ade_m"]
        print(f"{b:<14} step {r['step_ms']:7.2f} ms ({r['vs_eager']:.2f}x eager)  ADE {r['ade_m']:.4f} m "
              f"({r['ade_diff_vs_eager_m']:+.4f})  max |diff| {r['max_abs_diff_vs_eager_m']:.2e} m")
    print(f"{len(gts)} test samples of {run}, torch threads {torch.get_num_threads()}, load average "
          f"{os.getloadavg()[0]:.1f}")
    if args.json:
        from n2n.io import atomic_write_json

        atomic_write_json(Path(args.json), {"rows": rows, "samples": len(gts), "run": str(run)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
