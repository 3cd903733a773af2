"""The written contract of every plugin kind: one typed Protocol per kind, checked at registration.

A Protocol states what a plugin of its kind must have: its attributes (class attributes,
properties or annotations: an instance attribute set in ``__init__`` is declared by annotating it
on the class) and its methods. ``check(kind, name, obj)`` reads them off the Protocol and checks a
registered class against them, before anything is built, and raises one line naming the plugin,
the kind and what is missing (``n2n.registry.register`` calls it). A factory (a function) is
checked through the class its return annotation names.

A method counts as provided when the class or a base defines it and it is not a placeholder: a
base class marks its placeholders ``@abc.abstractmethod`` (no ABCMeta needed: the mark is what is
read), and torch's ``nn.Module.forward`` placeholder counts as missing too. Some kinds also state
values (a metric's ``direction``) and the constructor parameters their builder injects
(``INJECTED``: a fusion is always built with ``d_model`` and ``has_actions``).

This module sits at the bottom of the stack with the registry, so it imports nothing heavy;
the types in the signatures are for readers and type checkers (docs/plugins.md states each
contract with an example).
"""
from __future__ import annotations

import inspect
import typing
from typing import TYPE_CHECKING, Any, Literal, Mapping, Protocol, Sequence, runtime_checkable

from n2n.errors import UserError

if TYPE_CHECKING:
    from pathlib import Path

    import torch


# ----------------------------------------------------------------------------- the Protocols

class VisionEncoderPlugin(Protocol):
    """``encoder`` with ``modality = "vision"``: frames ``(B, T, 3, H, W)`` -> ``(B, T, out_dim)``."""

    modality: str                  # "vision"
    out_dim: int                   # feature width
    frozen: bool                   # kept in eval mode, no gradient

    def embed(self, x: torch.Tensor) -> torch.Tensor: ...          # prepared images (N, 3, H, W) -> (N, out_dim)

    def feature_map(self, images: torch.Tensor) -> torch.Tensor: ...  # the map Grad-CAM reads

    def forward(self, images: torch.Tensor) -> torch.Tensor: ...


class TextEncoderPlugin(Protocol):
    """``encoder`` with ``modality = "text"``: ``list[str | None]`` -> ``(B, out_dim)``; None is no narration."""

    modality: str                  # "text"
    out_dim: int
    frozen: bool

    def forward(self, texts: list[str | None]) -> torch.Tensor: ...


class FusionPlugin(Protocol):
    """``fusion``: action and observation embeddings -> state tokens ``(B, L, d_model)``."""

    def num_tokens(self, n_states: int) -> int: ...

    def forward(self, obs: torch.Tensor, act: torch.Tensor | None) -> torch.Tensor: ...


class PositionalPlugin(Protocol):
    """``positional``: tokens ``(B, L, d_model)`` -> the same plus position encodings."""

    def forward(self, x: torch.Tensor) -> torch.Tensor: ...


class DecoderPlugin(Protocol):
    """``decoder``: context ``(B, d_model)`` -> waypoints ``(B, horizon, 2)``."""

    def forward(self, ctx: torch.Tensor) -> torch.Tensor: ...


class LossPlugin(Protocol):
    """``loss``: two tensors (prediction and target, or two embeddings) -> a scalar tensor."""

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor: ...


