"""Export a policy's network for deployment.

A streaming network (per-frame encoder) becomes two graphs; ``export_policy(..., out=FILE)`` writes:

* ``FILE``                 encoder: image uint8 (1, 3, H, W) at the training size -> feature (1, d)
* ``<stem>.head<suffix>``  head: features (1, n+1, d) oldest first, goal (1, 2) metres in the
                           robot frame, goal_present (1,) float (1 = goal, 0 = exploration)
                           [, the newest frame and the goal image, uint8 (1, 3, H, W), for
                           policies that read a goal image] -> waypoints (1, n, 2) metres
* ``<stem>.json``          the NavigatorSpec (n, d, image size, frame period), inputs and file names

A deployment keeps the last n+1 encoder outputs in a ring buffer (as ``n2n.deploy.Navigator``
does) and runs the head on them once per frame. A network that stacks its frames (GNM) is one
graph, ``FILE``: frames uint8 (1, n+1, 3, H, W), goal, goal_present[, goal image] -> waypoints.
A network whose inference is a sampling loop (NoMaD) says why it cannot be one graph. The metres <-> model-unit scaling of a run
trained on normalised waypoints is inside the head graph. TorchScript files are traced modules
(``torch.jit.load``); their encoder also accepts float images in [0, 255]. ONNX needs the
optional extra (``pip install 'n2n[onnx]'``).
"""
from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from n2n.deploy.navigator import NavigatorSpec, navigator_spec
from n2n.errors import UserError
from n2n.io import atomic_write_json
from n2n.models.navnet import NavigationNet, Observation

FORMATS = ("torchscript", "onnx")
SUFFIX = {"torchscript": ".pt", "onnx": ".onnx"}
ONNX_HINT = "pip install 'n2n[onnx]'"


class EncoderGraph(nn.Module):
    """image (1, 3, H, W), uint8 or float in [0, 255] -> feature (1, d): ``net.frame_features``."""

    def __init__(self, net: NavigationNet):
        super().__init__()
        self.net = net

    def forward(self, image: Tensor) -> Tensor:
        # the same float conversion the encoders apply to uint8 input
        return self.net.frame_features((image.float() / 255.0)[:, None])[:, 0]


def _observation(net: NavigationNet, frames: Tensor, goal: Tensor, goal_present: Tensor, scale: float,
                 goal_image: Tensor | None) -> Observation:
    return Observation(frames=frames, goal=goal / scale, explore=goal_present < 0.5,
                       goal_image=goal_image.float() / 255.0 if goal_image is not None else None)


class HeadGraph(nn.Module):
    """(features (1, n+1, d), goal (1, 2) metres, goal_present (1,)[, frame, goal image])
    -> waypoints (1, n, 2) metres: ``net.decode`` on cached features."""

    def __init__(self, net: NavigationNet, metres_per_unit: float):
        super().__init__()
        self.net, self.scale = net, float(metres_per_unit)

    def forward(self, feats: Tensor, goal: Tensor, goal_present: Tensor, frame: Tensor | None = None,
                goal_image: Tensor | None = None) -> Tensor:
        frames = (frame.float() / 255.0)[:, None] if frame is not None else feats.new_zeros(feats.shape[0], 1, 3, 1, 1)
        obs = _observation(self.net, frames, goal, goal_present, self.scale, goal_image)
        return self.net.decode(feats, obs) * self.scale


class PolicyGraph(nn.Module):
    """(frames uint8 (1, n+1, 3, H, W), goal (1, 2) metres, goal_present (1,)[, goal image])
    -> waypoints (1, n, 2) metres: ``net.predict`` on the window."""

    def __init__(self, net: NavigationNet, metres_per_unit: float):
        super().__init__()
        self.net, self.scale = net, float(metres_per_unit)

    def forward(self, frames: Tensor, goal: Tensor, goal_present: Tensor, goal_image: Tensor | None = None) -> Tensor:
        obs = _observation(self.net, frames.float() / 255.0, goal, goal_present, self.scale, goal_image)
        return self.net.predict(obs) * self.scale


@dataclass
class ExportResult:
    format: str
    files: dict[str, Path]              # encoder, head, meta
    max_abs_diff: dict[str, float]      # exported vs PyTorch on random inputs, per graph
    spec: NavigatorSpec

    @property
    def worst(self) -> float:
        return max(self.max_abs_diff.values())


