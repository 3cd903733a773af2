"""Offline metrics: ADE, FDE, AOE and collision, as per-sample functions and ``metric`` plugins.

The per-sample functions take ``(N, n, 2)`` waypoints in the robot frame at the current pose
(numpy or torch; the result has the input's type) and return ``(N,)``. NaN marks a sample that
does not count for that metric (AOE with ``min_gt_norm``); aggregation skips it and reports how
many samples counted.

AOE follows CityWalker (Liu et al.): per waypoint k the angle ``arccos(cos_sim(pred_k, gt_k))``
between the predicted and true waypoint vectors, both measured from the current pose. n2n
reports it in radians and averages it over the n waypoints (the convention of the Narrate2Nav
table, whose values lie in [0, pi]). As CityWalker's released test code does (UrbanNav: its
waypoints are rescaled to metres, then only samples with ``||gt_final|| > 1`` count), a sample
whose final true waypoint is at most ``min_gt_norm`` metres from the current pose (default
``AOE_MIN_GT_NORM`` = 1 m) has no reliable heading and is excluded from AOE (NaN);
``min_gt_norm: 0`` keeps every sample (a near-stationary truth then scores pi/2). CityWalker
reports degrees and takes the max over waypoints; n2n reports radians and the mean by default.
"""
from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

import numpy as np

from n2n import registry
from n2n.config.loader import DEFAULTS, read_yaml
from n2n.contracts import AGGREGATIONS, MetricDirection, plugin_class
from n2n.errors import UserError
from n2n.registry import register
from n2n.sim.world import SCENARIOS

if TYPE_CHECKING:  # torch is optional for the numpy path
    import torch

    from n2n.analysis.predictions import Predictions

# Below this length (metres) a waypoint vector has no direction.
ZERO_NORM = 1e-6
# CityWalker's exclusion threshold (metres): samples whose final true waypoint is not farther are dropped
AOE_MIN_GT_NORM = 1.0
# what an evaluation computes when neither the experiment nor the command names metrics: the
# config's default (eval.metrics), its one home
DEFAULT_METRICS = tuple(read_yaml(DEFAULTS)["eval"]["metrics"])
# the paper's column order (Table 1): the simulator's; other labels follow alphabetically, "all" last
SCENARIO_ORDER = SCENARIOS


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _check_pair(pred: Any, gt: Any) -> None:
    if tuple(pred.shape) != tuple(gt.shape) or len(pred.shape) != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred and gt must both be (N, n, 2); got {tuple(pred.shape)} and {tuple(gt.shape)}")


def _norm(x: Any) -> Any:
    return x.norm(dim=-1) if _is_torch(x) else np.linalg.norm(x, axis=-1)


def _as_float(x: Any) -> Any:
    return x.double() if _is_torch(x) else np.asarray(x, dtype=np.float64)


# ----------------------------------------------------------------------------- per-sample functions

def displacement(pred: Any, gt: Any) -> Any:
    """Euclidean error per waypoint, ``(N, n)``."""
    _check_pair(pred, gt)
    return _norm(_as_float(pred) - _as_float(gt))


def ade(pred: Any, gt: Any) -> Any:
    """Average displacement error per sample (mean over the n waypoints), ``(N,)``."""
    return displacement(pred, gt).mean(-1)


def fde(pred: Any, gt: Any) -> Any:
    """Final displacement error per sample (the last waypoint), ``(N,)``."""
    return displacement(pred, gt)[..., -1]


def waypoint_angles(pred: Any, gt: Any) -> Any:
    """``arccos(cos_sim(pred_k, gt_k))`` per waypoint, ``(N, n)``, radians in [0, pi].

    A pair where both vectors are (near) zero counts 0: both stand still, nothing to disagree on.
    Where only one is zero the cosine similarity is 0 (as torch's ``cosine_similarity`` gives with
    its epsilon), so the angle is pi/2. Never NaN.
    """
    _check_pair(pred, gt)
    p, g = _as_float(pred), _as_float(gt)
    npn, ngn = _norm(p), _norm(g)
    dot = (p * g).sum(-1)
    if _is_torch(p):
        import torch

        cos = (dot / (npn * ngn).clamp_min(ZERO_NORM ** 2)).clamp(-1.0, 1.0)
        angle = torch.acos(cos)
        return torch.where((npn < ZERO_NORM) & (ngn < ZERO_NORM), torch.zeros_like(angle), angle)
    cos = np.clip(dot / np.maximum(npn * ngn, ZERO_NORM ** 2), -1.0, 1.0)
    return np.where((npn < ZERO_NORM) & (ngn < ZERO_NORM), 0.0, np.arccos(cos))


