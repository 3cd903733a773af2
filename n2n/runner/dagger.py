"""The ``dagger`` stage: DAgger (Ross, Gordon and Bagnell, 2011) in the embedded simulator, after
a policy's last training stage, for any policy (n2n.policies.base.dagger_stage).

Round 0 validates the upstream network in closed loop. Each round ``i`` then
1. drives ``episodes`` rollouts per training scenario (seeds n2n.deploy.dagger_rollout.rollout_seed)
   with the current network mixed with the expert at β_i = beta * beta_decay ** i, the expert
   labelling every visited state from a copy of the world (n2n.deploy.dagger_rollout);
2. appends the labelled states to the aggregate, a GNM dataset in the stage folder that starts as
   the training data's train and val splits (n2n.sim.aggregate);
3. trains the network on the aggregate for ``max_steps`` optimiser steps, with the policy's own
   module, loss and data module for the stage it follows;
4. validates in closed loop on ``val_episodes`` episodes per scenario (n2n.deploy.dagger_rollout.
   validation_seed): score = success - collision_weight * collision, without the final approach.
The artifact is the best-scoring round's network (round 0: the upstream one); ``patience`` rounds
without the score rising by more than ``min_delta`` end the stage early. The aggregate is part of
the stage's artifact: every file is checksummed in stage.json and the stage is reused by its hash.
"""
from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from n2n.errors import UserError
from n2n.policies.base import Upstream

if TYPE_CHECKING:
    from n2n.policies import Policy
    from n2n.runner.plan import StagePlan

AGGREGATE = "aggregate"
#: the dagger section's options that set the rounds' training (the rest drive the rollouts)
TRAINING_KEYS = ("batch_size", "lr", "weight_decay", "scheduler", "warmup_epochs", "limit_batches", "val_every",
                 "max_steps", "max_samples", "epochs")


def round_config(cfg: dict[str, Any], after: str, stage: str) -> dict[str, Any]:
    """``cfg`` with the stage ``after``'s section trained as a round: its optimiser and loss
    options, the dagger section's budget and optimiser settings, no open-loop early stopping, on
    one device."""
    out = copy.deepcopy(cfg)
    out[after] = {**cfg[after], **{k: cfg[stage][k] for k in TRAINING_KEYS}, "patience": None, "min_steps": None}
    # one process: the rounds alternate with rollouts in this process, which DDP's ranks would each repeat
    out["trainer"] = {**out["trainer"], "devices": 1, "num_nodes": 1}
    out["trainer"].pop("strategy", None)
    return out


def aggregate_dataset(root: Path, dataset: Any) -> Any:
    """The aggregate as the GNM dataset plugin reads it, cut as the run's data is."""
    from n2n.data.dataset import GNMDataset

    params = dataset.load_params()
    keep = ("context", "stride", "normalize", "goal", "goal_max_offset", "action_horizon", "image_size",
            "metric_waypoint_spacing", "seed")
    return GNMDataset(str(root), **{k: params[k] for k in keep}, cache_frames=bool(getattr(dataset, "cache_frames", True)))


def source_splits(dataset: Any) -> dict[str, list[str]]:
    """The training data's train and validation trajectories, as the aggregate starts."""
    from n2n.data.datamodule import N2NDataModule

    val = N2NDataModule(dataset).val_split
    return {"train": list(dataset.split_names("train")), val: list(dataset.split_names(val))}


def _check(policy: Policy, after: str, cfg: dict[str, Any], module: Any, dataset: Any) -> None:
    if int(dataset.stride) != 1:
        raise UserError(f"dagger: the data's stride is {dataset.stride}; DAgger writes its states at the data's "
                        f"sample rate and needs data recorded at it (stride 1, as the embedded simulator's)")
    try:   # a stage that reads a table derived from an upstream stage asks this Upstream for it
        policy.datamodule(after, cfg, module, dataset, Upstream())
    except KeyError:
        raise UserError(f"dagger: policy {policy.name}'s stage {after} trains on tables derived from an upstream "
                        f"stage, which the aggregate has none of; add the dagger stage after a stage that reads "
                        f"the data") from None


