"""Sweeps: a base experiment, named variants and/or a grid, and seeds, expanded into runs.

Runs share every stage whose hash matches, so e.g. Student-only variants train one Teacher.
"""
from __future__ import annotations

import csv
import io
import itertools
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from n2n import registry
from n2n.config.loader import apply_overrides, dotlist_value as _dotlist_value, read_yaml
from n2n.config.names import check_name
from n2n.config.schema import Validator
from n2n.errors import UserError, did_you_mean, nearest
from n2n.io import atomic_write_text
from n2n.runner.jobs import RunJob
from n2n.runner.launchers import DEFAULT_LAUNCHER, build_launcher
from n2n.io import read_json_or_none
from n2n.analysis.training_totals import TRAINING_COLUMNS, converged_flag, run_training
from n2n.runner.pipeline import stage_status
from n2n.runner.plan import plan_stages

SWEEP_KEYS = ("name", "description", "extends", "base", "seeds", "overrides", "variants", "grid", "launcher", "logger",
              "budget", "tune")
BUDGET_KEYS = ("steps", "samples", "patience")
# results.csv: these, a column per metric the runs evaluated (n2n.analysis.metrics.metric_names), then the rest
ID_COLUMNS = ("variant", "seed", "scenario")
TAIL_COLUMNS = ("n", "run", *TRAINING_COLUMNS)


@dataclass
class Sweep:
    name: str
    jobs: list[RunJob]
    launcher: dict[str, Any]
    source: Path
    tuning: dict[str, Any] = field(default_factory=dict)  # variant label -> TuneSpec (n2n.runner.tune.variants)


def _override_list(raw: Any, where: str) -> list[str]:
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(s, str) for s in raw):
        raise UserError(f"{where}: expected a list of key.path=value strings, e.g. [model.text=null]")
    return list(raw)


def _variant_entries(raw: Any, path: Path) -> dict[str, tuple[str | None, list[str]]]:
    """name -> (experiment file or None, overrides)."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise UserError(f"{path}: variants: expected a mapping of variant name to overrides")
    out = {}
    for name, spec in raw.items():
        where = f"{path}: variants.{name}"
        if spec is None:
            spec = []
        if isinstance(spec, list):
            out[str(name)] = (None, _override_list(spec, where))
            continue
        if not isinstance(spec, dict):
            raise UserError(f"{where}: expected a list of overrides or {{experiment: FILE, overrides: [...]}}")
        for key in spec:
            if key not in ("experiment", "overrides", "tune"):
                raise UserError(f"{where}.{key}: unknown key; {did_you_mean(key, ('experiment', 'overrides', 'tune'))}")
        exp = spec.get("experiment")
        exp_path = str((path.parent / exp).resolve()) if exp else None
        if exp_path and not Path(exp_path).is_file():
            raise UserError(f"{where}.experiment: file '{exp}' not found (relative to {path.parent})")
        out[str(name)] = (exp_path, _override_list(spec.get("overrides"), f"{where}.overrides"))
    return out


def _grid_entries(raw: Any, path: Path) -> list[tuple[str, list[str]]]:
    if raw is None:
        return [("", [])]
    if not isinstance(raw, dict) or not all(isinstance(v, list) and v for v in raw.values()):
        raise UserError(f"{path}: grid: expected a mapping of key path to a non-empty list of values")
    keys = list(raw)
    combos = []
    for values in itertools.product(*(raw[k] for k in keys)):
        overrides = [f"{k}={_dotlist_value(v)}" for k, v in zip(keys, values)]
        label = ",".join(f"{k.split('.')[-2] if k.endswith('.name') else k.split('.')[-1]}={str(v).replace(' ', '')}"
                         for k, v in zip(keys, values))
        combos.append((label, overrides))
    return combos


def _budget(raw: Any, path: Path) -> list[str]:
    """``budget: {steps: N}`` or ``{samples: N}`` (and optionally ``patience: P``): the fair protocol,
    one budget for every training stage of every variant; the stage overrides it becomes."""
    if raw is None:
        return []
    where = f"{path}: budget"
    if not isinstance(raw, dict):
        raise UserError(f"{where}: expected a mapping like {{samples: 20000}} or {{steps: 300, patience: 5}}")
    for key in raw:
        if key not in BUDGET_KEYS:
            raise UserError(f"{where}.{key}: unknown budget key; valid: {', '.join(BUDGET_KEYS)}")
    if ("steps" in raw) == ("samples" in raw):
        raise UserError(f"{where}: give exactly one of steps (optimiser steps) or samples (training samples seen)")
    out = []
    for key, value in raw.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise UserError(f"{where}.{key}: expected a positive int, got {value!r}")
        out.append({"steps": "max_steps={}", "samples": "max_samples={}", "patience": "patience={}"}[key].format(value))
    # the other budget key is cleared, so a variant's own max_steps cannot outlive a sample budget
    out.append("max_samples=null" if "steps" in raw else "max_steps=null")
    return out


def apply_budget(jobs: list[RunJob], budget: list[str]) -> None:
    """Give every training stage of every job the sweep's budget (last, so it wins). A dagger
    stage keeps its own (optimiser steps per round, rounds without a closed-loop gain): its budget
    is counted in rounds, and the sweep's would make each round as long as a whole stage."""
    if not budget:
        return
    stages_of: dict[tuple[str | None, tuple[str, ...]], list[str]] = {}  # a variant's seeds share its policy
    for job in jobs:
        key = (job.experiment, tuple(job.overrides))
        if key not in stages_of:
            stages_of[key] = [s.name for s in job.load().policy.stages if s.trainer == "fit"]
        job.overrides = [*job.overrides, *(f"{stage}.{b}" for stage in stages_of[key] for b in budget)]