class CriterionPlugin(Protocol):
    """``criterion``: a policy's training objective over a batch, ``(net, batch) -> (loss,
    terms)``, the scalar to minimise and the named terms it logs (docs/plugins.md, "Losses and
    criteria"); built from the policy's ``train`` options."""

    def forward(self, net: Any, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...


class DatasetPlugin(Protocol):
    """``dataset``: a folder of trajectories and its splits (docs/data_format.md)."""

    @property
    def root(self) -> Path: ...                                    # the dataset folder

    @property
    def info(self) -> Any: ...                                     # n2n.data.dataset.DatasetInfo

    def fingerprint(self) -> str: ...                              # changes when the data changes

    def scenes(self) -> Any: ...   # n2n.data.scenes.FolderScenes-like: poses(traj), pedestrians(traj), where(traj)

    def split(self, name: str, load_frames: str = "both") -> Any: ...  # a torch Dataset of sample dicts


MetricDirection = Literal["lower", "higher"]
DIRECTIONS: tuple[str, ...] = typing.get_args(MetricDirection)
# How per-sample values become a table cell. The crossed intervals, the paired differences and
# the verification of results.csv are defined for the mean over counted samples, so it is the one.
AGGREGATIONS = ("mean",)


class MetricPlugin(Protocol):
    """``metric``: per-sample values of an evaluation's predictions, and what every table, plot
    and dashboard needs to show them."""

    name: str                      # the column name in metrics.json and results.csv (the registry name)
    unit: str                      # in words: "metres", "radians", "fraction"
    symbol: str                    # short unit in headers: "m", "rad", "rate"
    label: str                     # the short column label: "ADE", "Coll."
    title: str                     # a heading: "ADE (m)", "Collision rate"
    direction: MetricDirection     # which way is better
    aggregation: str               # one of AGGREGATIONS: "mean" over the counted (non-NaN) samples
    table1: bool                   # a column of Table 1 (else a table of its own after it)
    order: int                     # where its column goes among the metrics (ties by name)

    def compute(self, data: Any) -> Any: ...                       # Predictions -> MetricResult (N,) values, NaN: not counted

    def convention(self) -> str: ...                               # one line: what the number means

    def params(self) -> Mapping[str, Any]: ...                     # the parameters it was built with


class LoggerPlugin(Protocol):
    """``logger``: a Lightning logger per stage, and the eval stage's figures."""

    def create(self, ctx: Any) -> Any: ...                         # LogContext -> lightning Logger

    def log_eval(self, ctx: Any, record: Any) -> None: ...         # LogContext, EvalLog


@runtime_checkable
class LauncherPlugin(Protocol):
    """``launcher``: runs jobs, a sweep's runs or ``n2n tune``'s workers (n2n.runner.jobs.Job:
    ``job.execute(forced)``, in this process or another; ``n2n.runner.jobs.execute_job`` is the
    picklable entry), and returns their results in order, a failed job's as ``{"run", "status":
    "failed", "error"}``: it never raises for one job. Optional: ``slots``, how many jobs it runs
    at once (``n2n tune`` starts that many workers; without it, ``--parallel`` of them, default
    min(trials, 4)), and a constructor parameter ``parallel``, which ``n2n tune --parallel K``
    sets too."""

    def launch(self, jobs: Sequence[Any]) -> list[dict[str, Any]]: ...


class NarratorPlugin(Protocol):
    """``narrator``: a frame with its future -> a narration record."""

    signature: str                 # names its output (the resumable journal and the cache key)

    def narrate(self, frame: Any) -> dict[str, Any]: ...


class PolicyPlugin(Protocol):
    """``policy``: a whole navigation model family (docs/plugins.md, "Writing a policy")."""

    name: str
    stages: tuple[Any, ...]        # StageSpec, in order

    def schema(self) -> dict[str, Any]: ...

    def defaults(self) -> dict[str, Any]: ...

    def build_net(self, cfg: dict[str, Any]) -> Any: ...           # -> NavigationNet

    def module(self, stage: str, cfg: dict[str, Any], upstream: Mapping[str, Any]) -> Any: ...

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Mapping[str, Any]) -> Any: ...


CONTRACTS: dict[str, type] = {
    "encoder": VisionEncoderPlugin,   # or TextEncoderPlugin, by its modality (``protocol_for``)
    "fusion": FusionPlugin, "positional": PositionalPlugin, "decoder": DecoderPlugin, "loss": LossPlugin,
    "criterion": CriterionPlugin,
    "dataset": DatasetPlugin, "metric": MetricPlugin, "logger": LoggerPlugin, "launcher": LauncherPlugin,
    "narrator": NarratorPlugin, "policy": PolicyPlugin,
}
ENCODERS = {"vision": VisionEncoderPlugin, "text": TextEncoderPlugin}
# Constructor parameters the model builder passes (n2n.models.build): the constructor must take them.
INJECTED: dict[str, tuple[str, ...]] = {"fusion": ("d_model", "has_actions"), "positional": ("d_model",),
                                        "decoder": ("d_model", "horizon")}


# ----------------------------------------------------------------------------- reading a Protocol

def members(protocol: type) -> tuple[list[str], list[str]]:
    """(attributes, methods) a Protocol states, in the order written (its bases' first)."""
    attrs: list[str] = []
    methods: list[str] = []
    for base in reversed(protocol.__mro__):
        if base is object or base is Protocol or not getattr(base, "_is_protocol", False):
            continue
        for key in base.__dict__.get("__annotations__", {}):
            if not key.startswith("_") and key not in attrs:
                attrs.append(key)
        for key, value in base.__dict__.items():
            if key.startswith("_"):
                continue
            target = attrs if isinstance(value, property) else methods if callable(value) else None
            if target is not None and key not in target:
                target.append(key)
    return attrs, methods


