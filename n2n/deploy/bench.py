"""Deployment latency, measured in one process so every figure is a ratio taken side by side.

``run_policies`` (``n2n bench --policies``): every policy at its published size (or one input
size), random weights, batch 1, one ``Navigator.step`` (streaming where the network streams,
the whole window where it stacks frames), on one or more backends, interleaved round-robin so
that load from other processes hits all alike; GFLOPs per step and a matmul roof from the same run.

``run_bench`` (``n2n bench --sizes``): the Narrate2Nav Student per size, batch 1, inference:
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
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from n2n.deploy.navigator import Navigator, goal_tensor, prepare_image
from n2n.errors import UserError
from n2n.progress import NO_BAR, Bar
from n2n.models.navnet import Observation
from n2n.models.networks import Student, count_parameters

SIZES = ("quickstart", "paper", "paper96")
DEFAULT_SIZES = SIZES
REPO = Path(__file__).resolve().parents[2]
TARGETS = {"stream_over_encoder": 1.3, "paper_step_ms": 500.0}


@dataclass(frozen=True)
class Timing:
    median: float
    p95: float

    @classmethod
    def of(cls, samples_ms: Sequence[float]) -> Timing:
        a = np.asarray(samples_ms, float)
        return cls(float(np.median(a)), float(np.percentile(a, 95)))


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


def _clock(fn: Callable[[], Any], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t0) * 1e3


def matmul_roof(device: torch.device, size: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of a large fp32 matmul right now (best of `reps`): the roof on this machine, which
    need not be the one REFERENCE.md measured."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    best = float("inf")
    for _ in range(reps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * size ** 3 / best / 1e9


def encoder_gflops(student: Student, image_size: Sequence[int], device: torch.device) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, 1, 3, *image_size, dtype=torch.uint8, device=device)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        student.frame_features(x)
    return counter.get_total_flops() / 1e9


def bench_student(name: str, build: Callable[[], tuple[Student, dict[str, Any]]], device: str = "cpu",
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
        times["stream"].append(_clock(stream, dev))
        times["encoder"].append(_clock(encoder, dev))
        times["head"].append(_clock(lambda: nav.replan(goal), dev))
        if i % 2 == 0:   # n+1 times the work: every other step
            times["recompute"].append(_clock(recompute, dev))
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


#: published-weight keys the sizes built from experiments/ left out (timing does not depend on them)
UNLOADED: set[str] = set()


def _experiment(path: Path, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The experiment's config with random init everywhere: the published weights it asks for
    (ResNet50's for the paper Student) would need a hub, and timing does not depend on them."""
    from n2n.config import load_experiment
    from n2n.models.weights import without_pretrained

    if not path.is_file():
        raise UserError(f"{path} not found: the bench builds its random-init sizes from the repo's experiments/")
    cfg, unloaded = without_pretrained(load_experiment(str(path), list(overrides)).cfg)
    UNLOADED.update(unloaded)
    return cfg