def read_sweep(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A sweep file's keys over those of the sweep it ``extends`` (each key replaced whole), with the
    parent's file paths made absolute, so they stay relative to the file that wrote them."""
    raw = read_yaml(path)
    parent = raw.pop("extends", None)
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise UserError(f"{path}: extends: expected the path of a sweep file, got {parent!r}")
    parent_path = (path.parent / parent).resolve()
    if parent_path in chain or parent_path == path.resolve():
        raise UserError(f"{path}: extends: '{parent}' extends this file again (a cycle)")
    if not parent_path.is_file():
        raise UserError(f"{path}: extends: file '{parent}' not found (relative to {path.parent})")
    base = read_sweep(parent_path, (*chain, path.resolve()))
    if isinstance(base.get("base"), str):
        base["base"] = str((parent_path.parent / base["base"]).resolve())
    if isinstance(base.get("variants"), dict):
        base["variants"] = {name: ({**spec, "experiment": str((parent_path.parent / spec["experiment"]).resolve())}
                                   if isinstance(spec, dict) and isinstance(spec.get("experiment"), str) else spec)
                            for name, spec in base["variants"].items()}
    return {**base, **raw}


def load_sweep(path: str | Path, overrides: Sequence[str] = (), out: str | Path = "runs",
               force: bool = False, launcher: str | None = None) -> Sweep:
    path = Path(path)
    raw = read_sweep(path)
    for key in raw:
        if key not in SWEEP_KEYS:
            hint = nearest(key, SWEEP_KEYS)
            raise UserError(f"{path}: {key}: unknown sweep key" + (f"; did you mean '{hint}'?" if hint else
                                                                  f"; valid: {', '.join(SWEEP_KEYS)}"))
    if "base" not in raw:
        raise UserError(f"{path}: base: missing required value (the experiment file the variants start from)")
    base = (path.parent / str(raw["base"])).resolve()
    if not base.is_file():
        raise UserError(f"{path}: base: file '{raw['base']}' not found (relative to {path.parent})")
    seeds = raw.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise UserError(f"{path}: seeds: expected a non-empty list of int, got {seeds!r}")
    common = _override_list(raw.get("overrides"), f"{path}: overrides")
    if raw.get("logger") is not None and not isinstance(raw["logger"], dict):
        raise UserError(f"{path}: logger: expected a mapping of logger name to parameters, e.g. {{wandb: {{project: x}}}}")
    if raw.get("logger") is not None:  # sweep-level logger settings, e.g. the wandb project
        common += [f"logger.{name}={_dotlist_value(params)}" for name, params in raw["logger"].items()]
    variants = _variant_entries(raw.get("variants"), path) or {"base": (None, [])}
    grid = _grid_entries(raw.get("grid"), path)
    name = str(raw.get("name") or path.stem)
    jobs = []
    tune_settings = _tune_settings(raw, path, variants)
    labels: dict[str, dict[str, Any]] = {}
    for vname in variants:
        check_name(vname, f"{path}: variants: variant name")
    for (vname, (exp, v_over)), (glabel, g_over) in itertools.product(variants.items(), grid):
        label = vname if not glabel else (glabel if vname == "base" and len(variants) == 1 else f"{vname}[{glabel}]")
        if tune_settings.get(vname):
            labels[label] = tune_settings[vname]
        for seed in seeds:
            jobs.append(RunJob(run_name=f"{label}-s{seed}", variant=label, seed=seed,
                               experiment=exp or str(base), overrides=[*common, *v_over, *g_over, *overrides],
                               out=str(Path(out).resolve()), group=name, tags=[name, f"seed{seed}"], force=force))
    for job in jobs:  # a grid's labels and the seed make names too: check them before anything runs
        check_name(job.run_name, f"{path}: run name of variant '{job.variant}'")
    apply_budget(jobs, _budget(raw.get("budget"), path))
    launch = raw.get("launcher") or {"name": DEFAULT_LAUNCHER}
    if isinstance(launch, str):  # shorthand: `launcher: submitit`
        launch = {"name": launch}
    if not isinstance(launch, dict):
        raise UserError(f"{path}: launcher: expected a name or a mapping with 'name', got {type(launch).__name__}")
    launch = dict(launch)
    if launcher:
        launch = {"name": launcher} if launch.get("name") != launcher else launch
    lname = launch.get("name", DEFAULT_LAUNCHER)
    if lname not in registry.names("launcher"):
        raise UserError(f"{path}: launcher.name: unknown launcher '{lname}'; {did_you_mean(lname, registry.names('launcher'))}")
    params = Validator(str(path)).plugin_params("launcher", lname, {k: v for k, v in launch.items() if k != "name"},
                                                "launcher")
    sweep = Sweep(name, jobs, {"name": lname, **params}, path)
    if labels:
        from n2n.runner.tune.variants import tune_specs

        sweep.tuning = tune_specs(sweep, labels)
    return sweep


def _tune_settings(raw: dict[str, Any], path: Path, variants: dict[str, Any]) -> dict[str, dict[str, Any] | None]:
    """variant name -> its ``tune:`` settings (the sweep-wide ones, merged with the variant's own)."""
    if "tune" not in raw and not any(isinstance(v, dict) and "tune" in v for v in (raw.get("variants") or {}).values()):
        return {}
    from n2n.runner.tune.variants import check_tune_keys, parse_tune

    top = None if raw.get("tune") is None else check_tune_keys(raw["tune"], f"{path}: tune")
    out = {}
    for vname in variants:
        spec = (raw.get("variants") or {}).get(vname)
        own = spec.get("tune") if isinstance(spec, dict) else None
        out[vname] = parse_tune(own, f"{path}: variants.{vname}.tune" if own is not None else f"{path}: tune", top)
    return out


def plan_table(sweep: Sweep, notes: list[str] | None = None) -> tuple[list[tuple[RunJob, list]], dict[str, dict[str, Any]]]:
    """Every run's stage plans (validating every run's config first) and the distinct stages,
    generating no data (``notes`` collects a line for each dataset not generated yet)."""
    from n2n.runner.eval_stage import plan_fingerprint

    runs, stages = [], {}
    fingerprints: dict[str, str] = {}
    out = Path(sweep.jobs[0].out) if sweep.jobs else Path("runs")
    for job in sweep.jobs:
        exp = job.load()
        cfg = exp.cfg
        key = repr(sorted(cfg["data"].items()))
        if key not in fingerprints:
            fingerprints[key], note = plan_fingerprint(cfg)
            if note and notes is not None:
                notes.append(note)
        plans = plan_stages(cfg, fingerprints[key], exp.policy)
        runs.append((job, plans))
        for p in plans:
            entry = stages.setdefault(p.folder_name, {"stage": p.stage, "runs": [],
                                                      "status": stage_status(out / "stages" / p.folder_name)})
            entry["runs"].append(job.run_name)
    return runs, stages


def format_plan(sweep: Sweep) -> str:
    notes: list[str] = []
    runs, stages = plan_table(sweep, notes)
    status = Counter(s["status"] for s in stages.values())
    lines = [f"sweep {sweep.name}: {len(runs)} runs, {len(stages)} distinct stages "
             f"({sum(len(s['runs']) for s in stages.values())} stage uses); launcher {sweep.launcher['name']}",
             *(f"  {n}" for n in notes), "", "runs:"]
    for job, plans in runs:
        lines.append(f"  {job.run_name:<32} " + " ".join(p.folder_name for p in plans))
    lines += ["", "stages:"]
    for name, s in stages.items():
        lines.append(f"  {name:<20} {s['status']:<8} used by {len(s['runs'])} run{'s' if len(s['runs']) != 1 else ''}")
    todo = [n for n, s in stages.items() if s["status"] != "done"]
    lines += ["", f"finished: {status.get('done', 0)}; will train or evaluate: {len(todo)} "
                  f"({status.get('partial', 0)} resume from a checkpoint, {status.get('failed', 0)} retry after failure)"]
    if sweep.tuning:
        from n2n.runner.tune.variants import check_tuning, format_tuning

        check_tuning(sweep.tuning)
        lines += format_tuning(sweep.tuning)
    return "\n".join(lines)


def collect_results(sweep: Sweep) -> list[dict[str, Any]]:
    """One row per (variant, seed, scenario) from each finished run's eval metrics: every
    registered metric its metrics.json holds (a plugin's too)."""
    from n2n.analysis.metrics import metric_names

    rows = []
    for job in sweep.jobs:
        run_dir = Path(job.out) / "runs" / job.run_name
        record = read_json_or_none(run_dir / "run.json") or {}
        folder = record.get("stages", {}).get("eval")
        metrics = read_json_or_none(run_dir / folder / "metrics.json") if folder and record.get("status") == "done" else None
        if not metrics:
            continue
        totals = run_training(run_dir, record)
        training = {**{k: totals[k] for k in TRAINING_COLUMNS}, "converged": converged_flag(totals)}
        for scenario, values in metrics.items():
            if scenario.startswith("_") or not isinstance(values, dict):
                continue
            rows.append({"variant": job.variant, "seed": job.seed, "scenario": scenario,
                         **{k: values.get(k) for k in metric_names(values)}, "n": values.get("n"), "run": job.run_name,
                         **training})
    return rows


def result_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """results.csv's header: the ids, a column per metric any row holds (in table order), the rest."""
    from n2n.analysis.metrics import metric_names

    return [*ID_COLUMNS, *metric_names(k for row in rows for k in row), *TAIL_COLUMNS]


def write_results(rows: list[dict[str, Any]], path: Path) -> Path:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=result_columns(rows))
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(path, buffer.getvalue())


