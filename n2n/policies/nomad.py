"""NoMaD (Sridhar et al. 2024) as a policy: ViNT's encoders with GroupNorm and goal masking, a
1-D U-Net denoising 8 waypoints (n2n/models/baselines/nomad.py), one ``train`` stage. It is ViNT's
policy with its own network: the same published schedule and the same unused published parameters."""
from __future__ import annotations

from typing import Any

from torch import nn

from n2n.config.schema import NON_NEGATIVE, POSITIVE_INT, PROBABILITY
from n2n.config.stages import Option
from n2n.models.baselines.common import WeightEMA
from n2n.models.baselines.nomad import NoMaDNet
from n2n.policies.base import BenchCase, Published, register_policy
from n2n.policies.baselines import action_loss
from n2n.policies.vint import ViNTPolicy


@register_policy
class NoMaDPolicy(ViNTPolicy):
    """NoMaD (Sridhar et al.): ViNT encoders with goal masking and a diffusion action head."""

    name = "nomad"
    net_class = NoMaDNet
    criterion = "nomad"
    #: train/config/nomad.yaml's optimisation: ViNT's, at a lower learning rate; its own loss
    #: and the EMA of its weights it evaluates and deploys (diffusers' EMAModel(power=0.75))
    train = ViNTPolicy.train.replace({"goal_mask_prob": Option(PROBABILITY, 0.5),
                                      **action_loss(alpha=1e-4, min_action_distance=3, max_action_distance=20),
                                      "ema_power": Option(NON_NEGATIVE, 0.75),
                                      "noise_samples": Option(POSITIVE_INT, 1)},
                                     # the diffusion head's first validations score worse than
                                     # standing still, rising before they fall (about 80 steps at
                                     # lr 3e-3, more than 135 at 7e-4 on the demo's data): early
                                     # stopping (or pruning) must not read that as a plateau
                                     lr=1e-4, min_steps=400)
    tiny = {"model": {"image_size": [36, 48], "backbone": "test_efficientnet", "encoding_size": 64,
                      "mha_num_attention_heads": 4, "mha_num_attention_layers": 2, "down_dims": [16, 32, 64],
                      "diffusion_step_embed_dim": 32}}
    published = Published(params_m=19.05, ours=15_697_915)

    @property
    def moved(self) -> dict[str, str]:  # type: ignore[override]
        # the EMA power was the net's before it moved to `train`, with the loss's options;
        # noise_samples came later, in `train`, and never lived under `model`
        moved = {**super().moved, "model.ema_power": "train.ema_power"}
        moved.pop("model.noise_samples")
        return moved

    def build_ema(self, cfg: dict[str, Any], stage: str, net: nn.Module) -> nn.Module:
        return WeightEMA(net, power=float(cfg[stage]["ema_power"]))

    def bench_cases(self) -> tuple[BenchCase, ...]:
        # timed twice: its published deployment setting, and one sample
        return (self.bench_case(self.name, "published deployment: 10 denoising steps, 8 samples"),
                self.bench_case(f"{self.name}-1sample", "10 denoising steps, 1 sample", num_samples=1))
