"""The coverage of n2n's 95% intervals, measured by simulating studies shaped like a finished sweep.

    python benchmarks/bench_coverage.py [SWEEP_DIR] [--studies 2000] [--metric ade] [--reference V]
    python benchmarks/bench_coverage.py --grid    # the calibration over components no sweep showed

SWEEP_DIR defaults to the demo's (runs/demo). From its predictions the variance components of
every variant's cells (training seeds, test trajectories, their interaction, and the windows'
own noise and correlation along a trajectory) and of every variant's paired difference against
the reference are estimated (n2n.analysis.coverage). For each, studies of k = 2, 3, 5, 10 seeds
on 15 and 60 test trajectories are simulated with that shape and a known mean, and the share
whose interval covers it is printed; the target is every figure within [93%, 97%]. For two and
three seeds, n2n's calibrated fiducial interval beside the fiducial at its nominal level and
Satterthwaite's df (what it printed before). Beside them,
at the demo's own structure, the intervals n2n printed before (a bootstrap of seeds and windows,
and a Student-t over seed means) on the same simulated studies. Then the closed loop's success
rates: seeds crossed with episodes, Bernoulli with logit-normal seed and episode effects, over a
grid that spans the demo's and the study's policies, and the closed loop's paired differences of
success rates between two such policies on shared episodes. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

TARGET = (0.93, 0.97)
SEEDS = (2, 3, 5, 10)
TRAJECTORIES = (15, 60)
# success rate p, seed and episode sd on the logit scale: CityWalker-like seeds (1, 46, 17 of 50)
# need a seed sd near 2
BINARY = ((0.0, 1.5, 1.0, "p≈0.50, seeds vary widely"), (2.5, 0.3, 1.0, "p≈0.89, seeds agree"),
          (1.0, 0.5, 1.0, "p≈0.69"), (0.0, 2.0, 0.5, "CityWalker-like"), (-2.0, 0.5, 1.0, "p≈0.15"),
          (-3.0, 0.5, 1.0, "p≈0.06"))
# the closed loop's paired differences (indices into BINARY): apart, level, rare events
PAIRS = ((0, 2), (1, 2), (3, 0), (4, 5), (2, 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", default="runs/demo")
    ap.add_argument("--studies", type=int, default=2000)
    ap.add_argument("--metric", default="ade")
    ap.add_argument("--reference", default="narrate2nav")
    ap.add_argument("--old-studies", type=int, default=400, help="studies for the previous methods (slow)")
    ap.add_argument("--grid", action="store_true",
                    help="only the calibration's grid: balanced normal studies over components no sweep showed")
    args = ap.parse_args()
    if args.grid:
        return grid(args.studies)

    from n2n.analysis.compare import find_runs
    from n2n.analysis.coverage import (BinaryShape, binary_coverage, coverage, crossed_method, paired_binary_coverage,
                                       run_windows, seed_t_method, sweep_shapes, unit_coverage,
                                       window_bootstrap_method)

    t0 = time.time()
    runs = [r for r in find_runs(Path(args.sweep)) if r.trial is None]
    cells, pairs = sweep_shapes(run_windows(runs, args.metric), args.reference)
    if not cells:
        raise SystemExit(f"{args.sweep}: no variant with 2 seeds and predictions; run `make demo` first")
    print(f"Coverage of n2n's 95% intervals ({args.metric}, scenario all), {args.studies} simulated studies a cell")
    print(f"Shapes from {args.sweep}; {platform.processor() or platform.machine()}, load {os.getloadavg()[0]:.1f}")
    print()
    print("| shape | seed sd | trajectory sd | seed×traj sd | window sd | window ρ | windows |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for s in cells + pairs:
        print(f"| {s.label} | {s.seed_sd:.4f} | {s.unit_sd:.4f} | {s.interaction_sd:.4f} | {s.window_sd:.4f} | "
              f"{s.window_rho:.2f} | {s.windows} |")
    print()
    head = [f"k={k}, J={j}" for k in SEEDS for j in TRAJECTORIES]
    print("| crossed interval | " + " | ".join(head) + " |")
    print("|---|" + "---:|" * len(head))
    outside = []
    crossed = {}   # (shape, k, J) -> n2n's coverage, reused below beside the methods it replaced
    for kind, shapes in (("cell", cells), ("paired", pairs)):
        for s in shapes:
            figs = []
            for k in SEEDS:
                for j in TRAJECTORIES:
                    c = crossed[(s.label, k, j)] = unit_coverage(s, k, j, args.studies, seed=k * 100 + j)
                    ok = TARGET[0] <= c.rate <= TARGET[1]
                    figs.append(c.text() + ("" if ok else " ✗"))
                    if not ok:
                        outside.append(f"{kind} {s.label} k={k} J={j}: {c.text()}")
            print(f"| {kind}: {s.label} | " + " | ".join(figs) + " |")
    print()
    print(f"{len(outside)} of {len(head) * (len(cells) + len(pairs))} outside [93%, 97%]" +
          (": " + "; ".join(outside) if outside else ""))
    print()
    print("Two and three seeds: n2n's calibrated fiducial interval beside the fiducial interval at its nominal level "
          "(what n2n printed at two seeds before) and Satterthwaite's df (corrected, as from 4 seeds; what n2n "
          "printed at three seeds before):")
    variants = (("calibrated", True, True), ("nominal fiducial", True, False), ("Satterthwaite", False, True))
    print("| shape | " + " | ".join(f"k={k}, J={j}: {name}" for k in (2, 3) for j in TRAJECTORIES
                                   for name, _, _ in variants) + " |")
    print("|---|" + "---:|" * (2 * len(TRAJECTORIES) * len(variants)))
    spans = {name: [1.0, 0.0] for name, _, _ in variants}
    for s in cells + pairs:
        figs = []
        for k in (2, 3):
            for j in TRAJECTORIES:
                for name, fid, cal in variants:
                    c = (crossed[(s.label, k, j)] if fid and cal else
                         unit_coverage(s, k, j, args.studies, seed=k * 100 + j, fiducial=fid, calibrated=cal))
                    spans[name] = [min(spans[name][0], c.rate), max(spans[name][1], c.rate)]
                    figs.append(c.text())
        print(f"| {s.label} | " + " | ".join(figs) + " |")
    print("at two and three seeds: " + "; ".join(f"{name} {100 * lo:.1f}-{100 * hi:.1f}%"
                                                 for name, (lo, hi) in spans.items()))
    print()
    print(f"The same studies at the demo's structure (J=15, windows simulated), {args.old_studies} studies a cell:")
    print("| shape | k | crossed (n2n) | seeds × windows bootstrap (before) | Student-t over seed means |")
    print("|---|---:|---:|---:|---:|")
    for s in cells[:2] + pairs[:1]:
        for k in (2, 3):
            figs = [coverage(s, k, 15, args.old_studies, method, seed=7 + k).text()
                    for method in (crossed_method, window_bootstrap_method, seed_t_method)]
            print(f"| {s.label} | {k} | " + " | ".join(figs) + " |")
    print()
    print(f"Closed-loop success rates (seeds × episodes, one episode set), {args.studies // 2} studies a cell;")
    print("k=1: the Wilson interval, covering that one trained model's own rate")
    kb = (1, 2, 3, 5, 10)
    print("| success | " + " | ".join(f"k={k}, E={e}" for k in kb for e in (10, 50)) + " |")
    print("|---|" + "---:|" * (2 * len(kb)))
    for m, sa, sb, label in BINARY:
        shape = BinaryShape(m, sa, sb, label)
        figs = [binary_coverage(shape, k, e, args.studies // 2, seed=k * 10 + e).text() for k in kb for e in (10, 50)]
        print(f"| {label} (p={shape.true_rate():.2f}) | " + " | ".join(figs) + " |")
    print()
    print(f"Closed-loop paired differences of success rates (variant − reference, seeds paired by label, the same "
          f"episodes), {args.studies // 2} studies a cell; shared: one episode effect for both policies")
    kp = (2, 3, 5)
    print("| pair (Δ) | " + " | ".join(f"k={k}, E={e}" for k in kp for e in (20, 50)) + " |")
    print("|---|" + "---:|" * (2 * len(kp)))
    for a, b in PAIRS:
        va, vb = BinaryShape(*BINARY[a]), BinaryShape(*BINARY[b])
        figs = [paired_binary_coverage(va, vb, k, e, args.studies // 2, seed=k * 100 + e).text() for k in kp
                for e in (20, 50)]
        print(f"| {va.label} − {vb.label} ({va.true_rate() - vb.true_rate():+.2f}) | " + " | ".join(figs) + " |")
    print(f"\n{time.time() - t0:.0f} s")


GRID_SEEDS = (2, 3)
GRID_TRAJECTORIES = (3, 5, 15, 60)
GRID_SHARES = tuple((d, c) for c in (0.0, 0.1, 0.3, 0.5) for d in (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.98) if c <= 1 - d)


def grid(studies: int) -> None:
    """The calibrated interval at two and three seeds on balanced normal studies (their mean
    squares drawn directly) over a grid of components: the seed term's share of the variance
    beyond the residual's (d) and the residual term's share (c), on 3-60 test units (3: a
    scenario's trajectories)."""
    from n2n.analysis.coverage import share_coverage

    t0 = time.time()
    print(f"Coverage of the calibrated interval over a grid of components, {studies} balanced normal studies a cell")
    print(f"{platform.processor() or platform.machine()}, load {os.getloadavg()[0]:.1f}")
    head = [f"d={d:g}, c={c:g}" for d, c in GRID_SHARES]
    print("| k, J | " + " | ".join(head) + " | span |")
    print("|---|" + "---:|" * (len(head) + 1))
    for k in GRID_SEEDS:
        for j in GRID_TRAJECTORIES:
            cal = [share_coverage(k, j, d, c, studies, seed=int(1000 * d + 10 * c) + j).rate for d, c in GRID_SHARES]
            print(f"| k={k}, J={j} | " + " | ".join(f"{100 * r:.1f}%" for r in cal) +
                  f" | {100 * min(cal):.1f}-{100 * max(cal):.1f}% |", flush=True)
    print(f"\n{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
