"""What the field's baselines share as policies: one network, one ``train`` stage with the
network's published loss and optimiser. Each baseline is its own module (n2n/policies/gnm.py,
vint.py, nomad.py, citywalker.py): its network and loss classes, published stage options, CPU
size, bench cases and published parameter count.

The loss's options (its weights, goal masking, the goal offsets that carry an action loss) are
training-only, so they are ``train`` options, not the net's; the loss is built from them and
handed to the LightningModule with the net. Before, they were ``model`` options: a stored config
that has them there is read with them moved (``Policy.moved``), an experiment that sets them
there is a one-line error naming the new key.

The ``model`` section is the network's constructor (n2n/models/baselines/), so its defaults are
the published ones, kept once, in the signature. ``horizon`` is injected: every policy is scored
on the benchmark's horizon (the dataset's ``context``); a longer native horizon (NoMaD's 8) is
trained in full and scored on its first steps.
"""
from __future__ import annotations

import inspect
from typing import Any, Mapping

from torch import nn

from n2n.artifacts import Artifact
from n2n.config.context import context_of
from n2n.config.schema import NON_NEGATIVE_INT, PROBABILITY, Signature
from n2n.config.stages import OPTIMIZER, Option, StageConfig
from n2n.errors import UserError
from n2n.models.navnet import NavigationNet
from n2n.policies.base import BenchCase, BenchNet, Policy, StageSpec, dagger_sections, dagger_stage

STAGE = "train"
TRAIN_STAGE = StageSpec(STAGE, holds="net")
#: the horizon every baseline is benched at (the paper's 5 waypoints)
BENCH_HORIZON = 5


class BaselinePolicy(Policy):
    """One network, one training stage with the network's published loss and optimiser."""

    net_class: type[NavigationNet]
    #: the training criterion's name in the registry (kind ``criterion``, docs/plugins.md):
    #: ``criterion(**its options from the train section)(net, batch) -> (loss, terms)``; its
    #: constructor's parameters are ``train`` options the policy states
    criterion: str
    stages = (TRAIN_STAGE, dagger_stage(TRAIN_STAGE))
    #: the ``train`` section: each baseline states the optimiser, learning rate, batch size and
    #: epochs its authors published, and its loss's options with their published values
    train: StageConfig = StageConfig(OPTIMIZER)

    @property
    def experiments(self) -> Mapping[str, str]:  # type: ignore[override]
        """Each baseline's CPU card (experiments/baselines/cpu/<name>.yaml)."""
        return {"quickstart": f"baselines/cpu/{self.name}.yaml"}

    def schema(self) -> dict[str, Any]:
        return {"model": Signature(self.net_class, f"{self.name} network", injected=("horizon",)),
                STAGE: self.train.schema(), **dagger_sections()[0]}

    def defaults(self) -> dict[str, Any]:
        return {"model": {}, STAGE: self.train.defaults(), **dagger_sections()[1]}

    def check(self, cfg: dict[str, Any], source: str) -> None:
        horizon = context_of(cfg)
        native = int(cfg["model"].get("len_traj_pred", horizon))
        if native < horizon:
            raise UserError(f"{source}: model.len_traj_pred: {self.name} predicts {native} waypoints, fewer than the "
                            f"benchmark's horizon (data.context = {horizon})")
        actions = cfg["data"].get("action_horizon") or horizon
        if actions < native:
            raise UserError(f"{source}: data.action_horizon: {self.name} trains on {native} future waypoints "
                            f"(model.len_traj_pred); set data.action_horizon >= {native} (now {actions})")
        frames = int(cfg["model"].get("context_size", 0))
        if frames > horizon + 1:
            raise UserError(f"{source}: model.context_size: {self.name} reads {frames} past frames; the dataset gives "
                            f"data.context + 1 = {horizon + 1}")

    def build_net(self, cfg: dict[str, Any]) -> NavigationNet:
        return self.net_class(**cfg["model"], horizon=context_of(cfg))

    @property
    def loss_class(self) -> type[nn.Module]:
        """The registered criterion's class."""
        from n2n import registry

        return registry.get("criterion", self.criterion)

    def loss_options(self) -> tuple[str, ...]:
        """The ``train`` options the loss takes: its constructor's parameters."""
        return tuple(k for k in inspect.signature(self.loss_class).parameters)

    def build_loss(self, cfg: dict[str, Any], stage: str = STAGE) -> nn.Module:
        missing = [k for k in self.loss_options() if k not in cfg[stage]]
        if missing:  # the policy author's omission, not the user's
            raise ValueError(f"{self.name}: {self.loss_class.__name__} takes {', '.join(missing)}, which the "
                             f"policy's `{stage}` StageConfig does not define; add them as its own options")
        return self.loss_class(**{k: cfg[stage][k] for k in self.loss_options()})

    @property
    def moved(self) -> dict[str, str]:  # type: ignore[override]
        # n2n kept the loss's options in `model` before they moved to `train`
        return {f"model.{k}": f"{STAGE}.{k}" for k in self.loss_options()}

    def networks(self, cfg: dict[str, Any], stages: tuple[str, ...]) -> dict[str, nn.Module]:
        return {self.name: self.build_net(cfg)}

    def module(self, stage: str, cfg: dict[str, Any], upstream: Mapping[str, Artifact]) -> Any:
        from n2n.training import NetModule

        net = self.build_net(cfg)
        return NetModule(cfg, stage, net, self.build_loss(cfg, stage), self.build_ema(cfg, stage, net))

    def build_ema(self, cfg: dict[str, Any], stage: str, net: nn.Module) -> nn.Module | None:
        """An EMA of the net's weights to train, validate and deploy (None: the weights themselves)."""
        return None

    def prepare(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any) -> None:
        set_action_scale(module.net, dataset, cfg)

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Mapping[str, Artifact]) -> Any:
        from n2n.data.datamodule import N2NDataModule

        stage_cfg = cfg[stage]
        # future frames only where the loss reads them (CityWalker's feature loss)
        frames = "both" if "future_frames" in getattr(self.loss_class, "batch_needs", ()) else "past"
        return N2NDataModule(dataset, batch_size=stage_cfg["batch_size"], seed=cfg["seed"],
                             eval_batch_size=cfg["eval"]["batch_size"], load_frames=frames)

    def frozen_encoders(self, module: Any) -> dict[str, Any]:
        """A baseline that freezes its image encoder (CityWalker) names it with its weight source."""
        from types import SimpleNamespace

        from n2n.models.encoders import weights_source
        from n2n.models.weights import WeightSource

        model = module.cfg["model"]
        if not model.get("freeze_encoder"):
            return {}
        source = WeightSource("file" if model.get("pretrained") else "random", model.get("pretrained"))
        # what random_frozen_encoders reads of an encoder: frozen, and None for random weights
        return {"model.encoder": SimpleNamespace(frozen=True, weights=source, weights_source=weights_source(source))}


    # ------------------------------------------------------------------ bench
    def bench_cases(self) -> tuple[BenchCase, ...]:
        return (self.bench_case(self.name, "published defaults"),)

    def bench_case(self, name: str, note: str, **model: Any) -> BenchCase:
        """The network at its published defaults (changed by ``model``), at an input size."""
        def build(image_size: tuple[int, int] | None) -> BenchNet:
            kwargs = {**model, **(self.bench_input(image_size) if image_size is not None else {})}
            net = self.net_class(horizon=BENCH_HORIZON, **kwargs).eval()
            size = [int(v) for v in net.images.size]
            cfg = {"data": {"name": "synthetic", "context": BENCH_HORIZON, "image_size": size},
                   "policy": {"name": self.name}}
            return BenchNet(net, cfg)
        return BenchCase(name, note, build)

    def bench_input(self, image_size: tuple[int, int]) -> dict[str, Any]:
        """The constructor keywords that set the network's input size."""
        return {"image_size": list(image_size)}


