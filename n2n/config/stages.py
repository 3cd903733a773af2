"""A training stage's config section, defined once: each option's schema and its default.

Every stage has ``COMMON``'s options; a policy states only what its stage changes (the
defaults it publishes) and the options its stage adds::

    TEACHER = StageConfig(epochs=267, weight_decay=0.01, own={"feature_cache": Option(BOOL, True)})
    schema = {"teacher": TEACHER.schema()}       # what validation checks
    defaults = {"teacher": TEACHER.defaults()}   # what the config starts from

The budget is ``epochs``, or ``max_steps`` / ``max_samples`` when one is set (then epochs do not
bound the stage); ``patience`` validations without an improvement of ``monitor`` by more than
``min_delta`` stop it early (null: train to the budget), never before ``min_steps`` optimiser
steps (for a metric that first gets worse before it improves). Docs: docs/configuration.md.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

from n2n.config.schema import LIST, NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE_INT, Field
from n2n.errors import UserError, did_you_mean


@dataclass(frozen=True)
class Option:
    """One key of a stage section: its schema (a Field, Slot or mapping) and its default value."""

    spec: Any
    default: Any


DEFAULT_PATIENCE = 5  # validations without improvement that stop a stage (and the convergence rule's window)

#: the options every training stage has, in the order configs print them
COMMON: dict[str, Option] = {
    "epochs": Option(POSITIVE_INT, 30),
    "batch_size": Option(POSITIVE_INT, 64),
    "lr": Option(Field((float, int), minimum=1e-12), 2.0e-4),   # the paper's (AdamW, every stage)
    "weight_decay": Option(NON_NEGATIVE, 0.0),
    "scheduler": Option(Field((str,), choices=("cosine", "none")), "none"),
    "warmup_epochs": Option(NON_NEGATIVE_INT, 0),
    "limit_batches": Option(Field((int, float), nullable=True, minimum=1e-9), None),
    "val_every": Option(POSITIVE_INT, 1),
    "max_steps": Option(Field((int,), nullable=True, minimum=1), None),
    "max_samples": Option(Field((int,), nullable=True, minimum=1), None),
    "patience": Option(Field((int,), nullable=True, minimum=1), DEFAULT_PATIENCE),
    "min_steps": Option(Field((int,), nullable=True, minimum=1), None),
    "min_delta": Option(Field((float, int), minimum=0), 0.0),
    "monitor": Option(Field((str,), nullable=True), None),
}

#: the optimiser a stage trains with, for stages that let a config choose it (the baselines')
OPTIMIZER: dict[str, Option] = {
    "optimizer": Option(Field((str,), choices=("adam", "adamw")), "adamw"),
    "betas": Option(LIST, [0.9, 0.999]),
}


@dataclass(frozen=True, init=False)
class StageConfig:
    """A stage section: ``COMMON`` plus ``own`` options, with ``changes`` to their defaults."""

    changes: Mapping[str, Any] = field(default_factory=dict)
    own: Mapping[str, Option] = field(default_factory=dict)

    def __init__(self, own: Mapping[str, Option] | None = None, **changes: Any):
        own = dict(own or {})
        unknown = sorted(set(changes) - set(COMMON) - set(own))
        if unknown:  # a policy author's typo, caught at import
            raise ValueError(f"StageConfig: unknown option(s) {', '.join(unknown)}; "
                             f"valid: {', '.join([*COMMON, *own])}")
        object.__setattr__(self, "changes", changes)
        object.__setattr__(self, "own", own)

    @property
    def options(self) -> dict[str, Option]:
        return {**COMMON, **self.own}

    def schema(self) -> dict[str, Any]:
        """Each option's spec; a plain value's spec carries its default, so that a section
        missing a key (a config written before the key existed) validates with it."""
        return {k: replace(o.spec, default=copy.deepcopy(self.changes.get(k, o.default)))
                if isinstance(o.spec, Field) else o.spec for k, o in self.options.items()}

    def defaults(self) -> dict[str, Any]:
        """A fresh copy: callers merge into it."""
        return {k: copy.deepcopy(self.changes.get(k, o.default)) for k, o in self.options.items()}

    def replace(self, own: Mapping[str, Option] | None = None, **changes: Any) -> StageConfig:
        """This stage with more changes (and options): stages sharing defaults state them once."""
        return StageConfig({**self.own, **(own or {})}, **{**self.changes, **changes})


#: the ``dagger`` stage a policy may add after its last training stage (n2n.policies.base.dagger_stage):
#: ``iterations`` rounds, each driving ``episodes`` rollouts per scenario mixed with the expert at
#: β = ``beta * beta_decay ** round``, then ``max_steps`` optimiser steps on the aggregate; early
#: stopping (``patience`` rounds without the closed-loop score rising by more than ``min_delta``)
#: reads ``val_episodes`` validation episodes per scenario. Docs: docs/dagger.md.
DAGGER = StageConfig({
    "iterations": Option(POSITIVE_INT, 3),
    "episodes": Option(POSITIVE_INT, 2),
    "scenarios": Option(LIST, ["crowd", "frontal_approach", "human_following", "narrow_passageway", "intersection"]),
    "beta": Option(Field((float, int), minimum=0, maximum=1), 0.5),
    "beta_decay": Option(Field((float, int), minimum=0, maximum=1), 0.5),
    "val_episodes": Option(POSITIVE_INT, 2),
    "collision_weight": Option(NON_NEGATIVE, 0.5),
    "max_time": Option(Field((float, int), nullable=True, minimum=1e-9), None),
    "workers": Option(POSITIVE_INT, 2),
    "noise": Option(Field((float, int), minimum=0, maximum=1), 0.0),
}, lr=1.0e-4, max_steps=100, patience=2, epochs=1)


def check_dagger_stages(cfg: dict[str, Any], source: str, stages: Any) -> None:
    """Each dagger stage an experiment runs names the simulator's scenarios (the default lists
    them all), at least one. ``stages``: the policy's StageSpecs."""
    valid = DAGGER.defaults()["scenarios"]
    for spec in stages:
        if getattr(spec, "trainer", "fit") != "dagger" or spec.name not in cfg["stages"]:
            continue
        names = (cfg.get(spec.name) or {}).get("scenarios") or []
        where = f"{source}: {spec.name}.scenarios"
        if not names:
            raise UserError(f"{where}: empty; give some of {', '.join(valid)}")
        for i, name in enumerate(names):
            if name not in valid:
                raise UserError(f"{where}[{i}]: unknown scenario {name!r}; {did_you_mean(str(name), valid)}")
