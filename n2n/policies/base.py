"""A policy: a whole navigation model family, its stage graph and its deployable network.

The runner walks ``Policy.stages`` in order and never tests a stage's or a policy's name; eval,
sim, attention, bench and export load a ``LoadedPolicy`` and call only the ``NavigationNet``
contract (n2n/models/navnet.py). A policy is registered like every other plugin::

    @register_policy
    class Mine(Policy):
        name = "mine"
        stages = (StageSpec("train", holds="net"),)
        ...

Everything specific to a policy lives on its class, in its own module (timm's one file per
model family): its stages and config, its CPU-size overrides (``tiny``), the networks
``n2n bench --policies`` times (``bench_cases``) and its published parameter count
(``published``). The bench and the tests iterate ``registry.names("policy")`` and read these.
"""
from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

from torch import nn

from n2n.artifacts import Artifact
from n2n.models.navnet import NavigationNet
from n2n.registry import register

P = TypeVar("P", bound="type[Policy]")


@dataclass(frozen=True)
class StageSpec:
    """One training stage of a policy.

    ``needs``: stages that must run first (added to the plan when this one is asked for).
    ``uses``: stages whose artifacts it takes when they are in the plan (e.g. fine-tuning starts
    from pretraining if there was one). ``hashed``: config sections besides the stage's own that
    change its result. ``model_keys``: the slice of ``model`` it builds (None: all of it).
    ``holds``: the LightningModule attribute whose state is the stage's artifact.
    ``deployable``: its artifact is the policy's ``NavigationNet``.
    ``revision``: bumped when the stage's training changes in a way its config does not show (how
    it validates or stops), so stored stages of the older kind are retrained, not reused; 0 is
    left out of the hash, which keeps the hashes of stages never revised.
    """

    name: str
    holds: str
    needs: tuple[str, ...] = ()
    uses: tuple[str, ...] = ()
    hashed: tuple[str, ...] = ()
    model_keys: tuple[str, ...] | None = None
    deployable: bool = True
    revision: int = 0
    #: ``optional``: left out of the default pipeline; a config lists it in ``stages`` to run it
    #: (and ``eval`` then evaluates it when it is the last deployable stage listed)
    optional: bool = False
    #: how the runner trains it: ``fit`` (Lightning on the dataset) or ``dagger`` (n2n.runner.dagger)
    trainer: str = "fit"


DAGGER_STAGE = "dagger"


def dagger_stage(after: StageSpec) -> StageSpec:
    """The DAgger stage a policy adds after its last training stage ``after``: it continues
    training ``after``'s network (the same ``holds``, model slice and loss sections) on the
    aggregate of the expert's labels of the states that network visits in the simulator.
    Optional: an experiment lists ``dagger`` in ``stages`` to run it (docs/dagger.md)."""
    return StageSpec(DAGGER_STAGE, holds=after.holds, needs=(after.name,), hashed=after.hashed,
                     model_keys=after.model_keys, deployable=True, optional=True, trainer="dagger")


def dagger_sections() -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``dagger`` section's (schema, defaults), for a policy that adds the stage."""
    from n2n.config.stages import DAGGER

    return {DAGGER_STAGE: DAGGER.schema()}, {DAGGER_STAGE: DAGGER.defaults()}


@dataclass(frozen=True)
class DerivedTable:
    """A per-sample table a stage computes from an upstream stage's artifact once, and every
    stage sharing that artifact reuses (Narrate2Nav: the frozen Teacher's ctx for each sample).
    A policy asks for it in ``datamodule`` with ``upstream.table(...)``; the runner keeps it in the
    upstream folder, checksummed in its stage.json (n2n/runner/tables.py)."""

    name: str                            # the file stem (``<name>_<split>.npy``) and the batch key
    upstream: str                        # the stage whose folder keeps it
    compute: Callable[[str], Any]        # split -> float32 rows, row i for split sample i


#: how a caller keeps a derived table: (table, split) -> its rows (the runner: a checksummed file)
TableKeeper = Callable[[DerivedTable, str], Any]


