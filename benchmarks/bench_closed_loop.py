"""What one closed-loop episode costs per policy: the figure that sizes `make demo`'s `n2n sim` line.

Each demo variant's network (every variant of experiments/sweeps/quickstart.yaml)
is built at its CPU size with random weights (the cost of a step does not depend on the weights),
then driven for one episode of every scenario at one torch thread, the policy planning to the end
(``--capture 0``) and with the time limit of each scenario, which a failing policy runs out. The
wall time of an episode is then an upper bound of a trained policy's, whose successful episodes
end early. Interleaved round-robin (policy by policy per scenario), so machine load hits all alike;
the load average is printed with the figures.

    python benchmarks/bench_closed_loop.py [--scenarios all] [--max-time S] [--fork] [--untraced]

``--fork``: what success without the capture costs. The oracle (the expert's future through a
tiny Student's loop, which reaches every goal) drives each scenario's episode as a pair that shares
its prefix (``run_episode_pair``) and as two whole episodes (capture on, capture off), CPU seconds
of each, and checks that both give the same trajectory and outcome.

``--untraced``: each policy also drives the same episodes with its deployed copy's traced
submodules (``traced_modules``, n2n.models.baselines.common.TracedOnFirstCall) run eagerly, the two
interleaved episode by episode; prints both, their ratio, and whether the trajectories are identical.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SWEEP = ROOT / "experiments" / "sweeps" / "quickstart.yaml"   # make demo's sweep


def demo_variants() -> dict[str, Path]:
    """Variant -> experiment file of the demo's sweep (the file's own ``experiment:`` entries)."""
    import yaml

    variants = yaml.safe_load(SWEEP.read_text())["variants"]
    return {name: (SWEEP.parent / spec["experiment"]).resolve() for name, spec in variants.items()
            if isinstance(spec, dict) and spec.get("experiment")}


def main() -> None:
    from n2n.deploy.bench_policies import experiment_net
    from n2n.deploy.closed_loop import LoopParams, NavigatorDriver, camera_for, check_scenarios, episode_seed, run_episode
    from n2n.deploy.navigator import Navigator
    from n2n.models.baselines.common import without_traces

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="all")
    ap.add_argument("--max-time", type=float, default=None, help="cap each episode (s); default: the scenario's limit")
    ap.add_argument("--fork", action="store_true", help="time the shared-prefix pair against two whole episodes")
    ap.add_argument("--untraced", action="store_true", help="also drive each policy with its traced modules eager")
    args = ap.parse_args()
    if args.fork:
        return fork(check_scenarios(args.scenarios))
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(1)
    drivers = {}
    for name, path in demo_variants().items():
        made = experiment_net(path, None)
        nav = Navigator(made.net, made.cfg)
        drivers[name] = NavigatorDriver(nav, camera_for(nav), name, LoopParams(capture_m=0.0))
        if args.untraced:
            plain = Navigator(without_traces(nav.net), made.cfg)
            drivers[f"{name} (untraced)"] = NavigatorDriver(plain, camera_for(plain), name, LoopParams(capture_m=0.0))
    wall = {n: 0.0 for n in drivers}
    cpu = {n: 0.0 for n in drivers}   # this process's CPU time: less sensitive to other processes' load
    sim = {n: 0.0 for n in drivers}
    paths: dict[str, list] = {n: [] for n in drivers}
    scenarios = check_scenarios(args.scenarios)
    for scenario in scenarios:
        for name, driver in drivers.items():
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_episode(driver, scenario, episode_seed(0, 0), max_time=args.max_time)
            wall[name] += time.perf_counter() - t0
            cpu[name] += time.process_time() - c0
            sim[name] += res.time
            paths[name].append(res.trajectory)
    load = open("/proc/loadavg").read().split()[:3]
    print(f"one episode of each of {len(scenarios)} scenarios per policy, 1 torch thread, load average {' '.join(load)}")
    print("| policy | wall s / episode | CPU s / episode | simulated s / episode | CPU ms / simulated s |")
    print("|---|---:|---:|---:|---:|")
    for name in drivers:
        k = len(scenarios)
        print(f"| {name} | {wall[name] / k:.2f} | {cpu[name] / k:.2f} | {sim[name] / k:.1f} | "
              f"{1e3 * cpu[name] / max(sim[name], 1e-9):.0f} |")
    if args.untraced:
        print("\n| policy | CPU s traced / untraced | trajectories identical |\n|---|---:|---|")
        for name in [n for n in drivers if not n.endswith("(untraced)")]:
            other = f"{name} (untraced)"
            same = all(a.shape == b.shape and (a == b).all() for a, b in zip(paths[name], paths[other]))
            print(f"| {name} | {cpu[name] / max(cpu[other], 1e-9):.2f} | {'yes' if same else 'NO'} |")


def fork(scenarios: list[str]) -> None:
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from n2n.deploy.closed_loop import (OracleDriver, camera_for, episode_seed, run_episode, run_episode_pair,
                                        without_capture_driver)
    from n2n.deploy.navigator import Navigator
    from test_navigator import _student, tiny_cfg

    torch.set_num_threads(1)
    cfg = tiny_cfg()
    nav = Navigator(_student(cfg), cfg)
    on = OracleDriver(nav, camera_for(nav))
    off = without_capture_driver(on)
    pair_s = twice_s = 0.0
    for scenario in scenarios:
        seed = episode_seed(0, 0)
        c0 = time.process_time()
        pair = run_episode_pair(on, off, scenario, seed)
        c1 = time.process_time()
        a, b = run_episode(on, scenario, seed), run_episode(off, scenario, seed)
        twice_s += time.process_time() - c1
        pair_s += c1 - c0
        assert (pair.trajectory == a.trajectory).all() and pair.without_capture["success"] == b.success, scenario
    load = " ".join(open("/proc/loadavg").read().split()[:3])
    print(f"oracle, {len(scenarios)} scenarios, CPU s: shared prefix {pair_s:.1f}, two whole episodes {twice_s:.1f} "
          f"(load average {load}); the same trajectories and outcomes")


if __name__ == "__main__":
    main()
