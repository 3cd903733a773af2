"""GNM (Shah et al. 2023) as a policy: stacked-frame MobileNetV2 observation and goal-image
encoders, distance and action heads (n2n/models/baselines/gnm.py), one ``train`` stage."""
from __future__ import annotations

from n2n.models.baselines.gnm import GNMNet
from n2n.policies.base import Published, register_policy
from n2n.policies.baselines import BaselinePolicy, action_loss


@register_policy
class GNMPolicy(BaselinePolicy):
    """GNM (Shah et al.): stacked-frame MobileNetV2, image goal, distance and action heads."""

    name = "gnm"
    net_class = GNMNet
    criterion = "vnt"
    #: train/config/gnm.yaml's optimisation and loss
    train = BaselinePolicy.train.replace(action_loss(alpha=0.5, min_action_distance=2, max_action_distance=10),
                                         optimizer="adam", lr=7e-4, betas=[0.9, 0.98], batch_size=400, epochs=30)
    tiny = {"model": {"image_size": [36, 48], "backbone": "mobilenetv2_050", "obs_encoding_size": 128,
                      "goal_encoding_size": 128}}
    published = Published(params_m=8.66, ours=8_663_797)   # GNM keeps MobileNetV2's features only
    bench_default = True