def aoe(pred: Any, gt: Any, min_gt_norm: float = AOE_MIN_GT_NORM, reduce: str = "mean") -> Any:
    """Average orientation error per sample, radians, ``(N,)``; NaN for excluded samples.

    ``min_gt_norm`` (metres): samples whose final true waypoint is not longer (``<=``, as
    CityWalker keeps ``> 1``) are excluded; 0 keeps all. ``reduce``: ``mean`` over waypoints (n2n's default) or ``max``
    (what CityWalker's UrbanNav test code takes).
    """
    if reduce not in ("mean", "max"):
        raise UserError(f"metric aoe: reduce must be 'mean' or 'max', got {reduce!r}")
    angles = waypoint_angles(pred, gt)
    per = angles.mean(-1) if reduce == "mean" else (angles.amax(-1) if _is_torch(angles) else angles.max(-1))
    if min_gt_norm and min_gt_norm > 0:
        short = _norm(_as_float(gt)[..., -1, :]) <= float(min_gt_norm)
        if _is_torch(per):
            import torch

            per = torch.where(short, torch.full_like(per, math.nan), per)
        else:
            per = np.where(short, np.nan, per)
    return per


def collision(pred: Any, ped_future: Any, radius: float = 0.5) -> Any:
    """1.0 where a predicted waypoint k lies within ``radius`` metres of any pedestrian's true
    position at the same step k, else 0.0; ``(N,)``.

    ``ped_future``: ``(N, n, P, 2)`` pedestrian positions at the future steps in the robot frame at
    the current pose, NaN where a pedestrian is absent (absent never collides).
    """
    if len(pred.shape) != 3 or tuple(ped_future.shape[:2]) != tuple(pred.shape[:2]) \
            or len(ped_future.shape) != 4 or ped_future.shape[-1] != 2:
        raise ValueError(f"ped_future must be (N, n, P, 2) matching pred {tuple(pred.shape)}; "
                         f"got {tuple(ped_future.shape)}")
    if ped_future.shape[2] == 0:
        return _as_float(pred)[..., 0, 0] * 0
    d = _norm(_as_float(ped_future) - _as_float(pred)[:, :, None, :])  # (N, n, P)
    if _is_torch(d):
        hit = (d.nan_to_num(nan=math.inf) < radius).flatten(1).any(-1)
        return hit.double()
    with np.errstate(invalid="ignore"):
        hit = (np.nan_to_num(d, nan=np.inf) < radius).reshape(len(d), -1).any(-1)
    return hit.astype(np.float64)


# ----------------------------------------------------------------------------- plugins

@dataclass
class MetricResult:
    """Per-sample values (NaN: not counted) and extra counts to report beside the mean."""

    values: np.ndarray
    counts: dict[str, np.ndarray]  # name -> (N,) bool, summed per scenario


class Metric:
    """A metric plugin (``n2n.contracts.MetricPlugin``): ``compute(predictions) -> MetricResult``
    and what the tables, plots and dashboards show of it. A subclass states ``unit``, ``symbol``,
    ``label``, ``title`` and ``direction``; the registry refuses it without them."""

    name = ""                 # the registry name when empty
    unit = ""                 # in words
    symbol: str               # short unit in headers: "m", "rad", "rate"
    label: str                # the short column label: "ADE"
    title: str                # a heading: "ADE (m)"
    direction: MetricDirection
    aggregation = AGGREGATIONS[0]   # a cell is the mean over the counted (non-NaN) samples
    table1 = True             # a column of Table 1 (else a table of its own after it)
    order = 100               # where its column goes among the metrics (ties by name)
    minimum: float | None = None    # no value is below it (its intervals are clipped there)
    figure: str | None = None       # the bar figure drawing it: its own (None), a shared one, "" none
    caption = ""              # a phrase after its title where it has a section of its own

    @abstractmethod  # the mark the registry's contract check reads (n2n.contracts)
    def compute(self, data: "Predictions") -> MetricResult:
        raise NotImplementedError

    def convention(self) -> str:
        return self.unit

    def params(self) -> dict[str, Any]:
        return {}