def run_sweep(sweep: Sweep) -> tuple[list[dict[str, Any]], Path]:
    plan_table(sweep)  # validate every run's config before anything trains
    out = Path(sweep.jobs[0].out) if sweep.jobs else Path("runs")
    jobs, untuned = list(sweep.jobs), []
    if sweep.tuning:
        jobs, untuned = _tune_first(sweep, out)
    results = [*build_launcher(sweep.launcher).launch(jobs), *untuned]
    csv_path = write_results(collect_results(sweep), out / "results.csv")
    return results, csv_path


def _tune_first(sweep: Sweep, out: Path) -> tuple[list[RunJob], list[dict[str, Any]]]:
    """Tune each tuned variant, then give its seed runs the best values; a variant whose study
    finished no trial fails its runs."""
    from n2n.runner.tune.variants import check_tuning, tune_variants, write_summary
    from n2n.runner.tune.space import overrides_for

    check_tuning(sweep.tuning)
    chosen = tune_variants(sweep, sweep.tuning)
    write_summary(out, chosen)
    jobs, failed = [], []
    for job in sweep.jobs:
        best = chosen.get(job.variant)
        if best is not None and best["params"] is None:
            failed.append({"run": job.run_name, "status": "failed",
                           "error": f"tuning of {job.variant} finished no trial (see {best['report']})"})
            continue
        if best is not None:
            job.overrides = [*job.overrides, *overrides_for(best["params"])]
        jobs.append(job)
    return jobs, failed
