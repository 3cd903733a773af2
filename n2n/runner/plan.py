"""Which stages an experiment runs, and each stage's hash: its own config, its data, and the hashes
of the stages upstream. Equal hashes mean equal work, so a finished stage is reused."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from n2n.config.hashing import config_hash
from n2n.errors import UserError

ORDER = ("teacher", "pretrain", "finetune", "eval")
TEACHER_MODEL = ("d_model", "vision", "text", "fusion", "positional", "transformer", "decoder")
STUDENT_MODEL = ("d_model", "student_vision", "fusion", "positional", "transformer", "decoder", "goal_mask_prob")
# Trainer settings that only change where a stage runs; every other Trainer key is hashed.
TRAINER_PLACEMENT = ("accelerator", "devices", "strategy", "num_nodes")


@dataclass
class StagePlan:
    stage: str
    hash: str
    upstream: str | None            # the stage whose artifact this one consumes
    spec: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def folder_name(self) -> str:
        return f"{self.stage}-{self.hash}"


def stages_to_run(cfg: dict[str, Any]) -> list[str]:
    """The named stages plus what they need: eval needs finetune, pretrain needs teacher."""
    wanted = set(cfg["stages"])
    if not wanted:
        raise UserError("stages: empty; name some of teacher, pretrain, finetune, eval")
    if "eval" in wanted:
        wanted.add("finetune")
    if "pretrain" in wanted:
        wanted.add("teacher")
    return [s for s in ORDER if s in wanted]


def _subset(section: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: section.get(k) for k in keys}


def plan_stages(cfg: dict[str, Any], data_fingerprint: str) -> list[StagePlan]:
    stages = stages_to_run(cfg)
    trainer = {k: v for k, v in cfg["trainer"].items() if k not in TRAINER_PLACEMENT}
    common = {"seed": cfg["seed"], "data": cfg["data"], "data_fingerprint": data_fingerprint, "trainer": trainer}
    plans: dict[str, StagePlan] = {}

    def add(stage: str, upstream: str | None, spec: dict[str, Any]) -> None:
        spec = {"stage": stage, **common, "upstream": plans[upstream].hash if upstream else None, **spec}
        plans[stage] = StagePlan(stage, config_hash(spec, exclude=()), upstream, spec)

    m = cfg["model"]
    if "teacher" in stages:
        add("teacher", None, {"model": _subset(m, TEACHER_MODEL), "loss": cfg["loss"], "teacher": cfg["teacher"]})
    if "pretrain" in stages:
        add("pretrain", "teacher", {"model": {**_subset(m, STUDENT_MODEL), "projector": m["projector"]},
                                    "pretrain": cfg["pretrain"]})
    if "finetune" in stages:
        add("finetune", "pretrain" if "pretrain" in stages else None,
            {"model": _subset(m, STUDENT_MODEL), "loss": cfg["loss"], "finetune": cfg["finetune"]})
    if "eval" in stages:
        add("eval", "finetune", {"eval": cfg["eval"]})
    return [plans[s] for s in stages]
