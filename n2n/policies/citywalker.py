"""CityWalker (Liu et al. 2025) as a policy: a frozen DINOv2 over past frames, past positions and
a target coordinate, a transformer, waypoints and arrival (n2n/models/baselines/citywalker.py),
one ``train`` stage."""
from __future__ import annotations

from typing import Any, Callable, Mapping

from torch import nn

from n2n.artifacts import Artifact

from n2n.config.schema import BOOL, NON_NEGATIVE, NON_NEGATIVE_INT
from n2n.config.stages import Option
from n2n.models.baselines.citywalker import CityWalkerNet, FrozenFrames
from n2n.policies.base import BenchCase, Published, register_policy
from n2n.policies.baselines import STAGE, BaselinePolicy, transformer_template

PATCH = 14  # DINOv2's patch side


@register_policy
class CityWalkerPolicy(BaselinePolicy):
    """CityWalker (Liu et al.): frozen image encoder, past positions and a target coordinate,
    transformer, waypoints and arrival."""

    name = "citywalker"
    net_class = CityWalkerNet
    criterion = "citywalker"
    #: config/citywalk_2000hr.yaml's optimisation and loss (arrived_threshold: steps past the
    #: last waypoint; input_noise: normalised units on the past positions). feature_cache (n2n's):
    #: the frozen encoder's features of every frame computed once (n2n/data/cache.py) and read
    #: per step, as the Narrate2Nav Teacher's are; the same training, without the encoder's
    #: forward passes (the frames it reads carry no random augmentation)
    train = BaselinePolicy.train.replace(
        {"direction_loss_weight": Option(NON_NEGATIVE, 5.0), "feature_loss_weight": Option(NON_NEGATIVE, 0.1),
         "arrived_threshold": Option(NON_NEGATIVE_INT, 5), "input_noise": Option(NON_NEGATIVE, 0.1),
         "feature_cache": Option(BOOL, True)},
        lr=2e-4, scheduler="cosine", batch_size=32, epochs=10)   # its published lr (n2n's default by chance)
    tiny = {"model": {"encoder": "test_vit", "encoder_image_size": [64, 64], "num_heads": 4, "num_layers": 2}}
    published = Published(params_m=208.42, ours=201_329_739)

    def caches_features(self, cfg: dict[str, Any], stage: str = STAGE) -> bool:
        """The stage reads the frozen encoder's features from the cache (a trained encoder: never)."""
        return bool(cfg[stage].get("feature_cache")) and bool((cfg.get("model") or {}).get("freeze_encoder", True))

    def build_loss(self, cfg: dict[str, Any], stage: str = STAGE) -> nn.Module:
        loss = super().build_loss(cfg, stage)
        if self.caches_features(cfg, stage):
            loss.batch_needs = ("future_feats",)
        return loss

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Mapping[str, Artifact]) -> Any:
        if not self.caches_features(cfg, stage):
            return super().datamodule(stage, cfg, module, dataset, upstream)
        from n2n.data.datamodule import N2NDataModule

        stage_cfg = cfg[stage]
        # past frames still load: validation scores net.predict on them; future frames do not
        return N2NDataModule(dataset, batch_size=stage_cfg["batch_size"], seed=cfg["seed"],
                             eval_batch_size=cfg["eval"]["batch_size"], load_frames="past",
                             features=frame_feature_sources(module.net, dataset))

    def bench_cases(self) -> tuple[BenchCase, ...]:
        return (self.bench_case(self.name, "published defaults (DINOv2 ViT-B/14, frozen)"),)

    def bench_input(self, image_size: tuple[int, int]) -> dict[str, Any]:
        # a ViT reads whole patches: its input is rounded up to a multiple of the patch
        return {"encoder_image_size": [-(-v // PATCH) * PATCH for v in image_size]}

    def unpublished_params(self, net: nn.Module) -> int:
        # the transformer's template layer and DINOv2's mask token
        return transformer_template(net) + net.feature_dim


def frame_feature_sources(net: CityWalkerNet, dataset: Any) -> dict[str, Callable[[str], Any]]:
    """The cache's tables for the past and the future frames: one per-frame table per split
    (both index it, by the batch's past and future frame ids), float32 so that a step reads what
    the encoder gives."""
    from n2n.data.cache import feature_provider

    provide = feature_provider(FrozenFrames(net), dataset, "vision", dtype="float32")
    tables: dict[str, Any] = {}

    def once(split: str) -> Any:
        if split not in tables:
            tables[split] = provide(split)
        return tables[split]

    return {"past_vision": once, "vision": once}
