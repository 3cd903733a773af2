"""What a DAgger round's rollouts cost, at the demo's size (docs/dagger.md, "Cost").

A finished run's network (a stage folder or model.pt; default: a random-weight CPU-size
Narrate2Nav Student) drives ``--episodes`` training-scenario episodes per scenario in lockstep,
three ways, interleaved so that machine load hits all alike, with the load average printed:

- ``drive``: the learner alone, no labels (what closed-loop validation costs);
- ``label``: β = 0.5 with the expert labelling every visited state from a world copy and the
  states written to a throwaway aggregate (what a round's rollout costs);
- ``predict``: the policy's share alone: the same windows predicted in one batch across the
  episodes (``predict_batch``) and one episode at a time (``Navigator.recompute``).

    python benchmarks/bench_dagger.py [RUN_OR_STAGE] [--episodes 1] [--max-time 20] [--repeats 2]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch


def network(path: str | None) -> tuple[dict, dict, dict]:
    from n2n.policies import get_policy, load_policy

    if path:
        loaded = load_policy(path)
        return loaded.cfg, loaded.net.state_dict(), dict(loaded.artifact.data_info or {})
    policy = get_policy("narrate2nav")
    cfg = policy.config(policy.tiny)
    return cfg, policy.build_net(cfg).state_dict(), {}


def main() -> None:
    from n2n.deploy.dagger_rollout import RolloutJob, rollout_seed, run_rollouts
    from n2n.deploy.navigator import Navigator, predict_batch
    from n2n.sim.world import SCENARIOS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", default=None)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--max-time", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg, state, info = network(args.run)
    eps = tuple((s, rollout_seed(0, 0, k)) for k, s in enumerate(s for s in SCENARIOS for _ in range(args.episodes)))
    rows: dict[str, list[float]] = {"drive": [], "label": []}
    steps: dict[str, int] = {}
    shares: dict[str, float] = {}
    for _ in range(args.repeats):
        for mode in rows:
            with tempfile.TemporaryDirectory() as tmp:
                job = RolloutJob(cfg=cfg, state_dict=state, data_info=info, episodes=eps, beta=0.5,
                                 max_time=args.max_time, out=tmp if mode == "label" else None)
                t0, c0 = time.perf_counter(), time.process_time()
                out = run_rollouts(job)
                rows[mode].append(time.process_time() - c0)
                steps[mode] = out.sim_steps
                if mode == "label":
                    steps["label_steps"], steps["states"] = out.label_steps, len(out.states)
                    shares = {k: v / out.seconds["total"] for k, v in out.seconds.items() if k != "total"}
    # the policy alone: one batch of every episode's window against one window at a time
    net_cfg = dict(cfg)
    from n2n.policies import policy_for

    net = policy_for(net_cfg).build_net(net_cfg)
    net.load_state_dict(state)
    navs = [Navigator(net.eval(), net_cfg, data_info=info) for _ in eps]
    rng = np.random.default_rng(0)
    size = navs[0].spec.image_size
    for nav in navs:
        for _ in range(nav.context + 1):
            nav.push(rng.integers(0, 255, (*size, 3), dtype=np.uint8), None,
                     np.zeros((nav.context, 2)), encode=False)
    goals = [np.array([3.0, 0.5])] * len(navs)
    batched, single = [], []
    for _ in range(5):
        t0 = time.process_time()
        predict_batch(navs, goals)
        batched.append(time.process_time() - t0)
        t0 = time.process_time()
        for nav, g in zip(navs, goals):
            nav.recompute(g)
        single.append(time.process_time() - t0)
    print(f"load average {os.getloadavg()[0]:.2f}; {len(eps)} episodes (max {args.max_time:g} s simulated), "
          f"1 torch thread, CPU seconds (median of {args.repeats})")
    for mode, cpu in rows.items():
        med = float(np.median(cpu))
        print(f"  {mode:6s}: {med:6.2f} CPU s, {steps[mode]} driven steps, {steps[mode] / med:7.1f} steps/s")
    print(f"  label : {steps['states']} states, {steps['label_steps']} expert steps in world copies; "
          f"shares of the rollout: " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
    print(f"  predict: {len(navs)} windows in one batch {1e3 * np.median(batched):.1f} ms, "
          f"one at a time {1e3 * np.median(single):.1f} ms")


if __name__ == "__main__":
    main()
