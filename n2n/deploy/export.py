"""Export a Student for streaming deployment: a per-frame encoder graph and a head graph.

``export_student(..., out=FILE)`` writes three files:

* ``FILE``                 encoder: image uint8 (1, 3, H, W) at the training size -> feature (1, d)
* ``<stem>.head<suffix>``  head: features (1, n+1, d) oldest first, goal (1, 2) metres in the
                           robot frame, goal_present (1,) float (1 = goal, 0 = exploration)
                           -> waypoints (1, n, 2) metres
* ``<stem>.json``          the NavigatorSpec (n, d, image size, frame period) and file names

A deployment keeps the last n+1 encoder outputs in a ring buffer (as ``n2n.deploy.Navigator``
does) and runs the head on them once per frame. The metres <-> model-unit scaling of a run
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
from n2n.io import atomic_file, atomic_write_json
from n2n.models.networks import Student

FORMATS = ("torchscript", "onnx")
SUFFIX = {"torchscript": ".pt", "onnx": ".onnx"}
ONNX_HINT = "pip install 'n2n[onnx]'"


class EncoderGraph(nn.Module):
    """image (1, 3, H, W), uint8 or float in [0, 255] -> feature (1, d).

    Holds only the Student's per-frame modules (a traced module saves every submodule it holds)
    and runs ``Student.frame_features`` on them, so the maths stays the Student's own."""

    def __init__(self, student: Student):
        super().__init__()
        self.vision, self.obs_proj = student.vision, student.obs_proj

    def forward(self, image: Tensor) -> Tensor:
        # the same float conversion the encoders apply to uint8 input
        return Student.frame_features(self, (image.float() / 255.0)[:, None])[:, 0]  # type: ignore[arg-type]


class HeadGraph(nn.Module):
    """(features (1, n+1, d), goal (1, 2) metres, goal_present (1,)) -> waypoints (1, n, 2) metres.

    Holds only the modules ``Student.head`` and the decoder use."""

    def __init__(self, student: Student, metres_per_unit: float):
        super().__init__()
        self.fusion, self.goal_enc, self.positional = student.fusion, student.goal_enc, student.positional
        self.transformer, self.decoder = student.transformer, student.decoder
        self.scale = float(metres_per_unit)

    def forward(self, feats: Tensor, goal: Tensor, goal_present: Tensor) -> Tensor:
        mask = goal_present < 0.5          # True selects the learned mask embedding
        ctx = Student.head(self, feats, goal / self.scale, mask).ctx  # type: ignore[arg-type]
        return self.decoder(ctx) * self.scale


@dataclass
class ExportResult:
    format: str
    files: dict[str, Path]              # encoder, head, meta
    max_abs_diff: dict[str, float]      # exported vs PyTorch on random inputs, per graph
    spec: NavigatorSpec

    @property
    def worst(self) -> float:
        return max(self.max_abs_diff.values())


def output_paths(out: str | Path, fmt: str) -> dict[str, Path]:
    out = Path(out)
    suffix = out.suffix or SUFFIX[fmt]
    enc = out if out.suffix else out.with_suffix(suffix)
    return {"encoder": enc, "head": enc.with_name(f"{enc.stem}.head{suffix}"),
            "meta": enc.with_name(f"{enc.stem}.json")}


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


def example_inputs(spec: NavigatorSpec, seed: int = 0) -> dict[str, tuple[Tensor, ...]]:
    if spec.image_size is None:
        raise UserError("the run's config has no data.image_size, so the encoder graph's input size is unknown; "
                        "give it with --image-size H W (the size of the frames the run was trained on)")
    g = torch.Generator().manual_seed(seed)
    h, w = spec.image_size
    image = torch.randint(0, 256, (1, 3, h, w), generator=g, dtype=torch.uint8)
    feats = torch.randn(1, spec.context + 1, spec.feature_dim, generator=g)
    goal = torch.randn(1, 2, generator=g) * 2.0
    return {"encoder": (image,), "head": (feats, goal, torch.ones(1)),
            "head_explore": (feats, goal, torch.zeros(1))}


