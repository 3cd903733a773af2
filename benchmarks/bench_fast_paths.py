"""The CPU training fast paths against torch's own modules, side by side in one process.

    .venv/bin/python benchmarks/bench_fast_paths.py [--steps 60] [--threads 2] [--stages teacher,finetune]

Each stage's bare training step (benchmarks/bench_train.py's ``Step``, quickstart size) is built
twice from one config: as n2n builds it, and with torch's modules put back (the transformer's
layers as ``nn.TransformerEncoderLayer``, whose parameters they share; tiny_text through the
generic ``TextEncoder.forward``, a bag a sentence). Steps of the two alternate, so machine noise
falls on both alike; medians and their ratio are printed, with the dropout mask alone
(``F.dropout`` against ``n2n.models.dropout.dropout``) at the Teacher's activation shape.
Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from functools import partial
from typing import Any, Callable

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def with_torch_modules(step: Any) -> Any:
    """``step`` with torch's encoder layers and tiny_text's generic forward put back."""
    from torch import nn

    from n2n.models.encoders import HashedBagOfWords, TextEncoder
    from n2n.models.transformer import PreNormEncoderLayer

    for m in step.module.modules():
        if isinstance(m, PreNormEncoderLayer):
            m.__class__ = nn.TransformerEncoderLayer   # same parameters; torch's forward
        elif isinstance(m, HashedBagOfWords):
            m.forward = partial(TextEncoder.forward, m)
    return step


def interleaved(steps: dict[str, Callable[[], Any]], n: int) -> dict[str, float]:
    """Median seconds of each callable over ``n`` rounds, one call of each a round."""
    for f in steps.values():
        for _ in range(5):
            f()
    times: dict[str, list[float]] = {k: [] for k in steps}
    for _ in range(n):
        for k, f in steps.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stages", default="teacher,pretrain,finetune")
    args = ap.parse_args()

    import torch
    import torch.nn.functional as F

    torch.set_num_threads(args.threads)
    import bench_train as bt
    from n2n.models.dropout import dropout
    from n2n.runner.stages import build_dataset

    load = os.getloadavg()[0]
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {args.threads} threads, "
          f"load average {load:.2f} at the start")
    x = torch.randn(64, 8, 128)
    mask = interleaved({"torch": lambda: F.dropout(x, 0.1, True), "n2n": lambda: dropout(x, 0.1)}, 200)
    print(f"dropout mask, (64, 8, 128): torch {mask['torch'] * 1e6:.0f} us, n2n {mask['n2n'] * 1e6:.0f} us, "
          f"{mask['torch'] / mask['n2n']:.2f}x")
    cfg = bt.experiment("quickstart", "narrate2nav", None)
    dataset = build_dataset(cfg)
    print("| stage | torch's modules, ms a step | n2n's, ms a step | speed-up |")
    print("|---|---|---|---|")
    for stage in args.stages.split(","):
        cache = stage in bt.CACHED_STAGES
        torch.manual_seed(0)
        old = with_torch_modules(bt.Step(*bt.stage_batches(cfg, stage, cache, dataset)))
        torch.manual_seed(0)
        new = bt.Step(*bt.stage_batches(cfg, stage, cache, dataset))
        t = interleaved({"old": old, "new": new}, args.steps)
        print(f"| {stage} | {t['old'] * 1e3:.1f} | {t['new'] * 1e3:.1f} | {t['old'] / t['new']:.2f}x |", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
