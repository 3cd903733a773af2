"""Export a policy's network for deployment.

A streaming network (per-frame encoder) becomes two graphs; ``export_policy(..., out=FILE)`` writes:

* ``FILE``                 encoder: image uint8 (1, 3, H, W) at the training size -> feature (1, d)
* ``<stem>.head<suffix>``  head: features (1, n+1, d) oldest first, goal (1, 2) metres in the
                           robot frame, goal_present (1,) float (1 = goal, 0 = exploration)
                           [, the newest frame and the goal image, uint8 (1, 3, H, W), for
                           policies that read a goal image][, past_waypoints (1, n, 2) metres,
                           for policies that read the robot's past positions (CityWalker)]
                           -> waypoints (1, n, 2) metres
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

from n2n.deploy.spec import NavigatorSpec, navigator_spec
from n2n.errors import UserError
from n2n.io import atomic_write_json
from n2n.models.navnet import NavigationNet, Observation
from n2n.policies import policy_name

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
                 goal_image: Tensor | None, past_waypoints: Tensor | None = None) -> Observation:
    return Observation(frames=frames, goal=goal / scale, explore=goal_present < 0.5,
                       goal_image=goal_image.float() / 255.0 if goal_image is not None else None,
                       past_waypoints=past_waypoints / scale if past_waypoints is not None else None)


class HeadGraph(nn.Module):
    """(features (1, n+1, d), goal (1, 2) metres, goal_present (1,)[, frame, goal image]
    [, past_waypoints (1, n, 2) metres]) -> waypoints (1, n, 2) metres: ``net.decode`` on cached
    features. Inputs are positional, in the order ``graph_inputs`` names them."""

    def __init__(self, net: NavigationNet, metres_per_unit: float):
        super().__init__()
        self.net, self.scale = net, float(metres_per_unit)
        self.names = graph_inputs(True, "goal_image" in net.needs, "past_waypoints" in net.needs)["head"]

    def forward(self, *args: Tensor) -> Tensor:
        x = dict(zip(self.names, args))
        feats = x["feats"]
        frame = x.get("frame")
        frames = (frame.float() / 255.0)[:, None] if frame is not None else feats.new_zeros(feats.shape[0], 1, 3, 1, 1)
        obs = _observation(self.net, frames, x["goal"], x["goal_present"], self.scale, x.get("goal_image"),
                           x.get("past_waypoints"))
        return self.net.decode(feats, obs) * self.scale


class PolicyGraph(nn.Module):
    """(frames uint8 (1, n+1, 3, H, W), goal (1, 2) metres, goal_present (1,)[, goal image]
    [, past_waypoints]) -> waypoints (1, n, 2) metres: ``net.predict`` on the window."""

    def __init__(self, net: NavigationNet, metres_per_unit: float):
        super().__init__()
        self.net, self.scale = net, float(metres_per_unit)
        self.names = graph_inputs(False, "goal_image" in net.needs, "past_waypoints" in net.needs)["policy"]

    def forward(self, *args: Tensor) -> Tensor:
        x = dict(zip(self.names, args))
        obs = _observation(self.net, x["frames"].float() / 255.0, x["goal"], x["goal_present"], self.scale,
                           x.get("goal_image"), x.get("past_waypoints"))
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


def example_inputs(spec: NavigatorSpec, streaming: bool, goal_image: bool, seed: int = 0,
                   past_waypoints: bool = False) -> dict[str, tuple[Tensor, ...]]:
    """Random inputs for each graph (``*_explore``: the same without a goal)."""
    if spec.image_size is None:
        raise UserError("the run's config has no data.image_size, so the encoder graph's input size is unknown; "
                        "give it with --image-size H W (the size of the frames the run was trained on)")
    g = torch.Generator().manual_seed(seed)
    h, w = spec.image_size
    image = lambda *lead: torch.randint(0, 256, (*lead, 3, h, w), generator=g, dtype=torch.uint8)  # noqa: E731
    goal = torch.randn(1, 2, generator=g) * 2.0
    extra = (image(1), image(1)) if goal_image else ()
    past = (torch.randn(1, spec.context, 2, generator=g),) if past_waypoints else ()
    if not streaming:
        frames = image(1, spec.context + 1)
        return {"policy": (frames, goal, torch.ones(1), *extra[1:], *past),
                "policy_explore": (frames, goal, torch.zeros(1), *extra[1:], *past)}
    feats = torch.randn(1, spec.context + 1, spec.feature_dim, generator=g)
    return {"encoder": (image(1),), "head": (feats, goal, torch.ones(1), *extra, *past),
            "head_explore": (feats, goal, torch.zeros(1), *extra, *past)}


INPUT_DOCS = {"image": "image uint8 (1, 3, H, W)", "frames": "frames uint8 (1, n+1, 3, H, W), oldest first",
              "feats": "feats float32 (1, n+1, d), oldest first", "goal": "goal float32 (1, 2) metres",
              "goal_present": "goal_present float32 (1,), 1 = goal, 0 = exploration",
              "frame": "frame uint8 (1, 3, H, W), the newest", "goal_image": "goal_image uint8 (1, 3, H, W)",
              "past_waypoints": "past_waypoints float32 (1, n, 2) metres, the robot's positions at the window's "
                                "past frames, oldest first, in the frame of the newest"}


def graph_inputs(streaming: bool, goal_image: bool, past_waypoints: bool = False) -> dict[str, list[str]]:
    """Each graph's input names, in their positional order."""
    past = ["past_waypoints"] if past_waypoints else []
    if not streaming:
        return {"policy": ["frames", "goal", "goal_present", *(["goal_image"] if goal_image else []), *past]}
    return {"encoder": ["image"],
            "head": ["feats", "goal", "goal_present", *(["frame", "goal_image"] if goal_image else []), *past]}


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
    streaming, wants_image, wants_past = bool(net.streaming), "goal_image" in net.needs, "past_waypoints" in net.needs
    if streaming:
        graphs = {"encoder": EncoderGraph(net).eval(), "head": HeadGraph(net, spec.metres_per_unit).eval()}
    else:
        graphs = {"policy": PolicyGraph(net, spec.metres_per_unit).eval()}
    inputs = example_inputs(spec, streaming, wants_image, past_waypoints=wants_past)
    names = graph_inputs(streaming, wants_image, wants_past)
    paths = output_paths(out, fmt, list(graphs))
    paths[next(iter(graphs))].parent.mkdir(parents=True, exist_ok=True)
    with _export_mode():
        for name, graph in graphs.items():
            (_export_torchscript if fmt == "torchscript" else _export_onnx)(name, graph, inputs[name], names[name],
                                                                              paths[name])
    meta = {"format": fmt, "policy": policy_name(cfg), "spec": spec.to_json(),
            **{name: paths[name].name for name in graphs},
            "inputs": {name: [INPUT_DOCS[i] for i in names[name]] for name in graphs},
            "outputs": {name: ("feature float32 (1, d)" if name == "encoder" else "waypoints float32 (1, n, 2) metres")
                        for name in graphs}}
    atomic_write_json(paths["meta"], meta)
    diffs = check_export(graphs, spec, paths, fmt, streaming, wants_image, wants_past) if check else {}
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


