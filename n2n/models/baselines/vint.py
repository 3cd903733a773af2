"""ViNT (Shah et al. 2023) as visualnav-transformer's train/vint_train/models/vint builds it.

Each context frame is one EfficientNet-B0 token; a second EfficientNet-B0 reads [current frame,
goal image] on 6 channels and gives the goal token. Context + 2 tokens plus a fixed sinusoidal
encoding go through a pre-norm transformer; the flattened output goes through an MLP to a
temporal distance and actions, as GNM. The per-frame encoder streams.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from n2n.models.baselines.common import FrameTokens, ImageInput, ScaledActionsNet, mlp, size_hw, timm_backbone
from n2n.models.baselines.gnm import actions_from
from n2n.models.navnet import Observation
from n2n.models.positional import SinusoidalPositional
from n2n.errors import UserError


def efficientnet(backbone: str, in_chans: int) -> nn.Module:
    """efficientnet_pytorch's ``EfficientNet.from_name`` in timm: dropout 0.2 after pooling and
    drop-connect 0.2, random init (visualnav-transformer never loads ImageNet weights)."""
    return timm_backbone(backbone, in_chans=in_chans, drop_rate=0.2, drop_path_rate=0.2)


def encoder_layers(d: int, heads: int, layers: int, ff_factor: int, policy: str) -> nn.TransformerEncoder:
    """Their self-attention stack: pre-norm, GELU, dropout 0.1, and no final norm."""
    if d % heads:
        raise UserError(f"{policy}: the encoding size {d} must be divisible by mha_num_attention_heads {heads}")
    layer = nn.TransformerEncoderLayer(d, heads, ff_factor * d, activation="gelu", batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ViNTNet(FrameTokens, ScaledActionsNet):
    """Defaults are train/config/vint.yaml's (image_size there is [W, H] = [85, 64])."""

    streaming = True
    needs = ("goal_image",)
    folded_encoders = ("obs_encoder", "goal_encoder")   # the deployed step: BatchNorms folded
    traced_modules = ("obs_encoder", "goal_encoder")   # batch-1 steps: Python dispatch is most of a call

    def __init__(self, context_size: int = 5, len_traj_pred: int = 5, learn_angle: bool = True,
                 obs_encoding_size: int = 512, mha_num_attention_heads: int = 4,
                 mha_num_attention_layers: int = 4, mha_ff_dim_factor: int = 4,
                 output_layers: list[int] = [256, 128, 64, 32], image_size: list[int] = [64, 85],
                 backbone: str = "tf_efficientnet_b0", horizon: int = 5):
        super().__init__(horizon, len_traj_pred, "vint")
        self.context = int(context_size)
        self.len_traj_pred = int(len_traj_pred)
        self.learn_angle = bool(learn_angle)
        self.images = ImageInput(size_hw(image_size, "vint"))
        d = int(obs_encoding_size)
        self.d = d
        self.obs_encoder = efficientnet(backbone, 3)
        self.goal_encoder = efficientnet(backbone, 6)
        self.compress_obs = nn.Linear(self.obs_encoder.num_features, d)
        self.compress_goal = nn.Linear(self.goal_encoder.num_features, d)
        tokens = self.context + 2
        self.positional = SinusoidalPositional(d, max_len=tokens)
        self.transformer = encoder_layers(d, mha_num_attention_heads, mha_num_attention_layers, mha_ff_dim_factor, "vint")
        self.head = mlp([tokens * d, d, *output_layers], final_relu=True)
        self.dist_head = nn.Linear(output_layers[-1], 1)
        self.action_head = nn.Linear(output_layers[-1], self.len_traj_pred * (4 if self.learn_angle else 2))

    def goal_token(self, obs: Observation) -> Tensor:
        pair = torch.cat([self.images(obs.frames[:, -1]), self.images(self.require(obs, "goal_image"))], dim=1)
        return self.compress_goal(self.goal_encoder(pair))

    def heads_from(self, feats: Tensor, obs: Observation) -> tuple[Tensor, Tensor]:
        tokens = torch.cat([feats[:, -(self.context + 1):], self.goal_token(obs)[:, None]], dim=1)
        z = self.head(self.transformer(self.positional(tokens)).flatten(1))
        return self.dist_head(z).squeeze(-1), actions_from(self.action_head(z), self.len_traj_pred, self.learn_angle)

    def heads(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(B,) distance and (B, len_traj_pred, 2 or 4) actions in normalised units."""
        return self.heads_from(self.frame_features(obs.frames[:, -(self.context + 1):]), obs)

    def decode(self, feats: Tensor, obs: Observation) -> Tensor:
        return self.to_units(self.heads_from(feats, obs)[1][:, : self.horizon, :2])

    def gradcam_layer(self) -> nn.Module:
        return self.obs_encoder.bn2  # the head conv's norm + SiLU: (B*T, 1280, h, w)