def train_dagger(plan: StagePlan, cfg: dict[str, Any], folder: Path, folders: dict[str, Path], opts: Any,
                 dataset: Any, policy: Policy, info: dict[str, Any]) -> dict[str, Any]:
    """Run the stage in ``folder``; its metrics. ``info``: the data's record for the artifact (data_info)."""
    from n2n.artifacts import ARTIFACT, load_artifact, save_artifact
    from n2n.deploy.dagger_rollout import RolloutJob, beta_at, rollout_seed, rollouts, summarize, validation_seed
    from n2n.sim.aggregate import append_states, start_aggregate

    spec = policy.stage(plan.stage)
    after = spec.needs[0]
    d = cfg[plan.stage]
    rcfg = round_config(cfg, after, plan.stage)
    module = policy.module(after, rcfg, {})
    _check(policy, after, rcfg, module, dataset)
    policy.prepare(after, rcfg, module, dataset)
    net = getattr(module, spec.holds)
    net.load_state_dict(load_artifact(folders[after] / ARTIFACT).state_dict)
    root = folder / AGGREGATE
    start_aggregate(root, Path(dataset.root), source_splits(dataset))

    def weights() -> dict[str, Any]:
        return {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}

    def drive(state: dict[str, Any], episodes: list[tuple[str, int]], **kw: Any) -> Any:
        return rollouts(RolloutJob(cfg=cfg, state_dict=state, data_info=info, episodes=tuple(episodes),
                                   max_time=d["max_time"], noise=d["noise"], **kw), d["workers"])

    val_eps = [(s, validation_seed(k)) for s in d["scenarios"] for k in range(d["val_episodes"])]

    def validate(state: dict[str, Any]) -> tuple[dict[str, float], float]:
        t0 = time.perf_counter()
        out = drive(state, val_eps)
        return summarize(out.episodes, d["collision_weight"]), time.perf_counter() - t0

    best_state = weights()
    val0, val_s = validate(best_state)
    opts.say(f"  dagger round 0 (upstream): closed-loop val success {val0['success']:.2f}, "
             f"collision {val0['collision']:.2f}")
    rounds: list[dict[str, Any]] = [{"round": 0, "val": val0, "seconds": {"validation": round(val_s, 2)}}]
    best, best_round, stale = val0["score"], 0, 0
    stopped = "budget"
    for i in range(d["iterations"]):
        beta = beta_at(d["beta"], d["beta_decay"], i)
        episodes = [(s, rollout_seed(cfg["seed"], i, k)) for k, s in
                    enumerate(s for s in d["scenarios"] for _ in range(d["episodes"]))]
        t0 = time.perf_counter()
        out = drive(weights(), episodes, beta=beta, mix_seed=cfg["seed"] * 100 + i, out=str(root),
                    prefix=f"dagger_r{i + 1:02d}")
        size = append_states(root, out.states)
        t1 = time.perf_counter()
        steps = _train_round(policy, after, rcfg, module, root, dataset, folder / f"round-{i + 1}", plan, spec, info)
        t2 = time.perf_counter()
        val, val_s = validate(weights())
        record = {"round": i + 1, "beta": beta, "states": len(out.states), "aggregate_train": size,
                  "learner_states": sum(s.learner_drove for s in out.states), "sim_steps": out.sim_steps,
                  "label_steps": out.label_steps, "optimizer_steps": steps,
                  "rollout_success": sum(e.success for e in out.episodes) / max(1, len(out.episodes)), "val": val,
                  "seconds": {"rollout": round(t1 - t0, 2), "training": round(t2 - t1, 2),
                              "validation": round(val_s, 2),
                              **{f"rollout_{k}": round(v, 2) for k, v in out.seconds.items()}}}
        rounds.append(record)
        opts.say(f"  dagger round {i + 1}: beta {beta:.2f}, {len(out.states)} states (aggregate {size}), "
                 f"{steps} steps, closed-loop val success {val['success']:.2f}, collision {val['collision']:.2f} "
                 f"({t2 - t0 + val_s:.0f} s)")
        if val["score"] > best + float(d["min_delta"]):
            best, best_round, stale, best_state = val["score"], i + 1, 0, weights()
        else:
            stale += 1
            if d["patience"] and stale >= int(d["patience"]):
                stopped = "early"
                break
    save_artifact(folder / ARTIFACT, stage=plan.stage, stage_hash=plan.hash, config=cfg, state_dict=best_state,
                  extra={"data_info": info})
    last = rounds[best_round]["val"]
    steps = sum(r.get("optimizer_steps", 0) for r in rounds)
    # the runner's record of a stage's training (n2n.analysis.training_totals sums it into a run's):
    # converged when the closed-loop score stopped rising before the rounds ran out
    training = {"steps": steps, "samples": steps * int(d["batch_size"]), "stopped": stopped,
                "seconds": round(sum(r["seconds"].get("training", 0.0) for r in rounds), 2),
                "converged": stopped == "early" or best_round < len(rounds) - 1}
    return {**{f"val/closed_loop/{k}": v for k, v in last.items()}, "best_round": best_round, "stopped": stopped,
            "rounds": rounds, "sim_steps": sum(r.get("sim_steps", 0) for r in rounds), "optimizer_steps": steps,
            "training": training, "aggregate": {"root": AGGREGATE, "train": rounds[-1].get("aggregate_train")}}


def _train_round(policy: Policy, after: str, rcfg: dict[str, Any], module: Any, root: Path, dataset: Any,
                 folder: Path, plan: StagePlan, spec: Any, info: dict[str, Any]) -> int:
    """Continue training ``module`` on the aggregate for the round's budget; its optimiser steps."""
    from n2n.runner.trainer import make_trainer

    agg = aggregate_dataset(root, dataset)
    dm = policy.datamodule(after, rcfg, module, agg, Upstream())
    monitor = rcfg[after].get("monitor") or getattr(module, "monitor", "val/loss")
    trainer = make_trainer(rcfg, after, plan.hash, folder, [], stamp={"holds": spec.holds, "data_info": info},
                           monitor=monitor)
    trainer.fit(module, datamodule=dm, weights_only=True)
    return int(trainer.global_step)
