"""``n2n bench --policies``: every policy side by side, measured in one process.

Each registered policy names the networks it is timed as (``Policy.bench_cases``: its published
size, random weights); an experiment file given instead of a key is timed as its config builds
it. Batch 1, one ``Navigator.step`` (streaming where the network streams, the whole window where
it stacks frames), on one or more backends, interleaved: every round times each case once, in a
fresh random order, so that load from other processes hits all alike and no case's figure
depends on which ran before it (ONNX Runtime's sessions do not spin between runs: export.py);
GFLOPs per step and a matmul roof from the same run.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from n2n.deploy.navigator import Navigator
from n2n.deploy.timing import Timing, check_steps, clock, cpu_model, load_average, matmul_roof, set_threads
from n2n.errors import UserError
from n2n.models.networks import count_parameters
from n2n.policies.base import BenchCase, BenchNet
from n2n.progress import NO_BAR, Bar

@dataclass
class PolicyCase:
    """One policy built for the bench: its Navigator per backend and the inputs of a step."""

    name: str
    net: Any
    cfg: dict[str, Any]
    image_size: tuple[int, int]
    navs: dict[str, Navigator]
    errors: dict[str, str]
    note: str = ""


def bench_cases() -> dict[str, list[BenchCase]]:
    """Policy name -> its bench cases, for every registered policy that has some."""
    from n2n import registry
    from n2n.policies import get_policy

    return {name: cases for name in registry.names("policy") if (cases := list(get_policy(name).bench_cases()))}


def default_policies() -> list[str]:
    """The policies timed when none are named, the paper's first."""
    from n2n import registry
    from n2n.policies import DEFAULT_POLICY, get_policy

    names = [name for name in registry.names("policy") if get_policy(name).bench_default]
    return sorted(names, key=lambda name: name != DEFAULT_POLICY)


def parse_policies(text: str | Sequence[str] | None) -> list[str]:
    """Comma-separated keys: a policy (all its cases: ``nomad`` brings ``nomad-1sample`` along),
    one case, or an experiment file."""
    names = default_policies() if text is None else \
        ([s.strip() for s in text.split(",")] if isinstance(text, str) else list(text))
    cases = bench_cases()
    keys = [*cases, *(c.name for group in cases.values() for c in group if c.name not in cases)]
    bad = [s for s in names if s not in keys and not _is_experiment(s)]
    if bad or not names:
        raise UserError(f"--policies {','.join(bad) or '(empty)'}: valid: {', '.join(keys)}, or an experiment "
                        f"file (comma-separated)")
    out: list[str] = []
    for name in names:
        out += [c.name for c in cases[name]] if name in cases else [name]
    return list(dict.fromkeys(out))


def _is_experiment(key: str) -> bool:
    return key.endswith((".yaml", ".yml")) and Path(key).is_file()


def find_case(key: str) -> BenchCase:
    """The bench case a key names: a policy's own, or an experiment file's network."""
    if _is_experiment(key):
        return BenchCase(Path(key).stem, f"as {key} configures it", lambda size: experiment_net(Path(key), size))
    return next(c for group in bench_cases().values() for c in group if c.name == key)


def experiment_net(path: Path, image_size: tuple[int, int] | None) -> BenchNet:
    """An experiment's deployable network, random init (its published weights left out)."""
    from n2n.policies.loading import load_experiment
    from n2n.models.weights import without_pretrained

    over = [] if image_size is None else [f"data.image_size=[{image_size[0]}, {image_size[1]}]"]
    exp = load_experiment(path, over)
    cfg, unloaded = without_pretrained(exp.cfg)
    return BenchNet(exp.policy.build_net(cfg).eval(), cfg, tuple(unloaded))


def parse_backends(text: str | Sequence[str] | None) -> list[str]:
    from n2n.deploy.export import check_backend

    names = ["eager"] if text is None else ([s.strip() for s in text.split(",")] if isinstance(text, str) else list(text))
    if not names:
        raise UserError("--backend: give at least one backend")
    return list(dict.fromkeys(check_backend(n) for n in names))


def parse_image_size(values: Sequence[Any] | None) -> tuple[int, int] | None:
    if values is None:
        return None
    try:
        size = tuple(int(v) for v in values)
    except (TypeError, ValueError):
        size = ()
    if len(size) != 2 or min(size) < 8:
        raise UserError(f"--image-size: expected two ints H W, each >= 8, got {' '.join(map(str, values))}")
    return size  # type: ignore[return-value]


