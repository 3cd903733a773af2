"""Logger plugins. Each is configured from YAML and creates a Lightning logger per stage.

wandb runs offline unless an API key is configured (or ``mode: online`` is set), so nothing
fails on a machine without network. As wandb's reference for ``wandb.init`` recommends for the
jobs of one experiment (train, eval), each stage is a wandb run of job type ``<stage>`` in the
group of its experiment run (``<run name>``); the sweep and the variant are tags and config
values, so the dashboard groups by run and compares variants. The eval stage logs its metrics as
scalars, as a table with a row per scenario and, when it saved predictions, a top-down figure of
a few samples; TensorBoard (when enabled) gets the same scalars, table (as text) and figure.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from n2n.errors import UserError
from n2n.registry import register
from n2n.wandb_mode import resolve_wandb_mode, wandb_key_configured


@dataclass
class LogContext:
    """Where and under which names a stage logs."""

    save_dir: Path
    run_name: str
    stage: str
    group: str | None = None
    tags: list[str] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    variant: str | None = None  # the sweep variant's name; dashboards compare variants by it

    def dashboard_tags(self) -> dict[str, str]:
        """The names a dashboard groups and compares eval results by (``sweep``: the sweep's name)."""
        return {"run": self.run_name, "variant": self.variant or self.run_name, "sweep": self.group or "",
                "stage": self.stage}


@dataclass
class EvalLog:
    """What an eval stage logs: ``eval/<scenario>/<metric>`` scalars, the same figures as a table
    with a row per scenario, and PNG figures by name (logged as ``eval/<name>``)."""

    scalars: dict[str, float]
    columns: list[str]
    rows: list[list[Any]]
    images: dict[str, Path] = field(default_factory=dict)

    def markdown(self) -> str:
        fmt = lambda x: f"{x:.4g}" if isinstance(x, float) else str(x)
        lines = ["| " + " | ".join(self.columns) + " |", "|" + "---|" * len(self.columns)]
        return "\n".join(lines + ["| " + " | ".join(fmt(x) for x in row) + " |" for row in self.rows])


@register("logger", "csv")
class CSVLoggerPlugin:
    """Lightning's CSVLogger: <stage folder>/logs/attempt<k>/metrics.csv (always on; compare reads it)."""

    def __init__(self, flush_logs_every_n_steps: int = 50):
        self.flush = flush_logs_every_n_steps

    def create(self, ctx: LogContext):
        from lightning.pytorch.loggers import CSVLogger

        # one folder per attempt: a resumed stage must not delete the curves logged before the kill
        attempts = sorted((ctx.save_dir / "logs").glob("attempt*")) if (ctx.save_dir / "logs").is_dir() else []
        return CSVLogger(save_dir=str(ctx.save_dir), name="logs", version=f"attempt{len(attempts)}",
                         flush_logs_every_n_steps=self.flush)

    def log_eval(self, ctx: LogContext, record: EvalLog) -> None:
        logger = self.create(ctx)  # hparams.yaml holds the tags, metrics.csv the metrics
        logger.log_hyperparams(ctx.dashboard_tags())
        logger.log_metrics(record.scalars, step=0)
        logger.finalize("success")


@register("logger", "tensorboard")
class TensorBoardLoggerPlugin:
    """TensorBoard event files under <stage folder>/tensorboard (needs the 'tensorboard' extra)."""

    def __init__(self, log_graph: bool = False):
        self.log_graph = log_graph

    def create(self, ctx: LogContext):
        from lightning.pytorch.loggers import TensorBoardLogger

        try:
            return TensorBoardLogger(save_dir=str(ctx.save_dir), name="tensorboard", version="", log_graph=self.log_graph)
        except ModuleNotFoundError:
            raise UserError("logger.tensorboard: the tensorboard package is not installed; "
                            "pip install 'n2n[tensorboard]' or set logger.tensorboard=null") from None

    def log_eval(self, ctx: LogContext, record: EvalLog) -> None:
        import matplotlib.image

        logger = self.create(ctx)  # the HParams tab: one row per run, its tags against its metrics
        logger.log_hyperparams(ctx.dashboard_tags(), metrics=record.scalars)
        writer = logger.experiment
        writer.add_text("eval/metrics", record.markdown(), 0)  # TensorBoard's text tab renders markdown tables
        for name, path in record.images.items():
            writer.add_image(f"eval/{name}", matplotlib.image.imread(str(path))[..., :3], 0, dataformats="HWC")
        logger.finalize("success")


@register("logger", "wandb")
class WandbLoggerPlugin:
    """Weights & Biases. ``mode``: auto (online only with an API key), offline, online, disabled."""

    def __init__(self, mode: Literal["auto", "offline", "online", "disabled"] = "auto", project: str = "n2n",
                 entity: str | None = None, group: str | None = None, tags: Sequence[str] = ()):
        self.mode, self.project, self.entity, self.group, self.tags = mode, project, entity, group, list(tags)

    def resolved_mode(self) -> str:
        return resolve_wandb_mode(self.mode)

    def create(self, ctx: LogContext):
        from lightning.pytorch.loggers import WandbLogger

        os.environ.setdefault("WANDB_SILENT", "true")  # its banners would drown the runner's lines
        mode = self.resolved_mode()
        if mode == "online" and not wandb_key_configured():
            raise UserError("logger.wandb.mode=online needs an API key (wandb login, or WANDB_API_KEY); "
                            "use mode=offline to log locally and `wandb sync` later")
        return WandbLogger(name=f"{ctx.run_name}/{ctx.stage}", project=self.project, entity=self.entity,
                           group=self.group or ctx.run_name, job_type=ctx.stage,
                           tags=[*self.tags, *ctx.tags, *([f"sweep:{ctx.group}"] if ctx.group else []), ctx.stage],
                           save_dir=str(ctx.save_dir), dir=str(ctx.save_dir), mode=mode,
                           config={**ctx.config, "n2n": ctx.dashboard_tags()}, reinit="finish_previous")

    def log_eval(self, ctx: LogContext, record: EvalLog) -> None:
        import wandb

        run = self.create(ctx).experiment
        run.config.update(ctx.dashboard_tags(), allow_val_change=True)
        media: dict[str, Any] = {"eval/metrics": wandb.Table(columns=record.columns, data=record.rows)}
        media.update({f"eval/{name}": wandb.Image(str(path)) for name, path in record.images.items()})
        run.log({**record.scalars, **media})
        run.summary.update(record.scalars)  # the summary feeds wandb's runs table and parallel coordinates
        finish_loggers()


def create_loggers(logger_cfg: dict[str, Any], ctx: LogContext) -> list:
    """Lightning loggers for a stage; CSV comes first, so checkpoints stay in the stage folder."""
    from n2n import registry

    loggers = []
    table = dict(logger_cfg or {})
    table.setdefault("csv", {})
    for name in sorted(table, key=lambda n: n != "csv"):
        params = table[name]
        if params is None:
            continue
        loggers.append(registry.build("logger", name, **params).create(ctx))
    return loggers


def eval_scalars(metrics: dict[str, Any]) -> dict[str, float]:
    """``eval/<scenario>/<metric>`` for each numeric entry of an eval stage's metrics.json."""
    return {f"eval/{scenario}/{name}": float(value)
            for scenario, row in _scenario_rows(metrics).items()
            for name, value in row.items() if _number(value)}


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _scenario_rows(metrics: Mapping[str, Any]) -> dict[str, Mapping[str, Any]]:
    return {s: row for s, row in metrics.items() if not s.startswith("_") and isinstance(row, Mapping)}


def eval_table(metrics: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """Columns and rows of the eval table: a row per scenario (``all`` last), a column per metric."""
    from n2n.analysis.metrics import scenario_order

    rows = _scenario_rows(metrics)
    names = list(dict.fromkeys(k for row in rows.values() for k, v in row.items() if _number(v) and k != "n"))
    columns = ["scenario", *names, "n"]
    body = [[scen, *(float(rows[scen][k]) if _number(rows[scen].get(k)) else None for k in names),
             int(rows[scen].get("n") or 0)] for scen in scenario_order(rows)]
    return columns, body


EVAL_FIGURE = "topdown"  # logged as eval/topdown, written as topdown.png in the stage folder
EVAL_FIGURE_SAMPLES = 3


def eval_figures(ctx: LogContext) -> dict[str, Path]:
    """A top-down figure of a few close encounters from the eval stage's ``predictions.npz``,
    written beside it; none where the stage saved no predictions."""
    from n2n.analysis.predictions import load_predictions
    from n2n.analysis.report import topdown_from_predictions
    from n2n.io import atomic_write_bytes

    path = ctx.save_dir / "predictions.npz"
    if not path.is_file():
        return {}
    png = topdown_from_predictions({ctx.variant or ctx.run_name: load_predictions(path)}, EVAL_FIGURE_SAMPLES)
    return {EVAL_FIGURE: atomic_write_bytes(ctx.save_dir / f"{EVAL_FIGURE}.png", png)} if png else {}


def log_eval_metrics(logger_cfg: dict[str, Any], ctx: LogContext, metrics: dict[str, Any]) -> None:
    """Log an eval stage's per-scenario metrics to the run's loggers, tagged with the run, its
    variant and its sweep, so dashboards compare variants without n2n's own report: scalars for
    every logger, and for the dashboards (wandb, TensorBoard) a table and the stage's figure."""
    from n2n import registry

    table = {name: params for name, params in {"csv": {}, **dict(logger_cfg or {})}.items() if params is not None}
    columns, rows = eval_table(metrics)
    record = EvalLog(eval_scalars(metrics), columns, rows,
                     eval_figures(ctx) if set(table) - {"csv"} else {})  # the CSV log holds no image
    for name, params in table.items():
        registry.build("logger", name, **params).log_eval(ctx, record)


def finish_loggers() -> None:
    """Close a wandb run between runs in one process (Lightning does not)."""
    import sys

    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish()
