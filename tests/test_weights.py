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
    from n2n.policies.loading import load_experiment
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

    from n2n.policies.loading import load_experiment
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


# ---- checkpoint I/O (n2n/artifacts.py): what mutation testing found unguarded in this file's reach

class _Exploit:
    """Unpickling this would write a file: what a hostile checkpoint does."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (str(self.target), "w"))


def test_checkpoints_load_weights_only_and_every_failure_is_one_line(tmp_path):
    from n2n.artifacts import safe_torch_load

    target = tmp_path / "pwned"
    hostile = tmp_path / "hostile.pt"
    torch.save({"state_dict": {}, "x": _Exploit(target)}, hostile)
    with pytest.raises(UserError, match=r"hostile.pt: not a loadable checkpoint: it holds objects other than "
                                        r"tensors and plain data \(\S*open\), which n2n never unpickles$"):
        safe_torch_load(hostile)
    assert not target.exists()
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x80\x02 not a checkpoint")   # a pickle stream that breaks off
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(hostile.read_bytes()[:200])
    with pytest.raises(UserError, match=r"truncated.pt: not a loadable checkpoint: the file is truncated"):
        safe_torch_load(truncated)
    with pytest.raises(UserError, match=r"corrupt.pt: not a loadable checkpoint: the file is truncated or corrupt, "
                                        r"or not a torch checkpoint$"):
        safe_torch_load(corrupt)
    with pytest.raises(UserError, match=r"^checkpoint '.*missing.pt' not found$"):
        safe_torch_load(tmp_path / "missing.pt")
    plain = tmp_path / "plain.pt"
    torch.save({"w": torch.ones(2, device="cpu")}, plain)
    assert safe_torch_load(plain)["w"].device.type == "cpu"


def test_state_dict_files_in_each_accepted_form(tmp_path):
    from safetensors.torch import save_file

    from n2n.artifacts import load_state_dict_file

    weights = {"a": torch.arange(3.0), "b.c": torch.ones(2, 2)}
    save_file(weights, str(tmp_path / "w.safetensors"))
    torch.save({"state_dict": weights, "epoch": 3}, tmp_path / "wrapped.pt")
    torch.save(weights, tmp_path / "bare.pt")
    for name in ("w.safetensors", "wrapped.pt", "bare.pt"):
        loaded = load_state_dict_file(tmp_path / name)
        assert set(loaded) == {"a", "b.c"} and torch.equal(loaded["a"], weights["a"]), name
    torch.save([torch.ones(1)], tmp_path / "list.pt")
    with pytest.raises(UserError, match=r"list.pt: expected a state_dict$"):
        load_state_dict_file(tmp_path / "list.pt")


def test_an_artifact_round_trips_and_a_run_folder_resolves_to_its_stages(tmp_path):
    import json

    from n2n import __version__
    from n2n.artifacts import load_artifact, resolve_artifact, save_artifact

    stage = tmp_path / "stages" / "train-1"
    save_artifact(stage / "model.pt", stage="train", stage_hash="1", config={"seed": 0},
                  state_dict={"w": torch.ones(2, requires_grad=True)}, extra={"data_info": {"fps": 4}})
    art = load_artifact(stage)
    assert (art.stage, art.stage_hash, art.config, art.n2n_version) == ("train", "1", {"seed": 0}, __version__)
    assert art.data_info == {"fps": 4} and not art.state_dict["w"].requires_grad
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"final": "train", "stages": {"train": "../../stages/train-1",
                                                                          "eval": "../../stages/eval-1"}}))
    assert resolve_artifact(run) == run / "../../stages/train-1/model.pt"    # the run's final stage
    save_artifact(tmp_path / "stages" / "eval-1" / "model.pt", stage="eval", stage_hash="2", config={"seed": 1},
                  state_dict={})
    assert load_artifact(run, "eval").stage_hash == "2" and load_artifact(run).stage_hash == "1"
    with pytest.raises(UserError, match=r"the run has no finished 'teacher' stage; finished: train, eval$"):
        resolve_artifact(run, "teacher")
    (run / "run.json").write_text(json.dumps({"status": "running"}))
    with pytest.raises(UserError, match=r"no finished 'finetune' stage; finished: none$"):
        resolve_artifact(run)
    with pytest.raises(UserError, match="does not exist; give a run folder, a stage folder or a model.pt file"):
        resolve_artifact(tmp_path / "nowhere")


def test_a_baselines_frozen_random_image_encoder_is_reported():
    """CityWalker freezes its image encoder: with random weights its rows must carry the † mark."""
    from types import SimpleNamespace

    from n2n.models.encoders import random_frozen_encoders
    from n2n.policies import get_policy

    policy = get_policy("citywalker")
    random = SimpleNamespace(cfg={"model": {"freeze_encoder": True, "pretrained": None}})
    loaded = SimpleNamespace(cfg={"model": {"freeze_encoder": True, "pretrained": "/weights/vit.pt"}})
    trained = SimpleNamespace(cfg={"model": {"freeze_encoder": False, "pretrained": None}})
    assert random_frozen_encoders(policy.frozen_encoders(random)) == ["model.encoder"]
    assert random_frozen_encoders(policy.frozen_encoders(loaded)) == []
    assert random_frozen_encoders(policy.frozen_encoders(trained)) == []
