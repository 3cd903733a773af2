"""Which stages an experiment runs, and each stage's hash: its own config, its data, and the hashes
of the stages upstream. Equal hashes mean equal work, so a finished stage is reused.

The stage graph is the policy's (``Policy.stages``) followed by the runner's ``eval``; nothing here
knows a stage by name."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from n2n.config.config_hash import config_hash
from n2n.config.schema import EVAL_STAGE
from n2n.errors import UserError
from n2n.policies import Policy, policy_for

# Trainer settings that only change where a stage runs; every other Trainer key is hashed.
TRAINER_PLACEMENT = ("accelerator", "devices", "strategy", "num_nodes")


def runner_revision(stage_cfg: dict[str, Any]) -> dict[str, int]:
    """The runner's own revisions of how a stage trains, hashed only into the stages they change
    (so every other stage keeps its stored work). 1: ``min_steps`` holds under ``max_samples``
    (n2n.runner.trainer.stage_limits lowered it to 1 step before)."""
    return {"runner_revision": 1} if (stage_cfg.get("min_steps") or 0) > 1 and stage_cfg.get("max_samples") else {}


@dataclass
class StagePlan:
    stage: str
    hash: str
    upstream: tuple[str, ...]       # the stages whose artifacts this one consumes
    trains: bool = True             # False: the eval stage
    spec: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def folder_name(self) -> str:
        return f"{self.stage}-{self.hash}"


def stage_order(policy: Policy) -> list[str]:
    return [*(s.name for s in policy.stages), EVAL_STAGE]


def stages_to_run(cfg: dict[str, Any], policy: Policy | None = None) -> list[str]:
    """The named stages plus what they need: eval needs the policy's final stage, and each stage
    what its ``needs`` lists."""
    policy = policy or policy_for(cfg)
    wanted = set(cfg["stages"])
    if not wanted:
        raise UserError(f"stages: empty; name some of {', '.join(stage_order(policy))}")
    if EVAL_STAGE in wanted:
        wanted.add(policy.deployed_stage(cfg["stages"]))
    for spec in reversed(policy.stages):  # needs point upstream: one pass from the end closes the set
        if spec.name in wanted:
            wanted.update(spec.needs)
    return [s for s in stage_order(policy) if s in wanted]


def plan_stages(cfg: dict[str, Any], data_fingerprint: str, policy: Policy | None = None) -> list[StagePlan]:
    policy = policy or policy_for(cfg)
    stages = stages_to_run(cfg, policy)
    trainer = {k: v for k, v in cfg["trainer"].items() if k not in TRAINER_PLACEMENT}
    common = {"seed": cfg["seed"], "policy": cfg["policy"], "data": cfg["data"], "data_fingerprint": data_fingerprint,
              "trainer": trainer}
    plans: dict[str, StagePlan] = {}

    def add(stage: str, upstream: tuple[str, ...], trains: bool, spec: dict[str, Any]) -> None:
        spec = {"stage": stage, **common, "upstream": {u: plans[u].hash for u in upstream}, **spec}
        plans[stage] = StagePlan(stage, config_hash(spec, exclude=()), upstream, trains, spec)

    for s in policy.stages:
        if s.name not in stages:
            continue
        model = cfg["model"] if s.model_keys is None else {k: cfg["model"].get(k) for k in s.model_keys}
        upstream = tuple(u for u in (*s.needs, *s.uses) if u in stages)
        revision = {"revision": s.revision} if s.revision else {}
        add(s.name, upstream, True, {"model": model, **{k: cfg[k] for k in (*s.hashed, s.name)}, **revision,
                                     **runner_revision(cfg[s.name])})
    if EVAL_STAGE in stages:
        add(EVAL_STAGE, (policy.deployed_stage(stages),), False, {EVAL_STAGE: cfg[EVAL_STAGE]})
    return [plans[s] for s in stages]
