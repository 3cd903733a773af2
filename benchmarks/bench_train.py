"""Training throughput near the hardware: every policy's training step at quickstart size (or
paper size), where its time goes, and how close it runs to what the machine can do.

    .venv/bin/python benchmarks/bench_train.py [--sizes quickstart,paper] [--stages ...] [--batches 10]
        [--threads 2] [--json FILE] [--device cuda] [--options bf16-mixed,channels-last,compile] [--batch N]
        [--no-trainer] [--no-profile] [--top 8]

For each stage (Narrate2Nav's teacher, pretrain and finetune; each baseline's train), in one process:

- ``step_ms``: the median of ``--batches`` timed optimiser steps (load + forward + backward + step)
  after 3 warm-up steps, the loader in-process so its share is measured; samples/s from it.
- ``train_gflop``: one step's FLOPs (forward + backward), counted by
  ``torch.utils.flop_counter.FlopCounterMode``; GFLOP/s; ``of_roof``: the share of the fp32
  matmul roof (a square GEMM at the same thread count) measured before and after the cases.
- ``breakdown``: load (and collation), forward, backward and optimiser, in ms a step, from
  ``torch.profiler`` record_function ranges; ``top``: the profiler's top operators by self time.
- ``lightning``: the same step inside n2n's own ``make_trainer`` (its callbacks; no loggers,
  no validation) against the bare loop: ms a step and the ratio.
- ``layers_alone``: every convolution and linear layer of the step replayed alone at the shapes
  it saw (forward + backward, random inputs), its FLOPs over its time: the throughput that
  operator class reaches on this machine at these shapes. ``of_layers``: the step's GFLOP/s over
  it. A step far below the roof but near its layers' own throughput is bound by its operators
  (small convolutions, small GEMMs), not by the framework.

``cache on`` is how the runner trains (the Teacher reads frozen encoder features from the cache;
pretraining reads the frozen Teacher's ctx from its table); ``off`` runs those encoders each step.
Each of ``--options`` is measured against the default (fp32) side by side: bf16-mixed also on the
CPU (autocast), channels-last and compile on a GPU only. ``--json`` is rewritten after every row,
so a run cut short keeps what it measured. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Iterator

os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init only: never wait on a hub
os.environ.setdefault("WANDB_MODE", "offline")
REPO = Path(__file__).resolve().parents[1]
WARMUP = 3
# the paper-size configs on this machine's CPU (their published weights are left out after loading)
ON_CPU = ["trainer.accelerator=cpu", "trainer.devices=1", "trainer.strategy=auto", "trainer.precision=32"]
# a policy with no paper-size experiment: its CPU card with the network's published sizes
PUBLISHED_SIZES = ["model={}", "data.image_size=[96, 96]"]
PHASES = ("load", "forward", "backward", "optimizer")
# the stages stage_batches runs with and without their cache (Narrate2Nav's Teacher reads frozen
# encoder features, its pretraining the Teacher's ctx table): stage names, no policy's; besides
# these, every stage whose section has a `feature_cache` option (CityWalker's train)
CACHED_STAGES = ("teacher", "pretrain")


def has_cache(policy: str, stage: str) -> bool:
    from n2n.policies import get_policy

    return stage in CACHED_STAGES or "feature_cache" in (get_policy(policy).defaults().get(stage) or {})


def case_keys() -> dict[str, tuple[str, str]]:
    """``--stages`` keys, each a (policy, stage) of the registry's policies: a one-stage policy
    by its own name (``gnm``), the stages of a policy with several by theirs (``teacher``)."""
    from n2n import registry
    from n2n.policies import get_policy

    keys: dict[str, tuple[str, str]] = {}
    for name in registry.names("policy"):
        stages = [s.name for s in get_policy(name).stages if not s.optional]   # not the dagger stage
        for key, stage in ([(name, stages[0])] if len(stages) == 1 else [(s, s) for s in stages]):
            if key in keys:
                raise ValueError(f"bench_train: key '{key}' names a stage of {keys[key][0]} and of {name}")
            keys[key] = (name, stage)
    return keys


def experiment_file(size: str, policy: str) -> tuple[str, list[str]]:
    """The experiment (relative to experiments/) that trains ``policy`` at ``size``, with the
    overrides that make it so (bench_versions reads them here and loads them in an older tree)."""
    from n2n.policies import get_policy

    files = get_policy(policy).experiments
    if size == "quickstart":
        return files["quickstart"], []
    if "paper" in files:
        return files["paper"], list(ON_CPU)
    return files["quickstart"], [*PUBLISHED_SIZES, *ON_CPU]


def stage_config(path: Path, over: list[str], stages: list[str], batch: int | None) -> dict[str, Any]:
    """An experiment's config with ``batch`` (if set) for each of ``stages``, random init."""
    try:
        from n2n.policies.loading import load_experiment
    except ImportError:  # trees from before the policies layer looked the policy up (bench_versions)
        from n2n.config import load_experiment  # type: ignore[attr-defined,no-redef]

    over = [*over, *(f"{s}.batch_size={batch}" for s in stages if batch)]
    cfg = load_experiment(str(path), over).cfg
    try:
        from n2n.models.weights import without_pretrained
    except ImportError:
        return cfg
    return without_pretrained(cfg)[0]


