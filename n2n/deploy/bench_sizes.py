"""``n2n bench --sizes``: a streaming policy's network per size, measured in one process so every
figure is a ratio taken side by side (the policies side by side: n2n/deploy/bench_policies.py).

``run_bench``: the paper's policy (Narrate2Nav's Student) per size, batch 1, inference. The sizes
come with the package, never from a source tree's experiments/: ``quickstart`` is the policy's
CPU size (``Policy.tiny``) or a run's own network, ``paper`` its first bench case at the published
size, ``paper96`` the same at 96x96:
* ``stream_ms``    one ``Navigator.step`` (one encoder forward + the head on cached features);
* ``recompute_ms`` the batch model on the n+1-frame window, every frame re-encoded, each step;
* ``encoder_ms``   one encoder forward on one frame: the floor a streaming step cannot beat;
* ``peak_mem_mb``  CPU: the process's peak RSS while building the Student and streaming, minus
                   its RSS before (the peak is reset first through /proc/self/clear_refs), and
                   never less than the bytes of the Student's own tensors: a long-lived process
                   can serve the model from heap it already holds, so RSS alone may not grow;
                   CUDA: max_memory_allocated during the same;
* ``gflops``       one encoder forward, counted with ``torch.utils.flop_counter.FlopCounterMode``
                   (a multiply-add is 2 FLOPs), and ``gflops_per_s`` = gflops / encoder median.
"""
from __future__ import annotations

import gc
import os
import resource
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from n2n.deploy.navigator import Navigator, goal_tensor, prepare_image
from n2n.deploy.timing import Timing, check_steps, clock, load_average, matmul_roof, set_threads
from n2n.errors import UserError
from n2n.progress import NO_BAR, Bar
from n2n.models.navnet import NavigationNet, Observation
from n2n.models.networks import count_parameters

SIZES = ("quickstart", "paper", "paper96")
DEFAULT_SIZES = SIZES
TARGETS = {"stream_over_encoder": 1.3, "paper_step_ms": 500.0}
SMALL_INPUT = (96, 96)  # paper96's input size

@dataclass
class SizeReport:
    name: str
    image_size: list[int]
    context: int
    params_m: float
    stream_ms: Timing
    recompute_ms: Timing
    encoder_ms: Timing
    head_ms: Timing
    peak_mem_mb: float
    gflops: float
    gflops_per_s: float
    stream_over_encoder: float
    speedup_vs_recompute: float

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _status_mb(key: str) -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0   # kB
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Linux: writing 5 to clear_refs resets the peak RSS (VmHWM), so each size gets its own peak."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb(reset_ok: bool) -> float:
    hwm = _status_mb("VmHWM") if reset_ok else None
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def tensor_mb(module: torch.nn.Module) -> float:
    """MiB held by a module's parameters and buffers (shared storage counted once)."""
    seen: dict[int, int] = {}
    for t in (*module.parameters(), *module.buffers()):
        storage = t.untyped_storage()
        seen[storage.data_ptr()] = storage.nbytes()
    return sum(seen.values()) / 2**20


def encoder_gflops(student: NavigationNet, image_size: Sequence[int], device: torch.device) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, 1, 3, *image_size, dtype=torch.uint8, device=device)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        student.frame_features(x)
    return counter.get_total_flops() / 1e9


