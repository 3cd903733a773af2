"""Offline weights: local files load; hub tags fail fast with the option to set."""
import time

import pytest
import torch

from n2n import registry
from n2n.errors import UserError


def test_timm_weights_from_a_local_file(tmp_path):
    from safetensors.torch import save_file

    src = registry.build("encoder", "resnet18")
    path = tmp_path / "resnet18.safetensors"
    save_file(src.backbone.state_dict(), str(path))
    loaded = registry.build("encoder", "resnet18", pretrained=str(path))
    for (k, a), b in zip(src.backbone.state_dict().items(), loaded.backbone.state_dict().values()):
        assert torch.equal(a, b), k


def test_dinov2_weights_from_a_local_file_at_another_size(tmp_path):
    src = registry.build("encoder", "dinov2", variant="small", image_size=56)
    path = tmp_path / "dino.pth"
    torch.save(src.backbone.state_dict(), path)
    loaded = registry.build("encoder", "dinov2", variant="small", image_size=56, pretrained=str(path))
    assert torch.equal(src.backbone.blocks[0].attn.qkv.weight, loaded.backbone.blocks[0].attn.qkv.weight)
    x = torch.randint(0, 255, (1, 2, 3, 40, 50), dtype=torch.uint8)
    assert loaded(x).shape == (1, 2, src.out_dim)
    assert all(not p.requires_grad for p in loaded.parameters())


def test_open_clip_text_tower_from_a_local_file(tmp_path):
    import open_clip

    full = open_clip.create_model("ViT-B-32", pretrained=None)
    path = tmp_path / "clip.pt"
    torch.save(full.state_dict(), path)
    enc = registry.build("encoder", "clip", pretrained=str(path))
    assert enc.clip.visual is None
    assert torch.equal(enc.clip.token_embedding.weight, full.token_embedding.weight)
    out = enc(["a person crossing from left to right", None])
    assert out.shape == (2, enc.out_dim)


def test_hub_tag_offline_fails_fast_naming_the_option(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    start = time.time()
    with pytest.raises(UserError, match="pretrained.*local weights file"):
        registry.build("encoder", "resnet18", pretrained="a1_in1k")
    assert time.time() - start < 10


def test_missing_weights_file_names_the_file():
    with pytest.raises(UserError, match="weights file '/nope/w.pth' does not exist"):
        registry.build("encoder", "resnet18", pretrained="/nope/w.pth")


def test_model_builder_prefixes_the_key_path():
    from n2n.config import load_experiment
    from n2n.models.build import build_student

    exp = load_experiment("experiments/quickstart.yaml", ["model.student_vision.pretrained=/nope/w.pth"])
    with pytest.raises(UserError, match=r"^model\.student_vision\.pretrained: weights file"):
        build_student(exp.cfg)


def test_a_hub_tag_with_a_slash_is_a_hub_tag(monkeypatch):
    from n2n.models.weights import looks_like_path, resolve_weights

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(UserError, match="'timm/vit_large_patch14_dinov2.lvd142m' need the model hub"):
        resolve_weights("timm/vit_large_patch14_dinov2.lvd142m")
    assert not looks_like_path("laion/CLIP-ViT-B-32") and not looks_like_path("a1_in1k")
    for path in ("./w", "/abs/w", "~/w", "dir/w.pt", "a/b/c"):
        assert looks_like_path(path), path


def test_encoders_record_their_weights_and_random_frozen_ones_are_listed(tmp_path):
    from n2n.models.encoders import random_frozen_encoders

    vision = registry.build("encoder", "tiny_cnn", frozen=True)
    path = tmp_path / "text.pt"
    torch.save(registry.build("encoder", "tiny_text").state_dict(), path)
    text = registry.build("encoder", "tiny_text", pretrained=str(path), frozen=True)
    trainable = registry.build("encoder", "tiny_cnn", frozen=False)
    assert vision.weights_source is None and text.weights_source == f"file:{path.resolve()}"
    teacher = torch.nn.ModuleDict({"vision": vision, "text": text})
    assert random_frozen_encoders({"teacher": teacher, "student": torch.nn.ModuleDict({"vision": trainable})}) \
        == ["teacher.vision"]
    assert random_frozen_encoders({"enc": vision}) == ["enc"]


def test_paper_experiments_ask_for_published_weights_and_fail_fast_offline(monkeypatch):
    from pathlib import Path

    from n2n.config import load_experiment
    from n2n.models.build import build_teacher

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = Path(__file__).resolve().parent.parent
    for path in sorted((root / "experiments" / "paper").glob("*.yaml")):
        cfg = load_experiment(str(path)).cfg
        for slot in ("vision", "text", "student_vision"):
            assert cfg["model"][slot].get("pretrained") not in (None, False, "", "none", "random"), (path, slot)
        start = time.time()
        with pytest.raises(UserError, match=r"^model\.vision\.pretrained: .*need the model hub"):
            build_teacher(cfg)
        assert time.time() - start < 10, path