def build_policy(name: str, image_size: tuple[int, int] | None = None) -> tuple[Any, dict[str, Any], tuple[int, int]]:
    """(network in eval mode, config, input size) of a bench key, random init."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init: never ask a hub
    made = find_case(name).build(image_size)
    size = tuple(int(v) for v in made.cfg["data"]["image_size"])
    return made.net, made.cfg, size  # type: ignore[return-value]


def _step_inputs(case: PolicyCase, k: int) -> tuple[np.ndarray, dict[str, Any]]:
    rng = np.random.default_rng(k % 8)
    frame = rng.integers(0, 256, (*case.image_size, 3), dtype=np.uint8)
    kw: dict[str, Any] = {}
    if "goal_image" in case.net.needs:
        kw["goal_image"] = frame
    if "past_waypoints" in case.net.needs:
        kw["past_waypoints"] = -np.outer(np.arange(case.net.context, 0, -1), [0.4, 0.0])
    return frame, kw


def step_gflops(nav: Navigator, case: PolicyCase) -> float:
    """GFLOPs of one steady-state step (a multiply-add is 2), counted on the PyTorch network."""
    from torch.utils.flop_counter import FlopCounterMode

    frame, kw = _step_inputs(case, 0)
    counter = FlopCounterMode(display=False)
    with counter:
        nav.step(frame, (2.0, 0.5), **kw)
    return counter.get_total_flops() / 1e9


def round_orders(cases: int, rounds: int, seed: int = 0) -> list[list[int]]:
    """The order of the cases in each timed round: a fresh permutation per round (seeded, so a
    run repeats), so that no case always follows the same one and inherits what it leaves behind
    (a busy thread pool, a cold cache)."""
    rng = np.random.default_rng(seed)
    return [[int(j) for j in rng.permutation(cases)] for _ in range(rounds)]


def run_policies(names: Sequence[str] | str | None = None, image_size: Sequence[Any] | None = None,
                 backends: Sequence[str] | str | None = None, steps: int = 20, warmup: int = 3,
                 threads: int | None = 2, bar: Bar = NO_BAR) -> dict[str, Any]:
    """``{"policies": {NAME: {"step_ms": {median, p95}, "params", "gflops", "gflops_per_s",
    "streaming", ...}}, "roof_gflops_per_s"}``; with several backends each policy also has
    ``backends: {B: {"step_ms", "vs_eager"}}`` and its ``step_ms`` is the first backend's.
    ``bar`` advances per policy built and per timed round (give a steady one)."""
    names, backend_names = parse_policies(names), parse_backends(backends)
    size = parse_image_size(image_size)
    check_steps(steps)
    set_threads(threads)
    cases: list[PolicyCase] = []
    bar.set_total(len(names) + steps)
    for name in names:
        bar.describe(f"bench: building {name}")
        net, cfg, hw = build_policy(name, size)
        case = PolicyCase(name, net, cfg, hw, {}, {}, find_case(name).note)
        for backend in backend_names:
            try:
                case.navs[backend] = Navigator(net, cfg, backend=backend)
            except UserError as exc:   # e.g. NoMaD's sampling loop has no graph
                case.errors[backend] = str(exc)
        cases.append(case)
        bar.advance()
    runs = [(c, b) for c in cases for b in c.navs]
    counters = {id(c): iter(range(10**9)) for c in cases}

    def step(case: PolicyCase, backend: str) -> None:
        frame, kw = _step_inputs(case, next(counters[id(case)]))
        case.navs[backend].step(frame, (2.0, 0.5), **kw)

    bar.describe("bench: warm-up")
    for case, backend in runs:   # a full window first: the steady state
        for _ in range(case.navs[backend].context + 1 + warmup):
            step(case, backend)
    times: dict[tuple[str, str], list[float]] = {(c.name, b): [] for c, b in runs}
    cpu = torch.device("cpu")
    bar.describe("bench: timed rounds")
    for order in round_orders(len(runs), steps):
        for case, backend in (runs[j] for j in order):
            times[(case.name, backend)].append(clock(lambda: step(case, backend), cpu))
        bar.advance()
    roof = matmul_roof(cpu)
    out: dict[str, Any] = {}
    for case in cases:
        eager = case.navs.get("eager") or Navigator(case.net, case.cfg)
        gflops = step_gflops(eager, case)
        per = {b: Timing.of(times[(case.name, b)]) for b in case.navs}
        first = per[next(iter(per))] if per else Timing(float("nan"), float("nan"))
        entry: dict[str, Any] = {
            "step_ms": asdict(first), "params": int(count_parameters(case.net)["total"]), "gflops": gflops,
            "gflops_per_s": gflops / (first.median / 1e3), "streaming": bool(case.net.streaming),
            "image_size": list(case.image_size), "frames": int(case.net.context) + 1, "note": case.note}
        if len(backend_names) > 1 or backend_names != ["eager"]:
            ref = per.get("eager")
            entry["backends"] = {b: {"step_ms": asdict(t), **({"vs_eager": t.median / ref.median} if ref else {})}
                                 for b, t in per.items()}
            entry["backend_errors"] = case.errors
        out[case.name] = entry
    return {"policies": out, "roof_gflops_per_s": roof, "backends": backend_names,
            "env": {"torch_threads": torch.get_num_threads(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
                    "cpu": cpu_model(), "load_average": load_average()}}


def format_policies(out: dict[str, Any]) -> str:
    pol = out["policies"]
    backends = out.get("backends", ["eager"])
    head = f"{'policy':<14} {'input':>8} {'frames':>6} {'stream':>6} {'params':>8} {'GFLOP':>7} {'GFLOP/s':>8}"
    head += "".join(f" {b + ' ms':>22}" for b in backends)
    lines = [head]
    for name, r in pol.items():
        row = (f"{name:<14} {'x'.join(map(str, r['image_size'])):>8} {r['frames']:>6} {'yes' if r['streaming'] else 'no':>6} "
               f"{r['params'] / 1e6:7.1f}M {r['gflops']:7.2f} {r['gflops_per_s']:8.1f}")
        for b in backends:
            t = r.get("backends", {b: {"step_ms": r["step_ms"]}}).get(b)
            cell = "n/a" if t is None else f"{t['step_ms']['median']:.1f} (p95 {t['step_ms']['p95']:.1f})"
            if t is not None and "vs_eager" in t and b != "eager":
                cell += f" {t['vs_eager']:.2f}x"
            row += f" {cell:>22}"
        lines.append(row)
    for name, r in pol.items():
        lines.append(f"  {name}: {r['note']}" + "".join(f"; {b}: not available ({e})"
                                                      for b, e in r.get("backend_errors", {}).items()))
    env = out["env"]
    lines.append(f"batch 1, random weights, measured interleaved in one process on {env['cpu']} "
                 f"({env['cpu_count']} cores, torch threads {env['torch_threads']}, load average "
                 f"{env['load_average'][0]:.1f}); fp32 matmul roof in this run: {out['roof_gflops_per_s']:.0f} GFLOP/s")
    return "\n".join(lines)