@register("metric", "ade")
class ADE(Metric):
    """Mean over waypoints of the Euclidean error, metres."""

    name, unit, symbol, label, title, direction = "ade", "metres", "m", "ADE", "ADE (m)", "lower"
    order, minimum, figure = 1, 0.0, "ade_fde"

    def compute(self, data: "Predictions") -> MetricResult:
        return MetricResult(ade(data.pred, data.gt), {})

    def convention(self) -> str:
        return "metres, mean over waypoints"


@register("metric", "fde")
class FDE(Metric):
    """Euclidean error of the last waypoint, metres."""

    name, unit, symbol, label, title, direction = "fde", "metres", "m", "FDE", "FDE (m)", "lower"
    order, minimum, figure = 2, 0.0, "ade_fde"

    def compute(self, data: "Predictions") -> MetricResult:
        return MetricResult(fde(data.pred, data.gt), {})

    def convention(self) -> str:
        return "metres, last waypoint"


@register("metric", "aoe")
class AOE(Metric):
    """CityWalker's orientation error, radians (see the module docstring)."""

    name, unit, symbol, label, title, direction = "aoe", "radians", "rad", "AOE", "AOE (rad)", "lower"
    order, minimum, figure = 0, 0.0, ""   # the paper's Table 1 leads with AOE; no bar figure

    def __init__(self, min_gt_norm: float = AOE_MIN_GT_NORM, reduce: str = "mean"):
        if isinstance(min_gt_norm, bool) or not isinstance(min_gt_norm, (int, float)) or min_gt_norm < 0:
            raise UserError(f"metric aoe: min_gt_norm must be a number >= 0 (metres), got {min_gt_norm!r}")
        if reduce not in ("mean", "max"):
            raise UserError(f"metric aoe: reduce must be 'mean' or 'max', got {reduce!r}")
        self.min_gt_norm, self.reduce = float(min_gt_norm), reduce

    def compute(self, data: "Predictions") -> MetricResult:
        values = aoe(data.pred, data.gt, self.min_gt_norm, self.reduce)
        return MetricResult(values, {})

    def convention(self) -> str:
        excl = (f"samples with final true waypoint <= {self.min_gt_norm:g} m excluded (CityWalker)"
                if self.min_gt_norm > 0 else "no exclusion")
        return f"radians, {self.reduce} over waypoints, min_gt_norm={self.min_gt_norm:g} ({excl})"

    def params(self) -> dict[str, Any]:
        return {"min_gt_norm": self.min_gt_norm, "reduce": self.reduce}


@register("metric", "collision")
class Collision(Metric):
    """Fraction of predictions passing within ``radius`` of a pedestrian's true future position."""

    name, unit, symbol, label, title, direction = "collision", "fraction", "rate", "Coll.", "Collision rate", "lower"
    order, minimum, figure, table1 = 3, 0.0, "", False
    caption = "fraction of predictions within the radius of a pedestrian"

    def __init__(self, radius: float = 0.5):
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or radius <= 0:
            raise UserError(f"metric collision: radius must be a positive number (metres), got {radius!r}")
        self.radius = float(radius)

    def compute(self, data: "Predictions") -> MetricResult:
        values = collision(data.pred, data.ped_future, self.radius)
        # no pedestrian data: counted as no collision, and said so
        return MetricResult(np.where(data.has_peds, values, 0.0), {"no_ped_data": ~data.has_peds})

    def convention(self) -> str:
        return (f"fraction of samples with a waypoint within {self.radius:g} m of a pedestrian's true position "
                "at the same step; samples without pedestrian data count as no collision")

    def params(self) -> dict[str, Any]:
        return {"radius": self.radius}


# ----------------------------------------------------------------------------- what consumers show

