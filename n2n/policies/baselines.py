"""The field's baselines as policies: GNM, ViNT, NoMaD and CityWalker, one ``train`` stage each.

The ``model`` section is the network's constructor (n2n/models/baselines/), so its defaults are
the published ones, kept once, in the signature. ``horizon`` is injected: every policy is scored
on the benchmark's horizon (the dataset's ``context``); a longer native horizon (NoMaD's 8) is
trained in full and scored on its first steps.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from torch import nn

from n2n.artifacts import Artifact
from n2n.config.schema import LIST, Field, Signature, stage_section
from n2n.errors import UserError
from n2n.models.baselines import NETS
from n2n.models.navnet import NavigationNet
from n2n.policies.base import Policy, StageSpec
from n2n.registry import register

STAGE = "train"


def horizon_of(cfg: Mapping[str, Any]) -> int:
    """The benchmark's horizon: the dataset's context (n future waypoints)."""
    return int(cfg["data"].get("context", 5))


class BaselinePolicy(Policy):
    """One network, one training stage with the network's published loss and optimiser."""

    net_class: type[NavigationNet]
    stages = (StageSpec(STAGE, holds="net"),)

    def schema(self) -> dict[str, Any]:
        return {"model": Signature(self.net_class, f"{self.name} network", injected=("horizon",)),
                STAGE: stage_section(optimizer=Field((str,), choices=("adam", "adamw")), betas=LIST)}

    @property
    def name(self) -> str:
        return next(k for k, v in NETS.items() if v is self.net_class)

    def defaults(self) -> dict[str, Any]:
        published = dict(self.net_class.optimizer_defaults)
        train = {"epochs": published.get("epochs", 30), "batch_size": published.get("batch_size", 256),
                 "lr": published["lr"], "weight_decay": published.get("weight_decay", 0.0),
                 "scheduler": published.get("scheduler", "none"), "warmup_epochs": published.get("warmup_epochs", 0),
                 "limit_batches": None, "val_every": 1, "optimizer": published.get("optimizer", "adamw"),
                 "betas": list(published.get("betas", (0.9, 0.999)))}
        return {"model": {}, STAGE: train}

    def check(self, cfg: dict[str, Any], source: str) -> None:
        native = int(cfg["model"].get("len_traj_pred", horizon_of(cfg)))
        horizon = horizon_of(cfg)
        if native < horizon:
            raise UserError(f"{source}: model.len_traj_pred: {self.name} predicts {native} waypoints, fewer than the "
                            f"benchmark's horizon (data.context = {horizon})")
        actions = cfg["data"].get("action_horizon") or horizon
        if actions < native:
            raise UserError(f"{source}: data.action_horizon: {self.name} trains on {native} future waypoints "
                            f"(model.len_traj_pred); set data.action_horizon >= {native} (now {actions})")
        frames = int(cfg["model"].get("context_size", 0))
        if frames > int(cfg["data"].get("context", 5)) + 1:
            raise UserError(f"{source}: model.context_size: {self.name} reads {frames} past frames; the dataset gives "
                            f"data.context + 1 = {int(cfg['data'].get('context', 5)) + 1}")

    def build_net(self, cfg: dict[str, Any]) -> NavigationNet:
        return self.net_class(**cfg["model"], horizon=horizon_of(cfg))

    def networks(self, cfg: dict[str, Any], stages: tuple[str, ...]) -> dict[str, nn.Module]:
        return {self.name: self.build_net(cfg)}

    def module(self, stage: str, cfg: dict[str, Any], upstream: Mapping[str, Artifact]) -> Any:
        from n2n.training import NetModule

        return NetModule(cfg, stage, self.build_net(cfg))

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Mapping[str, Path]) -> Any:
        from n2n.data.datamodule import N2NDataModule

        set_action_scale(module.net, dataset, cfg)
        stage_cfg = cfg[stage]
        # future frames only where the loss reads them (CityWalker's feature loss)
        frames = "both" if "future_frames" in getattr(self.net_class, "batch_needs", ()) else "past"
        return N2NDataModule(dataset, batch_size=stage_cfg["batch_size"], seed=cfg["seed"],
                             eval_batch_size=cfg["eval"]["batch_size"], load_frames=frames)

    def frozen_encoders(self, module: Any) -> dict[str, Any]:
        """A baseline that freezes its image encoder (CityWalker) names it with its weight source."""
        from types import SimpleNamespace

        from n2n.models.weights import WeightSource

        model = module.cfg["model"]
        if not model.get("freeze_encoder"):
            return {}
        source = WeightSource("file" if model.get("pretrained") else "random", model.get("pretrained"))
        return {"model.encoder": SimpleNamespace(frozen=True, weights=source)}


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


def _policy(name: str, description: str) -> type[BaselinePolicy]:
    cls = type(f"{NETS[name].__name__.removesuffix('Net')}Policy", (BaselinePolicy,),
               {"net_class": NETS[name], "__doc__": description, "__module__": __name__})
    return register("policy", name)(cls)


GNMPolicy = _policy("gnm", "GNM (Shah et al.): stacked-frame MobileNetV2, image goal, distance and action heads.")
ViNTPolicy = _policy("vint", "ViNT (Shah et al.): per-frame EfficientNet-B0 tokens, image goal, 4-layer transformer.")
NoMaDPolicy = _policy("nomad", "NoMaD (Sridhar et al.): ViNT encoders with goal masking and a diffusion action head.")
CityWalkerPolicy = _policy("citywalker", "CityWalker (Liu et al.): frozen image encoder, past positions and a target "
                                         "coordinate, transformer, waypoints and arrival.")