def bench_student(name: str, build: Callable[[], tuple[NavigationNet, dict[str, Any]]], device: str = "cpu",
                  steps: int = 20, warmup: int = 3) -> SizeReport:
    """Time one Student (built by `build`, so its memory can be measured) on random frames."""
    dev = torch.device(device)
    gc.collect()
    rss0 = _status_mb("VmRSS") or 0.0
    reset_ok = _reset_peak_rss()
    if dev.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
        base_cuda = torch.cuda.memory_allocated(dev)
    student, cfg = build()
    built = max((_status_mb("VmRSS") or 0.0) - rss0, tensor_mb(student))   # floors, whatever the peak counter says
    nav = Navigator(student, cfg, device=dev)
    size = nav.spec.image_size or (96, 96)
    n1 = nav.context + 1
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(8)]
    goal = (2.0, 0.5)
    k = iter(range(10**9))

    def stream() -> None:
        nav.step(frames[next(k) % len(frames)], goal)

    for _ in range(n1 + warmup):   # a full window first: the steady state
        stream()
    peak = (torch.cuda.max_memory_allocated(dev) - base_cuda) / 2**20 if dev.type == "cuda" \
        else max(built, _peak_rss_mb(reset_ok) - rss0)

    window: deque[torch.Tensor] = deque([prepare_image(f, size).to(dev) for f in frames[:n1]], maxlen=n1)
    g = goal_tensor(goal, nav.spec.metres_per_unit, dev)

    def recompute() -> None:   # what a policy without the cache does at every step
        window.append(prepare_image(frames[next(k) % len(frames)], size).to(dev))
        student.predict(Observation(frames=torch.stack(list(window))[None], goal=g))

    one = prepare_image(frames[0], size).to(dev)[None, None]

    def encoder() -> None:
        with torch.inference_mode():
            student.frame_features(one)

    recompute()   # its larger batch has its own warm-up
    # interleaved, so that load from other processes hits every measurement alike
    times: dict[str, list[float]] = {"stream": [], "encoder": [], "head": [], "recompute": []}
    for i in range(steps):
        times["stream"].append(clock(stream, dev))
        times["encoder"].append(clock(encoder, dev))
        times["head"].append(clock(lambda: nav.replan(goal), dev))
        if i % 2 == 0:   # n+1 times the work: every other step
            times["recompute"].append(clock(recompute, dev))
    stream_ms, encoder_ms, head_ms, recompute_ms = (times[key] for key in ("stream", "encoder", "head", "recompute"))
    gflops = encoder_gflops(student, size, dev)
    enc, st = Timing.of(encoder_ms), Timing.of(stream_ms)
    rec = Timing.of(recompute_ms)
    report = SizeReport(
        name=name, image_size=list(size), context=nav.context,
        params_m=count_parameters(student)["total"] / 1e6, stream_ms=st, recompute_ms=rec, encoder_ms=enc,
        head_ms=Timing.of(head_ms), peak_mem_mb=float(peak), gflops=gflops,
        gflops_per_s=gflops / (enc.median / 1e3), stream_over_encoder=st.median / enc.median,
        speedup_vs_recompute=rec.median / st.median)
    del nav, student
    gc.collect()
    return report


#: published-weight keys the sizes built left out (timing does not depend on them)
UNLOADED: set[str] = set()


