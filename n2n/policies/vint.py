"""ViNT (Shah et al. 2023) as a policy: per-frame EfficientNet-B0 tokens and a goal token from
[current frame, goal image], a 4-layer transformer (n2n/models/baselines/vint.py), one ``train`` stage."""
from __future__ import annotations

from torch import nn

from n2n.models.baselines.vint import ViNTNet
from n2n.policies.base import Published, register_policy
from n2n.policies.baselines import BaselinePolicy, action_loss, transformer_template

#: the classifier (Linear 1280 -> 1000) of an EfficientNet-B0, which the published code keeps
EFFICIENTNET_CLASSIFIER = 1280 * 1000 + 1000


@register_policy
class ViNTPolicy(BaselinePolicy):
    """ViNT (Shah et al.): per-frame EfficientNet-B0 tokens, image goal, 4-layer transformer."""

    name = "vint"
    net_class = ViNTNet
    criterion = "vnt"  # GNM's
    #: train/config/vint.yaml's optimisation and loss
    train = BaselinePolicy.train.replace(action_loss(alpha=0.5, min_action_distance=0, max_action_distance=10),
                                         lr=5e-4, scheduler="cosine", warmup_epochs=4, batch_size=256, epochs=100)
    tiny = {"model": {"image_size": [36, 48], "backbone": "test_efficientnet", "obs_encoding_size": 64,
                      "mha_num_attention_heads": 4, "mha_num_attention_layers": 2}}
    published = Published(params_m=29.66, ours=23_948_013)
    bench_default = True

    def unpublished_params(self, net: nn.Module) -> int:
        # the published code (NoMaD's too) keeps two EfficientNet classifiers and the
        # transformer's template layer, none of them used
        return transformer_template(net) + 2 * EFFICIENTNET_CLASSIFIER
