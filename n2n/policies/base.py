"""A policy: a whole navigation model family, its stage graph and its deployable network.

The runner walks ``Policy.stages`` in order and never tests a stage's or a policy's name; eval,
sim, attention, bench and export load a ``LoadedPolicy`` and call only the ``NavigationNet``
contract (n2n/models/navnet.py). A policy is registered like every other plugin::

    @register("policy", "mine")
    class Mine(Policy):
        stages = (StageSpec("train", holds="net"),)
        ...
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from torch import nn

from n2n.artifacts import Artifact
from n2n.models.navnet import NavigationNet


@dataclass(frozen=True)
class StageSpec:
    """One training stage of a policy.

    ``needs``: stages that must run first (added to the plan when this one is asked for).
    ``uses``: stages whose artifacts it takes when they are in the plan (e.g. fine-tuning starts
    from pretraining if there was one). ``hashed``: config sections besides the stage's own that
    change its result. ``model_keys``: the slice of ``model`` it builds (None: all of it).
    ``holds``: the LightningModule attribute whose state is the stage's artifact.
    ``deployable``: its artifact is the policy's ``NavigationNet``.
    """

    name: str
    holds: str
    needs: tuple[str, ...] = ()
    uses: tuple[str, ...] = ()
    hashed: tuple[str, ...] = ()
    model_keys: tuple[str, ...] | None = None
    deployable: bool = True


class Policy:
    """Base class of policy plugins; see the module docstring and docs/plugins.md."""

    #: the training stages in order; the runner appends ``eval`` after the last deployable one
    stages: tuple[StageSpec, ...] = ()
    #: a one-line note shown by `n2n registry list` and kept in reports (e.g. horizon caveats)
    note: str = ""

    # ------------------------------------------------------------------ config
    def schema(self) -> dict[str, Any]:
        """The config sections this policy owns (``model`` and one per stage), in n2n's schema
        language (n2n/config/schema.py)."""
        raise NotImplementedError

    def defaults(self) -> dict[str, Any]:
        """Default values of those sections."""
        raise NotImplementedError

    def check(self, cfg: dict[str, Any], source: str) -> None:
        """Cross-key checks the schema cannot express; raise UserError."""

    # ------------------------------------------------------------------ networks
    def build_net(self, cfg: dict[str, Any]) -> NavigationNet:
        """The deployable network (random init); a deployable artifact's state loads into it."""
        raise NotImplementedError

    def networks(self, cfg: dict[str, Any], stages: tuple[str, ...]) -> dict[str, nn.Module]:
        """What `n2n summary` counts, by model name, for the stages in the plan."""
        return {self.name_of(cfg): self.build_net(cfg)}

    @staticmethod
    def name_of(cfg: Mapping[str, Any]) -> str:
        return str(cfg["policy"]["name"])

    # ------------------------------------------------------------------ training
    def module(self, stage: str, cfg: dict[str, Any], upstream: Mapping[str, Artifact]) -> Any:
        """The LightningModule training ``stage``, from the artifacts of the stages it needs/uses."""
        raise NotImplementedError

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Mapping[str, Path]) -> Any:
        """The LightningDataModule feeding ``stage`` (upstream: stage name -> stage folder)."""
        raise NotImplementedError

    def frozen_encoders(self, module: Any) -> dict[str, nn.Module]:
        """Encoders a stage keeps frozen, by config path, so a random one can be reported."""
        return {}

    # ------------------------------------------------------------------ helpers
    def stage(self, name: str) -> StageSpec:
        for spec in self.stages:
            if spec.name == name:
                return spec
        raise KeyError(name)

    @property
    def final_stage(self) -> str:
        """The last deployable stage: its artifact is what eval, sim and export load."""
        return [s.name for s in self.stages if s.deployable][-1]


@dataclass
class LoadedPolicy:
    """A deployable network with the config and artifact it came from."""

    net: NavigationNet
    cfg: dict[str, Any]
    artifact: Artifact
    policy: Policy
    label: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return Policy.name_of(self.cfg)