@dataclass(frozen=True)
class MetricInfo:
    """What a table, plot or dashboard shows of a metric: its class's contract attributes."""

    name: str
    unit: str
    symbol: str
    label: str
    title: str
    direction: str
    table1: bool
    order: int
    minimum: float | None
    figure: str | None
    caption: str

    @property
    def arrow(self) -> str:
        """The header's sign of which way is better."""
        return "↓" if self.direction == "lower" else "↑"

    @property
    def lower_is_better(self) -> bool:
        return self.direction == "lower"


def metric_info(name: str) -> MetricInfo:
    """The registered metric's metadata, read off its class (nothing is built); a column whose
    metric is not installed is shown by its name, lower taken as better."""
    if name not in registry.names("metric"):
        return MetricInfo(name, "", "-", name.upper(), name.upper(), "lower", True, 100, None, None, "")
    cls = plugin_class("metric", name, registry.get("metric", name))
    return MetricInfo(name, str(cls.unit), str(cls.symbol), str(cls.label), str(cls.title), str(cls.direction),
                      bool(getattr(cls, "table1", True)), int(getattr(cls, "order", 100)),
                      getattr(cls, "minimum", None), getattr(cls, "figure", None), str(getattr(cls, "caption", "")))


def metric_names(names: Iterable[str] | None = None) -> list[str]:
    """The registered metrics among ``names`` (a CSV's columns, a metrics.json row's keys; default
    every registered metric), in table order: ``order``, then name."""
    known = registry.names("metric")
    wanted = known if names is None else [n for n in dict.fromkeys(names) if n in known]
    return sorted(wanted, key=lambda n: (metric_info(n).order, n))


def table1_metrics(names: Iterable[str]) -> list[str]:
    """Those of ``names`` that are columns of Table 1, in order."""
    return [n for n in names if metric_info(n).table1]


# ----------------------------------------------------------------------------- aggregation

def build_metrics(names: Sequence[str] = DEFAULT_METRICS,
                  params: Mapping[str, Mapping[str, Any]] | None = None) -> list[Metric]:
    """Metric plugins by name, with per-metric parameter overrides ``{name: {param: value}}``."""
    from n2n import registry

    params = dict(params or {})
    unknown = set(params) - set(names)
    if unknown:
        raise UserError(f"metric parameters given for {', '.join(sorted(unknown))}, which are not evaluated "
                        f"(metrics: {', '.join(names)})")
    out = []
    for name in names:
        metric = registry.build("metric", name, **dict(params.get(name) or {}))
        metric.name = metric.name or name
        out.append(metric)
    return out


def _mean(values: np.ndarray) -> float | None:
    values = values[~np.isnan(values)]
    return float(values.mean()) if len(values) else None  # None: JSON has no NaN


def summarise(results: Mapping[str, MetricResult], mask: np.ndarray) -> dict[str, Any]:
    """One table row: each metric's mean over the counted samples in ``mask``, and counts."""
    row: dict[str, Any] = {}
    for name, res in results.items():
        vals = res.values[mask]
        row[name] = _mean(vals)
        if np.isnan(res.values).any():  # some samples excluded: say how many counted
            row[f"{name}_n"] = int((~np.isnan(vals)).sum())
        for key, flags in res.counts.items():
            row[f"{name}_{key}"] = int(flags[mask].sum())
    row["n"] = int(mask.sum())
    return row


def aggregate(results: Mapping[str, MetricResult], scenarios: np.ndarray) -> dict[str, dict[str, Any]]:
    """``{"all": row, "<scenario>": row, ...}``; ``all`` includes unlabeled samples."""
    scenarios = np.asarray(scenarios).astype(str)
    out = {"all": summarise(results, np.ones(len(scenarios), dtype=bool))}
    for scen in scenario_order(scenarios.tolist()):
        out[scen] = summarise(results, scenarios == scen)
    return out


def scenario_order(names: Iterable[str]) -> list[str]:
    """Distinct scenario names in the paper's order, others alphabetically, ``all`` last."""
    names = set(names)
    known = [s for s in SCENARIO_ORDER if s in names]
    return known + sorted(names - set(SCENARIO_ORDER) - {"all"}) + (["all"] if "all" in names else [])


def conventions(metrics: Sequence[Metric]) -> dict[str, str]:
    out = {m.name: m.convention() for m in metrics}
    out["units"] = "metres"
    out["frame"] = "robot frame at the current pose (x forward, y left)"
    return out
