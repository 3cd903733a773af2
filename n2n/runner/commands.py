"""``n2n run``, ``n2n sweep`` and ``n2n tune``."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from n2n.policies.loading import load_experiment
    from n2n.runner.pipeline import RunOptions, check_run_name, run_experiment

    exp = load_experiment(args.experiment, args.overrides)
    name = args.name or f"{exp.name}-s{exp.cfg['seed']}"
    check_run_name(name)
    only = [s.strip() for s in args.stages.split(",") if s.strip()] if args.stages else None
    if args.dry_run:
        print(format_run_plan(exp, name, Path(args.out), only))
        return 0
    started = time.time()
    record = run_experiment(exp, RunOptions(out=Path(args.out), run_name=name, variant=exp.name, force=args.force),
                            only=only)
    if record.status != "done":
        sys.stderr.write(f"n2n: run {name} failed: {record.error}\n")
        return 1
    print(f"run {name} done in {time.time() - started:.1f}s: {Path(args.out) / 'runs' / name}")
    return 0


def format_run_plan(exp, name: str, out: Path, only: list[str] | None) -> str:
    """The stages `n2n run` would run, with their hashes and whether each is reused or trained."""
    from n2n.runner.pipeline import select_stages, stage_status
    from n2n.runner.plan import plan_stages
    from n2n.runner.eval_stage import plan_fingerprint

    fingerprint, note = plan_fingerprint(exp.cfg)
    plans = select_stages(plan_stages(exp.cfg, fingerprint, exp.policy), only)
    verdict = {"done": "reuse (finished)", "partial": "resume from its checkpoint", "failed": "retry (failed before)",
               "running": "train (another run may hold it)", "new": "train"}
    lines = [f"run {name}: policy {exp.cfg['policy']['name']}, {len(plans)} stages, store {out}"]
    if note:
        lines.append(f"  {note}")
    for p in plans:
        what = verdict[stage_status(out / "stages" / p.folder_name)]
        what = what if p.trains else what.replace("train", "evaluate")
        needs = f" <- {', '.join(p.upstream)}" if p.upstream else ""
        lines.append(f"  {p.folder_name:<22} {what}{needs}")
    return "\n".join(lines)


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


def _tune(args: argparse.Namespace) -> int:
    from n2n.runner.tune.worker import run_tune
    from n2n.runner.tune.args import spec_from_args
    from n2n.runner.tune.report import write_reports

    spec, launcher = spec_from_args(args)
    started = time.time()
    study = run_tune(spec, launcher, args.parallel)
    report = write_reports(study, spec)
    print(report["table"], end="")
    best = report["best"]
    states = [r["state"] for r in report["rows"]]
    print(f"tune {spec.study}: {states.count('COMPLETE')} complete, {states.count('PRUNED')} pruned, "
          f"{states.count('FAIL')} failed in {time.time() - started:.1f}s; table: {report['written']['csv']}")
    if best is None:
        sys.stderr.write(f"n2n: tune {spec.study}: no trial finished\n")
        return 1
    print(f"best: trial {best.number}, {spec.metric} {best.value:.4g}; n2n run {report['written']['best']} "
          f"reproduces it (its stages: {Path(args.out) / 'runs' / best.user_attrs.get('run', '')})")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from n2n.errors import UserError
    from n2n.runner.pipeline import STAGE_RECORD, damaged_artifacts
    from n2n.runner.tables import damaged_tables
    from n2n.io import read_json_or_none

    store = Path(args.dir) / "stages"
    if not store.is_dir():
        raise UserError(f"runs verify: {args.dir} has no stages/ folder; give the --out folder of n2n run or n2n sweep")
    checked, bad = 0, 0
    for folder in sorted(p for p in store.iterdir() if p.is_dir()):
        record = read_json_or_none(folder / STAGE_RECORD) or {}
        if record.get("status") != "done":
            continue
        checked += 1
        problems = damaged_artifacts(folder, record) + damaged_tables(folder, record)
        if problems:
            bad += 1
            print(f"damaged  {folder.name}: {'; '.join(problems)}")
        elif args.verbose:
            print(f"ok       {folder.name}")
    print(f"{checked} finished stages checked, {bad} damaged" +
          ("; a rerun retrains them (or rebuilds a damaged table from its Teacher)" if bad else ""))
    return 1 if bad + _verify_results(Path(args.dir)) else 0


def _verify_results(store: Path) -> int:
    """results.csv and every run's metrics.json against its predictions.npz, as ``n2n compare``
    checks them (n2n.analysis.verify); prints a line per problem and returns their count."""
    from n2n.analysis.compare import collect, find_runs, read_results_csv
    from n2n.errors import UserError

    csv_path = store / "results.csv"
    try:
        if not (csv_path.is_file() and read_results_csv(csv_path)) and not any(r.metrics_file() for r in find_runs(store)):
            return 0  # nothing evaluated yet
        report = collect([store]).verification
    except UserError as exc:  # a results.csv or metrics.json that no longer parses is damage too
        print(f"unreadable  {exc}")
        return 1
    for m in report.mismatches:
        print(f"mismatch    {m.text()}")
    for u in report.unverified:
        print(f"unverified  {u.text()}")
    print(f"{report.checked} values in results.csv and metrics.json checked against predictions.npz: "
          f"{len(report.mismatches)} differ, {len(report.unverified)} run(s) unverified")
    return len(report.mismatches) + len(report.unverified)


def add_commands(sub) -> None:
    from n2n.runner.launchers import LAUNCHER_HELP, launcher_name

    runs = sub.add_parser("runs", help="inspect a run store")
    runs_sub = runs.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = runs_sub.add_parser("verify", help="check every finished stage's artifacts against their recorded size and "
                                           "checksum, and results.csv and each run's metrics.json against its "
                                           "predictions.npz (exit 1 if any is damaged or differs)")
    p.add_argument("dir", help="the store: the --out folder of n2n run or n2n sweep")
    p.add_argument("-v", "--verbose", action="store_true", help="also list the intact stages")
    p.set_defaults(func=_verify)

    p = sub.add_parser("run", help="run an experiment's stages (its policy's, then eval)")
    p.add_argument("experiment", help="experiment YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides, e.g. model.text=null")
    p.add_argument("--out", default="runs", help="stage store and run records (default: runs)")
    p.add_argument("--force", action="store_true", help="retrain this run's stages even if finished")
    p.add_argument("--stages", help="run up to these stages (e.g. teacher); upstream stages are reused or trained")
    p.add_argument("--name", help="run name (default: <experiment>-s<seed>)")
    p.add_argument("--dry-run", action="store_true", help="print the stage plan (hashes, reuse, what would train); "
                                                          "train nothing")
    p.set_defaults(func=_run)

    p = sub.add_parser("sweep", help="run a grid of variants, sharing the stages they have in common")
    p.add_argument("sweep", help="sweep YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides applied to every run")
    p.add_argument("--out", default="runs", help="stage store, run records and results.csv (default: runs)")
    p.add_argument("--dry-run", action="store_true", help="print the runs and stages; train nothing")
    p.add_argument("--launcher", type=launcher_name, metavar="NAME",
                   help=f"override the sweep file's launcher: {LAUNCHER_HELP}")
    p.add_argument("--force", action="store_true", help="retrain every stage once")
    p.set_defaults(func=_sweep)

    from n2n.runner.tune.args import add_tune_arguments

    p = sub.add_parser("tune", help="hyper-parameter search with Optuna; every trial is a run in the store")
    add_tune_arguments(p)
    p.set_defaults(func=_tune)