def output_paths(out: str | Path, fmt: str, graphs: Sequence[str] = ("encoder", "head")) -> dict[str, Path]:
    """The first graph is ``out`` itself; others are ``<stem>.<graph><suffix>``; then ``<stem>.json``."""
    out = Path(out)
    suffix = out.suffix or SUFFIX[fmt]
    first = out if out.suffix else out.with_suffix(suffix)
    paths = {name: first if i == 0 else first.with_name(f"{first.stem}.{name}{suffix}") for i, name in enumerate(graphs)}
    return {**paths, "meta": first.with_name(f"{first.stem}.json")}


def require_onnx() -> None:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise UserError(f"--format onnx needs the optional ONNX packages ({exc.name} is not installed): "
                        f"{ONNX_HINT}") from None


@contextlib.contextmanager
def _export_mode() -> Iterator[None]:
    """The transformer's fused fast path is an aten op without an ONNX translation (and traces
    into a less portable graph); the plain ops compute the same thing."""
    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # tracer warnings about frozen shape checks
            yield
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)


def example_inputs(spec: NavigatorSpec, streaming: bool, goal_image: bool, seed: int = 0) -> dict[str, tuple[Tensor, ...]]:
    """Random inputs for each graph (``*_explore``: the same without a goal)."""
    if spec.image_size is None:
        raise UserError("the run's config has no data.image_size, so the encoder graph's input size is unknown; "
                        "give it with --image-size H W (the size of the frames the run was trained on)")
    g = torch.Generator().manual_seed(seed)
    h, w = spec.image_size
    image = lambda *lead: torch.randint(0, 256, (*lead, 3, h, w), generator=g, dtype=torch.uint8)  # noqa: E731
    goal = torch.randn(1, 2, generator=g) * 2.0
    extra = (image(1), image(1)) if goal_image else ()
    if not streaming:
        frames = image(1, spec.context + 1)
        return {"policy": (frames, goal, torch.ones(1), *extra[1:]),
                "policy_explore": (frames, goal, torch.zeros(1), *extra[1:])}
    feats = torch.randn(1, spec.context + 1, spec.feature_dim, generator=g)
    return {"encoder": (image(1),), "head": (feats, goal, torch.ones(1), *extra),
            "head_explore": (feats, goal, torch.zeros(1), *extra)}


INPUT_DOCS = {"image": "image uint8 (1, 3, H, W)", "frames": "frames uint8 (1, n+1, 3, H, W), oldest first",
              "feats": "feats float32 (1, n+1, d), oldest first", "goal": "goal float32 (1, 2) metres",
              "goal_present": "goal_present float32 (1,), 1 = goal, 0 = exploration",
              "frame": "frame uint8 (1, 3, H, W), the newest", "goal_image": "goal_image uint8 (1, 3, H, W)"}


def graph_inputs(streaming: bool, goal_image: bool) -> dict[str, list[str]]:
    if not streaming:
        return {"policy": ["frames", "goal", "goal_present", *(["goal_image"] if goal_image else [])]}
    return {"encoder": ["image"], "head": ["feats", "goal", "goal_present", *(["frame", "goal_image"] if goal_image else [])]}