class Upstream(dict):
    """The upstream stages' artifacts by stage name (a ``dict[str, Artifact]``), as a stage's
    ``module`` and ``datamodule`` get them, and the one way a policy asks for a table derived
    from one of them: ``upstream.table(DerivedTable(...))`` is ``split -> rows``, kept by the
    caller's ``keep`` (the runner: in the upstream folder, checksummed in its stage.json), or
    computed in memory when there is none (a caller outside the runner)."""

    def __init__(self, artifacts: Mapping[str, Artifact] | None = None, keep: TableKeeper | None = None):
        super().__init__(artifacts or {})
        self._keep = keep

    def table(self, table: DerivedTable) -> Callable[[str], Any]:
        if table.upstream not in self:
            raise KeyError(f"table {table.name}: stage {table.upstream} is not upstream ({', '.join(self) or 'none'})")
        keep = self._keep
        return (lambda split: keep(table, split)) if keep is not None else table.compute


@dataclass(frozen=True)
class Published:
    """A policy's size as its authors published it (docs/baselines.md's table checks both)."""

    #: millions of parameters the published code holds (REFERENCE.md), two decimals
    params_m: float
    #: parameters of n2n's network at the published defaults (what `n2n summary` counts)
    ours: int


@dataclass
class BenchNet:
    """A network built for timing: in eval mode, random init, with the config a Navigator reads
    and the published-weight keys left out (timing does not depend on weight values)."""

    net: NavigationNet
    cfg: dict[str, Any]
    unloaded: tuple[str, ...] = ()


#: a bench case's builder: an input size (None: the published one) -> the network
BenchBuild = Callable[["tuple[int, int] | None"], BenchNet]


@dataclass(frozen=True)
class BenchCase:
    """One network `n2n bench --policies` times, at the policy's published size, random init."""

    name: str        # the key a user gives to --policies
    note: str        # what it times, printed under the table
    build: BenchBuild


