"""The closed loop as a study: each variant over all its training seeds, on the same episodes.

Input: episode records (the dicts ``n2n sim`` writes under ``episodes`` in ``closed_loop.json``),
each with ``variant``, ``train_seed``, ``scenario``, ``seed`` (the simulator seed), the social
metrics (``metrics``, n2n.sim.social_metrics) and the final approach's record (``capture_m``,
``capture``, ``reached_capture_zone``, ``without_capture``).

**Crossed design.** Every training seed of a variant drives the same simulator episodes, so a
cell is a (training seeds x episodes) matrix: ``proportion_interval`` for the 0/1 outcomes,
``crossed_mean_interval`` for the quantities (n2n.analysis.intervals); both account for the
episodes being shared by the seeds. A variant whose seeds drove different episodes is refused.
Column ``all`` takes every scenario's episodes as units; each scenario has the same number, so
it is the mean over scenarios, as the paper's "All".
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from n2n.analysis.intervals import Interval, crossed_mean_interval, proportion_interval
from n2n.errors import UserError
from n2n.sim.social_metrics import BY_NAME, METRICS
from n2n.sim.world import SCENARIOS

PAPER_ORDER = ("intersection", "frontal_approach", "human_following", "narrow_passageway", "crowd")
Record = Mapping[str, Any]


def _metric(name: str) -> Callable[[Record], float | None]:
    return lambda e: (e.get("metrics") or {}).get(name)


def _without_capture(e: Record) -> float | None:
    w = e.get("without_capture")
    return None if not isinstance(w, Mapping) else float(bool(w.get("success")))


def _zone(e: Record) -> float | None:
    z = e.get("reached_capture_zone")
    return None if z is None else float(bool(z))


@dataclass(frozen=True)
class Column:
    """A column of the study: a value per episode, a proportion or a mean."""

    name: str
    title: str
    unit: str
    direction: str
    kind: str
    value: Callable[[Record], float | None]


# the success split comes first: with the capture, under the policy alone, and how far the policy got
OUTCOMES: tuple[Column, ...] = (
    Column("success", "Success (goal, capture on)", "rate", "higher", "rate", _metric("success")),
    Column("success_without_capture", "Success without capture (policy alone to the goal)", "rate", "higher", "rate",
           _without_capture),
    Column("reached_capture_zone", "Reached the capture zone under the policy", "rate", "higher", "rate", _zone),
)
COLUMNS: tuple[Column, ...] = OUTCOMES + tuple(
    Column(m.name, m.title, m.unit, m.direction, m.kind, _metric(m.name)) for m in METRICS if m.name != "success")
BY_COLUMN = {c.name: c for c in COLUMNS}
assert set(BY_NAME) <= set(BY_COLUMN)


def scenario_order(records: Sequence[Record]) -> list[str]:
    seen = {str(e["scenario"]) for e in records}
    return [s for s in dict.fromkeys((*PAPER_ORDER, *SCENARIOS)) if s in seen] + sorted(seen - set(SCENARIOS))


def seed_matrix(records: Sequence[Record], column: Column) -> tuple[np.ndarray, list[str]]:
    """(training seeds, episodes) of one variant's records: row = seed (sorted), column = (scenario,
    simulator seed), the same episodes for every seed; NaN where the value is undefined."""
    seeds = sorted({str(e.get("train_seed")) for e in records}, key=_seed_key)
    units = sorted({(str(e["scenario"]), int(e["seed"])) for e in records})
    where: dict[tuple[str, str, int], Record] = {}
    for e in records:
        key = (str(e.get("train_seed")), str(e["scenario"]), int(e["seed"]))
        if key in where:
            raise UserError(f"closed loop: variant {e.get('variant')!r} seed {key[0]} drove episode {key[1]}/{key[2]} "
                            "twice; give each run once")
        where[key] = e
    for s in seeds:
        missing = [u for u in units if (s, *u) not in where]
        if missing:
            variant = records[0].get("variant")
            raise UserError(f"closed loop: variant {variant!r} seed {s} did not drive episode(s) "
                            f"{', '.join(f'{a}/{b}' for a, b in missing[:3])}; every training seed of a variant must "
                            "drive the same simulator episodes (run them with the same --episodes and --seed)")
    out = np.full((len(seeds), len(units)), np.nan)
    for i, s in enumerate(seeds):
        for j, u in enumerate(units):
            v = column.value(where[(s, *u)])
            out[i, j] = np.nan if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)
    return out, seeds


def _seed_key(seed: str) -> tuple[int, float | str]:
    try:
        return (0, float(seed))
    except ValueError:
        return (1, seed)


def cell_interval(records: Sequence[Record], column: Column) -> Interval | None:
    """The column's interval over one variant's seeds and episodes; None when no episode defines it
    for every seed. A quantity undefined for some seed on an episode (time to goal where one seed
    failed) is averaged over the episodes every seed defines (the paired units of the crossed design)."""
    values, _ = seed_matrix(records, column)
    if not np.isfinite(values).all(axis=0).any():   # no episode defines it for every seed
        return None
    if column.kind == "rate":
        if np.isnan(values).any():   # a rate is defined for every episode or for none of a variant's
            return None
        return proportion_interval(values)
    # every social quantity is non-negative, a ratio (SPL) at most 1
    return crossed_mean_interval(values, bounds=(0.0, 1.0 if column.unit == "ratio" else math.inf))


def paired_rate_interval(differences: np.ndarray) -> Interval:
    """The interval of a rate difference from (seeds, episodes) differences of 0/1 outcomes: two
    variants, their seeds paired by label, on the same episodes. The crossed interval of the
    mean difference (``crossed_mean_interval``, its floor at the episodes' term where the seeds
    tie included) with the fiducial df at every number of seeds, at its nominal level, cut to [-1, 1]; its coverage is
    bench_coverage's paired closed-loop figure. Tables that differ nowhere give no interval: the
    episodes then say nothing about a difference either way. Where one variant succeeds on every
    episode and the other on none, the table has no spread at all; its interval is the two
    rates' Wilson intervals over the episodes alone combined (Newcombe's square-and-add), as if
    the seeds told nothing apart."""
    from n2n.analysis.intervals import crossed_mean_interval, wilson

    d = np.asarray(differences, dtype=float)
    d = d[:, np.isfinite(d).all(axis=0)]
    k, units = d.shape
    if not np.any(d != 0):
        return Interval(float(d.mean()) if d.size else 0.0, None, None, k, units, PAIRED_METHOD)
    # the fiducial df at every k, at its nominal level: on 0/1 differences over 20 episodes
    # (bench_coverage) Satterthwaite's, from three seeds on, covered 91.8-93.3%, the fiducial
    # 93.1-98.3%, and the fiducial calibrated as the means' (a table of normal studies) 92.2-97.4%
    iv = crossed_mean_interval(d, bounds=(-1.0, 1.0), fiducial_seeds=k, method=PAIRED_METHOD, calibrated=False)
    if iv.low is not None or iv.components is None or np.ptp(d) > 0:
        return iv
    sign = float(np.sign(d.flat[0]))   # every difference +1 (or -1): all of one side, none of the other
    low_all, _ = wilson(units, units)
    _, high_none = wilson(0, units)
    reach = math.hypot(1.0 - low_all, high_none)
    low, high = (1.0 - reach, 1.0) if sign > 0 else (-1.0, -1.0 + reach)
    return Interval(sign, low, high, k, units, PAIRED_METHOD + "; no spread: Wilson square-and-add over the episodes",
                    None, iv.components)


PAIRED_METHOD = "the crossed interval of the paired difference (seeds by label x the same episodes)"
PAIRED_COLUMNS = ("success", "success_without_capture", "collision", "forced_yields")


def paired_interval(records: Sequence[Record], reference: Sequence[Record], column: Column) -> Interval | None:
    """``records`` minus ``reference`` on one column over the seeds both have and the episodes both
    drove: a rate through ``paired_rate_interval``, a quantity through the crossed interval of the
    differences. None when they share no seed or no episode."""
    mine, seeds = seed_matrix(records, column)
    theirs, ref_seeds = seed_matrix(reference, column)
    units = sorted({(str(e["scenario"]), int(e["seed"])) for e in records})
    ref_units = sorted({(str(e["scenario"]), int(e["seed"])) for e in reference})
    common = [s for s in seeds if s in ref_seeds]
    shared = [u for u in units if u in ref_units]
    if not common or not shared:
        return None
    rows = lambda m, labels: m[[labels.index(s) for s in common]]   # noqa: E731
    cols_mine, cols_ref = [units.index(u) for u in shared], [ref_units.index(u) for u in shared]
    d = rows(mine, seeds)[:, cols_mine] - rows(theirs, ref_seeds)[:, cols_ref]
    if not np.isfinite(d).all(axis=0).any():
        return None
    if column.kind == "rate":
        return paired_rate_interval(d)
    return crossed_mean_interval(d)


@dataclass
class Study:
    """Per variant and scenario (and ``all``), an interval per column; the runs and capture distances."""

    variants: list[str]
    scenarios: list[str]                                    # then "all"
    cells: dict[tuple[str, str, str], Interval | None]      # (variant, scenario, column)
    seeds: dict[str, list[str]]
    capture_m: dict[str, list[float]]                       # the distinct capture distances of a variant's runs
    episodes: dict[str, int]                                # per variant: episodes per scenario

    def cell(self, variant: str, scenario: str, column: str) -> Interval | None:
        return self.cells.get((variant, scenario, column))


def build_study(records: Sequence[Record]) -> Study:
    """Every variant's intervals from its episode records (crossed seeds x episodes)."""
    if not records:
        raise UserError("closed loop: no episodes to tabulate")
    variants = list(dict.fromkeys(str(e["variant"]) for e in records))
    scenarios = scenario_order(records)
    cells: dict[tuple[str, str, str], Interval | None] = {}
    seeds: dict[str, list[str]] = {}
    capture: dict[str, list[float]] = {}
    episodes: dict[str, int] = {}
    for v in variants:
        mine = [e for e in records if str(e["variant"]) == v]
        seeds[v] = seed_matrix(mine, COLUMNS[0])[1]
        capture[v] = sorted({float(e.get("capture_m") or 0.0) for e in mine})
        per = [len({int(e["seed"]) for e in mine if e["scenario"] == s}) for s in scenarios]
        episodes[v] = max(per)
        for s in [*scenarios, "all"]:
            subset = mine if s == "all" else [e for e in mine if e["scenario"] == s]
            for c in COLUMNS:
                cells[(v, s, c.name)] = cell_interval(subset, c) if subset else None
    return Study(variants, scenarios, cells, seeds, capture, episodes)


def interval_json(iv: Interval | None) -> dict[str, Any] | None:
    if iv is None:
        return None
    return {"estimate": iv.estimate, "low": iv.low, "high": iv.high, "seeds": iv.seeds, "units": iv.units,
            "method": iv.method}


def study_json(study: Study) -> dict[str, Any]:
    """The study's intervals as JSON: variant -> scenario -> column -> interval."""
    return {v: {"seeds": study.seeds[v], "capture_m": study.capture_m[v], "episodes_per_scenario": study.episodes[v],
                "cells": {s: {c.name: interval_json(study.cell(v, s, c.name)) for c in COLUMNS}
                          for s in [*study.scenarios, "all"]}}
            for v in study.variants}
