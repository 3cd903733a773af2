"""GNM (Shah et al. 2023) as visualnav-transformer's train/vint_train/models/gnm builds it.

Two MobileNetV2 stacks: one on the context+1 frames stacked on channels, one on those frames plus
the goal image. Their pooled features are compressed, concatenated and mapped to a temporal
distance and ``len_traj_pred`` actions (x, y, cos, sin); x, y are deltas summed into waypoints.
Frames are stacked, so there is no per-frame encoder to stream.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.models.baselines.common import (ImageInput, ScaledActionsNet, goal_action_mask, masked_mean, mlp,
                                         path_headings, size_hw, timm_backbone, waypoint_cosines)
from n2n.models.navnet import Observation
from n2n.registry import register


class GNMNet(ScaledActionsNet):
    """Defaults are train/config/gnm.yaml's (image_size there is [W, H] = [85, 64])."""

    streaming = False
    needs = ("goal_image",)
    # the deployed step: BatchNorms folded, NHWC (benchmarks/bench_published.py: 0.66x the unfolded NCHW step)
    folded_encoders = ("obs_encoder", "goal_encoder")
    inference_channels_last = True
    traced_modules = ("obs_encoder", "goal_encoder")   # batch-1 steps: Python dispatch is most of a call

    def __init__(self, context_size: int = 5, len_traj_pred: int = 5, learn_angle: bool = True,
                 obs_encoding_size: int = 1024, goal_encoding_size: int = 1024,
                 image_size: list[int] = [64, 85], backbone: str = "mobilenetv2_100", horizon: int = 5):
        super().__init__(horizon, len_traj_pred, "gnm")
        self.context = int(context_size)
        self.len_traj_pred = int(len_traj_pred)
        self.learn_angle = bool(learn_angle)
        self.images = ImageInput(size_hw(image_size, "gnm"))
        frames = self.context + 1
        self.obs_encoder = timm_backbone(backbone, in_chans=3 * frames)
        self.goal_encoder = timm_backbone(backbone, in_chans=3 * (frames + 1))
        width = self.obs_encoder.num_features
        self.compress_obs = mlp([width, obs_encoding_size], final_relu=True)
        self.compress_goal = mlp([width, 1024, goal_encoding_size], final_relu=True)
        self.trunk = mlp([obs_encoding_size + goal_encoding_size, 256, 32], final_relu=True)
        self.dist_head = nn.Linear(32, 1)
        self.action_head = nn.Linear(32, self.len_traj_pred * (4 if self.learn_angle else 2))

    def heads(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(B,) distance and (B, len_traj_pred, 2 or 4) actions in normalised units."""
        frames = self.images(obs.frames[:, -(self.context + 1):]).flatten(1, 2)
        goal = self.images(self.require(obs, "goal_image"))
        z_obs = self.compress_obs(self.obs_encoder(frames))
        z_goal = self.compress_goal(self.goal_encoder(torch.cat([frames, goal], dim=1)))
        z = self.trunk(torch.cat([z_obs, z_goal], dim=1))
        return self.dist_head(z).squeeze(-1), actions_from(self.action_head(z), self.len_traj_pred, self.learn_angle)

    def predict(self, obs: Observation) -> Tensor:
        return self.to_units(self.heads(obs)[1][:, : self.horizon, :2])

    def gradcam_layer(self) -> nn.Module:
        return self.obs_encoder.bn2  # the last conv's norm + ReLU6: (B, 1280, h, w)


def actions_from(raw: Tensor, steps: int, learn_angle: bool) -> Tensor:
    """The action head's output -> waypoints (summed deltas) and unit (cos, sin) when learning angles."""
    raw = raw.view(raw.shape[0], steps, 4 if learn_angle else 2)
    parts = [raw[..., :2].cumsum(dim=1)]
    if learn_angle:
        parts.append(F.normalize(raw[..., 2:], dim=-1))
    return torch.cat(parts, dim=-1)


@register("criterion", "vnt")
class VNTLoss(nn.Module):
    """visualnav-transformer's GNM / ViNT loss: ``alpha 1e-2 MSE(dist) + (1 - alpha) masked MSE(actions)``.

    The action label is (x, y) in normalised units, plus (cos, sin) of the heading when the net
    learns angles; samples whose goal is too close or too far (``min_action_distance`` <
    goal_offset < ``max_action_distance``) carry no action loss. Its options are the policy's
    ``train`` section (training only: the net never reads them).
    """

    def __init__(self, alpha: float, min_action_distance: int, max_action_distance: int):
        super().__init__()
        self.alpha = float(alpha)
        self.action_range = (int(min_action_distance), int(max_action_distance))

    def forward(self, net: nn.Module, batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """``net``: GNM's or ViNT's (their ``heads``)."""
        dist, actions = net.heads(Observation.from_batch(batch))
        positions = net.future_labels(batch, net.len_traj_pred)
        label = torch.cat([positions, path_headings(positions)], dim=-1) if net.learn_angle else positions
        mask = goal_action_mask(batch["goal_offset"], *self.action_range)
        dist_loss = F.mse_loss(dist, batch["goal_offset"].float())
        action_loss = masked_mean(F.mse_loss(actions, label, reduction="none"), mask)
        loss = self.alpha * 1e-2 * dist_loss + (1 - self.alpha) * action_loss
        terms = {"dist_loss": dist_loss.detach(), "action_loss": action_loss.detach(),
                 **waypoint_cosines(actions[..., :2], label[..., :2], mask, prefix="action_")}
        if net.learn_angle:
            angles = waypoint_cosines(actions[..., 2:], label[..., 2:], mask, prefix="action_")
            terms.update({k.replace("waypts", "orien"): v for k, v in angles.items()})
        return loss, terms
