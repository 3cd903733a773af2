"""Vision and text encoders: DINOv2, ResNet, CLIP text, and tiny ones that need no weights.

Vision encoders map images ``(B, T, 3, H, W)`` (uint8 or float in [0, 1]) to ``(B, T, D)``;
text encoders map ``list[str | None]`` to ``(B, D)``. ``feature_map`` exposes the last
convolutional / patch layer as ``(B*T, C, h, w)`` for attention maps.
"""
from __future__ import annotations

import logging
import os
import zlib
from abc import abstractmethod
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n2n.errors import UserError
from n2n.models.text import LONG_TEXT, split_sentences, token_count
from n2n.models.weights import WeightSource, resolve_weights
from n2n.registry import register

log = logging.getLogger("n2n.models")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def freeze_(module: nn.Module) -> None:
    for p in module.parameters():
        p.requires_grad_(False)
    module.eval()


def weights_source(weights: WeightSource) -> str | None:
    """Where an encoder's weights came from: ``file:<path>``, ``hub:<tag>``, or None (random init)."""
    return None if weights.kind == "random" else f"{weights.kind}:{weights.value}"


def random_frozen_encoders(modules: Mapping[str, nn.Module]) -> list[str]:
    """Dotted names of the frozen encoders inside ``modules`` whose weights are random: features a
    run presents as "frozen DINOv2" or "frozen CLIP" would be noise."""
    out = []
    for prefix, root in modules.items():
        # an encoder module, or any object saying `frozen` and `weights_source` (a baseline's own encoder)
        parts = root.named_modules() if isinstance(root, nn.Module) else [("", root)]
        for name, m in parts:
            is_encoder = isinstance(m, (VisionEncoder, TextEncoder)) or not isinstance(m, nn.Module)
            if is_encoder and getattr(m, "frozen", False) and getattr(m, "weights_source", "") is None:
                out.append(f"{prefix}.{name}" if name else prefix)
    return out


