"""What the four baselines share: image input, timm backbones, action scaling, their loss terms, EMA.

visualnav-transformer's nets (GNM, ViNT, NoMaD) and CityWalker all feed ImageNet-normalised RGB,
predict waypoint *deltas* that are summed into positions, and reduce per-sample action losses with
a mask; the pieces live here once.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.errors import UserError
from n2n.models.encoders import IMAGENET_MEAN, IMAGENET_STD, _timm
from n2n.models.navnet import NavigationNet, Observation, as_float_images


def size_hw(image_size: Sequence[int], policy: str) -> tuple[int, int]:
    """``[H, W]`` from a config list (the baselines' own configs say [W, H]; ours say [H, W])."""
    if len(image_size) != 2 or any(int(s) < 8 for s in image_size):
        raise UserError(f"{policy}: image_size must be [H, W] with both >= 8, got {list(image_size)!r}")
    return int(image_size[0]), int(image_size[1])


class ImageInput(nn.Module):
    """uint8 or [0, 1] images (..., 3, H, W) -> resized, ImageNet-normalised float images."""

    def __init__(self, size: tuple[int, int]):
        super().__init__()
        self.size = size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        lead = images.shape[:-3]
        x = as_float_images(images).reshape(-1, *images.shape[-3:])
        if tuple(x.shape[-2:]) != self.size:
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False, antialias=True)
        x = (x - self.mean) / self.std
        return x.reshape(*lead, 3, *self.size)


def timm_backbone(name: str, in_chans: int = 3, **kwargs) -> nn.Module:
    """A randomly initialised timm model with no classifier: ``forward`` returns pooled features."""
    timm = _timm()
    try:
        return timm.create_model(name, pretrained=False, in_chans=in_chans, num_classes=0, **kwargs)
    except RuntimeError as exc:  # timm's "Unknown model"
        raise UserError(f"backbone {name!r} is not a timm model ({exc})") from None