def experiment(size: str, policy: str, batch: int | None, repo: Path = REPO) -> dict[str, Any]:
    """The stage configs of ``policy`` at ``size`` in the checkout ``repo``; ``batch`` (if set)
    for every stage."""
    from n2n.policies import get_policy

    rel, over = experiment_file(size, policy)
    return stage_config(repo / "experiments" / rel, over, [s.name for s in get_policy(policy).stages], batch)


class Batches:
    """The stage's training batches, as the runner feeds them, endlessly (``next``) or one epoch
    at a time (``iter``, for a Trainer)."""

    def __init__(self, loader: Callable[[], Any], extra: Callable[[dict], dict]):
        self.loader, self.extra = loader, extra
        self._it: Iterator[dict] | None = None

    def __iter__(self) -> Iterator[dict]:
        for b in self.loader():
            yield {**b, **self.extra(b)}

    def __len__(self) -> int:
        return len(self.loader())

    def __next__(self) -> dict:
        while True:
            if self._it is None:
                self._it = iter(self)
            try:
                return next(self._it)
            except StopIteration:
                self._it = None


def stage_batches(cfg: dict[str, Any], stage: str, cache: bool, dataset: Any) -> tuple[Any, Batches]:
    """(module in train mode, its batches) for one stage."""
    import torch

    from n2n.data.datamodule import N2NDataModule
    from n2n.policies import policy_for
    from n2n.policies.narrate2nav import teacher_feature_sources

    policy = policy_for(cfg)
    # bench_versions also drives trees from before the policy built the nets (no build_teacher,
    # no prepare): there a None state meant "random Teacher"
    build_teacher = getattr(policy, "build_teacher", None)
    teacher = build_teacher(cfg).state_dict() if build_teacher else None
    upstream = {"teacher": SimpleNamespace(state_dict=teacher)} if stage == "pretrain" else {}
    if "feature_cache" in cfg.get(stage, {}):   # the Teacher's, CityWalker's
        cfg = {**cfg, stage: {**cfg[stage], "feature_cache": cache}}
    module = policy.module(stage, cfg, upstream).train()
    extra: Callable[[dict], dict] = lambda b: {}  # noqa: E731
    if stage == "pretrain":
        bs = cfg["pretrain"]["batch_size"]
        if cache:   # the frozen Teacher's ctx read from its table: a (B, d) tensor a batch
            dm = N2NDataModule(dataset, batch_size=bs, load_frames="past", drop_last=True, num_workers=0)
            d = cfg["model"]["d_model"]
            extra = lambda b: {"teacher_ctx": torch.randn(len(b["traj"]), d)}  # noqa: E731
        else:
            feats, _ = teacher_feature_sources(module.teacher, dataset, False)
            dm = N2NDataModule(dataset, batch_size=bs, features=feats, load_frames="both", drop_last=True,
                               num_workers=0)
    else:
        if hasattr(policy, "prepare"):
            policy.prepare(stage, cfg, module, dataset)
        dm = policy.datamodule(stage, cfg, module, dataset, {})
        dm.num_workers = 0   # in-process, so the loader's share is measured, not hidden in workers
    return module, Batches(dm.train_dataloader, extra)


