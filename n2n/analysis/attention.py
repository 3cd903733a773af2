"""Attention maps of a policy's vision encoder (the paper's Figure 4); the samples to show are
chosen in ``attention_samples``, the figure drawn in ``attention_figure``.

Two methods, both on the encoder's last convolutional / patch layer and the current frame I_t:

* ``gradcam`` (default): Grad-CAM (Selvaraju et al.) with the L2 norm of the predicted waypoints
  as the target: channel weights = spatial mean of d||pred|| / dA, map = ReLU(sum_c w_c A_c).
* ``activation``: the mean absolute activation over channels (``encoder.feature_map``).

The layer is found without knowing the encoder: every submodule whose output has the shape of
``feature_map`` (or, for a ViT, its patch tokens) is recorded during one forward pass, and the last
one the prediction depends on (non-zero gradient on the current frame) is used. Frozen encoders
work too: the gradient is taken with respect to activations (``torch.autograd.grad``, so no
parameter's ``.grad`` changes), with the image itself requiring grad.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from n2n.errors import UserError

METHODS = ("gradcam", "activation")


@dataclass
class AttentionResult:
    heat: np.ndarray      # float32 (B, H, W) in [0, 1] at the input frame size
    pred: np.ndarray      # float32 (B, n, 2) in the model's units
    layer: str            # the module the map was taken from


def _normalise(cam: "Any", size: tuple[int, int]) -> np.ndarray:
    """(B, h, w) -> (B, H, W) bilinear, each map scaled to [0, 1] (a flat map becomes 0)."""
    import torch.nn.functional as F

    up = F.interpolate(cam[:, None].float(), size=size, mode="bilinear", align_corners=False)[:, 0]
    lo = up.flatten(1).min(1).values[:, None, None]
    hi = up.flatten(1).max(1).values[:, None, None]
    span = hi - lo
    out = (up - lo) / span.clamp_min(1e-12)
    return out.where(span > 1e-12, out.new_zeros(())).detach().cpu().numpy().astype(np.float32)


def _module_names(module: Any) -> dict[int, str]:
    return {id(m): name or type(m).__name__ for name, m in module.named_modules()}


def _layer_output_shape(net: Any, layer: Any, obs: Any) -> tuple[tuple[int, ...], int]:
    """(C, h, w) of the attention layer's map, and the batch size it runs at (B, or B*T when it
    encodes each frame on its own)."""
    import torch

    if hasattr(layer, "feature_map"):  # n2n's vision encoders say it themselves
        with torch.no_grad():
            fmap = layer.feature_map(obs.frames[:, -1:])
        return tuple(fmap.shape[1:]), obs.batch_size * min(obs.frames.shape[1], net.context + 1)
    seen: list[Any] = []
    handle = layer.register_forward_hook(lambda _m, _i, out: seen.append(out))
    try:
        with torch.no_grad():
            net.predict(obs)
    finally:
        handle.remove()
    out = seen[-1] if seen else None
    if not isinstance(out, torch.Tensor) or out.dim() != 4:
        raise UserError(f"{type(layer).__name__} (the policy's attention layer) gives no (B, C, h, w) map")
    return tuple(out.shape[1:]), int(out.shape[0])


def attention_layer(net: Any) -> Any:
    """The policy's attention layer, or a one-line error naming why it has none."""
    try:
        return net.gradcam_layer()
    except NotImplementedError as exc:
        raise UserError(f"no attention map for {type(net).__name__}: {exc}") from None


def _unfreeze(module: Any) -> list[Any]:
    """Frozen encoders switch autograd off in forward; Grad-CAM needs it on for the activations."""
    frozen = [m for m in module.modules() if getattr(m, "frozen", False)]
    for m in frozen:
        m.frozen = False
    return frozen


