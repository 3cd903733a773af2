"""Logger plugins. Each is configured from YAML and creates a Lightning logger per stage.

wandb runs offline unless an API key is configured (or ``mode: online`` is set), so nothing
fails on a machine without network; a sweep's name becomes the wandb group, so its variants
group together on the dashboard.
"""
from __future__ import annotations

import netrc
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

from n2n.errors import UserError
from n2n.registry import register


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
        """The names a dashboard groups and compares eval results by."""
        return {"run": self.run_name, "variant": self.variant or self.run_name, "group": self.group or ""}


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

    def log_eval(self, ctx: LogContext, metrics: dict[str, float]) -> None:
        logger = self.create(ctx)  # hparams.yaml holds the tags, metrics.csv the metrics
        logger.log_hyperparams(ctx.dashboard_tags())
        logger.log_metrics(metrics, step=0)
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

    def log_eval(self, ctx: LogContext, metrics: dict[str, float]) -> None:
        logger = self.create(ctx)  # the HParams tab: one row per run, its tags against its metrics
        logger.log_hyperparams(ctx.dashboard_tags(), metrics=metrics)
        logger.finalize("success")


def wandb_key_configured() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


@register("logger", "wandb")
class WandbLoggerPlugin:
    """Weights & Biases. ``mode``: auto (online only with an API key), offline, online, disabled."""

    def __init__(self, mode: Literal["auto", "offline", "online", "disabled"] = "auto", project: str = "n2n",
                 entity: str | None = None, group: str | None = None, tags: Sequence[str] = ()):
        self.mode, self.project, self.entity, self.group, self.tags = mode, project, entity, group, list(tags)

    def resolved_mode(self) -> str:
        if self.mode == "auto":
            return "online" if wandb_key_configured() else "offline"
        return self.mode

    def create(self, ctx: LogContext):
        from lightning.pytorch.loggers import WandbLogger

        os.environ.setdefault("WANDB_SILENT", "true")  # its banners would drown the runner's lines
        mode = self.resolved_mode()
        if mode == "online" and not wandb_key_configured():
            raise UserError("logger.wandb.mode=online needs an API key (wandb login, or WANDB_API_KEY); "
                            "use mode=offline to log locally and `wandb sync` later")
        return WandbLogger(name=f"{ctx.run_name}/{ctx.stage}", project=self.project, entity=self.entity,
                           group=self.group or ctx.group, tags=[*self.tags, *ctx.tags, ctx.stage],
                           save_dir=str(ctx.save_dir), dir=str(ctx.save_dir), mode=mode,
                           config=ctx.config, reinit="finish_previous")

    def log_eval(self, ctx: LogContext, metrics: dict[str, float]) -> None:
        run = self.create(ctx).experiment  # the summary feeds wandb's runs table and parallel coordinates
        run.config.update(ctx.dashboard_tags(), allow_val_change=True)
        run.summary.update(metrics)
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
            for scenario, row in metrics.items() if not scenario.startswith("_") and isinstance(row, dict)
            for name, value in row.items() if isinstance(value, (int, float)) and not isinstance(value, bool)}


def log_eval_metrics(logger_cfg: dict[str, Any], ctx: LogContext, metrics: dict[str, Any]) -> None:
    """Log an eval stage's per-scenario metrics to the run's loggers, tagged with the run, its
    variant and its sweep group, so dashboards compare variants without n2n's own report."""
    from n2n import registry

    scalars = eval_scalars(metrics)
    table = dict(logger_cfg or {})
    table.setdefault("csv", {})
    for name, params in table.items():
        if params is not None:
            registry.build("logger", name, **params).log_eval(ctx, scalars)


def finish_loggers() -> None:
    """Close a wandb run between runs in one process (Lightning does not)."""
    import sys

    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish()
