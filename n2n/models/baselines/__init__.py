"""The field's baselines as NavigationNets: GNM, ViNT, NoMaD (visualnav-transformer) and CityWalker.

Each class's constructor keywords, with their defaults, are the policy's model options at the
published sizes; ``TINY`` holds the ones a CPU demo overrides (small backbones, 36x48 images), so
a few training steps take seconds on 2 cores. See docs/baselines.md.
"""
from __future__ import annotations

from n2n.models.baselines.citywalker import CityWalkerNet
from n2n.models.baselines.gnm import GNMNet
from n2n.models.baselines.nomad import NoMaDNet
from n2n.models.baselines.vint import ViNTNet

NETS = {"gnm": GNMNet, "vint": ViNTNet, "nomad": NoMaDNet, "citywalker": CityWalkerNet}

#: CPU-sized overrides of the published defaults (timm's tiny test backbones, random init).
TINY: dict[str, dict] = {
    "gnm": {"image_size": [36, 48], "backbone": "mobilenetv2_050", "obs_encoding_size": 128,
            "goal_encoding_size": 128},
    "vint": {"image_size": [36, 48], "backbone": "test_efficientnet", "obs_encoding_size": 64,
             "mha_num_attention_heads": 4, "mha_num_attention_layers": 2},
    "nomad": {"image_size": [36, 48], "backbone": "test_efficientnet", "encoding_size": 64,
              "mha_num_attention_heads": 4, "mha_num_attention_layers": 2, "down_dims": [16, 32, 64],
              "diffusion_step_embed_dim": 32},
    "citywalker": {"encoder": "test_vit", "encoder_image_size": [64, 64], "num_heads": 4, "num_layers": 2},
}

__all__ = ["CityWalkerNet", "GNMNet", "NETS", "NoMaDNet", "TINY", "ViNTNet"]