class VisionEncoder(nn.Module):
    """Common input handling: dtype, resize, normalisation, (B, T) flattening, freezing."""

    out_dim: int
    frozen: bool
    modality = "vision"

    def __init__(self, image_size: Sequence[int] | int | None, frozen: bool, weights: WeightSource):
        super().__init__()
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size else None
        self.frozen = bool(frozen)
        self.weights = weights
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def weights_source(self) -> str | None:
        return weights_source(self.weights)

    def cache_identity(self) -> dict:
        """What the features depend on, for the frozen-feature cache key."""
        return {"class": type(self).__name__, "config": self.config, "weights": self.weights.digest(),
                "image_size": self.image_size}

    def train(self, mode: bool = True):  # a frozen encoder stays in eval mode (BN statistics, dropout)
        super().train(mode and not self.frozen)
        return self

    def prepare(self, images: Tensor) -> Tensor:
        x = images.flatten(0, 1) if images.dim() == 5 else images
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if self.image_size and tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        return (x - self.mean) / self.std

    @abstractmethod  # the mark the registry's contract check reads (n2n.contracts)
    def embed(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    @abstractmethod
    def feature_map(self, images: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, images: Tensor) -> Tensor:
        b, t = images.shape[:2]
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            out = self.embed(self.prepare(images))
        return out.view(b, t, -1)


def _timm():
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    import timm

    return timm


def _timm_create(arch: str, weights: WeightSource, **kwargs) -> nn.Module:
    timm = _timm()
    if weights.kind == "file":
        return timm.create_model(arch, pretrained=True, pretrained_cfg_overlay=dict(file=weights.value), **kwargs)
    if weights.kind == "hub" and weights.value not in (None, "default"):
        # a tag: "timm/<arch>.<tag>", "<arch>.<tag>" or just "<tag>" of this encoder's architecture
        name = str(weights.value).removeprefix("timm/")
        return timm.create_model(name if name.split(".")[0] == arch else f"{arch}.{name}", pretrained=True, **kwargs)
    return timm.create_model(arch, pretrained=weights.kind == "hub", **kwargs)


class TimmEncoder(VisionEncoder):
    """A timm backbone with no head; its pooled features are the frame feature."""

    def __init__(self, arch: str, image_size: Sequence[int] | int | None, pretrained: str | None,
                 frozen: bool, config: dict, **timm_kwargs):
        weights = resolve_weights(pretrained)
        super().__init__(image_size, frozen, weights)
        self.config = config
        self.backbone = _timm_create(arch, weights, num_classes=0, **timm_kwargs)
        self.out_dim = self.backbone.num_features
        if self.frozen:
            freeze_(self.backbone)

    def embed(self, x: Tensor) -> Tensor:
        return self.backbone(x)

    def feature_map(self, images: Tensor) -> Tensor:
        return self.backbone.forward_features(self.prepare(images))


@register("encoder", "dinov2")
class DinoV2(TimmEncoder):
    """DINOv2 ViT (timm ``vit_<variant>_patch14_dinov2``); the CLS token is the frame feature."""

    def __init__(self, variant: str = "small", image_size: Sequence[int] | int = 224,
                 pretrained: str | None = None, frozen: bool = True):
        size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        super().__init__(f"vit_{variant}_patch14_dinov2", size, pretrained, frozen, {"variant": variant},
                         img_size=size, dynamic_img_size=True)

    def feature_map(self, images: Tensor) -> Tensor:
        x = self.prepare(images)
        tokens = self.backbone.forward_features(x)[:, self.backbone.num_prefix_tokens:]
        h, w = x.shape[-2] // 14, x.shape[-1] // 14
        return tokens.transpose(1, 2).reshape(x.shape[0], -1, h, w)


class TimmCNN(TimmEncoder):
    """A timm CNN with global pooling; used for the ResNets."""

    arch = ""

    def __init__(self, image_size: Sequence[int] | int | None = None, pretrained: str | None = None,
                 frozen: bool = False):
        super().__init__(self.arch, image_size, pretrained, frozen, {"arch": self.arch})


@register("encoder", "resnet50")
class ResNet50(TimmCNN):
    """ResNet50 (timm), 2048-d pooled features; the paper's Student encoder."""

    arch = "resnet50"


@register("encoder", "resnet18")
class ResNet18(TimmCNN):
    """ResNet18 (timm), 512-d pooled features."""

    arch = "resnet18"


@register("encoder", "tiny_cnn")
class TinyCNN(VisionEncoder):
    """A few strided conv blocks: CPU-sized, random init, no weights to fetch."""

    def __init__(self, channels: Sequence[int] = (16, 32, 64, 64), out_dim: int = 64,
                 image_size: Sequence[int] | int | None = None, pretrained: str | None = None,
                 frozen: bool = False):
        weights = resolve_weights(pretrained)
        super().__init__(image_size, frozen, weights)
        self.config = {"channels": list(channels), "out_dim": out_dim}
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(c_in, out_dim)
        self.out_dim = out_dim
        if weights.kind == "file":
            from n2n.artifacts import load_state_dict_file

            self.load_state_dict(load_state_dict_file(weights.value))
        if self.frozen:
            freeze_(self)

    def embed(self, x: Tensor) -> Tensor:
        return self.head(self.features(x).mean(dim=(2, 3)))

    def feature_map(self, images: Tensor) -> Tensor:
        return self.features(self.prepare(images))


class TextEncoder(nn.Module):
    """``list[str | None]`` -> ``(B, D)``. ``long_text``: ``sentences`` (default) encodes each
    sentence and averages their embeddings, so nothing is lost to the context; ``truncate``
    encodes the whole text (CLIP cuts it at its context, with a warning counting the cut ones)."""

    out_dim: int
    frozen: bool
    modality = "text"
    long_text = "sentences"

    def _set_long_text(self, long_text: str) -> None:
        if long_text not in LONG_TEXT:
            raise UserError(f"encoder {type(self).__name__}: long_text must be one of {', '.join(LONG_TEXT)}, "
                            f"got {long_text!r}")
        self.long_text = long_text

    @property
    def weights_source(self) -> str | None:
        return weights_source(self.weights)

    def cache_identity(self) -> dict:
        return {"class": type(self).__name__, "config": self.config, "weights": self.weights.digest(),
                "long_text": self.long_text}

    def encode(self, texts: list[str]) -> Tensor:
        raise NotImplementedError

    def forward(self, texts: list[str | None]) -> Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            if self.long_text == "truncate":
                return self.encode([t or "" for t in texts])
            parts = [split_sentences(t) for t in texts]
            flat = self.encode([p for ps in parts for p in ps])
            # sentence counts are known here, on the host: made on the features' device, no bincount
            counts = [len(p) for p in parts]
            owner = torch.repeat_interleave(torch.arange(len(parts), device=flat.device),
                                            torch.tensor(counts, device=flat.device), output_size=len(flat))
            summed = torch.zeros(len(parts), flat.shape[1], device=flat.device, dtype=flat.dtype)
            summed.index_add_(0, owner, flat)
            return summed / torch.tensor(counts, device=flat.device, dtype=flat.dtype).unsqueeze(1)

    def train(self, mode: bool = True):
        super().train(mode and not self.frozen)
        return self


@register("encoder", "clip")
class ClipText(TextEncoder):
    """The open_clip text tower (ViT-B-32 by default); the visual tower is dropped after building.

    A missing narration (None) is encoded as the empty string.
    """

    def __init__(self, model: str = "ViT-B-32", pretrained: str | None = None, frozen: bool = True,
                 long_text: str = "sentences"):
        super().__init__()
        self._set_long_text(long_text)
        self._warned = False
        os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
        import open_clip

        self.weights = resolve_weights(pretrained)
        self.frozen = bool(frozen)
        self.config = {"model": model}
        self.context_length = int(getattr(self.tokenizer_for(model), "context_length", 77))
        source = self.weights.value if self.weights.kind != "random" else None
        if source == "default":  # pretrained: true means OpenAI's CLIP, the paper's text encoder
            source = "openai"
        clip = open_clip.create_model(model, pretrained=source)
        clip.visual = None  # no text-only factory in open_clip: build, then drop the visual tower
        self.clip = clip
        self.tokenizer = open_clip.get_tokenizer(model)
        self.out_dim = int(clip.text_projection.shape[1]) if clip.text_projection is not None else clip.transformer.width
        if self.frozen:
            freeze_(self)

    @staticmethod
    def tokenizer_for(model: str):
        from n2n.models.text import clip_tokenizer

        return clip_tokenizer(model)

    def encode(self, texts: list[str]) -> Tensor:
        cut = sum(token_count(self.tokenizer, t) > self.context_length for t in texts)
        if cut and not self._warned:  # once per encoder: a frozen-feature pass would repeat it per batch
            self._warned = True
            log.warning("CLIP text encoder: %d of %d %s exceed the %d-token context and are cut at it "
                        "(long_text: %s)", cut, len(texts), "sentences" if self.long_text == "sentences" else "texts",
                        self.context_length, self.long_text)
        tokens = self.tokenizer(texts).to(next(self.parameters()).device)
        return self.clip.encode_text(tokens).float()


TOKEN_MEMO_SIZE = 1 << 16   # distinct sentences whose ids tiny_text keeps (a dataset's narrations fit)


@register("encoder", "tiny_text")
class HashedBagOfWords(TextEncoder):
    """Hashed bag of words and bigrams (EmbeddingBag): CPU-sized, no weights, no tokenizer files.

    It has no context limit, so ``long_text: truncate`` cuts nothing; ``sentences`` averages
    per-sentence bags (no bigram across a sentence end)."""

    def __init__(self, buckets: int = 4096, out_dim: int = 64, pretrained: str | None = None,
                 frozen: bool = False, long_text: str = "sentences"):
        super().__init__()
        self._set_long_text(long_text)
        self.weights = resolve_weights(pretrained)
        self.frozen = bool(frozen)
        self.config = {"buckets": buckets, "out_dim": out_dim}
        self.buckets = buckets
        self._token_memo: dict[str, tuple[int, ...]] = {}
        self.bag = nn.EmbeddingBag(buckets + 1, out_dim, mode="mean", padding_idx=buckets)
        self.out_dim = out_dim
        if self.weights.kind == "file":
            from n2n.artifacts import load_state_dict_file

            self.load_state_dict(load_state_dict_file(self.weights.value))
        if self.frozen:
            freeze_(self)

    def token_ids(self, text: str | None) -> list[int]:
        # a dataset's narrations repeat every epoch: hashing them again cost a quickstart Teacher
        # step 40% of its time
        key = text or ""
        ids = self._token_memo.get(key)
        if ids is None:
            words = "".join(c.lower() if c.isalnum() else " " for c in key).split()
            grams = words + [f"{a}_{b}" for a, b in zip(words, words[1:])]
            # crc32 is stable across processes (str hash is salted), so features are reproducible
            ids = tuple(zlib.crc32(g.encode()) % self.buckets for g in grams) or (self.buckets,)
            if len(self._token_memo) < TOKEN_MEMO_SIZE:
                self._token_memo[key] = ids
        return list(ids)

    def encode(self, texts: list[str]) -> Tensor:
        ids = [self.token_ids(t) for t in texts]
        device = self.bag.weight.device
        offsets = torch.tensor([0] + [len(i) for i in ids[:-1]], device=device).cumsum(0)
        flat = torch.tensor([j for i in ids for j in i], dtype=torch.long, device=device)
        return self.bag(flat, offsets)
