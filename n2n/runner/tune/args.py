"""The ``n2n tune`` command line: its options, and the checked TuneSpec they describe."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.runner.tune.study import DIRECTIONS, PRUNERS, SAMPLERS, TuneSpec, storage_url


def add_tune_arguments(p: argparse.ArgumentParser) -> None:
    from n2n.runner.launchers import DEFAULT_LAUNCHER, LAUNCHER_HELP, launcher_name

    p.add_argument("experiment", help="experiment YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides applied to every trial")
    p.add_argument("--space", required=True, help="search space YAML: dotted key -> {type: float|int|categorical, "
                                                  "low, high, log, step, choices}")
    p.add_argument("--trials", type=int, required=True, help="trials in the study, counted over every worker")
    p.add_argument("--out", required=True, help="stage store, trial runs, study.db and the reports")
    p.add_argument("--metric", default="val/ade", help="a metric of the final stage's last validation "
                                                       "(default: val/ade)")
    p.add_argument("--direction", choices=DIRECTIONS, default="minimize")
    p.add_argument("--sampler", choices=SAMPLERS, default="tpe", help="default: tpe")
    p.add_argument("--pruner", choices=PRUNERS, default="median", help="default: median")
    p.add_argument("--seed", type=int, default=0, help="the sampler's seed (the experiment's is seed=...)")
    p.add_argument("--storage", help="Optuna storage: an RDB URL (sqlite:///F, postgresql://...) or a journal "
                                     "file (journal:PATH); default sqlite:///OUT/study.db")
    p.add_argument("--study", help="study name (default: the experiment's name)")
    p.add_argument("--launcher", type=launcher_name, metavar="NAME",
                   help=f"{LAUNCHER_HELP}, as n2n sweep's (default: {DEFAULT_LAUNCHER})")
    p.add_argument("--parallel", type=int, help="workers (local: at once, default one per GPU, else 1; "
                                                "submitit: array tasks; default min(trials, 4) for a launcher "
                                                "that does not say how many jobs it runs at once)")
    p.add_argument("--launcher-param", action="append", default=[], metavar="KEY=VALUE",
                   help="a launcher parameter, e.g. partition=gpu or cluster=local (repeatable)")


def launcher_params(name: str, items: list[str]) -> dict[str, Any]:
    from n2n.config.loader import parse_overrides
    from n2n.config.schema import Validator

    raw = {".".join(keys): value for keys, value in parse_overrides(items)}
    return Validator("--launcher-param").plugin_params("launcher", name, raw, "launcher")


def launcher_settings(name: str, items: list[str], parallel: int | None) -> dict[str, Any]:
    """``{name, **params}`` as a sweep's ``launcher:`` section; ``--parallel`` also sets a launcher's
    own ``parallel`` parameter where it has one (local: the worker processes at once)."""
    from n2n import registry

    params = launcher_params(name, items)
    if parallel is not None and "parallel" in registry.signature_params("launcher", name) \
            and params.get("parallel") is None:  # --launcher-param parallel=K, given, wins
        params["parallel"] = parallel
    return {"name": name, **params}


def spec_from_args(args: argparse.Namespace) -> tuple[TuneSpec, dict[str, Any]]:
    """The study's spec and its launcher, checked before anything runs: experiment, space, names,
    trial count, the launcher's parameters."""
    from n2n.policies.loading import load_experiment
    from n2n.runner.pipeline import check_run_name
    from n2n.runner.tune.space import load_space

    if args.trials < 1:
        raise UserError(f"--trials: expected at least 1, got {args.trials}")
    if args.parallel is not None and args.parallel < 1:
        raise UserError(f"--parallel: expected at least 1, got {args.parallel}")
    exp = load_experiment(args.experiment, args.overrides)
    study = args.study or exp.name
    check_run_name(study)  # the trials' run names start with it
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    spec = TuneSpec(experiment=str(Path(args.experiment).resolve()), overrides=list(args.overrides),
                    space=load_space(args.space), trials=args.trials, out=str(out),
                    storage=storage_url(out, args.storage), study=study, metric=args.metric,
                    direction=args.direction, sampler=args.sampler, pruner=args.pruner, seed=args.seed)
    from n2n.runner.launchers import DEFAULT_LAUNCHER

    return spec, launcher_settings(args.launcher or DEFAULT_LAUNCHER, args.launcher_param, args.parallel)
