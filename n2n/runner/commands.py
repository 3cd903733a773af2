"""``n2n run`` and ``n2n sweep``."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from n2n.config import load_experiment
    from n2n.runner.pipeline import RunOptions, check_run_name, run_experiment

    exp = load_experiment(args.experiment, args.overrides)
    name = args.name or f"{exp.name}-s{exp.cfg['seed']}"
    check_run_name(name)
    only = [s.strip() for s in args.stages.split(",") if s.strip()] if args.stages else None
    started = time.time()
    record = run_experiment(exp.cfg, RunOptions(out=Path(args.out), run_name=name, variant=exp.name, force=args.force),
                            only=only)
    if record.status != "done":
        sys.stderr.write(f"n2n: run {name} failed: {record.error}\n")
        return 1
    print(f"run {name} done in {time.time() - started:.1f}s: {Path(args.out) / 'runs' / name}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from n2n.runner.sweep import format_plan, load_sweep, run_sweep

    sweep = load_sweep(args.sweep, args.overrides, out=args.out, force=args.force, launcher=args.launcher)
    if args.dry_run:
        print(format_plan(sweep))
        return 0
    started = time.time()
    results, csv_path = run_sweep(sweep)
    failed = [r for r in results if r["status"] != "done"]
    for r in failed:
        sys.stderr.write(f"n2n: run {r['run']} failed: {r['error']}\n")
    print(f"sweep {sweep.name}: {len(results) - len(failed)}/{len(results)} runs done in "
          f"{time.time() - started:.1f}s; results: {csv_path}")
    return 1 if failed else 0


def add_commands(sub) -> None:
    p = sub.add_parser("run", help="run an experiment's stages (teacher, pretrain, finetune, eval)")
    p.add_argument("experiment", help="experiment YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides, e.g. model.text=null")
    p.add_argument("--out", default="runs", help="stage store and run records (default: runs)")
    p.add_argument("--force", action="store_true", help="retrain this run's stages even if finished")
    p.add_argument("--stages", help="run up to these stages (e.g. teacher); upstream stages are reused or trained")
    p.add_argument("--name", help="run name (default: <experiment>-s<seed>)")
    p.set_defaults(func=_run)

    p = sub.add_parser("sweep", help="run a grid of variants, sharing the stages they have in common")
    p.add_argument("sweep", help="sweep YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides applied to every run")
    p.add_argument("--out", default="runs", help="stage store, run records and results.csv (default: runs)")
    p.add_argument("--dry-run", action="store_true", help="print the runs and stages; train nothing")
    p.add_argument("--launcher", choices=["local", "submitit"], help="override the sweep file's launcher")
    p.add_argument("--force", action="store_true", help="retrain every stage once")
    p.set_defaults(func=_sweep)