def export_policy(net: NavigationNet, cfg: dict[str, Any], fmt: str, out: str | Path,
                  check: bool = True, image_size: Sequence[int] | None = None,
                  data_info: dict[str, Any] | None = None) -> ExportResult:
    """Write the graphs of a policy's network (moved to the CPU, in eval mode) and check them.
    `image_size` (H, W) overrides the run's data.image_size."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: valid: {', '.join(FORMATS)}")
    why_not = getattr(net, "export_blocker", None)
    if why_not:
        raise UserError(f"{type(net).__name__} cannot be exported as a graph: {why_not}")
    if fmt == "onnx":
        require_onnx()
    net = net.cpu().eval()
    spec = navigator_spec(net, cfg, data_info=data_info)
    if image_size is not None:
        if len(image_size) != 2 or min(int(v) for v in image_size) < 1:
            raise UserError(f"--image-size: expected two positive ints H W, got {list(image_size)}")
        spec = replace(spec, image_size=(int(image_size[0]), int(image_size[1])))
    streaming, wants_image = bool(net.streaming), "goal_image" in net.needs
    if streaming:
        graphs = {"encoder": EncoderGraph(net).eval(), "head": HeadGraph(net, spec.metres_per_unit).eval()}
    else:
        graphs = {"policy": PolicyGraph(net, spec.metres_per_unit).eval()}
    inputs = example_inputs(spec, streaming, wants_image)
    names = graph_inputs(streaming, wants_image)
    paths = output_paths(out, fmt, list(graphs))
    paths[next(iter(graphs))].parent.mkdir(parents=True, exist_ok=True)
    with _export_mode():
        for name, graph in graphs.items():
            (_export_torchscript if fmt == "torchscript" else _export_onnx)(name, graph, inputs[name], names[name],
                                                                              paths[name])
    meta = {"format": fmt, "policy": cfg.get("policy", {}).get("name", "narrate2nav"), "spec": spec.to_json(),
            **{name: paths[name].name for name in graphs},
            "inputs": {name: [INPUT_DOCS[i] for i in names[name]] for name in graphs},
            "outputs": {name: ("feature float32 (1, d)" if name == "encoder" else "waypoints float32 (1, n, 2) metres")
                        for name in graphs}}
    atomic_write_json(paths["meta"], meta)
    diffs = check_export(graphs, spec, paths, fmt, streaming, wants_image) if check else {}
    return ExportResult(fmt, paths, diffs, spec)


def _export_torchscript(name: str, graph: nn.Module, inputs: tuple[Tensor, ...], _names: list[str],
                        path: Path) -> None:
    from n2n.io import atomic_write

    with torch.no_grad():
        traced = torch.jit.trace(graph, inputs, check_trace=False)
    atomic_write(path, lambda fh: torch.jit.save(traced, fh))


def _export_onnx(name: str, graph: nn.Module, inputs: tuple[Tensor, ...], ins: list[str], path: Path) -> None:
    import tempfile

    # the TorchScript-based exporter first: these graphs need nothing newer and it takes ~1 s
    # where the torch.export-based one takes ~10 s on 2 cores; the latter is the fallback
    errors = []
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        staged = Path(tmp) / path.name   # written whole, then moved into place
        for dynamo in (False, True):
            try:
                kwargs = {"external_data": False} if dynamo else {"opset_version": 17}
                torch.onnx.export(graph, inputs, str(staged), input_names=ins, output_names=["out"],
                                  dynamo=dynamo, verbose=False, **kwargs)
                break
            except Exception as exc:   # the exporters' own errors are long; keep the first line
                text = str(exc).strip()
                errors.append(f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}")
        else:
            raise UserError(f"ONNX export of the {name} graph failed: {'; '.join(errors)}")
        import os

        os.replace(staged, path)


def load_exported(paths: dict[str, Path], fmt: str) -> dict[str, Any]:
    """Callables name -> f(*tensors) -> numpy, for each exported graph."""
    names = [k for k in paths if k != "meta"]
    if fmt == "torchscript":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # torch.jit's deprecation notice
            mods = {k: torch.jit.load(str(paths[k])).eval() for k in names}

        def ts(mod):
            def run(*args: Tensor) -> np.ndarray:
                with torch.no_grad():
                    return mod(*args).numpy()
            return run
        return {k: ts(m) for k, m in mods.items()}
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sessions = {k: ort.InferenceSession(str(paths[k]), opts, providers=["CPUExecutionProvider"]) for k in names}

    def onnx_run(sess):
        feeds = [i.name for i in sess.get_inputs()]

        def run(*args: Tensor) -> np.ndarray:
            return sess.run(None, {n: a.numpy() for n, a in zip(feeds, args)})[0]
        return run
    return {k: onnx_run(s) for k, s in sessions.items()}


def check_export(graphs: dict[str, nn.Module], spec: NavigatorSpec, paths: dict[str, Path],
                 fmt: str, streaming: bool = True, goal_image: bool = False) -> dict[str, float]:
    """Largest absolute difference between the exported graphs and PyTorch on random inputs
    (fresh ones, not those the graphs were traced with), with and without a goal."""
    runners = load_exported(paths, fmt)
    fresh = example_inputs(spec, streaming, goal_image, seed=1)
    diffs: dict[str, float] = {}
    with torch.no_grad():
        for key, args in fresh.items():
            graph_name = key.removesuffix("_explore")
            ref = graphs[graph_name](*args).numpy()
            got = runners[graph_name](*args)
            if got.shape != ref.shape:
                raise UserError(f"exported {graph_name} graph returns shape {got.shape}, PyTorch {ref.shape}")
            diffs[key] = float(np.abs(got - ref).max())
    return diffs
