"""CityWalker (Liu et al. 2025) as a policy: a frozen DINOv2 over past frames, past positions and
a target coordinate, a transformer, waypoints and arrival (n2n/models/baselines/citywalker.py),
one ``train`` stage."""
from __future__ import annotations

from typing import Any

from torch import nn

from n2n.config.schema import NON_NEGATIVE, NON_NEGATIVE_INT
from n2n.config.stages import Option
from n2n.models.baselines.citywalker import CityWalkerLoss, CityWalkerNet
from n2n.policies.base import BenchCase, Published, register_policy
from n2n.policies.baselines import BaselinePolicy, transformer_template

PATCH = 14  # DINOv2's patch side


@register_policy
class CityWalkerPolicy(BaselinePolicy):
    """CityWalker (Liu et al.): frozen image encoder, past positions and a target coordinate,
    transformer, waypoints and arrival."""

    name = "citywalker"
    net_class = CityWalkerNet
    loss_class = CityWalkerLoss
    #: config/citywalk_2000hr.yaml's optimisation and loss (arrived_threshold: steps past the
    #: last waypoint; input_noise: normalised units on the past positions)
    train = BaselinePolicy.train.replace(
        {"direction_loss_weight": Option(NON_NEGATIVE, 5.0), "feature_loss_weight": Option(NON_NEGATIVE, 0.1),
         "arrived_threshold": Option(NON_NEGATIVE_INT, 5), "input_noise": Option(NON_NEGATIVE, 0.1)},
        lr=2e-4, scheduler="cosine", batch_size=32, epochs=10)
    tiny = {"model": {"encoder": "test_vit", "encoder_image_size": [64, 64], "num_heads": 4, "num_layers": 2}}
    published = Published(params_m=208.42, ours=201_329_739)

    def bench_cases(self) -> tuple[BenchCase, ...]:
        return (self.bench_case(self.name, "published defaults (DINOv2 ViT-B/14, frozen)"),)

    def bench_input(self, image_size: tuple[int, int]) -> dict[str, Any]:
        # a ViT reads whole patches: its input is rounded up to a multiple of the patch
        return {"encoder_image_size": [-(-v // PATCH) * PATCH for v in image_size]}

    def unpublished_params(self, net: nn.Module) -> int:
        # the transformer's template layer and DINOv2's mask token
        return transformer_template(net) + net.feature_dim