#: ONNX Runtime session options that stop its intra- and inter-op threads spin-waiting between runs
NO_SPINNING = {"session.intra_op.allow_spinning": "0", "session.inter_op.allow_spinning": "0"}


def _ort_session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    opts.intra_op_num_threads = torch.get_num_threads()   # as many threads as PyTorch is given: a fair comparison
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # ORT's thread pools spin-wait after a run and hold the cores meanwhile: a PyTorch step that
    # follows (another backend, another policy, the robot's own code) ran 3-5x slower in `n2n bench`
    for key, value in NO_SPINNING.items():
        opts.add_session_config_entry(key, value)
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def load_exported(paths: dict[str, Path], fmt: str, names: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Callables name -> f(*tensors) -> numpy, for each exported graph. With ``names`` (each graph's
    input names in order, ``graph_inputs``) ONNX inputs are fed by name, so an input the exporter
    pruned as unused is skipped; without, positionally."""
    graphs = [k for k in paths if k != "meta"]
    if fmt == "torchscript":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # torch.jit's deprecation notice
            mods = {k: torch.jit.load(str(paths[k])).eval() for k in graphs}

        def ts(mod):
            def run(*args: Tensor) -> np.ndarray:
                with torch.no_grad():
                    return mod(*args).numpy()
            return run
        return {k: ts(m) for k, m in mods.items()}
    sessions = {k: _ort_session(paths[k]) for k in graphs}

    def onnx_run(key: str, sess):
        have = [i.name for i in sess.get_inputs()]
        order = (names or {}).get(key) or have

        def run(*args: Tensor) -> np.ndarray:
            return sess.run(None, {n: a.numpy() for n, a in zip(order, args) if n in have})[0]
        return run
    return {k: onnx_run(k, s) for k, s in sessions.items()}


def quantize_onnx(path: Path) -> None:
    """ONNX Runtime's dynamic int8 quantisation of a graph's weights, in place."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    import logging

    staged = path.with_name(path.stem + ".int8" + path.suffix)
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)   # its advice to pre-process graphs is logged once per graph
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # matrix products only: ORT's integer Conv needs constant weights the exporter may not fold,
            # and is slower than its float Conv on most CPUs
            quantize_dynamic(str(path), str(staged), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])
    finally:
        root.setLevel(level)
    staged.replace(path)


