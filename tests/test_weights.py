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
