"""What a shorter early-stopping patience would save and cost, replayed on recorded curves.

    python benchmarks/bench_patience.py STORE [STORE ...] [--patience 1,2,3] [--episodes 12]

Every finished stage in the stores (``STORE/stages/*``) that stopped on its plateau records its
validation curve (``metrics.json``: ``training.curve``, one value an epoch). For each patience p
the rule is replayed on that curve as the runner applies it (FlooredEarlyStopping: validations
before the stage's ``min_steps`` are not watched, and patience counts from its best since then): the
stage would have stopped at the first watched validation p after that best, keeping the best of
all its validations (the best checkpoint). Replaying each stage's own patience must reproduce its
recorded stop; the script says how many did. Per policy and stage it prints the mean share of the
recorded steps the shorter rule would have run, and how much worse its kept validation is than the
recorded best (mean and worst, relative). A stage is counted once however many stores hold it (by
its hash); ``--episodes`` keeps the stages trained on that many episodes a scenario (the demo's
12; 0: all). Reads files only; trains nothing.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def replay(values: list[float], steps: list[int], patience: int, min_steps: int = 0) -> tuple[int, float]:
    """(index of the validation the rule stops at, the best value it keeps)."""
    watched, waited = float("inf"), 0
    for i, v in enumerate(values):
        if steps[i] < min_steps:
            continue
        if v < watched:
            watched, waited = v, 0
        else:
            waited += 1
            if waited >= patience:
                return i, min(values[: i + 1])
    return len(values) - 1, min(values)


def stages(stores: list[Path], episodes: int) -> dict[str, tuple[str, dict, dict]]:
    """hash -> (policy:stage, training record, stage options) of every plateau-stopped stage in ``stores``."""
    out: dict[str, tuple[str, dict, dict]] = {}
    for store in stores:
        for metrics in sorted(store.glob("stages/*/metrics.json")):
            folder = metrics.parent
            if folder.name in out or not (folder / "stage.json").is_file():
                continue
            training = json.loads(metrics.read_text()).get("training") or {}
            if training.get("stopped") != "plateau" or not training.get("curve"):
                continue
            spec = json.loads((folder / "stage.json").read_text()).get("spec", {})
            if episodes and spec.get("data", {}).get("episodes_per_scenario") != episodes:
                continue
            policy = (spec.get("policy") or {}).get("name", "?")
            stage = folder.name.split("-")[0]
            out[folder.name] = (f"{policy}:{stage}", training, spec.get(spec.get("stage") or stage) or {})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--patience", default="1,2,3", help="comma-separated patiences to replay")
    ap.add_argument("--episodes", type=int, default=12, help="episodes a scenario the stages trained on (0: all)")
    args = ap.parse_args()
    rules = [int(p) for p in args.patience.split(",") if p]
    rows: dict[str, dict[int, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    found = stages(args.stores, args.episodes)
    reproduced = 0
    for key, training, options in found.values():
        curve = training["curve"]
        values, steps = [float(c["value"]) for c in curve], [int(c["step"]) for c in curve]
        recorded, floor = min(values), int(options.get("min_steps") or 0)
        own = int(options.get("patience") or 0)
        reproduced += own > 0 and replay(values, steps, own, floor)[0] == len(values) - 1
        for p in rules:
            stop, kept = replay(values, steps, p, floor)
            rows[key][p].append((steps[stop] / steps[-1], kept / recorded - 1))
    print(f"replaying each stage's own patience reproduced {reproduced} of {len(found)} recorded stops")
    head = " | ".join(f"patience {p}: steps, validation worse (mean / worst)" for p in rules)
    print(f"| stage | stages | {head} |")
    print("|---|---:|" + "---|" * len(rules))
    for key in sorted(rows):
        cells = []
        for p in rules:
            got = rows[key][p]
            share = sum(s for s, _ in got) / len(got)
            worse = [w for _, w in got]
            cells.append(f"{share:.2f}, +{100 * sum(worse) / len(worse):.1f}% / +{100 * max(worse):.0f}%")
        print(f"| {key} | {len(rows[key][rules[0]])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
