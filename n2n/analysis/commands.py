"""``n2n eval``, ``n2n attention`` and ``n2n compare``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.progress import add_progress_flag, progress_bar


def _min_gt_norm(text: str) -> float | str:
    if text == "step":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres (a number >= 0) or 'step', got '{text}'") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got '{text}'") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def step_length(dataset: Any) -> float:
    """One step of the (strided) trajectory in metres: CityWalker's AOE exclusion threshold."""
    info = getattr(dataset, "info", None)
    spacing = getattr(info, "metric_waypoint_spacing", None)
    if not spacing:
        raise UserError("--min-gt-norm step needs the dataset's metric_waypoint_spacing (dataset.yaml); "
                        "give the threshold in metres instead")
    return float(spacing) * int(getattr(info, "stride", 1) or 1)


# ----------------------------------------------------------------------------- eval

def _eval(args: argparse.Namespace) -> int:
    from n2n.analysis.evaluate import evaluate, format_metrics_table, load_run, write_metrics
    from n2n.analysis.metrics import DEFAULT_METRICS

    run = load_run(args.run, args.data)
    eval_cfg = run.cfg.get("eval") or {}
    split = args.split or eval_cfg.get("split") or "test"
    names = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics \
        else list(eval_cfg.get("metrics") or DEFAULT_METRICS)
    params: dict[str, dict[str, Any]] = {}
    if args.min_gt_norm is not None and "aoe" in names:
        value = step_length(run.dataset) if args.min_gt_norm == "step" else float(args.min_gt_norm)
        params["aoe"] = {"min_gt_norm": value}
    if args.radius is not None and "collision" in names:
        params["collision"] = {"radius": args.radius}
    out = Path(args.out)
    with progress_bar(f"eval {split}", enabled=not args.no_progress) as bar:
        result = evaluate(run.net, run.cfg, run.dataset, split=split, metrics=names,
                          batch_size=args.batch_size or int(eval_cfg.get("batch_size") or 64), device=args.device,
                          save_predictions=args.save_predictions, metric_params=params,
                          info={"checkpoint": str(run.artifact.path)}, bar=bar)
    write_metrics(result, out / "metrics.json")
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        print(f"{run.label}: split '{split}' of {run.dataset.root}")
        print(format_metrics_table(result, names))
        print(f"\nwrote {out / 'metrics.json'}" + (f" and {args.save_predictions}" if args.save_predictions else ""))
    return 0


# ----------------------------------------------------------------------------- attention