def builders(run: str | Path | None, names: Sequence[str] = SIZES
             ) -> dict[str, Callable[[], tuple[Student, dict[str, Any]]]]:
    """Size name -> a function building (Student in eval mode, cfg). `quickstart` is the run's own
    Student; without a run, a random-init one from experiments/quickstart.yaml. Configs are read
    and plugin modules imported here, so that a size's memory figure holds its model only."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init: never ask a hub
    from n2n import registry
    from n2n.models import encoders
    from n2n.models.build import build_student
    from n2n.policies import load_policy

    registry.discover()
    paper_cfg = REPO / "experiments" / "paper" / "narrate2nav.yaml"
    cfgs: dict[str, dict[str, Any]] = {}
    if "quickstart" in names and run is None:
        cfgs["quickstart"] = _experiment(REPO / "experiments" / "quickstart.yaml")
    if "paper" in names:
        cfgs["paper"] = _experiment(paper_cfg)
    if "paper96" in names:
        cfgs["paper96"] = _experiment(paper_cfg, ["data.image_size=[96, 96]", "model.student_vision.image_size=96"])
    if "paper" in cfgs or "paper96" in cfgs:
        encoders._timm()   # timm's import is hundreds of MB of RSS: not the model's

    def make(name: str) -> Callable[[], tuple[Student, dict[str, Any]]]:
        def build() -> tuple[Student, dict[str, Any]]:
            if name == "quickstart" and run is not None:
                loaded = load_policy(run)
                return loaded.net, loaded.cfg
            return build_student(cfgs[name]).eval(), cfgs[name]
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
    if steps < 1:
        raise UserError(f"--steps must be >= 1, got {steps}")
    names = parse_sizes(sizes)
    if threads:
        torch.set_num_threads(int(threads))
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
                  "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()),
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


# ------------------------------------------------------------------ every policy side by side

POLICIES = ("narrate2nav", "gnm", "vint", "nomad", "nomad-1sample", "citywalker")
DEFAULT_POLICIES = ("narrate2nav", "gnm", "vint", "nomad")
#: what each key times (NoMaD twice: its published deployment setting, and one sample)
POLICY_NOTES = {"narrate2nav": "paper-size Student (ResNet50, 6x256x8 transformer)",
                "gnm": "published defaults", "vint": "published defaults",
                "nomad": "published deployment: 10 denoising steps, 8 samples",
                "nomad-1sample": "10 denoising steps, 1 sample",
                "citywalker": "published defaults (DINOv2 ViT-B/14, frozen)"}


@dataclass
class PolicyCase:
    """One policy built for the bench: its Navigator per backend and the inputs of a step."""

    name: str
    net: Any
    cfg: dict[str, Any]
    image_size: tuple[int, int]
    navs: dict[str, Navigator]
    errors: dict[str, str]


def parse_policies(text: str | Sequence[str] | None) -> list[str]:
    """Comma-separated policy keys; ``nomad`` brings ``nomad-1sample`` along."""
    if text is None:
        names = list(DEFAULT_POLICIES)
    else:
        names = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    bad = [s for s in names if s not in POLICIES]
    if bad or not names:
        raise UserError(f"--policies {','.join(bad) or '(empty)'}: valid: {', '.join(POLICIES)} (comma-separated)")
    if "nomad" in names and "nomad-1sample" not in names:
        names.insert(names.index("nomad") + 1, "nomad-1sample")
    return list(dict.fromkeys(names))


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
    """(network in eval mode, config, input size) at the published size, random init."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init: never ask a hub
    from n2n import registry
    from n2n.models.baselines import NETS

    registry.discover()
    if name == "narrate2nav":
        from n2n.models.build import build_student

        over: list[str] = []   # the published weights are left out by _experiment
        if image_size is not None:
            over += [f"data.image_size=[{image_size[0]}, {image_size[1]}]",
                     f"model.student_vision.image_size=[{image_size[0]}, {image_size[1]}]"]
        cfg = _experiment(REPO / "experiments" / "paper" / "narrate2nav.yaml", over)
        size = tuple(int(v) for v in cfg["data"]["image_size"])
        return build_student(cfg).eval(), cfg, size  # type: ignore[return-value]
    base = name.removesuffix("-1sample")
    kwargs: dict[str, Any] = {"num_samples": 1} if name == "nomad-1sample" else {}
    key = "encoder_image_size" if base == "citywalker" else "image_size"
    if image_size is not None:
        # a ViT (CityWalker) reads whole patches: its input is rounded up to a multiple of 14
        kwargs[key] = [-(-v // 14) * 14 for v in image_size] if base == "citywalker" else list(image_size)
    net = NETS[base](horizon=5, **kwargs).eval()
    size = tuple(int(v) for v in (kwargs.get(key) or net.images.size))
    cfg = {"data": {"name": "synthetic", "context": 5, "image_size": list(size)}, "policy": {"name": base}}
    return net, cfg, size  # type: ignore[return-value]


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


def run_policies(names: Sequence[str] | str | None = None, image_size: Sequence[Any] | None = None,
                 backends: Sequence[str] | str | None = None, steps: int = 20, warmup: int = 3,
                 threads: int | None = 2, bar: Bar = NO_BAR) -> dict[str, Any]:
    """``{"policies": {NAME: {"step_ms": {median, p95}, "params", "gflops", "gflops_per_s",
    "streaming", ...}}, "roof_gflops_per_s"}``; with several backends each policy also has
    ``backends: {B: {"step_ms", "vs_eager"}}`` and its ``step_ms`` is the first backend's.
    ``bar`` advances per policy built and per timed round (give a steady one)."""
    names, backend_names = parse_policies(names), parse_backends(backends)
    size = parse_image_size(image_size)
    if steps < 1:
        raise UserError(f"--steps must be >= 1, got {steps}")
    if threads:
        torch.set_num_threads(int(threads))
    cases: list[PolicyCase] = []
    bar.set_total(len(names) + steps)
    for name in names:
        bar.describe(f"bench: building {name}")
        net, cfg, hw = build_policy(name, size)
        case = PolicyCase(name, net, cfg, hw, {}, {})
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
    for i in range(steps):   # round-robin, starting one further each round
        for case, backend in runs[i % len(runs):] + runs[: i % len(runs)]:
            times[(case.name, backend)].append(_clock(lambda: step(case, backend), cpu))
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
            "image_size": list(case.image_size), "frames": int(case.net.context) + 1, "note": POLICY_NOTES[case.name]}
        if len(backend_names) > 1 or backend_names != ["eager"]:
            ref = per.get("eager")
            entry["backends"] = {b: {"step_ms": asdict(t), **({"vs_eager": t.median / ref.median} if ref else {})}
                                 for b, t in per.items()}
            entry["backend_errors"] = case.errors
        out[case.name] = entry
    return {"policies": out, "roof_gflops_per_s": roof, "backends": backend_names,
            "env": {"torch_threads": torch.get_num_threads(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
                    "cpu": cpu_model(), "load_average": list(os.getloadavg())}}


def cpu_model() -> str | None:
    """/proc/cpuinfo's model name (what `lscpu` shows), for the figures' hardware line."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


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