#: The Navigator's backends. ``eager``: PyTorch as trained; ``torchscript`` / ``onnx``: the export's
#: graphs (TorchScript, ONNX Runtime); ``int8``: PyTorch with its Linear layers dynamically quantised;
#: ``onnx-int8``: the ONNX graphs dynamically quantised by ONNX Runtime; ``channels_last``: PyTorch with
#: NHWC convolutions. The last three trade accuracy or nothing for speed: benchmarks/bench_quant.py.
BACKENDS = ("eager", "torchscript", "onnx", "onnx-int8", "int8", "channels_last")
GRAPH_BACKENDS = {"torchscript": "torchscript", "onnx": "onnx", "onnx-int8": "onnx"}


def check_backend(name: str) -> str:
    if name not in BACKENDS:
        raise UserError(f"backend {name!r}: valid: {', '.join(BACKENDS)}")
    return name


def prepare_eager(net: NavigationNet, backend: str) -> NavigationNet:
    """The PyTorch network for an eager backend (``eager``, ``int8``, ``channels_last``): the
    network's own fast inference copy (``NavigationNet.for_inference``) for the float ones."""
    if backend == "int8":
        from torch.ao.quantization import quantize_dynamic

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # torch.ao's deprecation notice
            qnet = quantize_dynamic(net.cpu().eval(), {nn.Linear}, dtype=torch.qint8)
        for layer in qnet.modules():
            # the fused transformer fast path reads float weights, which quantised Linears lack; a
            # module with a hook takes the plain path (this network only, not the process)
            if isinstance(layer, nn.TransformerEncoderLayer):
                layer.register_forward_pre_hook(lambda module, args: None)
        return qnet
    if backend == "channels_last":   # a copy: Module.to converts in place, and the eager one stays NCHW
        import copy

        fast = net.for_inference()
        return (copy.deepcopy(fast) if fast is net else fast).to(memory_format=torch.channels_last)
    return net.for_inference()


class GraphBackend:
    """A policy's exported graphs in place of its PyTorch network, for the Navigator: written to
    a temporary folder that lives as long as this object."""

    def __init__(self, net: NavigationNet, cfg: dict[str, Any], backend: str, spec: NavigatorSpec,
                 data_info: dict[str, Any] | None = None):
        import tempfile

        fmt = GRAPH_BACKENDS[backend]
        self._tmp = tempfile.TemporaryDirectory(prefix="n2n-backend-")
        res = export_policy(net, cfg, fmt, Path(self._tmp.name) / f"policy{SUFFIX[fmt]}", check=False,
                            image_size=spec.image_size, data_info=data_info)
        if backend == "onnx-int8":
            for key, path in res.files.items():
                if key != "meta":
                    quantize_onnx(path)
        self.streaming = bool(net.streaming)
        self.names = graph_inputs(self.streaming, "goal_image" in net.needs, "past_waypoints" in net.needs)
        self.run = load_exported(res.files, fmt, self.names)

    def encode(self, frame: Tensor) -> Tensor:
        """uint8 (3, H, W) -> feature (d,)."""
        return torch.from_numpy(self.run["encoder"](frame[None]))[0]

    def waypoints(self, inputs: dict[str, Tensor]) -> np.ndarray:
        """Named inputs (``graph_inputs``' names, batch 1) -> waypoints (n, 2) metres."""
        key = "head" if self.streaming else "policy"
        return self.run[key](*(inputs[n] for n in self.names[key]))[0]


def check_export(graphs: dict[str, nn.Module], spec: NavigatorSpec, paths: dict[str, Path],
                 fmt: str, streaming: bool = True, goal_image: bool = False,
                 past_waypoints: bool = False) -> dict[str, float]:
    """Largest absolute difference between the exported graphs and PyTorch on random inputs
    (fresh ones, not those the graphs were traced with), with and without a goal."""
    runners = load_exported(paths, fmt, graph_inputs(streaming, goal_image, past_waypoints))
    fresh = example_inputs(spec, streaming, goal_image, seed=1, past_waypoints=past_waypoints)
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