def stage_optimizer(module: Any) -> Any:
    """The stage's own optimiser (``configure_optimizers``, as the runner trains), without its
    schedule: a schedule needs a Trainer, and it does not change a step's cost."""
    own = module.stage_cfg
    module.stage_cfg = {**own, "scheduler": "none"}
    try:
        return module.configure_optimizers()
    finally:
        module.stage_cfg = own


def attach_trainer(module: Any, device: str) -> None:
    """Give ``module`` a bare Lightning Trainer and run its ``configure_model`` hook, as ``fit``
    does before the first step."""
    import lightning.pytorch as pl

    module.trainer = pl.Trainer(accelerator="gpu" if device == "cuda" else "cpu", devices=1, logger=False,
                                enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    module.configure_model()


class Step:
    """One bare optimiser step of ``module`` on the next batch: what every figure here times."""

    def __init__(self, module: Any, batches: Batches, device: str = "cpu", precision: str = "32",
                 channels_last: bool = False, compiled: bool = False):
        import torch

        self.torch, self.dev = torch, torch.device(device)
        self.module = module.to(self.dev)
        attach_trainer(self.module, device)   # the runner's own model set-up (channels-last conv nets on the CPU)
        if channels_last:
            self.module = self.module.to(memory_format=torch.channels_last)
        self.module.log = lambda *a, **k: None   # outside a Trainer: logging is measured by the Trainer case
        self.fn = torch.compile(self.module.training_step) if compiled else self.module.training_step
        self.opt = stage_optimizer(self.module)
        self.autocast = lambda: torch.autocast(self.dev.type, dtype=torch.bfloat16, enabled=precision == "bf16-mixed")
        self.batches = batches
        self.after_step = getattr(self.module, "on_train_batch_end", None)

    def sync(self) -> None:
        if self.dev.type == "cuda":
            self.torch.cuda.synchronize(self.dev)

    def __call__(self, clock: Callable[[str], None] = lambda _: None) -> int:
        torch = self.torch
        with torch.profiler.record_function("load"):
            batch = next(self.batches)
            batch = {k: v.to(self.dev, non_blocking=True) if isinstance(v, torch.Tensor) else v
                     for k, v in batch.items()}
        clock("load")
        with torch.profiler.record_function("forward"), self.autocast():
            loss = self.fn(batch, 0)
        clock("forward")
        with torch.profiler.record_function("backward"):
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
        clock("backward")
        with torch.profiler.record_function("optimizer"):
            self.opt.step()
            if self.after_step is not None:   # the EMA update NoMaD trains with
                self.after_step(None, batch, 0)
        clock("optimizer")
        return len(batch["traj"])


def time_steps(step: Step, steps: int) -> dict[str, Any]:
    """Median ms a step (and of each phase) over ``steps`` steps after the warm-up."""
    for _ in range(WARMUP):
        step()
    step.sync()
    if step.dev.type == "cuda":
        step.torch.cuda.reset_peak_memory_stats(step.dev)
    totals, phases, samples = [], {p: [] for p in PHASES}, 0
    for _ in range(steps):
        marks = [("start", time.perf_counter())]

        def clock(name: str) -> None:
            step.sync()
            marks.append((name, time.perf_counter()))
        samples += step(clock)
        totals.append(marks[-1][1] - marks[0][1])
        for (_, t0), (name, t1) in zip(marks, marks[1:]):
            phases[name].append(t1 - t0)
    step_s = statistics.median(totals)
    peak = step.torch.cuda.max_memory_allocated(step.dev) / 2**20 if step.dev.type == "cuda" else None
    return {"step_ms": step_s * 1e3, "samples_per_s": samples / steps / step_s, "step_s": step_s,
            "loader_share": statistics.median(phases["load"]) / step_s, "peak_mem_mb": peak,
            "phases_ms": {p: statistics.median(v) * 1e3 for p, v in phases.items()},
            "timed_steps": steps}


def conv_backward_flops(grad_out_shape, x_shape, w_shape, _bias, _stride, _padding, _dilation, transposed,
                        _output_padding, _groups, output_mask, out_shape, **kwargs) -> int:
    """A convolution's backward: its input and weight gradients each cost the forward's
    multiply-adds. torch's own formula leaves ``groups`` out, so it counts a depthwise
    convolution's backward as a dense one (64x the forward for 64 channels): GNM's MobileNet
    step read 23.6 GFLOP, 4.6x its true count."""
    from torch.utils.flop_counter import conv_flop_count

    forward = conv_flop_count(x_shape, w_shape, grad_out_shape, transposed)
    return forward * (int(bool(output_mask[0])) + int(bool(output_mask[1])))


def count_flops(step: Step) -> float:
    """One step's FLOPs (forward + backward), counted by FlopCounterMode (convolution
    backwards by ``conv_backward_flops``)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False, custom_mapping={torch.ops.aten.convolution_backward: conv_backward_flops}) \
            as counter:
        step()
    return float(counter.get_total_flops())


def profile_step(step: Step, steps: int, top: int) -> dict[str, Any]:
    """The profiler's view of ``steps`` steps: ms a step in each phase and the top operators."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    events = prof.key_averages()
    by_name = {e.key: e for e in events}
    breakdown = {p: by_name[p].cpu_time_total / 1e3 / steps for p in PHASES if p in by_name}
    ops = sorted((e for e in events if e.key.startswith("aten::")), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events if e.key not in PHASES) or 1.0
    return {"breakdown_ms": breakdown,
            "top": [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3 / steps,
                     "share": e.self_cpu_time_total / total, "calls": e.count // steps} for e in ops[:top]]}


def layers_alone(step: Step, repeats: int = 5) -> dict[str, Any]:
    """Every conv/linear layer of one step, replayed alone at its shapes (forward + backward):
    per class, its FLOPs, its time alone and the GFLOP/s that gives."""
    import torch
    from torch import nn
    from torch.utils.flop_counter import FlopCounterMode

    classes = {"conv": (nn.Conv1d, nn.Conv2d, nn.Conv3d), "linear": (nn.Linear,)}
    seen: list[tuple[str, nn.Module, tuple, bool]] = []
    hooks = [m.register_forward_pre_hook(lambda m, a, c=c: seen.append((c, m, tuple(a[0].shape), a[0].requires_grad)))
             for c, kinds in classes.items() for m in step.module.modules() if isinstance(m, kinds)]
    try:
        step()
    finally:
        for h in hooks:
            h.remove()
    out: dict[str, Any] = {}
    for c in classes:
        flops = seconds = 0.0
        for _, m, shape, grad in (s for s in seen if s[0] == c):
            x = torch.randn(shape, device=step.dev, requires_grad=grad)
            train = any(p.requires_grad for p in m.parameters())

            def once() -> None:
                y = m(x)
                if train or grad:
                    y.backward(torch.ones_like(y))
            with FlopCounterMode(display=False,
                                 custom_mapping={torch.ops.aten.convolution_backward: conv_backward_flops}) as counter:
                once()
            once()
            times = []
            for _ in range(repeats):
                step.sync()
                t0 = time.perf_counter()
                once()
                step.sync()
                times.append(time.perf_counter() - t0)
            flops += counter.get_total_flops()
            seconds += statistics.median(times)
        m_zero = [p for s in seen if s[0] == c for p in s[1].parameters()]
        for p in m_zero:
            p.grad = None
        if seconds:
            out[c] = {"calls": sum(1 for s in seen if s[0] == c), "gflop": flops / 1e9, "ms": seconds * 1e3,
                      "gflop_per_s": flops / 1e9 / seconds}
    return out


def in_trainer(cfg: dict[str, Any], stage: str, module: Any, batches: Batches, steps: int) -> dict[str, float]:
    """ms a step of the same stage inside n2n's Trainer (its callbacks, no logger, no validation)."""
    from lightning.pytorch.callbacks import Callback

    from n2n.runner.trainer import make_trainer

    starts: list[float] = []

    class Clock(Callback):
        def on_train_batch_start(self, *a: Any) -> None:
            starts.append(time.perf_counter())

        def on_train_end(self, *a: Any) -> None:
            starts.append(time.perf_counter())

    stage_cfg = {**cfg[stage], "max_steps": WARMUP + steps, "max_samples": None, "patience": None,
                 "limit_batches": None}
    run_cfg = {**cfg, stage: stage_cfg, "trainer": {**cfg["trainer"], "limit_val_batches": 0}}
    with tempfile.TemporaryDirectory() as folder:
        trainer = make_trainer(run_cfg, stage, "bench", Path(folder), [], extra_callbacks=[Clock()])
        module.cfg, module.stage_cfg = run_cfg, stage_cfg
        trainer.fit(module, train_dataloaders=batches)
    gaps = [b - a for a, b in zip(starts, starts[1:])][WARMUP:]
    return {"step_ms": statistics.median(gaps) * 1e3, "steps": len(gaps)}


def matmul_roof(threads: int, device: str = "cpu", n: int = 1024, repeats: int = 20) -> float:
    """GFLOP/s of an n x n fp32 GEMM: the roof a training step's share is read against."""
    import torch

    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def cases(sizes: list[str], keys: list[str]) -> Iterator[tuple[str, str, str, bool]]:
    """(size, policy, stage, cache) in measuring order; cache on/off only where a stage has one."""
    known = case_keys()
    for size in sizes:
        for key in keys:
            policy, stage = known[key]
            for cache in ((True, False) if has_cache(policy, stage) else (True,)):
                yield size, policy, stage, cache


def measure(cfg: dict[str, Any], stage: str, cache: bool, dataset: Any, steps: int, device: str, kw: dict,
            full: bool, trainer: bool, profile: bool, top: int) -> dict[str, Any]:
    """Every figure of one case, each on a fresh module (what one figure does to the weights does
    not change another's)."""
    fresh = lambda: Step(*stage_batches(cfg, stage, cache, dataset), device, **kw)  # noqa: E731
    step = fresh()
    res = time_steps(step, steps)
    if not full:
        return res
    res["train_gflop"] = count_flops(step) / 1e9
    res["gflop_per_s"] = res["train_gflop"] / res["step_s"]
    res["layers_alone"] = layers_alone(step)
    alone = res["layers_alone"]
    flops, ms = sum(v["gflop"] for v in alone.values()), sum(v["ms"] for v in alone.values())
    if ms:
        res["layers_gflop_per_s"] = flops / ms * 1e3
        res["of_layers"] = res["gflop_per_s"] / res["layers_gflop_per_s"]
    if profile:
        res.update(profile_step(step, 3, top))
    if trainer and device == "cpu":
        module, batches = stage_batches(cfg, stage, cache, dataset)
        res["lightning"] = in_trainer(cfg, stage, module, batches, steps)
        res["lightning"]["vs_bare"] = res["lightning"]["step_ms"] / res["step_ms"]
    return res


def run(sizes: list[str], stages: list[str], steps: int, batch_paper: int, device: str = "cpu",
        options: tuple[str, ...] = (), batch_quickstart: int | None = None, on_row: Any = None,
        trainer: bool = True, profile: bool = True, top: int = 8, threads: int = 1) -> dict[str, Any]:
    import torch

    from n2n import registry
    from n2n.runner.eval_stage import build_dataset

    registry.discover()
    out: dict[str, Any] = {"rows": [], "device": device, "threads": torch.get_num_threads(),
                           "machine": machine(), "roof_gflop_per_s": [matmul_roof(threads, device)]}
    print(f"fp32 matmul roof {out['roof_gflop_per_s'][0]:.1f} GFLOP/s ({out['machine']})", file=sys.stderr, flush=True)
    datasets: dict[str, Any] = {}
    for size, policy, stage, cache in cases(sizes, stages):
        if device == "cpu" and size == "paper" and stage == "teacher" and cache:
            # building the cache runs the frozen ViT-L over every frame of the dataset: hours on 2 cores
            print(f"paper      {policy:<11} teacher   cache on   skipped on the CPU (the cache build is a ViT-L pass "
                  "over the dataset)", file=sys.stderr, flush=True)
            continue
        cfg = experiment(size, policy, batch_quickstart if size == "quickstart" else batch_paper)
        key = json.dumps(cfg["data"], sort_keys=True, default=str)
        dataset = datasets.setdefault(key, build_dataset(cfg))
        row: dict[str, Any] = {"size": size, "policy": policy, "stage": stage, "cache": cache}
        variants = {"default": {}}
        variants.update({o: {"precision": "bf16-mixed"} if o == "bf16-mixed" else
                         {("compiled" if o == "compile" else o.replace("-", "_")): True} for o in options})
        for label, kw in variants.items():
            row[label] = measure(cfg, stage, cache, dataset, steps, device, kw, full=label == "default",
                                 trainer=trainer, profile=profile, top=top)
            if label != "default":
                row[label]["vs_default"] = row[label]["samples_per_s"] / row["default"]["samples_per_s"]
        out["rows"].append(row)
        print(format_row(row, out["roof_gflop_per_s"][0]), file=sys.stderr, flush=True)
        if on_row is not None:
            on_row(out)
    out["roof_gflop_per_s"].append(matmul_roof(threads, device))
    for row in out["rows"]:
        d = row["default"]
        if "gflop_per_s" in d:
            d["of_roof"] = d["gflop_per_s"] / statistics.mean(out["roof_gflop_per_s"])
    return out


def machine() -> str:
    """The CPU model and core count, as a figure should name them."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cores"


def format_row(row: dict[str, Any], roof: float) -> str:
    d = row["default"]
    text = (f"{row['size']:<10} {row['policy']:<11} {row['stage']:<9} cache {'on ' if row['cache'] else 'off'} "
            f"{d['samples_per_s']:8.1f} samples/s {d['step_ms']:7.0f} ms/step  loader {d['loader_share']:5.1%}")
    if "gflop_per_s" in d:
        text += f"  {d['train_gflop']:.2f} GFLOP {d['gflop_per_s']:5.1f} GFLOP/s ({d['gflop_per_s'] / roof:.0%} of roof"
        text += f", {d['of_layers']:.0%} of its layers alone)" if "of_layers" in d else ")"
    if "lightning" in d:
        text += f"  Trainer {d['lightning']['vs_bare']:.2f}x bare"
    for k, v in row.items():
        if isinstance(v, dict) and "vs_default" in v:
            text += f"  {k} {v['vs_default']:.2f}x"
    return text


def markdown(out: dict[str, Any]) -> str:
    """The rows as docs/benchmarks.md tables: the step and its roof, where its time goes, its top operators."""
    roof = statistics.mean(out["roof_gflop_per_s"])
    lines = [f"{out['machine']}, {out['threads']} threads; fp32 matmul roof "
             f"{' / '.join(f'{r:.1f}' for r in out['roof_gflop_per_s'])} GFLOP/s (before / after)", "",
             "| stage | cache | ms a step | samples/s | train GFLOP a step | GFLOP/s | of roof | conv+linear alone, "
             "GFLOP/s | of that | in n2n's Trainer |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        d = r["default"]
        if "train_gflop" not in d:
            continue
        name = f"{r['policy']} {r['stage']}"
        cache = ("on" if r["cache"] else "off") if has_cache(r["policy"], r["stage"]) else "—"
        light = f"{d['lightning']['step_ms']:.0f} ms ({d['lightning']['vs_bare']:.2f}x)" if "lightning" in d else "—"
        lines.append(f"| {name} | {cache} | {d['step_ms']:.0f} | {d['samples_per_s']:.0f} | {d['train_gflop']:.2f} | "
                     f"{d['gflop_per_s']:.1f} | {d['gflop_per_s'] / roof:.0%} | "
                     f"{d.get('layers_gflop_per_s', float('nan')):.1f} | {d.get('of_layers', float('nan')):.0%} | {light} |")
    lines += ["", "| stage | cache | load | forward | backward | optimiser (ms a step, timed) | profiler's top operators "
              "(self ms a step) |", "|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        d = r["default"]
        ph = d["phases_ms"]
        top = ", ".join(f"{t['op'].removeprefix('aten::')} {t['self_ms']:.1f}" for t in d.get("top", [])[:5])
        cache = ("on" if r["cache"] else "off") if has_cache(r["policy"], r["stage"]) else "—"
        lines.append(f"| {r['policy']} {r['stage']} | {cache} | {ph['load']:.1f} | {ph['forward']:.1f} | "
                     f"{ph['backward']:.1f} | {ph['optimizer']:.1f} | {top} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="quickstart")
    p.add_argument("--stages", default=None, help="comma-separated keys (default: every registered policy's "
                                                  "stages; a one-stage policy by its name)")
    p.add_argument("--batches", type=int, default=10, help="timed optimiser steps per case (after 3 warm-up)")
    p.add_argument("--paper-batch", type=int, default=2, help="batch size at paper size")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--options", default="", help="comma-separated bf16-mixed, channels-last, compile "
                                                 "(the last two on a GPU only)")
    p.add_argument("--batch", type=int, default=None, help="batch size at quickstart size (default: the card's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-trainer", action="store_true", help="skip the step inside a Trainer")
    p.add_argument("--no-profile", action="store_true", help="skip the profiler's breakdown")
    p.add_argument("--top", type=int, default=8, help="top operators kept per case")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    sizes = [s for s in args.sizes.split(",") if s]
    keys = case_keys()
    stages = [s for s in args.stages.split(",") if s] if args.stages is not None else list(keys)
    options = tuple(o for o in args.options.split(",") if o)
    bad = [s for s in sizes if s not in ("quickstart", "paper")] + [s for s in stages if s not in keys]
    bad += [o for o in options if o not in ("bf16-mixed", "channels-last", "compile")]
    gpu_only = [o for o in options if o != "bf16-mixed"]
    if bad or args.batches < 1 or (gpu_only and args.device != "cuda") or \
            (args.device == "cuda" and not torch.cuda.is_available()):
        print(f"bench_train: error: bad --sizes/--stages/--options {bad}, --batches < 1, or GPU options without "
              f"a GPU", file=sys.stderr)
        return 2
    from n2n.io import atomic_write_json

    def save(out: dict[str, Any]) -> None:
        if args.json:
            atomic_write_json(Path(args.json), {**out, "load_average": os.getloadavg()})

    out = run(sizes, stages, args.batches, args.paper_batch, args.device, options, args.batch, save,
              trainer=not args.no_trainer, profile=not args.no_profile, top=args.top, threads=args.threads)
    save(out)
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
