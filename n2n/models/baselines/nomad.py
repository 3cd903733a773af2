"""NoMaD (Sridhar et al. 2023) as visualnav-transformer's train/vint_train/models/nomad builds it.

The ViNT encoders with GroupNorm for BatchNorm give context+1 observation tokens and a goal token
from [current frame, goal image]; a transformer mixes them and the mean of its output tokens
conditions a 1-D U-Net that denoises the normalised waypoint deltas (DDPM, 10 steps). With
probability ``goal_mask_prob`` in training (``NoMaDLoss``), and wherever the goal is withheld at
inference, the goal token is masked from attention and left out of the mean: the exploration mode.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.errors import UserError
from n2n.models.baselines.common import (FrameTokens, ImageInput, ScaledActionsNet, deltas, goal_action_mask,
                                         group_norm_, masked_mean, mlp, size_hw)
from n2n.models.baselines.vint import efficientnet, encoder_layers
from n2n.models.navnet import Observation
from n2n.models.positional import SinusoidalPositional
from n2n.registry import register

SAMPLE_CHOICES = ("first", "mean", "medoid")


# ---- the 1-D conditional U-Net (diffusion_policy's ConditionalUnet1D structure) ----------------

class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step, then Linear-Mish-Linear (4x wide in between)."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        angle = t.float()[:, None] * freq[None]
        return self.mlp(torch.cat([angle.sin(), angle.cos()], dim=-1))


def conv_block(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition adds a per-channel bias between them (FiLM, bias only)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.conv1 = conv_block(c_in, c_out, kernel, groups)
        self.conv2 = conv_block(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.conv1(x) + self.film(cond)[..., None]
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """(B, L, input_dim) noisy sequence + step + global condition -> (B, L, input_dim) noise.

    Down path of ``len(down_dims)`` levels (halving length on all but the last), two mid blocks,
    an up path over all levels but the first with skip connections, and a final conv. As in
    diffusion_policy, every up level upsamples and the first level's skip goes unused, so L must
    be divisible by ``2 ** (len(down_dims) - 1)``.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, down_dims: Sequence[int] = (64, 128, 256),
                 step_embed_dim: int = 256, kernel_size: int = 3, n_groups: int = 8):
        super().__init__()
        self.step = StepEmbedding(step_embed_dim)
        cond = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        block = lambda a, b: FiLMResBlock(a, b, cond, kernel_size, n_groups)  # noqa: E731
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([block(a, b), block(b, b),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([block(2 * b, a), block(a, a), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(conv_block(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], input_dim, 1))
        self.levels = len(down_dims)

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        x = sample.transpose(1, 2)
        t = timestep.reshape(-1)
        t = t.expand(x.shape[0]) if t.numel() == 1 else t
        cond = torch.cat([self.step(t), global_cond], dim=-1)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, up in self.up:
            x = up(res2(res1(torch.cat([x, skips.pop()], dim=1), cond), cond))
        return self.final(x).transpose(1, 2)


# ---- NoMaD ---------------------------------------------------------------------------------------

def make_scheduler(steps: int):
    """NoMaD's DDPM scheduler (train/train.py)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(num_train_timesteps=steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         prediction_type="epsilon")


class DiffusionSchedule(nn.Module):
    """diffusers' DDPM scheduler as a submodule: its tables (betas, alphas, cumulative products)
    are plain tensor attributes of a non-module object, so ``_apply`` (what ``.to()``, ``.cuda()``
    and ``.half()`` run through) moves them with the net. It holds no state worth saving.

    The sampling steps are fixed by the config, so they are set once, as Python ints. Its
    ``timesteps`` stay on the host: diffusers looks each step up in them with ``nonzero`` and an
    ``if``, which on a GPU would sync with the host twice a step (``host_side`` names it for
    tests/test_devices.py).
    """

    host_side = ("ddpm.timesteps",)

    def __init__(self, steps: int):
        super().__init__()
        self.ddpm = make_scheduler(steps)
        self.ddpm.set_timesteps(steps)
        self.sampling_steps: list[int] = self.ddpm.timesteps.tolist()

    @property
    def train_steps(self) -> int:
        return int(self.ddpm.config.num_train_timesteps)

    def tensors(self) -> dict[str, Tensor]:
        """The tables that follow the module's device (all but the host-side ``timesteps``)."""
        return {k: v for k, v in vars(self.ddpm).items() if isinstance(v, Tensor) and k != "timesteps"}

    def _apply(self, fn, *args, **kwargs):
        for name, value in self.tensors().items():
            setattr(self.ddpm, name, fn(value))
        return super()._apply(fn, *args, **kwargs)


def choose_sample(samples: Tensor, how: str) -> Tensor:
    """(B, S, L, 2) sampled paths -> (B, L, 2).

    ``first``: NoMaD's deployment (navigate.py / explore.py take sample 0); an honest draw from the
    policy's distribution. ``mean``: the average path; lowest expected L2 error, but between two
    modes (left or right of a person) it can be a path no sample took. ``medoid``: the sample with
    the least summed distance to the others; a real sample from the densest mode.
    """
    if how == "first":
        return samples[:, 0]
    if how == "mean":
        return samples.mean(dim=1)
    flat = samples.flatten(2)
    cost = torch.cdist(flat, flat).sum(dim=-1)  # (B, S)
    return samples[torch.arange(samples.shape[0], device=samples.device), cost.argmin(dim=1)]


class NoMaDNet(FrameTokens, ScaledActionsNet):
    """Defaults are train/config/nomad.yaml's; action statistics are data_config.yaml's ``action_stats``
    (min [-2.5, -4], max [5, 4] in normalised units: per-step deltas, then mapped to [-1, 1])."""

    streaming = True
    needs = ("goal_image",)
    # why `n2n export` writes no graph of it (n2n/deploy/export.py reads this)
    export_blocker = ("its actions come from a 10-step DDPM sampling loop with fresh noise at every call, which a "
                      "traced graph would freeze; deploy it with n2n's Navigator (PyTorch), which runs the loop")
    # a deployed step: the encoders once and the U-Net ten times at batch 1, where Python's dispatch is
    # most of each call; the sampling loop and its noise stay in Python
    traced_modules = ("obs_encoder", "goal_encoder", "noise_net")

    def __init__(self, context_size: int = 3, len_traj_pred: int = 8, encoding_size: int = 256,
                 mha_num_attention_heads: int = 4, mha_num_attention_layers: int = 4, mha_ff_dim_factor: int = 4,
                 down_dims: list[int] = [64, 128, 256], diffusion_step_embed_dim: int = 256,
                 num_diffusion_iters: int = 10,
                 action_min: list[float] = [-2.5, -4.0], action_max: list[float] = [5.0, 4.0],
                 image_size: list[int] = [96, 96], backbone: str = "tf_efficientnet_b0",
                 num_samples: int = 8, sample_choice: str = "first", sample_seed: int | None = None,
                 horizon: int = 5):
        super().__init__(horizon, len_traj_pred, "nomad")
        if len_traj_pred % 2 ** (len(down_dims) - 1):
            raise UserError(f"nomad: len_traj_pred ({len_traj_pred}) must be divisible by 2^(len(down_dims) - 1) "
                            f"= {2 ** (len(down_dims) - 1)} for the U-Net")
        if sample_choice not in SAMPLE_CHOICES:
            raise UserError(f"nomad: sample_choice must be one of {', '.join(SAMPLE_CHOICES)}, got {sample_choice!r}")
        if num_samples < 1:
            raise UserError(f"nomad: num_samples must be >= 1, got {num_samples}")
        self.context = int(context_size)
        self.len_traj_pred = int(len_traj_pred)
        self.num_samples, self.sample_choice, self.sample_seed = int(num_samples), sample_choice, sample_seed
        self.register_buffer("action_min", torch.tensor(action_min, dtype=torch.float32))
        self.register_buffer("action_max", torch.tensor(action_max, dtype=torch.float32))
        self.images = ImageInput(size_hw(image_size, "nomad"))
        d = self.d = int(encoding_size)
        self.obs_encoder = group_norm_(efficientnet(backbone, 3))
        self.goal_encoder = group_norm_(efficientnet(backbone, 6))
        self.compress_obs = nn.Linear(self.obs_encoder.num_features, d)
        self.compress_goal = nn.Linear(self.goal_encoder.num_features, d)
        self.positional = SinusoidalPositional(d, max_len=self.context + 2)
        self.transformer = encoder_layers(d, mha_num_attention_heads, mha_num_attention_layers, mha_ff_dim_factor, "nomad")
        self.dist_head = mlp([d, d // 4, d // 16, 1], final_relu=False)
        self.noise_net = ConditionalUnet1D(2, d, down_dims, diffusion_step_embed_dim)
        self.scheduler = DiffusionSchedule(int(num_diffusion_iters))
        self.diffusion_steps = int(num_diffusion_iters)

    # -- the vision encoder -------------------------------------------------------------------
    def explore_of(self, obs: Observation) -> Tensor:
        """(B,) bool: where the goal is withheld (no goal image at all: everywhere)."""
        b, device = obs.batch_size, obs.frames.device
        if obs.goal_image is None:
            return torch.ones(b, dtype=torch.bool, device=device)
        return obs.explore.to(device).bool() if obs.explore is not None else torch.zeros(b, dtype=torch.bool, device=device)

    def condition(self, feats: Tensor, obs: Observation, explore: Tensor) -> Tensor:
        """(B, d): the mean of the transformer's tokens, over observations only where ``explore``."""
        current = self.images(obs.frames[:, -1])
        # an exploring sample's goal token is masked out, so any image stands in for a missing goal
        goal = self.images(obs.goal_image) if obs.goal_image is not None else current
        goal_token = self.compress_goal(self.goal_encoder(torch.cat([current, goal], dim=1)))
        tokens = torch.cat([feats[:, -(self.context + 1):], goal_token[:, None]], dim=1)
        padding = torch.zeros(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        padding[:, -1] = explore
        out = self.transformer(self.positional(tokens), src_key_padding_mask=padding)
        keep = (~padding).float()[..., None]
        return (out * keep).sum(dim=1) / keep.sum(dim=1)

    # -- actions ----------------------------------------------------------------------------------
    def normalise(self, positions: Tensor) -> Tensor:
        """Positions (normalised units) -> per-step deltas in [-1, 1]."""
        return 2 * (deltas(positions) - self.action_min) / (self.action_max - self.action_min) - 1

    def unnormalise(self, ndeltas: Tensor) -> Tensor:
        """[-1, 1] deltas -> positions in normalised units (summed)."""
        return ((ndeltas + 1) / 2 * (self.action_max - self.action_min) + self.action_min).cumsum(dim=1)

    def sample(self, cond: Tensor, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """(B, d) condition -> (B, S, len_traj_pred, 2) denoised [-1, 1] deltas."""
        b = cond.shape[0]
        cond = cond.repeat_interleave(num_samples, dim=0)
        x = torch.randn((b * num_samples, self.len_traj_pred, 2), generator=generator, device=cond.device,
                        dtype=cond.dtype)
        for t in self.scheduler.sampling_steps:
            eps = self.noise_net(x, torch.full((1,), t, device=cond.device), cond)
            x = self.scheduler.ddpm.step(eps, t, x, generator=generator).prev_sample
        return x.view(b, num_samples, self.len_traj_pred, 2)

    def generator_for(self, device: torch.device) -> torch.Generator | None:
        """A fresh generator at ``sample_seed`` per call (same noise for the same input), or global RNG."""
        if self.sample_seed is None or torch.device(device).type == "meta":  # meta tensors hold no values to draw
            return None
        return torch.Generator(device=device).manual_seed(int(self.sample_seed))

    def decode(self, feats: Tensor, obs: Observation, generator: torch.Generator | None = None) -> Tensor:
        cond = self.condition(feats, obs, self.explore_of(obs))
        generator = generator if generator is not None else self.generator_for(cond.device)
        # "first" keeps one draw, so drawing the other samples would only cost denoising passes
        drawn = 1 if self.sample_choice == "first" else self.num_samples
        paths = self.unnormalise(self.sample(cond, drawn, generator).flatten(0, 1))
        chosen = choose_sample(paths.view(cond.shape[0], drawn, self.len_traj_pred, 2), self.sample_choice)
        return self.to_units(chosen[:, : self.horizon])

    def predict(self, obs: Observation, generator: torch.Generator | None = None) -> Tensor:
        """(B, horizon, 2): the first ``horizon`` of the 8 denoised waypoints, in data units."""
        return self.decode(self.frame_features(obs.frames[:, -(self.context + 1):]), obs, generator)

    def distance(self, obs: Observation) -> Tensor:
        """(B,) predicted temporal distance to the goal image (their topological-map localiser)."""
        feats = self.frame_features(obs.frames[:, -(self.context + 1):])
        return self.dist_head(self.condition(feats, obs, torch.zeros_like(self.explore_of(obs)))).squeeze(-1)

    def gradcam_layer(self) -> nn.Module:
        return self.obs_encoder.bn2  # the head conv's GroupNorm + SiLU: (B*T, 1280, h, w)


@register("criterion", "nomad")
class NoMaDLoss(nn.Module):
    """``alpha MSE(dist on goal-conditioned samples) + (1 - alpha) masked MSE(eps_hat, eps)``.

    Each sample's goal is masked with probability ``goal_mask_prob`` (the exploration mode it
    learns); samples whose goal is too close or too far carry no diffusion loss, as in
    visualnav-transformer. ``noise_samples`` draws that many (noise, timestep) pairs for each
    sample's one encoding (1: the published loss, draw for draw): the encoders are most of a
    step, the U-Net little, so more draws lower the diffusion gradient's variance at little cost.
    Its options are the policy's ``train`` section: training only.
    """

    def __init__(self, goal_mask_prob: float, alpha: float, min_action_distance: int, max_action_distance: int,
                 noise_samples: int = 1):
        super().__init__()
        self.goal_mask_prob = float(goal_mask_prob)
        self.alpha = float(alpha)
        self.action_range = (int(min_action_distance), int(max_action_distance))
        self.noise_samples = int(noise_samples)

    def forward(self, net: NoMaDNet, batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        obs = Observation.from_batch(batch)
        b, device = obs.batch_size, obs.frames.device
        explore = torch.rand(b, device=device) < self.goal_mask_prob
        feats = net.frame_features(obs.frames[:, -(net.context + 1):])
        cond = net.condition(feats, obs, explore)
        goal_kept = (~explore).float()
        dist = net.dist_head(cond).squeeze(-1)
        dist_loss = (F.mse_loss(dist, batch["goal_offset"].float(), reduction="none") * goal_kept).mean() \
            / (goal_kept.mean() + 1e-2)
        draws = self.noise_samples   # each sample's draws sit together: (b * draws, ...)
        clean = net.normalise(net.future_labels(batch, net.len_traj_pred)).repeat_interleave(draws, dim=0)
        noise = torch.randn_like(clean)
        t = torch.randint(0, net.scheduler.train_steps, (b * draws,), device=device)
        noisy = net.scheduler.ddpm.add_noise(clean, noise, t)
        mask = goal_action_mask(batch["goal_offset"], *self.action_range).repeat_interleave(draws, dim=0)
        eps = net.noise_net(noisy, t, cond.repeat_interleave(draws, dim=0))
        diffusion_loss = masked_mean(F.mse_loss(eps, noise, reduction="none"), mask)
        loss = self.alpha * dist_loss + (1 - self.alpha) * diffusion_loss
        return loss, {"dist_loss": dist_loss.detach(), "diffusion_loss": diffusion_loss.detach(),
                      "goal_mask_rate": explore.float().mean()}
