"""Training throughput: samples/s of every stage, the frozen-feature cache on and off, and the data
loader's share of each step (ratios measured side by side in one process).

    .venv/bin/python benchmarks/bench_train.py [--sizes quickstart,paper] [--batches 3] [--json FILE]
        [--device cuda] [--options bf16-mixed,channels-last,compile] [--batch N]

Stages: Narrate2Nav's teacher, pretrain and finetune, and each baseline's train stage, at
quickstart size (experiments/quickstart.yaml, experiments/baselines/cpu/) and at paper size
(experiments/paper/narrate2nav.yaml, the baselines' published defaults) with a small batch.
Random init, no hub. ``cache on`` is how the runner trains (the Teacher reads frozen encoder
features from the cache; pretraining reads the frozen Teacher's ctx from its table); ``off``
runs those encoders on decoded frames each step. Each of --options is measured against the
default (fp32) side by side: bf16-mixed on the CPU too (CPU autocast), channels-last and compile
on a GPU only. --json is rewritten after every row, so a run cut short keeps what it measured.
Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init only: never wait on a hub
REPO = Path(__file__).resolve().parents[1]
BASELINES = ("gnm", "vint", "nomad", "citywalker")
N2N_STAGES = ("teacher", "pretrain", "finetune")
PAPER_OFFLINE = ["model.vision.pretrained=null", "model.text.pretrained=null", "model.student_vision.pretrained=null",
                 "trainer.accelerator=cpu", "trainer.devices=1", "trainer.strategy=auto", "trainer.precision=32"]


def experiment(size: str, policy: str, batch: int | None) -> dict[str, Any]:
    """The stage configs of ``policy`` at ``size``; ``batch`` (if set) for every stage."""
    from n2n.config import load_experiment

    if policy == "narrate2nav":
        path = REPO / "experiments" / ("quickstart.yaml" if size == "quickstart" else "paper/narrate2nav.yaml")
        over = [] if size == "quickstart" else list(PAPER_OFFLINE)
        stages = N2N_STAGES
    else:
        path = REPO / "experiments" / "baselines" / "cpu" / f"{policy}.yaml"
        # paper size: the network's published defaults (the constructor's), on the CPU dataset
        over = [] if size == "quickstart" else ["model={}", "data.image_size=[96, 96]"]
        if size != "quickstart" and policy == "nomad":
            over.append("data.action_horizon=8")
        stages = ("train",)
    if batch:
        over += [f"{s}.batch_size={batch}" for s in stages]
    return load_experiment(str(path), over).cfg


def stage_loader(cfg: dict[str, Any], stage: str, cache: bool, dataset: Any) -> tuple[Any, Iterator[dict]]:
    """(module in train mode, endless batches) for one stage, as the runner feeds it."""
    import torch

    from n2n.data.datamodule import N2NDataModule
    from n2n.policies import policy_for
    from n2n.policies.narrate2nav import teacher_feature_sources

    policy = policy_for(cfg)
    upstream = {"teacher": SimpleNamespace(state_dict=None)} if stage == "pretrain" else {}
    if stage == "teacher":
        cfg = {**cfg, "teacher": {**cfg["teacher"], "feature_cache": cache}}
    module = policy.module(stage, cfg, upstream).train()
    if stage == "pretrain":
        bs = cfg["pretrain"]["batch_size"]
        if cache:   # the frozen Teacher's ctx read from its table: a (B, d) tensor a batch
            dm = N2NDataModule(dataset, batch_size=bs, load_frames="past", drop_last=True, num_workers=0)
            d = cfg["model"]["d_model"]
            extra = lambda b: {"teacher_ctx": torch.randn(len(b["traj"]), d)}  # noqa: E731
        else:
            feats, _ = teacher_feature_sources(module.teacher, dataset, False)
            dm = N2NDataModule(dataset, batch_size=bs, features=feats, load_frames="both", drop_last=True, num_workers=0)
            extra = lambda b: {}  # noqa: E731
    else:
        dm = policy.datamodule(stage, cfg, module, dataset, {})
        dm.num_workers = 0   # in-process, so the loader's share is measured, not hidden in workers
        extra = lambda b: {}  # noqa: E731

    def batches() -> Iterator[dict]:
        while True:
            for b in dm.train_dataloader():
                yield {**b, **extra(b)}
    return module, batches()


def time_stage(module: Any, batches: Iterator[dict], steps: int, device: str = "cpu", precision: str = "32",
               channels_last: bool = False, compiled: bool = False) -> dict[str, float]:
    """samples/s over ``steps`` optimiser steps (after one warm-up) and the loader's share of the time."""
    import torch

    dev = torch.device(device)
    module = module.to(dev)
    if channels_last:
        module = module.to(memory_format=torch.channels_last)
    step_fn = torch.compile(module.training_step) if compiled else module.training_step
    module.log = lambda *a, **k: None   # outside a Trainer: logging is not what is timed
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16-mixed")

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def one() -> tuple[float, int]:
        t0 = time.perf_counter()
        batch = next(batches)
        batch = {k: v.to(dev, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        loaded = time.perf_counter() - t0
        with autocast:
            loss = step_fn(batch, 0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loaded, len(batch["traj"])

    one()   # warm-up: allocations, compilation
    sync()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    start, load_s, samples = time.perf_counter(), 0.0, 0
    for _ in range(steps):
        loaded, n = one()
        load_s, samples = load_s + loaded, samples + n
    sync()
    total = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None
    return {"samples_per_s": samples / total, "step_s": total / steps, "loader_share": load_s / total,
            "peak_mem_mb": peak}


def cases(sizes: list[str], stages: list[str]) -> Iterator[tuple[str, str, str, bool]]:
    """(size, policy, stage, cache) in measuring order; cache on/off only where a stage has one."""
    for size in sizes:
        for stage in stages:
            policy = "narrate2nav" if stage in N2N_STAGES else stage
            for cache in ((True, False) if stage in ("teacher", "pretrain") else (True,)):
                yield size, policy, "train" if policy != "narrate2nav" else stage, cache


def run(sizes: list[str], stages: list[str], steps: int, batch_paper: int, device: str = "cpu",
        options: tuple[str, ...] = (), batch_quickstart: int | None = None,
        on_row: Any = None) -> list[dict[str, Any]]:
    from n2n import registry
    from n2n.runner.stages import build_dataset

    registry.discover()
    rows: list[dict[str, Any]] = []
    datasets: dict[str, Any] = {}
    for size, policy, stage, cache in cases(sizes, stages):
        if device == "cpu" and size == "paper" and stage == "teacher" and cache:
            # building the cache runs the frozen ViT-L over every frame of the dataset: hours on 2 cores
            print("paper      narrate2nav teacher   cache on   skipped on the CPU (the cache build is a ViT-L pass "
                  "over the dataset)", file=sys.stderr, flush=True)
            continue
        cfg = experiment(size, policy, batch_quickstart if size == "quickstart" else batch_paper)
        key = json.dumps(cfg["data"], sort_keys=True, default=str)
        dataset = datasets.setdefault(key, build_dataset(cfg))
        row = {"size": size, "policy": policy, "stage": stage, "cache": cache}
        variants = {"default": {}}
        variants.update({o: {"precision": "bf16-mixed"} if o == "bf16-mixed" else {o.replace("-", "_"): True}
                         for o in options})
        for label, kw in variants.items():
            module, batches = stage_loader(cfg, stage, cache, dataset)
            kw = {("compiled" if k == "compile" else k): v for k, v in kw.items()}
            row[label] = time_stage(module, batches, steps, device, **kw)
        for label in variants:
            if label != "default":
                row[label]["vs_default"] = row[label]["samples_per_s"] / row["default"]["samples_per_s"]
        rows.append(row)
        print(format_row(row), file=sys.stderr, flush=True)
        if on_row is not None:
            on_row(rows)
    return rows


def format_row(row: dict[str, Any]) -> str:
    d = row["default"]
    text = (f"{row['size']:<10} {row['policy']:<11} {row['stage']:<9} cache {'on ' if row['cache'] else 'off'} "
            f"{d['samples_per_s']:8.1f} samples/s  {d['step_s'] * 1e3:8.0f} ms/step  loader {d['loader_share']:5.1%}")
    for k, v in row.items():
        if isinstance(v, dict) and "vs_default" in v:
            text += f"  {k} {v['vs_default']:.2f}x"
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="quickstart,paper")
    p.add_argument("--stages", default=",".join((*N2N_STAGES, *BASELINES)))
    p.add_argument("--batches", type=int, default=2, help="timed optimiser steps per case (after one warm-up)")
    p.add_argument("--paper-batch", type=int, default=2, help="batch size at paper size")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--options", default="", help="comma-separated bf16-mixed, channels-last, compile "
                                                 "(the last two on a GPU only)")
    p.add_argument("--batch", type=int, default=None, help="batch size at quickstart size (default: the card's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    sizes = [s for s in args.sizes.split(",") if s]
    stages = [s for s in args.stages.split(",") if s]
    options = tuple(o for o in args.options.split(",") if o)
    bad = [s for s in sizes if s not in ("quickstart", "paper")] + [s for s in stages if s not in (*N2N_STAGES, *BASELINES)]
    bad += [o for o in options if o not in ("bf16-mixed", "channels-last", "compile")]
    gpu_only = [o for o in options if o != "bf16-mixed"]
    if bad or (gpu_only and args.device != "cuda") or (args.device == "cuda" and not torch.cuda.is_available()):
        print(f"bench_train: error: bad --sizes/--stages/--options {bad} or GPU options without a GPU", file=sys.stderr)
        return 2
    from n2n.io import atomic_write_json

    def save(rows: list[dict[str, Any]]) -> None:
        if args.json:
            atomic_write_json(Path(args.json), {"rows": rows, "device": args.device, "threads": torch.get_num_threads()})

    save(run(sizes, stages, args.batches, args.paper_batch, args.device, options, args.batch, save))
    return 0


if __name__ == "__main__":
    sys.exit(main())
