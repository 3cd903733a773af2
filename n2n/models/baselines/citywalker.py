"""CityWalker (Liu et al., CVPR 2025) as ai4ce/CityWalker's released model builds it (model/citywalker_feat.py,
config/citywalk_2000hr.yaml).

A frozen DINOv2 encodes each of the ``context_size`` frames to its CLS token. The frames'
positions in the current robot frame and the target coordinate, each in a polar Fourier embedding,
are flattened into one coordinate token. A pre-norm transformer over [frame tokens, coordinate
token] predicts features; its flattened output goes through an MLP to waypoint deltas (summed) and
an arrival logit. Training (``CityWalkerLoss``) also regresses the frame tokens' outputs onto the
frozen encoder's features of the future frames. The encoder is per frame, so the net streams.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.errors import UserError
from n2n.models.baselines.common import ImageInput, ScaledActionsNet, mlp, size_hw
from n2n.models.baselines.vint import encoder_layers
from n2n.models.encoders import _timm_create, freeze_
from n2n.models.navnet import Observation
from n2n.models.positional import SinusoidalPositional
from n2n.models.weights import resolve_weights
from n2n.registry import register


class PolarFourier(nn.Module):
    """(..., 2) x, y -> (r, theta, sin/cos(2^k theta), sin/cos(2^k r)) for k < num_freqs."""

    def __init__(self, num_freqs: int = 6, include_input: bool = True):
        super().__init__()
        self.include_input = include_input
        self.register_buffer("freqs", 2.0 ** torch.arange(num_freqs, dtype=torch.float32), persistent=False)
        self.out_dim = 4 * num_freqs + (2 if include_input else 0)

    def forward(self, xy: Tensor) -> Tensor:
        r = xy.norm(dim=-1, keepdim=True)
        x, y = xy[..., :1], xy[..., 1:]
        # atan2(0, 0) is 0 in torch; ONNX has no atan2 and its atan(y / x) form gives NaN there
        # (the current position is the origin), so 0 / 0 becomes 0 / 1: the same value
        theta = torch.atan2(y, torch.where((x == 0) & (y == 0), torch.ones_like(x), x))
        parts = [r, theta] if self.include_input else []
        parts += [torch.sin(theta * self.freqs), torch.cos(theta * self.freqs),
                  torch.sin(r * self.freqs), torch.cos(r * self.freqs)]
        return torch.cat(parts, dim=-1)


class CityWalkerNet(ScaledActionsNet):
    """Defaults are the released config (citywalk_2000hr.yaml): DINOv2 ViT-B/14 frozen, 5 frames,
    16 layers, 8 heads. ``context_size`` counts every frame read, the current one included (as
    CityWalker's own config does; visualnav-transformer's counts the past ones only)."""

    streaming = True
    needs = ("goal", "past_waypoints")
    traced_modules = ("encoder",)   # the frozen image encoder of a batch-1 step, without Python's dispatch

    def __init__(self, context_size: int = 5, len_traj_pred: int = 5, encoder: str = "vit_base_patch14_dinov2",
                 encoder_image_size: list[int] = [350, 630], pretrained: str | None = None,
                 freeze_encoder: bool = True, num_freqs: int = 6, num_heads: int = 8, num_layers: int = 16,
                 ff_dim_factor: int = 4, output_layers: list[int] = [256, 128, 64, 32], horizon: int = 5):
        super().__init__(horizon, len_traj_pred, "citywalker")
        if context_size < 1:
            raise UserError(f"citywalker: context_size counts the frames read, current one included: >= 1, got {context_size}")
        self.frames_read = int(context_size)
        self.context = self.frames_read - 1
        self.len_traj_pred = int(len_traj_pred)
        size = size_hw(encoder_image_size, "citywalker")
        self.images = ImageInput(size)
        # a ViT keeps its native position grid (DINOv2: 518 px, as the hub checkpoint) and interpolates
        # it to the input size, as DINOv2 itself does: local checkpoints load without resizing
        vit = {"dynamic_img_size": True} if encoder.startswith("vit") else {}
        self.encoder = _timm_create(encoder, resolve_weights(pretrained, "model.pretrained"), num_classes=0, **vit)
        self.frozen = bool(freeze_encoder)
        if self.frozen:
            freeze_(self.encoder)
        d = self.d = int(self.encoder.num_features)
        self.coords = PolarFourier(num_freqs)
        self.compress_coords = nn.Linear(self.coords.out_dim * (self.frames_read + 1), d)
        tokens = self.frames_read + 1
        self.positional = SinusoidalPositional(d, max_len=tokens)
        self.transformer = encoder_layers(d, num_heads, num_layers, ff_dim_factor, "citywalker")
        self.head = mlp([tokens * d, *output_layers], final_relu=False)
        self.wp_head = nn.Linear(output_layers[-1], self.len_traj_pred * 2)
        self.arrive_head = nn.Linear(output_layers[-1], 1)

    def train(self, mode: bool = True):  # the frozen encoder keeps eval mode (no dropout, no BN updates)
        super().train(mode)
        if self.frozen:
            self.encoder.eval()
        return self

    @property
    def feature_dim(self) -> int:
        return self.d

    def frame_features(self, frames: Tensor) -> Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return encode_frames(self.images, self.encoder, frames)

    def positions(self, obs: Observation) -> Tensor:
        """(B, frames_read + 1, 2) normalised: the frames' positions (the current one at 0) and the target."""
        past = self.require(obs, "past_waypoints")
        if past.shape[1] < self.context:
            raise ValueError(f"citywalker reads {self.context} past positions; obs.past_waypoints has {past.shape[1]}")
        b = past.shape[0]
        here = torch.zeros(b, 1, 2, dtype=past.dtype, device=past.device)
        target = self.require(obs, "goal")[:, None]
        return self.from_units(torch.cat([past[:, past.shape[1] - self.context:], here, target], dim=1).float())

    def forward_from(self, feats: Tensor, coords: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """-> waypoints (B, L, 2) normalised, arrival logits (B,), predicted frame features (B, N, d)."""
        b = feats.shape[0]
        coord_token = self.compress_coords(self.coords(coords).flatten(1))
        tokens = torch.cat([feats[:, -self.frames_read:], coord_token[:, None]], dim=1)
        out = self.transformer(self.positional(tokens))
        z = self.head(out.flatten(1))
        waypoints = self.wp_head(z).view(b, self.len_traj_pred, 2).cumsum(dim=1)
        return waypoints, self.arrive_head(z).squeeze(-1), out[:, :-1]

    def decode(self, feats: Tensor, obs: Observation) -> Tensor:
        return self.to_units(self.forward_from(feats, self.positions(obs))[0][:, : self.horizon])

    def gradcam_layer(self) -> nn.Module:
        raise NotImplementedError("citywalker's image encoder is a frozen ViT with no convolutional map; "
                                  "the paper shows no attention map for it either")


def encode_frames(images: ImageInput, encoder: nn.Module, frames: Tensor) -> Tensor:
    """(B, T, 3, H, W) frames -> (B, T, d): resized and normalised, each through the encoder."""
    b, t = frames.shape[:2]
    return encoder(images(frames).flatten(0, 1)).view(b, t, -1)


class FrozenFrames(nn.Module):
    """A CityWalker net's frozen per-frame path (resize + normalise + encoder) as the frozen-
    feature cache (n2n/data/cache.py) reads an encoder: ``(B, T, 3, H, W) -> (B, T, d)``.

    It shares the net's modules without being registered in the net (its state_dict stays the
    net's own). Its cache identity names no weights digest, so the cache hashes the encoder's
    parameters: a table is keyed by the weights themselves, whatever file they came from.
    """

    modality = "vision"

    def __init__(self, net: CityWalkerNet):
        super().__init__()
        if not net.frozen:
            raise ValueError("citywalker: the encoder is trained (freeze_encoder false); its features cannot be cached")
        self.images, self.encoder, self.frozen = net.images, net.encoder, True

    def train(self, mode: bool = True):  # the cache restores this mode: the shared encoder stays in eval
        return super().train(False)

    def cache_identity(self) -> dict:
        cfg = getattr(self.encoder, "pretrained_cfg", None) or {}
        return {"class": "CityWalkerNet.frame_features", "encoder": cfg.get("architecture", type(self.encoder).__name__),
                "encoder_image_size": list(self.images.size), "weights": None}

    def forward(self, frames: Tensor) -> Tensor:
        return encode_frames(self.images, self.encoder, frames)


@register("criterion", "citywalker")
class CityWalkerLoss(nn.Module):
    """``L1(waypoints) + BCE(arrived) + 5 (1 - cos) + 0.1 MSE(predicted, future frame features)``.

    Arrived: the goal lies at most ``arrived_threshold`` steps past the last waypoint. Past
    positions (not the current one, not the target) get Gaussian noise of ``input_noise``
    normalised units, as CityWalker's dataset adds. Its options are the policy's ``train``
    section: training only.
    """

    #: the feature loss predicts the future frames' features: from the frames, or from the frozen-
    #: feature cache (``train.feature_cache``: ``past_feats`` / ``future_feats`` rows instead of frames)
    batch_needs: tuple[str, ...] = ("future_frames",)

    def __init__(self, direction_loss_weight: float, feature_loss_weight: float, arrived_threshold: int,
                 input_noise: float):
        super().__init__()
        self.direction_loss_weight, self.feature_loss_weight = float(direction_loss_weight), float(feature_loss_weight)
        self.arrived_threshold, self.input_noise = int(arrived_threshold), float(input_noise)

    def forward(self, net: CityWalkerNet, batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        obs = Observation.from_batch(batch)
        cached = batch.get("past_feats")   # the frozen encoder's features of the same frames, from the cache
        feats = net.frame_features(obs.frames[:, -net.frames_read:]) if cached is None else cached[:, -net.frames_read:]
        coords = net.positions(obs)
        if self.input_noise > 0 and net.context > 0:
            noise = torch.zeros_like(coords)
            noise[:, : net.context] = torch.randn_like(coords[:, : net.context]) * self.input_noise
            coords = coords + noise
        waypoints, arrive, predicted = net.forward_from(feats, coords)
        label = net.future_labels(batch, net.len_traj_pred)
        wp_loss = F.l1_loss(waypoints, label)
        arrived = (batch["goal_offset"] <= net.len_traj_pred + self.arrived_threshold).float()
        arrived_loss = F.binary_cross_entropy_with_logits(arrive, arrived)
        cos = F.cosine_similarity(waypoints.reshape(-1, 2), label.reshape(-1, 2), dim=-1, eps=1e-8)
        direction_loss = 1 - cos.mean()
        loss = wp_loss + arrived_loss + self.direction_loss_weight * direction_loss
        terms = {"waypoints_loss": wp_loss.detach(), "arrived_loss": arrived_loss.detach(),
                 "direction_loss": direction_loss.detach()}
        if self.feature_loss_weight > 0:
            cached = batch.get("future_feats")
            future = batch.get("future_frames") if cached is None else cached
            if future is None or future.shape[1] < net.frames_read:
                have = "none" if future is None else future.shape[1]
                raise ValueError(f"citywalker's feature loss needs {net.frames_read} future frames; the batch has {have}")
            future = future[:, : net.frames_read]
            target = (net.frame_features(future) if cached is None else future).detach()
            feature_loss = F.mse_loss(predicted, target)
            loss = loss + self.feature_loss_weight * feature_loss
            terms["feature_loss"] = feature_loss.detach()
        return loss, terms
