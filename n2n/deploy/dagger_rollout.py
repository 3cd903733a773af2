"""DAgger's rollouts: the current policy drives training scenarios in the closed loop, mixed with
the expert, and the expert labels every state it visits (Ross, Gordon and Bagnell, 2011).

At every plan (the data's frame period), the state is labelled by rolling the expert on from it in
a copy of the world (n2n.sim.labels) and written to the aggregate (n2n.sim.aggregate); then, with
probability β, the expert's plan (those waypoints) is executed, else the learner's: the paper's
mixture π = β π* + (1 - β) π̂, drawn per decision. β = 1 drives the expert's own states (behaviour
cloning's data, through the same loop); β = 0 is the learner alone. The episodes of one job run in
lockstep so the policy predicts for all of them in one batch (``predict_batch``); jobs run in
separate processes (n2n.parallel).

Seeds: rollouts use simulator seeds >= n2n.sim.synth.TRAIN_SEED_MIN (hashed from the run's seed,
the round and the episode, as the generator's are), closed-loop validation uses
[VAL_SEED_OFFSET, EVAL_SEED_OFFSET) and test (``n2n sim``) [EVAL_SEED_OFFSET, TRAIN_SEED_MIN): the
three never meet.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from n2n.config.context import context_of
from n2n.deploy.closed_loop import (EVAL_SEED_OFFSET, EpisodeResult, LoopParams, NavigatorDriver, _begin, _finish,
                                    _people, camera_for)
from n2n.deploy.navigator import Navigator, predict_batch
from n2n.errors import UserError
from n2n.sim.aggregate import LabelledState, future_frames, write_state
from n2n.sim.geometry import to_robot_frame
from n2n.sim.labels import expert_future
from n2n.sim.recording import record_of, snapshot

VAL_SEED_OFFSET = 1_000
ROLLOUT_TAG = 34   # DAgger's own stream of the generator's seed space (the generator hashes 3 numbers)


def rollout_seed(seed: int, round_: int, episode: int) -> int:
    """The simulator seed of rollout ``episode`` of DAgger round ``round_`` under run seed ``seed``."""
    from n2n.sim.synth import TRAIN_SEED_MIN

    ss = np.random.SeedSequence([int(seed), int(round_), int(episode), ROLLOUT_TAG])
    return TRAIN_SEED_MIN + int(ss.generate_state(1, np.uint32)[0]) % (2**32 - TRAIN_SEED_MIN)


def validation_seed(episode: int) -> int:
    """The simulator seed of closed-loop validation episode ``episode`` (the same every round and run)."""
    if not 0 <= episode < EVAL_SEED_OFFSET - VAL_SEED_OFFSET:
        raise UserError(f"dagger.val_episodes: at most {EVAL_SEED_OFFSET - VAL_SEED_OFFSET} validation episodes "
                        f"per scenario (their seeds lie below the test seeds, {EVAL_SEED_OFFSET})")
    return VAL_SEED_OFFSET + int(episode)


def beta_at(beta: float, decay: float, round_: int) -> float:
    """β of round ``round_`` (0-based): ``beta * decay ** round_``, the paper's geometric schedule."""
    return float(beta) * float(decay) ** int(round_)


@dataclass(frozen=True)
class RolloutJob:
    """Episodes one process drives in lockstep. ``out``: the aggregate folder labelled states go
    to (None: no labels, the learner alone: closed-loop validation)."""

    cfg: dict[str, Any]
    state_dict: dict[str, Any]
    data_info: dict[str, Any]
    episodes: tuple[tuple[str, int], ...]
    beta: float = 0.0
    mix_seed: int = 0
    max_time: float | None = None
    out: str | None = None
    prefix: str = "dagger"
    noise: float = 0.0
    threads: int | None = None   # torch threads in this process (1 in a pool of several)


@dataclass
class RolloutOutput:
    episodes: list[EpisodeResult]
    states: list[LabelledState] = field(default_factory=list)
    sim_steps: int = 0        # steps of the driven episodes
    label_steps: int = 0      # the expert's steps in world copies
    seconds: dict[str, float] = field(default_factory=dict)   # policy, labelling, writing, total


@dataclass
class _Lane:
    scenario: str
    seed: int
    driver: NavigatorDriver
    run: Any                                   # closed_loop._Rollout
    window: deque = field(default_factory=deque)   # (FrameState, frame) of the last n + 1 plans
    rng: Any = None                                # its β draws: its own stream, however episodes are split


def _navigator_net(cfg: dict[str, Any], state_dict: dict[str, Any]) -> Any:
    from n2n.policies import policy_for

    net = policy_for(cfg).build_net(cfg)
    net.load_state_dict(state_dict)
    return net.eval()