def gradcam(net: Any, obs: Any) -> AttentionResult:
    """Grad-CAM of ||predicted waypoints|| on the current (last) frame, at the policy's attention
    layer (``net.gradcam_layer()``)."""
    import torch
    from dataclasses import replace

    vision = attention_layer(net)
    B = obs.batch_size
    shape, batch_rows = _layer_output_shape(net, vision, obs)
    T = batch_rows // B  # frames encoded one by one (1: frames stacked into one input)
    C, h, w = shape
    names = _module_names(vision)
    seen: list[tuple[str, torch.Tensor, str]] = []

    def hook(mod, _inp, out):
        if not isinstance(out, torch.Tensor) or not out.requires_grad or out.shape[0] != batch_rows:
            return
        if out.dim() == 4 and tuple(out.shape[1:]) == shape:
            kind = "map"
        elif out.dim() == 3 and out.shape[2] == C and out.shape[1] >= h * w:
            kind = "tokens"  # a ViT: prefix tokens, then h*w patch tokens
        else:
            return
        seen.append((names.get(id(mod), type(mod).__name__), out, kind))

    handles = [m.register_forward_hook(hook) for m in vision.modules()]
    was_training = net.training
    frozen = _unfreeze(net)
    try:
        net.eval()
        x = (obs.frames.float() / 255.0 if obs.frames.dtype == torch.uint8 else obs.frames.float()).requires_grad_(True)
        with torch.enable_grad():
            pred = net.predict(replace(obs, frames=x))
            # in-place activations make several records one tensor: ask for each tensor once
            unique = list({id(t): t for _, t, _ in seen}.values())
            grads = torch.autograd.grad(pred.flatten(1).norm(dim=1).sum(), unique, allow_unused=True) if unique else []
    finally:
        for hd in handles:
            hd.remove()
        for m in frozen:
            m.frozen = True
        net.train(was_training)
    grad_of = {id(t): g for t, g in zip(unique, grads)}
    for name, act, kind in reversed(seen):  # the last layer the output depends on (parameters' .grad untouched)
        grad = grad_of.get(id(act))
        if grad is None:
            continue
        if kind == "tokens":  # patch tokens only: after a ViT's last block only the CLS token counts
            act = act[:, -h * w:].transpose(1, 2).reshape(batch_rows, C, h, w)
            grad = grad[:, -h * w:].transpose(1, 2).reshape(batch_rows, C, h, w)
        if not torch.any(grad.view(B, T, C, h, w)[:, -1] != 0):
            continue
        act = act.detach().view(B, T, C, h, w)[:, -1]
        grad = grad.view(B, T, C, h, w)[:, -1]
        weights = grad.mean(dim=(2, 3), keepdim=True)
        raw = (weights * act).sum(1)
        cam = torch.relu(raw)
        flat = cam.flatten(1).amax(1) <= 0
        if flat.any():  # nothing raises the output anywhere: show the magnitude rather than a blank map
            cam = torch.where(flat[:, None, None], raw.abs(), cam)
            name += " (|Grad-CAM| where no positive evidence)"
        return AttentionResult(_normalise(cam, tuple(obs.frames.shape[-2:])), pred.detach().float().cpu().numpy(), name)
    raise UserError(f"Grad-CAM found no layer of the {type(vision).__name__} encoder with a {shape} output that "
                    f"the prediction depends on; use --method activation")


def activation(net: Any, obs: Any) -> AttentionResult:
    """Mean absolute activation over channels of the attention layer's map on the current frame."""
    import torch

    layer = attention_layer(net)
    if not hasattr(layer, "feature_map"):
        raise UserError(f"{type(layer).__name__} has no feature_map; use --method gradcam")
    with torch.no_grad():
        fmap = layer.feature_map(obs.frames[:, -1:])
        pred = net.predict(obs)
    if fmap.dim() != 4:
        raise UserError(f"{type(layer).__name__}.feature_map returned shape {tuple(fmap.shape)}; "
                        f"expected (B, C, h, w)")
    return AttentionResult(_normalise(fmap.abs().mean(1), tuple(obs.frames.shape[-2:])),
                           pred.float().cpu().numpy(), "feature_map")


def attention_maps(net: Any, obs: Any, method: str = "gradcam") -> AttentionResult:
    """Attention maps of a policy's network (a NavigationNet) for an Observation."""
    from dataclasses import fields

    if method not in METHODS:
        raise UserError(f"unknown attention method '{method}'; valid: {', '.join(METHODS)}")
    device = next(net.parameters()).device
    moved = {f.name: getattr(obs, f.name) for f in fields(obs)}
    obs = type(obs)(**{k: v.to(device) if hasattr(v, "to") else v for k, v in moved.items()})
    return (gradcam if method == "gradcam" else activation)(net, obs)


def method_caption(method: str) -> str:
    if method == "gradcam":
        return ("Grad-CAM of the L2 norm of the predicted waypoints with respect to the last layer of each "
                "model's vision encoder, on the current frame")
    return "Mean absolute activation over channels of the last layer of each model's vision encoder, on the current frame"
