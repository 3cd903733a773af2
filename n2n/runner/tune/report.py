"""What ``n2n tune`` leaves in DIR: trials.csv, trials.md, best.yaml and Optuna's plots as PNG."""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

import yaml

from n2n.config.loader import apply_overrides
from n2n.io import atomic_file, atomic_write_text
from n2n.runner.tune.study import TuneSpec
from n2n.runner.tune.space import overrides_for

EXTRA_COLUMNS = ("duration_s", "pruned_epoch", "run", "error")


def trial_rows(study: Any, spec: TuneSpec) -> list[dict[str, Any]]:
    """One row per trial: number, state, value, params_<key>..., then duration, pruned epoch, run, error."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        duration = (t.datetime_complete - t.datetime_start).total_seconds() if t.datetime_complete and t.datetime_start else None
        error = t.user_attrs.get("error") or t.user_attrs.get("interrupted")
        if t.user_attrs.get("retry_of") is not None:
            error = f"retry of trial {t.user_attrs['retry_of']}" + (f"; {error}" if error else "")
        rows.append({"number": t.number, "state": t.state.name, "value": t.value,
                     **{f"params_{p.key}": t.params.get(p.key) for p in spec.space},
                     "duration_s": None if duration is None else round(duration, 1),
                     "pruned_epoch": t.user_attrs.get("pruned_epoch"), "run": t.user_attrs.get("run"), "error": error})
    return rows


def columns(spec: TuneSpec) -> list[str]:
    return ["number", "state", "value", *(f"params_{p.key}" for p in spec.space), *EXTRA_COLUMNS]


def write_csv(rows: list[dict[str, Any]], spec: TuneSpec, path: Path) -> Path:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns(spec))
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(path, buffer.getvalue())


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def markdown(rows: list[dict[str, Any]], spec: TuneSpec, best: Any | None) -> str:
    cols = columns(spec)
    states = {}
    for r in rows:
        states[r["state"]] = states.get(r["state"], 0) + 1
    lines = [f"# Study {spec.study}", "",
             f"{spec.direction} `{spec.metric}` over {spec.trials} trials ({spec.sampler} sampler, "
             f"{'no pruning' if spec.pruner == 'none' else spec.pruner + ' pruner'}, seed {spec.seed}): "
             + ", ".join(f"{n} {s.lower()}" for s, n in sorted(states.items())), ""]
    if best is not None:
        shown = ", ".join(f"`{k}={_cell(v)}`" for k, v in best.params.items())
        lines += [f"Best: trial {best.number}, {spec.metric} {best.value:.4g}: {shown} "
                  f"(run `{best.user_attrs.get('run')}`; `n2n run best.yaml` reproduces it)", ""]
    lines += ["| " + " | ".join(c.removeprefix("params_") for c in cols) + " |",
              "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def best_trial(study: Any) -> Any | None:
    from optuna.trial import TrialState

    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        return None
    return study.best_trial


def best_yaml(spec: TuneSpec, best: Any, out: Path) -> str:
    """An experiment that ``extends:`` EXP with the tune's overrides and the best values, so
    ``n2n run best.yaml`` resolves to the best trial's config (and its hash)."""
    from n2n.policies.loading import load_experiment

    name = load_experiment(spec.experiment, spec.overrides).name
    values = apply_overrides({}, [*spec.overrides, *overrides_for(best.params)])
    header = (f"# n2n tune: best of study {spec.study} ({spec.metric} {best.value:.6g}, {spec.direction}); "
              f"trial {best.number}, run {best.user_attrs.get('run')}\n")
    exp, out = Path(spec.experiment), out.resolve()
    shared = os.path.commonpath([exp, out]) != exp.anchor  # e.g. both in one project: a relative path
    body = {"extends": os.path.relpath(exp, out) if shared else str(exp), "name": name, **values}
    return header + yaml.safe_dump(body, sort_keys=False, default_flow_style=None)


def save_plots(study: Any, out: Path) -> list[Path]:
    """Optuna's history, intermediate-values and importance plots as PNG (matplotlib); a plot that
    needs more finished trials than there are is left out."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as ovm

    written = []
    for name, plot in (("history", ovm.plot_optimization_history), ("intermediate", ovm.plot_intermediate_values),
                       ("importance", ovm.plot_param_importances)):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ax = plot(study)
        except (ValueError, RuntimeError, ZeroDivisionError):
            continue  # e.g. importances need two finished trials with different values
        fig = getattr(ax, "figure", None) or plt.gcf()
        fig.tight_layout()
        path = out / f"{name}.png"
        with atomic_file(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def write_reports(study: Any, spec: TuneSpec, folder: Path | None = None) -> dict[str, Any]:
    """Every report in ``folder`` (default DIR); returns what was written and the best trial."""
    out = Path(folder or spec.out)
    rows = trial_rows(study, spec)
    best = best_trial(study)
    written = {"csv": write_csv(rows, spec, out / "trials.csv")}
    table = markdown(rows, spec, best)
    written["md"] = atomic_write_text(out / "trials.md", table)
    if best is not None:
        written["best"] = atomic_write_text(out / "best.yaml", best_yaml(spec, best, out))
    written["plots"] = save_plots(study, out)
    return {"written": written, "best": best, "table": table, "rows": rows}