def action_loss(alpha: float, min_action_distance: int, max_action_distance: int) -> dict[str, Option]:
    """visualnav-transformer's loss options (GNM, ViNT, NoMaD) at a baseline's published values:
    the weight of the distance loss, and the goal offsets (steps) between which a sample carries
    an action loss."""
    return {"alpha": Option(PROBABILITY, alpha), "min_action_distance": Option(NON_NEGATIVE_INT, min_action_distance),
            "max_action_distance": Option(NON_NEGATIVE_INT, max_action_distance)}


def transformer_template(net: nn.Module) -> int:
    """Parameters of the template layer nn.TransformerEncoder deep-copies, which the published
    code registers beside its copies (n2n's networks hold only the copies)."""
    from n2n.models.networks import count_parameters

    return count_parameters(net.transformer.layers[0])["total"]


def set_action_scale(net: nn.Module, dataset: Any, cfg: Mapping[str, Any]) -> None:
    """The baseline's own normalisation: data units per step (metres per strided frame, or 1 when
    the dataset already normalises), from the data it trains on; saved with the weights."""
    import torch

    if not hasattr(net, "action_scale"):
        return
    info = dataset.info
    if cfg["data"].get("normalize"):
        scale = 1.0
    else:
        spacing = info.metric_waypoint_spacing or cfg["data"].get("metric_waypoint_spacing")
        if not spacing:
            raise UserError("data.metric_waypoint_spacing: the dataset records none, and the baselines normalise "
                            "actions by it; set it (metres per frame)")
        scale = float(spacing) * int(info.stride or 1)
    net.action_scale.copy_(torch.tensor(scale))
