"""NoMaD (Sridhar et al. 2024) as a policy: ViNT's encoders with GroupNorm and goal masking, a
1-D U-Net denoising 8 waypoints (n2n/models/baselines/nomad.py), one ``train`` stage."""
from __future__ import annotations

from torch import nn

from n2n.models.baselines.nomad import NoMaDNet
from n2n.policies.base import BenchCase, Published, register_policy
from n2n.policies.baselines import BaselinePolicy
from n2n.policies.vint import efficientnet_transformer_unused


@register_policy
class NoMaDPolicy(BaselinePolicy):
    """NoMaD (Sridhar et al.): ViNT encoders with goal masking and a diffusion action head."""

    name = "nomad"
    net_class = NoMaDNet
    #: train/config/nomad.yaml's optimisation
    train = BaselinePolicy.train.replace(lr=1e-4, scheduler="cosine", warmup_epochs=4, batch_size=256, epochs=100)
    tiny = {"model": {"image_size": [36, 48], "backbone": "test_efficientnet", "encoding_size": 64,
                      "mha_num_attention_heads": 4, "mha_num_attention_layers": 2, "down_dims": [16, 32, 64],
                      "diffusion_step_embed_dim": 32}}
    published = Published(params_m=19.05, ours=15_697_915)
    bench_default = True

    def bench_cases(self) -> tuple[BenchCase, ...]:
        # timed twice: its published deployment setting, and one sample
        return (self.bench_case(self.name, "published deployment: 10 denoising steps, 8 samples"),
                self.bench_case(f"{self.name}-1sample", "10 denoising steps, 1 sample", num_samples=1))

    def unpublished_params(self, net: nn.Module) -> int:
        return efficientnet_transformer_unused(net)