def _attention(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out {out}: the figure is written as PNG; give a file name ending in .png")
    if (args.traj is None) != (args.frame is None):
        raise UserError("--traj and --frame go together (a sample is a trajectory and a frame)")
    from n2n.analysis.attention_figure import attention_figure
    from n2n.analysis.attention_samples import check_sample, choose_samples, score_candidates
    from n2n.analysis.evaluate import load_run, split_samples

    # steps: load each run, pick the samples, each run's maps
    with progress_bar("attention", 2 * len(args.runs) + 1, not args.no_progress) as bar:
        runs = []
        for path in args.runs:
            bar.describe(f"attention: loading {path}")
            runs.append(load_run(path, args.data))
            bar.advance()
        bar.describe("attention: choosing samples")
        first = split_samples(runs[0].dataset, args.split)
        if args.traj is not None:
            check_sample(first, args.traj, args.frame)
            keys = [(args.traj, int(args.frame))]
        else:
            picks = choose_samples(score_candidates(first, runs[0].dataset.scenes()), args.samples)
            keys = [(c.traj, c.frame) for c in picks]
        bar.advance()
        fig = attention_figure(runs, keys, args.method, args.split, args.device, args.panel_px, bar=bar)
    fig.save(out)
    print(f"wrote {out} ({fig.width_px}x{fig.height_px} px): {', '.join(f'{t} @ {f}' for t, f in keys)}")
    print(fig.caption)
    return 0


# ----------------------------------------------------------------------------- compare

def _compare(args: argparse.Namespace) -> int:
    from n2n.analysis.compare import compare, compare_summary

    with progress_bar("compare", enabled=not args.no_progress) as bar:
        res = compare(args.dirs, args.out, report=not args.no_report, device=args.device,
                      attention_samples=args.attention_samples, topdown_samples=args.topdown_samples,
                      reference=args.reference, bar=bar)
    print(compare_summary(res))
    if args.wandb:
        from n2n.analysis.dashboards import log_compare

        print(f"logged Table 1, its plots and the report to wandb: {log_compare(res)}")
    return 0


def add_commands(subparsers: Any) -> None:
    p = subparsers.add_parser("eval", help="evaluate a Student offline: ADE, FDE, AOE, collision per scenario",
                              description="Evaluate a Student checkpoint (run folder, stage folder or model.pt) "
                                          "goal-directed on a dataset split; writes metrics.json.")
    p.add_argument("run", metavar="RUN_OR_CKPT", help="run folder, stage folder or model.pt")
    p.add_argument("--data", metavar="DIR", help="a GNM-format folder (default: the dataset the run was trained on)")
    p.add_argument("--split", default=None, help="split to evaluate (default: the run's eval.split, else test)")
    p.add_argument("--out", default=".", metavar="DIR", help="where metrics.json goes (default: .)")
    p.add_argument("--save-predictions", metavar="FILE", help="also write predictions, truth and pedestrians (.npz)")
    p.add_argument("--min-gt-norm", type=_min_gt_norm, default=None, metavar="M",
                   help="AOE: skip samples whose final true waypoint is at most M metres ('step': one "
                        "step); default 1 (CityWalker's rule); 0: no exclusion")
    p.add_argument("--radius", type=_positive, default=None, metavar="R", help="collision radius in metres (default 0.5)")
    p.add_argument("--metrics", default=None, help="comma-separated metric plugins (default: the run's eval.metrics)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:1 or auto (default)")
    p.add_argument("--json", action="store_true", help="print metrics.json instead of the table")
    add_progress_flag(p)
    p.set_defaults(func=_eval)

    p = subparsers.add_parser("attention", help="attention maps and projected trajectories of runs (Figure 4)",
                              description="The current frame with each model's vision-encoder last-layer map "
                                          "(Jet, red highest) and its predicted and true waypoints.")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders, stage folders or model.pt files")
    p.add_argument("--data", metavar="DIR", help="a GNM-format folder (default: each run's own dataset)")
    p.add_argument("--split", default="test")
    p.add_argument("--traj", help="trajectory name (with --frame); default: a sample with a person near the path")
    p.add_argument("--frame", type=int, help="frame index t within --traj")
    p.add_argument("--samples", type=int, default=1, help="without --traj: N samples chosen per scenario (rows)")
    p.add_argument("--method", choices=("gradcam", "activation"), default="gradcam",
                   help="gradcam: w.r.t. the norm of the predicted waypoints (default); activation: mean activation")
    p.add_argument("--out", required=True, metavar="FIG.png")
    p.add_argument("--panel-px", type=int, default=320, help="width of one panel in pixels")
    p.add_argument("--device", default="auto")
    add_progress_flag(p)
    p.set_defaults(func=_attention)

    p = subparsers.add_parser("compare", help="Table 1 for any runs or sweeps, with plots and an HTML report",
                              description="Mean ± std and 95% CI over seeds per variant and scenario from sweep folders "
                                          "(results.csv) and/or run folders (run.json).")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="sweep folders or run folders")
    p.add_argument("--out", default="compare", metavar="REPORT_DIR", help="output folder (default: ./compare)")
    p.add_argument("--no-report", action="store_true", help="tables and PNG plots only, no report.html")
    p.add_argument("--attention-samples", type=int, default=2, help="rows of the report's attention grid")
    p.add_argument("--topdown-samples", type=int, default=3, help="top-down trajectory plots in the report")
    p.add_argument("--device", default="auto", help="device for the report's attention maps")
    p.add_argument("--reference", metavar="VARIANT", default=None,
                   help="add each other variant's paired difference against VARIANT (per seed, 95%% CI)")
    p.add_argument("--wandb", action="store_true", help="also log Table 1 as a wandb Table and the report as an "
                                                         "artifact (offline unless an API key is configured)")
    add_progress_flag(p)
    p.set_defaults(func=_compare)