def run_rollouts(job: RolloutJob) -> RolloutOutput:
    """Drive ``job``'s episodes (module-level: a pool runs it in another process)."""
    import torch

    if job.threads:
        torch.set_num_threads(job.threads)
    started = time.perf_counter()
    cfg, n = job.cfg, context_of(job.cfg)
    ahead = future_frames(n, str(cfg["data"].get("goal", "beyond")))
    net = _navigator_net(cfg, job.state_dict).for_inference()   # one network every lane's Navigator shares
    lanes = []
    for scenario, seed in job.episodes:
        nav = Navigator(net, cfg, data_info=job.data_info)
        # no final approach: the policy is asked (and labelled) all the way to the goal
        driver = NavigatorDriver(nav, camera_for(nav, cfg), "dagger", LoopParams(capture_m=0.0))
        lanes.append(_Lane(scenario, seed, driver, _begin(driver, scenario, seed, job.max_time),
                           deque(maxlen=n + 1), np.random.default_rng([int(job.mix_seed), int(seed)])))
    out = RolloutOutput([], seconds={"policy": 0.0, "labelling": 0.0, "writing": 0.0})
    root = Path(job.out) if job.out is not None else None
    while True:
        live = [lane for lane in lanes if not lane.run.ep.done and not lane.run.wall]
        if not live:
            break
        asking = []
        for lane in live:
            ep, driver = lane.run.ep, lane.driver
            if not driver.replans(ep):
                continue
            frame, goal, goal_image, past = driver.observe(ep)
            driver.nav.push(frame, goal_image, past, encode=False)   # predicted whole, in a batch
            here = (snapshot(ep), frame)
            lane.window.extend([here] * (n + 1) if not lane.window else [here])
            if root is None:
                asking.append(lane)
                continue
            t0 = time.perf_counter()
            future = expert_future(ep, ahead, driver.replan_every, camera=driver.camera)
            out.label_steps += future.steps
            t1 = time.perf_counter()
            expert = lane.rng.random() < job.beta
            name = f"{job.prefix}_{lane.scenario}_{lane.seed}_{ep.steps:04d}"
            record = record_of(ep, [s for s, _ in lane.window] + future.states)
            out.states.append(write_state(root, name, list(lane.window), list(zip(future.states, future.frames)),
                                          record, job.noise, learner_drove=not expert))
            out.seconds["labelling"] += t1 - t0
            out.seconds["writing"] += time.perf_counter() - t1
            if expert:
                driver.set_plan(ep, to_robot_frame(future.positions[:n], ep.robot.pose))
            else:
                asking.append(lane)
        if asking:
            t0 = time.perf_counter()
            plans = predict_batch([lane.driver.nav for lane in asking], [lane.driver.goal for lane in asking])
            out.seconds["policy"] += time.perf_counter() - t0
            for lane, waypoints in zip(asking, plans):
                lane.driver.set_plan(lane.run.ep, waypoints)
        for lane in live:
            r = lane.run
            r.ep.step(*lane.driver.track(r.ep))
            out.sim_steps += 1
            r.poses.append(r.ep.robot.pose)
            r.people.append(_people(r.ep))
            if r.ep.wall_clearance() < 0.0:
                r.wall = True
    out.episodes = [_finish(lane.run, lane.driver, lane.scenario, lane.seed) for lane in lanes]
    out.seconds["total"] = time.perf_counter() - started
    return out


def rollouts(job: RolloutJob, workers: int = 1) -> RolloutOutput:
    """``job``'s episodes over ``workers`` processes (each a lockstep batch), merged in episode order."""
    from dataclasses import replace

    from n2n.parallel import run_jobs

    k = max(1, min(int(workers), len(job.episodes)))
    parts = [replace(job, episodes=job.episodes[i::k], threads=1 if k > 1 else job.threads) for i in range(k)]
    merged = RolloutOutput([], seconds={})
    for part in run_jobs(run_rollouts, parts, k, False, "dagger rollouts"):
        merged.episodes += part.episodes
        merged.states += part.states
        merged.sim_steps += part.sim_steps
        merged.label_steps += part.label_steps
        for key, v in part.seconds.items():
            merged.seconds[key] = merged.seconds.get(key, 0.0) + v
    order = {e: i for i, e in enumerate(job.episodes)}
    merged.episodes.sort(key=lambda e: order[(e.scenario, e.seed)])
    merged.states.sort(key=lambda s: s.name)
    return merged


def summarize(results: Sequence[EpisodeResult], collision_weight: float) -> dict[str, float]:
    """Closed-loop validation in numbers: success and collision rates, mean forced yields, the
    social metrics' means, and the score early stopping reads: success - weight * collision."""
    n = max(1, len(results))
    success = sum(r.success for r in results) / n
    collision = sum(r.collision for r in results) / n
    out = {"success": success, "collision": collision, "forced_yields": sum(r.forced_yields for r in results) / n,
           "episodes": float(len(results)), "score": success - float(collision_weight) * collision}
    keys = sorted({k for r in results for k in r.metrics})
    for k in keys:
        vals = [float(r.metrics[k]) for r in results if k in r.metrics and np.isfinite(float(r.metrics[k]))]
        if vals:
            out[f"social/{k}"] = float(np.mean(vals))
    return out