def builders(run: str | Path | None, names: Sequence[str] = SIZES, policy_name: str | None = None
             ) -> dict[str, Callable[[], tuple[NavigationNet, dict[str, Any]]]]:
    """Size name -> a function building (network in eval mode, cfg). `quickstart` is the run's own
    network; without a run, a random-init one at the policy's CPU size. Configs are read and
    plugin modules imported here, so that a size's memory figure holds its model only."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init: never ask a hub
    from n2n import registry
    from n2n.models import encoders
    from n2n.policies import DEFAULT_POLICY, get_policy, load_policy

    registry.discover()
    policy = get_policy(policy_name or DEFAULT_POLICY)
    cases = policy.bench_cases()
    if not cases and any(n != "quickstart" for n in names):
        raise UserError(f"--sizes: policy '{policy.name}' has no published size to bench (Policy.bench_cases)")
    tiny = policy.config(size="tiny") if "quickstart" in names and run is None else None
    if "paper" in names or "paper96" in names:
        encoders._timm()   # timm's import is hundreds of MB of RSS: not the model's

    def make(name: str) -> Callable[[], tuple[NavigationNet, dict[str, Any]]]:
        def build() -> tuple[NavigationNet, dict[str, Any]]:
            if name == "quickstart":
                if run is not None:
                    loaded = load_policy(run)
                    return loaded.net, loaded.cfg
                return policy.build_net(tiny).eval(), tiny
            made = cases[0].build(SMALL_INPUT if name == "paper96" else None)
            UNLOADED.update(made.unloaded)
            return made.net, made.cfg
        return build

    return {name: make(name) for name in names}


def parse_sizes(text: str | Sequence[str] | None) -> list[str]:
    if text is None:
        return list(DEFAULT_SIZES)
    names = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    bad = [s for s in names if s not in SIZES]
    if bad or not names:
        raise UserError(f"--sizes {','.join(bad) or '(empty)'}: valid: {', '.join(SIZES)} (comma-separated)")
    return list(dict.fromkeys(names))


def run_bench(run: str | Path | None = None, device: str = "cpu", sizes: Sequence[str] | str | None = None,
              steps: int = 20, threads: int | None = 2, bar: Bar = NO_BAR) -> dict[str, Any]:
    """The bench as one JSON-ready dict: a SizeReport per size, the roof note, the baselines;
    ``bar`` advances by one per size (give a steady one: no redraws while a step is timed)."""
    if device not in ("cpu", "cuda"):
        raise UserError(f"--device {device!r}: valid: cpu, cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is visible here; use --device cpu")
    check_steps(steps)
    names = parse_sizes(sizes)
    set_threads(threads)
    UNLOADED.clear()
    make = builders(run, names)
    out: dict[str, Any] = {}
    bar.set_total(len(names))
    for name in names:
        bar.describe(f"bench {name}")
        out[name] = bench_student(name, make[name], device, steps=steps).to_json()
        bar.advance()
    out["roof_gflops_per_s"] = matmul_roof(torch.device(device))
    out["targets"] = {**TARGETS, "met": _targets_met(out)}
    out["random_init"] = {"sizes": [n for n in names if not (n == "quickstart" and run is not None)],
                          "published_weights_not_loaded": sorted(UNLOADED)}
    out["env"] = {"device": device, "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                  "cpu_count": os.cpu_count(), "load_average": load_average(),
                  "gpu": torch.cuda.get_device_name() if device == "cuda" else None}
    return out


def _targets_met(out: dict[str, Any]) -> dict[str, bool]:
    met = {}
    for name in SIZES:
        if name in out:
            met[f"{name}_stream_over_encoder"] = out[name]["stream_over_encoder"] <= TARGETS["stream_over_encoder"]
    if "paper" in out:
        met["paper_step_ms"] = out["paper"]["stream_ms"]["median"] <= TARGETS["paper_step_ms"]
    return met


def format_report(out: dict[str, Any]) -> str:
    lines = [f"{'size':<11} {'input':>9} {'params':>8} {'stream ms':>18} {'recompute ms':>18} {'encoder ms':>18} "
             f"{'head ms':>8} {'stream/enc':>10} {'peak MB':>8} {'GFLOP':>7} {'GFLOP/s':>8}"]
    for name in SIZES:
        if name not in out:
            continue
        r = out[name]
        t = lambda k: f"{r[k]['median']:.1f} (p95 {r[k]['p95']:.1f})"  # noqa: E731
        lines.append(f"{name:<11} {'x'.join(map(str, r['image_size'])):>9} {r['params_m']:7.1f}M {t('stream_ms'):>18} "
                     f"{t('recompute_ms'):>18} {t('encoder_ms'):>18} {r['head_ms']['median']:8.1f} "
                     f"{r['stream_over_encoder']:10.2f} {r['peak_mem_mb']:8.0f} {r['gflops']:7.2f} "
                     f"{r['gflops_per_s']:8.1f}")
    env = out["env"]
    lines.append(f"device {env['device']}, torch threads {env['torch_threads']}, load average "
                 f"{env['load_average'][0]:.1f} (other processes skew CPU timings); fp32 matmul measured in this run: "
                 f"{out['roof_gflops_per_s']:.0f} GFLOP/s; the baselines side by side: n2n bench --policies")
    lines.append("targets: stream <= 1.3x encoder, paper-size step <= 500 ms: " + ", ".join(
        f"{k} {'met' if v else 'NOT met'}" for k, v in out["targets"]["met"].items()))
    rand = out.get("random_init") or {}
    if rand.get("sizes"):
        lines.append(f"random init for {', '.join(rand['sizes'])}: timing does not depend on weight values "
                     f"(published weights not loaded: {', '.join(rand['published_weights_not_loaded']) or 'none asked for'})")
    return "\n".join(lines)
