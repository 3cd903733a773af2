"""``tune:`` in a sweep: each variant is tuned with the same trial budget, then its seeds run with
its best values. The studies share the sweep's store (their trials' stages are reused by the
seed runs) and one database, ``DIR/study.db``; ``DIR/tuning.md`` and ``DIR/tuning.json`` state
the budget and each variant's chosen values.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from n2n.errors import UserError, did_you_mean
from n2n.io import atomic_write_json, atomic_write_text
from n2n.runner.tune.study import DIRECTIONS, PRUNERS, SAMPLERS, TuneSpec, storage_url
from n2n.runner.tune.space import load_space, parse_space

TUNE_KEYS = ("space", "trials", "metric", "direction", "sampler", "pruner", "seed")


def check_tune_keys(raw: Any, where: str) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise UserError(f"{where}: expected a mapping such as {{space: lr.yaml, trials: 8}}, or false")
    for key in raw:
        if key not in TUNE_KEYS:
            raise UserError(f"{where}.{key}: unknown tune key; {did_you_mean(str(key), TUNE_KEYS)}")
    return raw


def parse_tune(raw: Any, where: str, base: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """A variant's ``tune:`` merged over the sweep-wide one (``base``); ``false`` turns it off."""
    if raw is False:
        return None
    if raw is None and base is None:
        return None
    merged = {**(base or {}), **(check_tune_keys(raw, where) if raw is not None else {})}
    trials = merged.get("trials")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise UserError(f"{where}.trials: expected an int of at least 1, got {trials!r}")
    for key, valid in (("direction", DIRECTIONS), ("sampler", SAMPLERS), ("pruner", PRUNERS)):
        if key in merged and merged[key] not in valid:
            raise UserError(f"{where}.{key}: {did_you_mean(str(merged[key]), valid)}")
    if "space" not in merged:
        raise UserError(f"{where}.space: missing (a space file relative to the sweep file, or a mapping)")
    return merged


def space_of(settings: dict[str, Any], sweep_file: Path, where: str) -> list:
    space = settings["space"]
    if isinstance(space, str):
        return load_space(sweep_file.parent / space)
    return parse_space(space, f"{where}.space")


def tune_specs(sweep: Any, settings: dict[str, dict[str, Any]]) -> dict[str, TuneSpec]:
    """One study per tuned variant label, on its first seed's configuration."""
    from n2n.runner.pipeline import check_run_name

    specs = {}
    for label, tune in settings.items():
        check_run_name(f"{sweep.name}-{label}")  # the study's name starts its trials' run names
        job = next(j for j in sweep.jobs if j.variant == label)
        where = f"{sweep.source}: variants.{label.split('[')[0]}.tune"
        specs[label] = TuneSpec(experiment=job.experiment, overrides=[*job.overrides, f"seed={job.seed}"],
                                space=space_of(tune, sweep.source, where), trials=tune["trials"], out=job.out,
                                storage=storage_url(Path(job.out), None), study=f"{sweep.name}-{label}",
                                metric=tune.get("metric", "val/ade"), direction=tune.get("direction", "minimize"),
                                sampler=tune.get("sampler", "tpe"), pruner=tune.get("pruner", "median"),
                                seed=int(tune.get("seed", 0)), group=sweep.name, tags=[sweep.name, "tuning"])
    return specs


def check_tuning(specs: dict[str, TuneSpec]) -> None:
    """Every space through its variant's schema before anything trains."""
    from n2n.runner.tune.space import check_space

    for label, spec in specs.items():
        check_space(spec.space, spec.experiment, spec.overrides, f"tune of {label}")


def format_tuning(specs: dict[str, TuneSpec]) -> list[str]:
    if not specs:
        return []
    lines = ["", "tuning (before the seeds run; the tuned values change those stages' hashes):"]
    for label, spec in specs.items():
        lines.append(f"  {label:<20} {spec.trials} trials, {spec.direction} {spec.metric}: "
                     + "; ".join(p.describe() for p in spec.space))
    return lines


def tune_variants(sweep: Any, specs: dict[str, TuneSpec]) -> dict[str, dict[str, Any]]:
    """Run each variant's study with the sweep's launcher; returns label -> chosen values."""
    from n2n.runner.tune.worker import run_tune
    from n2n.runner.tune.report import best_trial, write_reports

    chosen = {}
    for label, spec in specs.items():
        print(f"tuning {label}: {spec.trials} trials ({spec.direction} {spec.metric})", flush=True)
        study = run_tune(spec, sweep.launcher)
        report_dir = Path(spec.out) / "tuning" / label
        write_reports(study, spec, report_dir)
        best = best_trial(study)
        states = [t.state.name for t in study.get_trials(deepcopy=False)]
        chosen[label] = {"study": spec.study, "trials": spec.trials, "metric": spec.metric,
                         "direction": spec.direction, "complete": states.count("COMPLETE"),
                         "pruned": states.count("PRUNED"), "failed": states.count("FAIL"),
                         "params": dict(best.params) if best else None, "value": best.value if best else None,
                         "best_trial": best.number if best else None, "report": str(report_dir)}
    return chosen


def summary_markdown(chosen: dict[str, dict[str, Any]]) -> str:
    budgets = sorted({c["trials"] for c in chosen.values()})
    lines = ["# Tuning", "", f"Budget: {', '.join(map(str, budgets))} trials per variant "
             f"({'the same for every variant' if len(budgets) == 1 else 'NOT the same for every variant'}).", "",
             "| variant | metric | best | chosen | complete | pruned | failed |", "|---|---|---|---|---|---|---|"]
    for label, c in chosen.items():
        values = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in (c["params"] or {}).items())
        best = f"{c['value']:.4g}" if c["value"] is not None else "none finished"
        lines.append(f"| {label} | {c['metric']} ({c['direction']}) | {best} | {values or '-'} | {c['complete']} | "
                     f"{c['pruned']} | {c['failed']} |")
    return "\n".join(lines) + "\n"


def write_summary(out: Path, chosen: dict[str, dict[str, Any]]) -> None:
    atomic_write_json(out / "tuning.json", chosen)
    atomic_write_text(out / "tuning.md", summary_markdown(chosen))
