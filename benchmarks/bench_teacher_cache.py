"""Teacher epoch time with and without the frozen-feature cache (ratios measured side by side).

    python benchmarks/bench_teacher_cache.py [--batches 6]

For each frozen Teacher encoder it times training batches (load + forward + backward + step) with
the features read from the memory-mapped cache, and with the encoder run on decoded frames. The
first, cache-building pass is timed separately. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def time_batches(module, dm, batches: int) -> float:
    import torch

    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-3)
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)  # warm-up batch
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
        loss = module.training_step(batch, 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - start) / batches


def main() -> None:
    import warnings

    import torch

    warnings.filterwarnings("ignore")
    parser = argparse.ArgumentParser()
    parser.add_argument("--batches", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(2)
    from n2n.policies.loading import load_experiment
    from n2n.data.cache import feature_provider
    from n2n.data.datamodule import N2NDataModule
    from n2n.runner.eval_stage import build_dataset
    from n2n.policies import policy_for

    cases = {
        "quickstart (tiny_cnn, 36x48)": [],
        "dinov2 vit-s/14 at 112x112": ["model.vision={name: dinov2, variant: small, image_size: 112}"],
    }
    print(f"{'teacher encoder':<30} {'build cache s':>13} {'cached s/batch':>15} {'uncached s/batch':>17} {'speed-up':>9} {'epoch cached s':>15} {'epoch uncached s':>17}")
    for label, overrides in cases.items():
        cfg = load_experiment("experiments/narrate2nav.yaml", overrides).cfg
        ds = build_dataset(cfg)
        module = policy_for(cfg).module("teacher", cfg, {}).train()
        bs = cfg["teacher"]["batch_size"]
        features = {"vision": feature_provider(module.teacher.vision, ds, "vision")}
        t0 = time.perf_counter()
        features["vision"]("train")  # computed once per (dataset, encoder, weights, image size)
        build = time.perf_counter() - t0
        cached = N2NDataModule(ds, batch_size=bs, features=features, load_frames="none", num_workers=0)
        plain = N2NDataModule(ds, batch_size=bs, load_frames="future", num_workers=0)
        t_cached = time_batches(module, cached, args.batches)
        t_plain = time_batches(module, plain, max(2, args.batches // 3))
        n_batches = len(cached.train_dataloader())
        print(f"{label:<30} {build:13.1f} {t_cached:15.4f} {t_plain:17.4f} {t_plain / t_cached:8.1f}x "
              f"{t_cached * n_batches:15.1f} {t_plain * n_batches:17.1f}", flush=True)


if __name__ == "__main__":
    main()