class Policy:
    """Base class of policy plugins; see the module docstring and docs/plugins.md."""

    #: the registry name (``register_policy`` registers the class under it)
    name: str = ""
    #: the training stages in order; the runner appends ``eval`` after the last deployable one
    stages: tuple[StageSpec, ...] = ()
    #: a one-line note shown by `n2n registry list` and kept in reports (e.g. horizon caveats)
    note: str = ""
    #: config sections overlaid on the defaults for a CPU run (small backbones): what `size: tiny`
    #: selects, over n2n/config/sizes.yaml's small frames and CPU training; a CPU experiment is
    #: its experiment with `size: tiny` (experiments/cpu.yaml), never these values written again
    tiny: Mapping[str, Any] = {}
    #: its published parameter count, when a paper gives one
    published: Published | None = None
    #: `n2n bench --policies` with no list times this policy's cases
    bench_default: bool = False
    #: the repository's experiment files (under experiments/) that train it at CPU size
    #: ("quickstart") and, where it has one, at the paper's ("paper"): the tests and
    #: benchmarks/bench_train.py read them (a wheel ships neither; nothing in n2n does)
    experiments: Mapping[str, str] = {}

    # ------------------------------------------------------------------ config
    @property
    def sizes(self) -> dict[str, Mapping[str, Any]]:
        """The sections each ``size:`` an experiment may select overlays (n2n.config.loader.size_layer)."""
        return {"tiny": self.tiny}

    @abstractmethod  # the mark the registry's contract check reads (n2n.contracts)
    def schema(self) -> dict[str, Any]:
        """The config sections this policy owns (``model`` and one per stage), in n2n's schema
        language (n2n/config/schema.py)."""
        raise NotImplementedError

    @abstractmethod
    def defaults(self) -> dict[str, Any]:
        """Default values of those sections."""
        raise NotImplementedError

    def check(self, cfg: dict[str, Any], source: str) -> None:
        """Cross-key checks the schema cannot express; raise UserError."""

    #: keys that moved, old dotted path -> new (a baseline's loss options, ``model.`` -> ``train.``):
    #: an experiment setting an old one is a one-line error naming the new one, and a stored
    #: config is read with them moved (``upgrade``)
    moved: Mapping[str, str] = {}

    def upgrade(self, cfg: dict[str, Any]) -> dict[str, Any]:
        """A config a run stored before keys moved, with them at their new paths (a copy;
        n2n.compat.move_keys)."""
        from n2n.compat import move_keys

        return move_keys(cfg, self.moved)

    # ------------------------------------------------------------------ networks
    @abstractmethod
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
    @abstractmethod
    def module(self, stage: str, cfg: dict[str, Any], upstream: Upstream) -> Any:
        """The LightningModule training ``stage``: the policy builds its networks (upstream
        weights loaded) and hands them to it."""
        raise NotImplementedError

    def prepare(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any) -> None:
        """Set what the stage's networks take from the data before training (a baseline's action
        scale); saved with their weights. Runs after ``module``, before ``datamodule``."""

    @abstractmethod
    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any, upstream: Upstream) -> Any:
        """The LightningDataModule feeding ``stage``; it only builds data. ``upstream``: the same
        artifacts ``module`` had; a per-sample table derived from one of them is
        ``upstream.table(DerivedTable(...))`` (computed once, kept by the runner)."""
        raise NotImplementedError

    def frozen_encoders(self, module: Any) -> dict[str, nn.Module]:
        """Encoders a stage keeps frozen, by config path, so a random one can be reported."""
        return {}

    # ------------------------------------------------------------------ bench and published size
    def bench_cases(self) -> tuple[BenchCase, ...]:
        """The networks `n2n bench --policies` times for this policy (none: it is not benched)."""
        return ()

    def unpublished_params(self, net: nn.Module) -> int:
        """Parameters the published code holds that ``net`` does not (heads it never uses):
        ``published.params_m`` counts them."""
        return 0

    def config(self, *layers: Mapping[str, Any], overrides: Sequence[str] = (), size: str | None = None
               ) -> dict[str, Any]:
        """This policy's validated config from its defaults, the ``size`` it names (``"tiny"``),
        ``layers`` and dotlist ``overrides``, without an experiment file."""
        from n2n.config import read_experiment, resolve_experiment
        from n2n.config.loader import SIZE_KEY, deep_merge

        base: dict[str, Any] = {"policy": {"name": self.name}, SIZE_KEY: size}
        for layer in layers:
            base = deep_merge(base, dict(layer))
        return resolve_experiment(read_experiment(None, list(overrides), base=base), self).cfg

    # ------------------------------------------------------------------ helpers
    def stage(self, name: str) -> StageSpec:
        for spec in self.stages:
            if spec.name == name:
                return spec
        raise KeyError(name)

    @property
    def final_stage(self) -> str:
        """The last deployable stage of the default pipeline (optional stages left out): its
        artifact is what eval, sim and export load unless a config adds an optional one."""
        return [s.name for s in self.stages if s.deployable and not s.optional][-1]

    def deployed_stage(self, stages: Sequence[str]) -> str:
        """The stage whose network a pipeline of ``stages`` deploys: the last deployable one
        listed, else ``final_stage``."""
        listed = [s.name for s in self.stages if s.deployable and s.name in stages]
        return listed[-1] if listed else self.final_stage

    @property
    def default_stages(self) -> list[str]:
        """The stages a config runs unless it says otherwise (optional ones left out)."""
        return [s.name for s in self.stages if not s.optional]


def register_policy(cls: P | None = None, *, card: dict | str | Path | None = None) -> Any:
    """Register a Policy subclass under its ``name`` (``@register_policy``, or
    ``@register_policy(card=...)`` for a card outside registry/policy/)."""
    def decorator(policy: P) -> P:
        if not policy.name:
            raise ValueError(f"{policy.__qualname__}: a policy sets `name` before it is registered")
        return register("policy", policy.name, card=card)(policy)

    return decorator(cls) if cls is not None else decorator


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