def export_student(student: Student, cfg: dict[str, Any], fmt: str, out: str | Path,
                   check: bool = True, image_size: Sequence[int] | None = None,
                   data_info: dict[str, Any] | None = None) -> ExportResult:
    """Write the encoder and head graphs of `student` (moved to the CPU, in eval mode) and check
    them. `image_size` (H, W) overrides the run's data.image_size."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: valid: {', '.join(FORMATS)}")
    if fmt == "onnx":
        require_onnx()
    student = student.cpu().eval()
    spec = navigator_spec(student, cfg, data_info=data_info)
    if image_size is not None:
        if len(image_size) != 2 or min(int(v) for v in image_size) < 1:
            raise UserError(f"--image-size: expected two positive ints H W, got {list(image_size)}")
        spec = replace(spec, image_size=(int(image_size[0]), int(image_size[1])))
    graphs = {"encoder": EncoderGraph(student).eval(), "head": HeadGraph(student, spec.metres_per_unit).eval()}
    inputs = example_inputs(spec)
    paths = output_paths(out, fmt)
    paths["encoder"].parent.mkdir(parents=True, exist_ok=True)
    with _export_mode():
        if fmt == "torchscript":
            _export_torchscript(graphs, inputs, paths)
        else:
            _export_onnx(graphs, inputs, paths)
    meta = {"format": fmt, "spec": spec.to_json(), "encoder": paths["encoder"].name, "head": paths["head"].name,
            "inputs": {"encoder": ["image uint8 (1, 3, H, W)"],
                       "head": ["feats float32 (1, n+1, d), oldest first", "goal float32 (1, 2) metres",
                                "goal_present float32 (1,), 1 = goal, 0 = exploration"]},
            "outputs": {"encoder": "feature float32 (1, d)", "head": "waypoints float32 (1, n, 2) metres"}}
    atomic_write_json(paths["meta"], meta)
    diffs = check_export(graphs, spec, paths, fmt) if check else {}
    return ExportResult(fmt, paths, diffs, spec)


def _export_torchscript(graphs: dict[str, nn.Module], inputs: dict[str, tuple[Tensor, ...]],
                        paths: dict[str, Path]) -> None:
    for name in ("encoder", "head"):
        with torch.no_grad():
            traced = torch.jit.trace(graphs[name], inputs[name], check_trace=False)
        with atomic_file(paths[name], suffix=paths[name].suffix) as tmp:
            traced.save(str(tmp))


def _export_onnx(graphs: dict[str, nn.Module], inputs: dict[str, tuple[Tensor, ...]],
                 paths: dict[str, Path]) -> None:
    names = {"encoder": (["image"], ["feature"]), "head": (["feats", "goal", "goal_present"], ["waypoints"])}
    for name in ("encoder", "head"):
        ins, outs = names[name]
        # the TorchScript-based exporter first: these graphs need nothing newer and it takes ~1 s
        # where the torch.export-based one takes ~10 s on 2 cores; the latter is the fallback
        errors = []
        for dynamo in (False, True):
            try:
                kwargs = {"external_data": False} if dynamo else {"opset_version": 17}
                with atomic_file(paths[name], suffix=".onnx") as tmp:
                    torch.onnx.export(graphs[name], inputs[name], str(tmp), input_names=ins,
                                      output_names=outs, dynamo=dynamo, verbose=False, **kwargs)
                break
            except Exception as exc:   # the exporters' own errors are long; keep the first line
                text = str(exc).strip()
                errors.append(f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}")
        else:
            raise UserError(f"ONNX export of the {name} graph failed: {'; '.join(errors)}")


def load_exported(paths: dict[str, Path], fmt: str) -> dict[str, Any]:
    """Callables name -> f(*tensors) -> numpy, for the exported encoder and head."""
    if fmt == "torchscript":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # torch.jit's deprecation notice
            mods = {k: torch.jit.load(str(paths[k])).eval() for k in ("encoder", "head")}

        def ts(mod):
            def run(*args: Tensor) -> np.ndarray:
                with torch.no_grad():
                    return mod(*args).numpy()
            return run
        return {k: ts(m) for k, m in mods.items()}
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sessions = {k: ort.InferenceSession(str(paths[k]), opts, providers=["CPUExecutionProvider"])
                for k in ("encoder", "head")}

    def onnx_run(sess):
        feeds = [i.name for i in sess.get_inputs()]

        def run(*args: Tensor) -> np.ndarray:
            return sess.run(None, {n: a.numpy() for n, a in zip(feeds, args)})[0]
        return run
    return {k: onnx_run(s) for k, s in sessions.items()}


def check_export(graphs: dict[str, nn.Module], spec: NavigatorSpec, paths: dict[str, Path],
                 fmt: str) -> dict[str, float]:
    """Largest absolute difference between the exported graphs and PyTorch on random inputs
    (fresh ones, not those the graphs were traced with), with and without a goal."""
    runners = load_exported(paths, fmt)
    fresh = example_inputs(spec, seed=1)
    diffs: dict[str, float] = {}
    with torch.no_grad():
        for key, graph_name in (("encoder", "encoder"), ("head", "head"), ("head_explore", "head")):
            ref = graphs[graph_name](*fresh[key]).numpy()
            got = runners[graph_name](*fresh[key])
            if got.shape != ref.shape:
                raise UserError(f"exported {graph_name} graph returns shape {got.shape}, PyTorch {ref.shape}")
            diffs[key] = float(np.abs(got - ref).max())
    return diffs