def protocol_for(kind: str, cls: type) -> type:
    """The Protocol ``cls`` must satisfy: the kind's, an encoder's by its ``modality``."""
    if kind == "encoder":
        return ENCODERS.get(getattr(cls, "modality", None), VisionEncoderPlugin)
    return CONTRACTS[kind]


# ----------------------------------------------------------------------------- the check

def _declared(cls: type, attr: str) -> bool:
    """A class attribute, a property, or an annotation on the class or a base."""
    return hasattr(cls, attr) or any(attr in vars(base).get("__annotations__", {}) for base in cls.__mro__)


def _placeholder(func: Any) -> bool:
    """A base class's stand-in: marked abstract, or torch's unimplemented ``forward``."""
    return bool(getattr(func, "__isabstractmethod__", False)) or \
        getattr(func, "__name__", "") == "_forward_unimplemented"


def plugin_class(kind: str, name: str, obj: Any) -> type:
    """The class to check: ``obj`` itself, or the return annotation of a factory."""
    if inspect.isclass(obj):
        return obj
    where = f"{kind} '{name}' ({getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', obj)})"
    try:
        hints = typing.get_type_hints(obj)
    except Exception:  # an annotation naming a type only a type checker imports
        hints = {}
    ret = hints.get("return")
    if not inspect.isclass(ret):
        raise UserError(f"{where}: a factory must annotate its return type with the class it builds, so its "
                        f"{protocol_for(kind, object).__name__} contract can be checked")
    return ret


def problems(kind: str, name: str, obj: Any) -> list[str]:
    """What ``obj`` lacks of its kind's contract, one phrase each (empty: it satisfies it)."""
    cls = plugin_class(kind, name, obj)
    protocol = protocol_for(kind, cls)
    attrs, methods = members(protocol)
    out = [f"attribute '{a}'" for a in attrs if not _declared(cls, a)]
    out += [f"method '{m}'" for m in methods if not callable(getattr(cls, m, None)) or _placeholder(getattr(cls, m))]
    injected = INJECTED.get(kind, ())
    if injected:  # a factory takes them itself
        params = inspect.signature(obj).parameters
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            out += [f"constructor parameter '{p}'" for p in injected if p not in params]
    out += _values(kind, name, cls)
    return out


def _values(kind: str, name: str, cls: type) -> list[str]:
    """The kinds whose stated values are checked too."""
    out = []
    own = getattr(cls, "name", "")
    if kind in ("metric", "policy") and isinstance(own, str) and own and own != name:
        out.append(f"'name' equal to its registered name '{name}' (it says '{own}')")
    if kind == "metric":
        for attr in ("unit", "symbol", "label", "title"):
            value = getattr(cls, attr, None)
            if _declared(cls, attr) and not (isinstance(value, str) and value.strip()):
                out.append(f"a non-empty '{attr}' (it has {value!r})")
        if _declared(cls, "direction") and getattr(cls, "direction", None) not in DIRECTIONS:
            out.append(f"'direction' one of {', '.join(DIRECTIONS)} (it has {getattr(cls, 'direction', None)!r})")
        if _declared(cls, "aggregation") and getattr(cls, "aggregation", None) not in AGGREGATIONS:
            out.append(f"'aggregation' one of {', '.join(AGGREGATIONS)} (it has {getattr(cls, 'aggregation', None)!r})")
        if _declared(cls, "table1") and not isinstance(getattr(cls, "table1", None), bool):
            out.append(f"'table1' a bool (it has {getattr(cls, 'table1', None)!r})")
        order = getattr(cls, "order", None)
        if _declared(cls, "order") and (isinstance(order, bool) or not isinstance(order, int)):
            out.append(f"'order' an int (it has {order!r})")
    if kind == "encoder" and _declared(cls, "modality") and getattr(cls, "modality", None) not in ENCODERS:
        out.append(f"'modality' one of {', '.join(ENCODERS)} (it has {getattr(cls, 'modality', None)!r})")
    return out


def check(kind: str, name: str, obj: Any) -> None:
    """Raise a one-line UserError naming the plugin, its kind and what its contract misses."""
    if kind not in CONTRACTS:
        return
    missing = problems(kind, name, obj)
    if missing:
        cls = plugin_class(kind, name, obj)
        protocol = protocol_for(kind, cls)
        raise UserError(f"{kind} '{name}' ({cls.__module__}.{cls.__qualname__}) does not satisfy the {kind} contract "
                        f"(n2n.contracts.{protocol.__name__}): it lacks {'; '.join(missing)}")
