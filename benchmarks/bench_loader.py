"""Loader throughput: samples/s with and without the decoded-frame cache, 0 and 2 workers.

Uses the synthetic plugin when the generator is installed, else a GNM folder generated here
(textured 72x96 JPEGs). Prints a table; asserts nothing about time.

    .venv/bin/python benchmarks/bench_loader.py [--trajectories 40] [--frames 60] [--batches 40]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def make_gnm(root: Path, trajectories: int, frames: int, size: tuple[int, int]) -> Path:
    import numpy as np

    from n2n.ingest import gnm

    rng = np.random.default_rng(0)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    names = [f"crowd_{i:04d}" for i in range(trajectories)]
    for i, name in enumerate(names):
        heading = rng.uniform(-np.pi, np.pi)
        pos = np.cumsum(0.25 * np.stack([np.cos(heading + 0.02 * np.arange(frames)),
                                         np.sin(heading + 0.02 * np.arange(frames))], 1), 0)
        imgs = []
        for t in range(frames):  # a moving gradient plus noise: JPEGs of realistic size, not flat colour
            base = ((xx * 3 + yy * 2 + 5 * t + 40 * i) % 256)[..., None] * np.array([1.0, 0.7, 0.4])
            imgs.append(np.clip(base + rng.normal(0, 12, (h, w, 3)), 0, 255).astype(np.uint8))
        gnm.write_trajectory(root, name, pos, heading + 0.02 * np.arange(frames), imgs, quality=90)
    cut = int(0.8 * trajectories)
    gnm.write_splits(root, {"train": names[:cut], "test": names[cut:]})
    (root / "dataset.yaml").write_text("fps: 2\nmetric_waypoint_spacing: 0.25\n")
    return root


def throughput(plugin, workers: int, batches: int, batch_size: int) -> tuple[float, float]:
    """(samples/s over ``batches`` batches after the first, seconds to the first batch)."""
    from n2n.data.datamodule import N2NDataModule

    dm = N2NDataModule(plugin, batch_size=batch_size, num_workers=workers)
    dm.split_dataset("train")  # scan and frame-cache build are not part of the loop
    start = time.perf_counter()
    n, first = 0, None
    while True:
        for batch in dm.train_dataloader():
            if first is None:
                first = time.perf_counter() - start
                start = time.perf_counter()
                continue
            n += len(batch["traj"])
            batches -= 1
            if batches <= 0:
                return n / (time.perf_counter() - start), first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=40)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--gnm", action="store_true", help="use a generated GNM folder even if the synthetic plugin exists")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="n2n-bench-") as tmp:
        os.environ["N2N_CACHE"] = str(Path(tmp) / "cache")  # fresh caches: build times are real
        import torch

        torch.set_num_threads(2)
        from n2n.data.dataset import GNMDataset

        source = "gnm"
        try:
            if args.gnm:
                raise ImportError
            import n2n.sim.synth  # noqa: F401
            from n2n.data.dataset import SyntheticDataset

            t0 = time.perf_counter()
            SyntheticDataset(episodes_per_scenario=8).root
            gen = time.perf_counter() - t0
            make = lambda **kw: SyntheticDataset(episodes_per_scenario=8, **kw)  # noqa: E731
            source = f"synthetic (8 episodes/scenario, generated in {gen:.1f} s)"
        except ImportError:
            t0 = time.perf_counter()
            root = make_gnm(Path(tmp) / "ds", args.trajectories, args.frames, (72, 96))
            gen = time.perf_counter() - t0
            make = lambda **kw: GNMDataset(root=str(root), **kw)  # noqa: E731
            source = f"generated GNM folder ({args.trajectories} x {args.frames} frames, 72x96, written in {gen:.1f} s)"

        t0 = time.perf_counter()
        plugin = make(cache_frames=False)
        train = plugin.split("train")
        scan = time.perf_counter() - t0
        t0 = time.perf_counter()
        make(cache_frames=True).split("train")
        build = time.perf_counter() - t0
        print(f"data: {source}")
        print(f"train split: {len(train)} samples, {train.num_frames} frames at {train.image_size[0]}x{train.image_size[1]}")
        print(f"first scan (decode-check every frame): {scan:.2f} s; frame-cache build: {build:.2f} s "
              f"({train.num_frames / max(build, 1e-9):.0f} frames/s)")
        print(f"cpus: {os.cpu_count()}, torch threads: {torch.get_num_threads()}, batch {args.batch_size}, "
              f"{args.batches} batches timed after the first")
        print(f"{'frame cache':<12} {'workers':>7} {'samples/s':>10} {'first batch s':>14}")
        for cache in (True, False):
            for workers in (0, 2):
                rate, first = throughput(make(cache_frames=cache), workers, args.batches, args.batch_size)
                print(f"{'on' if cache else 'off':<12} {workers:>7} {rate:>10.0f} {first:>14.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