def group_norm_(model: nn.Module, channels_per_group: int = 16) -> nn.Module:
    """Every BatchNorm -> GroupNorm(C // 16, C), as NoMaD does to its EfficientNets.

    timm's BatchNormAct2d carries its activation (and drop); the GroupNormAct that replaces it
    keeps both, so the SiLU after each norm survives the swap.
    """
    from timm.layers import BatchNormAct2d, GroupNormAct

    for name, module in list(model.named_modules()):
        if not isinstance(module, (BatchNormAct2d, nn.BatchNorm2d)):
            continue
        c = module.num_features
        new: nn.Module = nn.GroupNorm(max(1, c // channels_per_group), c)
        if isinstance(module, BatchNormAct2d):
            new = GroupNormAct(c, num_groups=max(1, c // channels_per_group), apply_act=False)
            new.act, new.drop = module.act, module.drop
        parent = model.get_submodule(name.rpartition(".")[0]) if "." in name else model
        setattr(parent, name.rpartition(".")[2], new)
    return model


def _conv_norm_pairs() -> dict[type, tuple[tuple[str, str], ...]]:
    """timm's EfficientNet family (MobileNetV2 included): per module class, each convolution
    with the norm its forward applies right after it, in forward order."""
    from timm.models._efficientnet_blocks import ConvBnAct, DepthwiseSeparableConv, EdgeResidual, InvertedResidual
    from timm.models.efficientnet import EfficientNet

    s2d = ("conv_s2d", "bn_s2d")
    return {EfficientNet: (("conv_stem", "bn1"), ("conv_head", "bn2")), ConvBnAct: (("conv", "bn1"),),
            DepthwiseSeparableConv: (s2d, ("conv_dw", "bn1"), ("conv_pw", "bn2")),
            InvertedResidual: (s2d, ("conv_pw", "bn1"), ("conv_dw", "bn2"), ("conv_pwl", "bn3")),
            EdgeResidual: (("conv_exp", "bn1"), ("conv_pwl", "bn2"))}


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """An eval copy of a timm EfficientNet / MobileNetV2 with every BatchNorm folded into the
    convolution before it (``torch.nn.utils.fusion.fuse_conv_bn_eval``): one pass over the
    activations less per layer, the same outputs to float rounding. timm's BatchNormAct2d keeps
    its activation (and drop) in place of the norm. Raises ValueError where a BatchNorm is left
    (a block this table does not know), rather than fold some and miss others silently."""
    import copy

    from timm.layers import BatchNormAct2d
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = copy.deepcopy(model).eval()
    pairs = _conv_norm_pairs()
    for module in list(folded.modules()):
        for cls, names in pairs.items():
            if type(module) is not cls:
                continue
            for conv_name, norm_name in names:
                conv, norm = getattr(module, conv_name, None), getattr(module, norm_name, None)
                if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):  # Conv2dSame too
                    setattr(module, conv_name, fuse_conv_bn_eval(conv, norm))
                    rest = nn.Sequential(norm.drop, norm.act) if isinstance(norm, BatchNormAct2d) else nn.Identity()
                    setattr(module, norm_name, rest)
    left = [name for name, m in folded.named_modules() if isinstance(m, nn.BatchNorm2d)]
    if left:
        raise ValueError(f"fold_batch_norms: {type(model).__name__} keeps BatchNorms it cannot fold: {', '.join(left[:3])}")
    return folded


class TracedOnFirstCall(nn.Module):
    """A frozen inference module run as its TorchScript trace, one trace per input signature
    (shapes, dtypes, strides) made on the first call with it. These networks are small: at batch 1
    Python's per-module dispatch is most of a call (NoMaD's U-Net: 120 module calls a denoising
    step), which a trace runs without. The same kernels run, so outputs are bitwise the eager
    module's (tests/test_inference_trace.py). With gradients enabled, or past ``MAX_TRACES``
    signatures, or where tracing fails, the eager module runs."""

    MAX_TRACES = 16

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module.eval()
        self._traces: dict[tuple, object] = {}

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:   # the wrapped module's own attributes (num_features, bn2, ...)
            return getattr(super().__getattr__("module"), name)

    def _apply(self, fn, recurse: bool = True):
        self._traces.clear()   # a trace holds the tensors it was made with
        return super()._apply(fn, recurse)

    def __getstate__(self) -> dict:
        # TorchScript modules do not pickle: a pickled or deep-copied module traces anew (a
        # Navigator's copy shares its network instead, n2n.deploy.navigator)
        return {**self.__dict__, "_traces": {}}

    def forward(self, *args: Tensor) -> Tensor:
        if torch.is_grad_enabled() or not all(isinstance(a, Tensor) for a in args):
            return self.module(*args)
        key = tuple((tuple(a.shape), a.dtype, a.stride(), a.device) for a in args)
        trace = self._traces.get(key)
        if trace is None:
            if len(self._traces) >= self.MAX_TRACES:
                return self.module(*args)
            trace = self._traces[key] = _trace(self.module, args)
        return trace(*args)


def without_traces(net: nn.Module) -> nn.Module:
    """A copy of an inference network with each ``TracedOnFirstCall`` replaced by the module it
    wraps: the eager step, to compare the traced one against."""
    import copy

    plain = copy.deepcopy(net)
    for name, module in list(plain.named_modules()):
        for child_name, child in list(module.named_children()):
            if isinstance(child, TracedOnFirstCall):
                setattr(module, child_name, child.module)
    return plain


def _trace(module: nn.Module, args: tuple[Tensor, ...]):
    """``module``'s TorchScript trace at ``args``, or the module itself where tracing fails."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # TorchScript's deprecation notice and its tracer warnings
            with torch.inference_mode(False), torch.no_grad():
                return torch.jit.trace(module, tuple(a.clone() for a in args), check_trace=False)
    except Exception:   # noqa: BLE001 - any tracer failure: the eager module is still correct
        return module


def mlp(sizes: Sequence[int], final_relu: bool) -> nn.Sequential:
    """Linear layers with ReLU between them (and after the last when ``final_relu``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class ScaledActionsNet(NavigationNet):
    """A baseline that works in its own normalised action units.

    ``action_scale`` is data units per normalised unit (visualnav-transformer divides by
    ``metric_waypoint_spacing x waypoint_spacing``; CityWalker by the mean step length). The lead
    sets it from the dataset before training; it is saved with the weights.
    """

    def __init__(self, horizon: int, native_horizon: int, policy: str):
        super().__init__()
        if not 1 <= horizon <= native_horizon:
            raise UserError(f"{policy}: horizon must be in 1..len_traj_pred ({native_horizon}), got {horizon}")
        self.horizon = int(horizon)
        self.policy = policy
        self.register_buffer("action_scale", torch.tensor(1.0))

    #: the timm encoders whose BatchNorms a deployed step folds into their convolutions
    folded_encoders: tuple[str, ...] = ()
    #: whether a deployed step runs NHWC (faster for MobileNetV2's depthwise convolutions here)
    inference_channels_last: bool = False

    #: the submodules a deployed step runs as TorchScript traces (``TracedOnFirstCall``): plain
    #: tensor-in, tensor-out networks with no data-dependent branches
    traced_modules: tuple[str, ...] = ()
    #: set on the copy ``for_inference`` makes: it is its own inference network, so the Navigators
    #: built on it share it (one batch across episodes) instead of folding a copy each
    inference_copy: bool = False

    def for_inference(self) -> NavigationNet:
        if self.inference_copy or not (self.folded_encoders or self.inference_channels_last or self.traced_modules):
            return self
        import copy

        fast = copy.deepcopy(self).eval()
        for name in self.folded_encoders:
            setattr(fast, name, fold_batch_norms(getattr(fast, name)))
        fast.inference_copy = True
        if self.inference_channels_last:
            fast = fast.to(memory_format=torch.channels_last)
        for name in self.traced_modules:   # last: each traces the module as converted
            setattr(fast, name, TracedOnFirstCall(getattr(fast, name)))
        return fast

    def to_units(self, normalised: Tensor) -> Tensor:
        return normalised * self.action_scale

    def from_units(self, actions: Tensor) -> Tensor:
        return actions / self.action_scale

    def require(self, obs: Observation, field: str) -> Tensor:
        value = getattr(obs, field)
        if value is None:
            raise ValueError(f"{self.policy} needs obs.{field}")
        return value

    def future_labels(self, batch: dict, steps: int) -> Tensor:
        """(B, steps, 2) future positions t+1.. in normalised units."""
        actions = batch["future_actions"]
        if actions.shape[1] < steps:
            raise ValueError(f"{self.policy} predicts {steps} waypoints; batch future_actions has {actions.shape[1]}")
        return self.from_units(actions[:, :steps].float())


def goal_action_mask(goal_offset: Tensor, low: int, high: int) -> Tensor:
    """visualnav-transformer's action mask: the goal is neither too close nor too far (low < d < high)."""
    d = goal_offset.float()
    return ((d > low) & (d < high)).float()


def masked_mean(per_elem: Tensor, mask: Tensor) -> Tensor:
    """Mean over non-batch dims, then the masked batch mean as visualnav-transformer reduces it
    (``mean(l * m) / (mean(m) + 1e-2)``, so an all-masked batch gives 0, not NaN)."""
    while per_elem.dim() > 1:
        per_elem = per_elem.mean(dim=-1)
    return (per_elem * mask).mean() / (mask.mean() + 1e-2)


def waypoint_cosines(pred: Tensor, label: Tensor, mask: Tensor, prefix: str = "") -> dict[str, Tensor]:
    """The cosine similarities visualnav-transformer logs: per waypoint, and of the whole flattened path."""
    per = masked_mean(F.cosine_similarity(pred, label, dim=-1), mask)
    whole = masked_mean(F.cosine_similarity(pred.flatten(1), label.flatten(1), dim=-1), mask)
    return {f"{prefix}waypts_cos_sim": per.detach(), f"multi_{prefix}waypts_cos_sim": whole.detach()}


def deltas(positions: Tensor) -> Tensor:
    """(B, L, 2) positions from the origin -> (B, L, 2) steps (the first from (0, 0))."""
    return torch.diff(positions, dim=1, prepend=torch.zeros_like(positions[:, :1]))


def path_headings(positions: Tensor, eps: float = 1e-6) -> Tensor:
    """(B, L, 2) positions -> (B, L, 2) (cos, sin) of the travel direction of each step.

    Stands in for visualnav-transformer's odometry yaw label, which our batches don't carry: the
    heading of a step with no motion is the previous step's (forward, 0 rad, before the first move).
    """
    d = deltas(positions)
    moving = d.norm(dim=-1) > eps
    yaw = torch.atan2(d[..., 1], d[..., 0])
    out = torch.zeros_like(yaw)
    prev = torch.zeros_like(yaw[:, 0])
    for k in range(yaw.shape[1]):
        prev = torch.where(moving[:, k], yaw[:, k], prev)
        out[:, k] = prev
    return torch.stack([out.cos(), out.sin()], dim=-1)


class FrameTokens:
    """ViNT's observation path, shared by NoMaD: each frame through the image encoder, pooled and
    compressed to a d-wide token (``self.images``, ``self.obs_encoder``, ``self.compress_obs``, ``self.d``)."""

    @property
    def feature_dim(self) -> int:
        return self.d

    def frame_features(self, frames: Tensor) -> Tensor:
        b, t = frames.shape[:2]
        return self.compress_obs(self.obs_encoder(self.images(frames).flatten(0, 1))).view(b, t, self.d)


def count_parameters(module: nn.Module) -> dict[str, int]:
    """{"total": N, "trainable": M}, the shape ``n2n summary`` prints."""
    total = sum(p.numel() for p in module.parameters())
    return {"total": total, "trainable": sum(p.numel() for p in module.parameters() if p.requires_grad)}


class WeightEMA(nn.Module):
    """An exponential moving average of a net's parameters, as NoMaD trains with (diffusers'
    ``EMAModel(model, power=0.75)``: warm-up decay ``1 - (1 + step)^-power``, 0 at the first
    update, capped at ``max_decay``; a frozen parameter is copied, not averaged).

    An ``nn.Module`` whose averages and update count are buffers: ``.to(device)`` moves them with
    the module that owns it, and its ``state_dict`` (so every Lightning checkpoint) carries them.
    Call ``step(net)`` after each optimiser step; evaluate or save inside ``with ema.weights(net):``.
    """

    def __init__(self, net: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        super().__init__()
        self.power, self.max_decay = float(power), float(max_decay)
        # the net's parameter names, '.' spelled '/' (a buffer name may not contain '.')
        self.names = [name for name, _ in net.named_parameters()]
        for name, p in net.named_parameters():
            self.register_buffer(self._key(name), p.detach().clone())
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    @staticmethod
    def _key(name: str) -> str:
        return "shadow/" + name.replace(".", "/")

    def shadow(self) -> list[Tensor]:
        """The averaged copies, in the order of ``net.named_parameters()``."""
        return [getattr(self, self._key(name)) for name in self.names]

    def _params(self, net: nn.Module) -> list[nn.Parameter]:
        params = dict(net.named_parameters())
        if list(params) != self.names:
            raise ValueError("WeightEMA.step: the net's parameters are not the ones this EMA was built from")
        return list(params.values())

    @torch.no_grad()
    def step(self, net: nn.Module) -> None:
        self.updates += 1
        # on the buffers' device, as tensors: no host sync per optimiser step
        steps = (self.updates - 1).clamp(min=0).float()
        decay = (1 - (1 + steps) ** -self.power).clamp(max=self.max_decay)
        pairs = list(zip(self.shadow(), self._params(net)))
        # one foreach kernel for all averages (the shadows keep the parameters' dtypes), not two
        # small ops per tensor
        trained = [(s, p.detach()) for s, p in pairs if p.requires_grad]
        frozen = [(s, p.detach()) for s, p in pairs if not p.requires_grad]
        if trained:   # shadow += (1 - decay) (param - shadow); a tensor weight: no host read of decay
            shadows = [s for s, _ in trained]
            moves = torch._foreach_sub([p for _, p in trained], shadows)
            torch._foreach_mul_(moves, 1 - decay)
            torch._foreach_add_(shadows, moves)
        if frozen:
            torch._foreach_copy_([s for s, _ in frozen], [p for _, p in frozen])

    @contextmanager
    def weights(self, net: nn.Module) -> Iterator[nn.Module]:
        """The net with the averaged weights inside the block, its own weights again after."""
        params = self._params(net)
        with torch.no_grad():
            own = [p.detach().clone() for p in params]
            for p, shadow in zip(params, self.shadow()):
                p.copy_(shadow)
        try:
            yield net
        finally:
            with torch.no_grad():
                for p, saved in zip(params, own):
                    p.copy_(saved)
