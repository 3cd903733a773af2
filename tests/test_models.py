import itertools
from pathlib import Path

import pytest
import torch

from n2n.models.navnet import Observation

from n2n import registry
from n2n.errors import UserError
from n2n.models.build import build_projector, build_student, build_teacher
from n2n.models.tokens import GoalEncoder
from n2n.training import StudentFinetuneModule, StudentPretrainModule, TeacherModule
from fixtures import tiny_model

N, B, H, W = 5, 4, 24, 32


def _tiny_cfg(fusion="early", positional="learned", text=True):
    return {
        "data": {"name": "synthetic", "context": N},
        "model": tiny_model(text, fusion, positional),
        "loss": {"name": "mse"},
        **{s: {"epochs": 1, "batch_size": B, "lr": 1e-3, "weight_decay": 0.0, "scheduler": "none",
               "warmup_epochs": 0, "limit_batches": None, "val_every": 1} for s in ("teacher", "pretrain", "finetune")},
    }


def tiny_cfg(*args, **kwargs):
    cfg = _tiny_cfg(*args, **kwargs)
    cfg["pretrain"]["loss"] = {"name": "barlow_twins", "lambd": 0.0051, "eps": 1e-5, "scale": 1.0}
    cfg["finetune"]["freeze_encoder"] = False
    cfg["teacher"]["waypoint_dropout"] = 0.0
    return cfg


def fake_batch(b=B):
    return {
        "past_frames": torch.randint(0, 255, (b, N + 1, 3, H, W), dtype=torch.uint8),
        "future_frames": torch.randint(0, 255, (b, N, 3, H, W), dtype=torch.uint8),
        "future_waypoints": torch.randn(b, N, 2),
        "goal": torch.randn(b, 2),
        "text": ["a person about 2 m ahead walking toward the robot", None] * (b // 2),
        "traj": ["t"] * b,
    }


@pytest.mark.parametrize("fusion,positional", list(itertools.product(registry.names("fusion"), registry.names("positional"))))
def test_teacher_and_student_shapes(fusion, positional):
    cfg = tiny_cfg(fusion, positional)
    batch = fake_batch()
    teacher, student = build_teacher(cfg), build_student(cfg)
    out = teacher.encode(batch)
    n_state = N if fusion == "early" else 2 * N
    assert out.tokens.shape == (B, 1 + n_state + 1 + 1, 32)
    assert out.ctx.shape == (B, 32)
    assert teacher(batch).shape == (B, N, 2)
    s_out = student.encode(batch)
    assert s_out.tokens.shape == (B, 1 + (N + 1) + 1 + 1, 32)
    assert student(batch).shape == (B, N, 2)
    assert student.predict(Observation(frames=batch["past_frames"], goal=None)).shape == (B, N, 2)


def test_text_ablation_removes_the_text_token():
    cfg = tiny_cfg(text=False)
    teacher = build_teacher(cfg)
    assert teacher.text is None
    assert teacher.encode(fake_batch()).tokens.shape[1] == 1 + N + 1


def test_cached_features_replace_the_frozen_encoders():
    cfg = tiny_cfg()
    teacher = build_teacher(cfg).eval()
    batch = fake_batch()
    feats = teacher.vision(batch["future_frames"])
    cached = {**batch, "future_feats": feats, "future_frames": None}
    torch.testing.assert_close(teacher(batch), teacher(cached))


def student_training_forward(student, batch):
    """The Student's forward as fine-tuning runs it (training mode: the goal may be masked)."""
    return student.train()(batch)


@pytest.mark.parametrize("prob", [0.0, 1.0])
def test_goal_masking_inside_the_students_training_forward(prob):
    cfg = tiny_cfg()
    cfg["model"]["goal_mask_prob"] = prob
    student = build_student(cfg)
    batch = fake_batch()
    other = {**batch, "goal": batch["goal"] + 3.0}
    a, b = student_training_forward(student, batch), student_training_forward(student, other)
    if prob == 1.0:  # always masked in training: the goal cannot matter
        torch.testing.assert_close(a, b)
    else:  # never masked: every sample's output follows its goal
        assert ((a - b).abs().flatten(1).amax(1) > 1e-4).all()
    with torch.no_grad():  # evaluation never masks
        assert not torch.allclose(student.eval()(batch), student.eval()(other))


def test_goal_encoder_masks_every_goal_in_training_with_probability_one():
    enc = GoalEncoder(8, mask_prob=1.0)
    goal = torch.randn(5, 2)
    torch.testing.assert_close(enc.train()(goal, 5), enc.mask_embedding.expand(5, -1))
    torch.testing.assert_close(enc.eval()(goal, 5), enc.proj(goal))
    never = GoalEncoder(8, mask_prob=0.0).train()
    torch.testing.assert_close(never(goal, 5), never.proj(goal))
    explicit = torch.tensor([True, False, True, False, False])
    mixed = enc.eval()(goal, 5, explicit)
    torch.testing.assert_close(mixed[explicit], enc.mask_embedding.expand(2, -1))
    torch.testing.assert_close(mixed[~explicit], enc.proj(goal[~explicit]))


def test_goal_mask_follows_the_goals_device():
    """The mask is drawn where the goal lives (on a GPU in training); meta tensors stand in for one."""
    meta = torch.device("meta")
    for prob, mode in ((0.5, "train"), (0.0, "train"), (0.5, "eval")):
        enc = GoalEncoder(8, mask_prob=prob)
        getattr(enc, mode)()
        assert enc.sample_mask(4, meta).device == meta
        enc.to(meta)
        out = enc(torch.zeros(4, 2, device=meta), 4)
        assert out.device == meta and out.shape == (4, 8)


def test_goal_mask_rate_and_inference_modes():
    enc = GoalEncoder(8, mask_prob=0.5).train()
    torch.manual_seed(1)
    mask = enc.sample_mask(20000, torch.device("cpu"))
    assert abs(mask.float().mean().item() - 0.5) < 0.02
    enc.eval()
    assert not enc.sample_mask(100, torch.device("cpu")).any()
    goal = torch.randn(3, 2)
    assert torch.allclose(enc(None, 3), enc.mask_embedding.expand(3, -1))
    assert not torch.allclose(enc(goal, 3), enc.mask_embedding.expand(3, -1))


def stage_module(stage: str, cfg: dict, **upstream_states):
    """The stage's LightningModule as the policy builds it, upstream weights given by stage."""
    from n2n.artifacts import Artifact
    from n2n.policies import policy_for

    upstream = {s: Artifact(s, "-", cfg, state, "-", Path("-")) for s, state in upstream_states.items()}
    return policy_for(cfg).module(stage, cfg, upstream)


def test_no_gradient_reaches_a_frozen_encoder():
    cfg = tiny_cfg()
    module = stage_module("teacher", cfg).train()
    assert isinstance(module, TeacherModule)
    assert not module.teacher.vision.training  # frozen stays in eval mode (BN statistics)
    loss = module.training_step(fake_batch(), 0)
    loss.backward()
    assert all(p.grad is None for p in module.teacher.vision.parameters())
    assert any(p.grad is not None for p in module.teacher.transformer.parameters())
    assert any(p.grad is not None for p in module.teacher.text.parameters())


def test_pretrain_trains_student_not_teacher_and_finetune_loads_it():
    cfg = tiny_cfg()
    teacher_state = build_teacher(cfg).state_dict()
    pre = stage_module("pretrain", cfg, teacher=teacher_state).train()
    assert isinstance(pre, StudentPretrainModule)
    assert not pre.teacher.training
    loss = pre.training_step(fake_batch(), 0)
    loss.backward()
    assert all(p.grad is None for p in pre.teacher.parameters())
    assert any(p.grad is not None for p in pre.student.vision.parameters())
    assert any(p.grad is not None for p in pre.proj_teacher.parameters())
    fine = stage_module("finetune", cfg, pretrain=pre.student.state_dict())
    assert isinstance(fine, StudentFinetuneModule)
    for a, b in zip(fine.student.parameters(), pre.student.parameters()):
        assert torch.equal(a, b)


def test_pretrain_validates_on_one_cross_correlation_of_the_whole_split():
    cfg = tiny_cfg()
    pre = stage_module("pretrain", cfg, teacher=build_teacher(cfg).state_dict()).eval()
    batches = [fake_batch(), fake_batch(), fake_batch(2)]
    logged = {}
    pre.log = lambda name, value, **kw: logged.__setitem__(name, value)
    with torch.no_grad():
        pre.on_validation_epoch_start()
        for i, batch in enumerate(batches):
            pre.validation_step(batch, i)
        pre.on_validation_epoch_end()
        z_s, z_t = (torch.cat(side) for side in zip(*(pre._embeddings(b) for b in batches)))
        whole = pre.loss_fn(z_s, z_t)
        per_batch = torch.stack([pre.loss_fn(*pre._embeddings(b)) for b in batches]).mean()
    assert torch.allclose(logged["val/loss"], whole)
    assert not torch.allclose(whole, per_batch)  # the mean of batch losses is a different (noisier) number
    assert pre._val_embeddings == []  # nothing held past the epoch


def test_finetune_can_freeze_the_encoder():
    cfg = tiny_cfg()
    cfg["finetune"]["freeze_encoder"] = True
    fine = stage_module("finetune", cfg).train()
    fine.training_step(fake_batch(), 0).backward()
    assert all(p.grad is None for p in fine.student.vision.parameters())
    assert fine.student.decoder.net[0].weight.grad is not None


def test_nonfinite_loss_raises():
    from n2n.training import NonFiniteLossError

    module = stage_module("teacher", tiny_cfg())
    batch = fake_batch()
    batch["future_waypoints"] = torch.full((B, N, 2), float("nan"))
    with pytest.raises(NonFiniteLossError, match="teacher"):
        module.training_step(batch, 0)


def test_projector_matches_reference_layout():
    proj = build_projector(32, [64, 64, 16])
    kinds = [type(m).__name__ for m in proj]
    assert kinds == ["Linear", "BatchNorm1d", "ReLU", "Linear", "BatchNorm1d", "ReLU", "Linear"]
    assert proj[0].bias is None


# ----------------------------------------------------------------- losses

def reference_barlow_twins(z1, z2, lambd):
    bn = torch.nn.BatchNorm1d(z1.shape[1], affine=False, eps=1e-10).train()
    c = bn(z1).T @ bn(z2) / z1.shape[0]
    on = (torch.diagonal(c) - 1).pow(2).sum()
    off = (c - torch.diag(torch.diagonal(c))).pow(2).sum()
    return on + lambd * off


def test_barlow_twins_matches_reference():
    loss = registry.build("loss", "barlow_twins", eps=1e-10)
    z1, z2 = torch.randn(64, 16), torch.randn(64, 16)
    torch.testing.assert_close(loss(z1, z2), reference_barlow_twins(z1, z2, 0.0051), rtol=1e-4, atol=1e-4)


def test_barlow_twins_standardises_each_feature_over_the_batch():
    """Embeddings with per-feature offsets and scales score as their standardised selves."""
    loss = registry.build("loss", "barlow_twins", eps=1e-10)
    z1, z2 = torch.randn(64, 16), torch.randn(64, 16)
    offset, scale = 3.0 * torch.arange(16.0) - 20.0, torch.linspace(0.5, 4.0, 16)
    torch.testing.assert_close(loss(z1 * scale + offset, z2 * 2.0 - 5.0), reference_barlow_twins(z1, z2, 0.0051),
                               rtol=1e-4, atol=1e-3)
    assert torch.isfinite(loss(torch.randn(2, 4), torch.randn(2, 4)))   # two samples are enough
    with pytest.raises(ValueError, match="^Barlow Twins needs a batch of at least 2 samples$"):
        loss(torch.randn(1, 4), torch.randn(1, 4))


def test_barlow_twins_falls_as_views_align():
    loss = registry.build("loss", "barlow_twins")
    z = torch.randn(128, 32)
    values = [loss(z, (1 - a) * torch.randn(128, 32) + a * z).item() for a in (0.0, 0.5, 0.9, 1.0)]
    assert values == sorted(values, reverse=True)
    assert values[-1] < 0.05 * values[0]


def test_barlow_twins_rejects_bad_shapes():
    loss = registry.build("loss", "barlow_twins")
    with pytest.raises(ValueError):
        loss(torch.randn(4, 8), torch.randn(4, 9))


def test_mse_loss():
    mse = registry.build("loss", "mse")
    assert mse(torch.zeros(2, 5, 2), torch.ones(2, 5, 2)).item() == pytest.approx(1.0)


def test_text_encoders_never_cut_silently(caplog):
    """sentences: the mean of per-sentence embeddings; truncate: CLIP warns once with the count."""
    import logging

    text = registry.build("encoder", "tiny_text", long_text="sentences").eval()
    whole = registry.build("encoder", "tiny_text", long_text="truncate").eval()
    whole.load_state_dict(text.state_dict())
    two = "A person ahead. They walk left."
    with torch.no_grad():
        got = text([two, None, "One sentence"])
        parts = whole(["A person ahead.", "They walk left."])
        torch.testing.assert_close(got[0], parts.mean(0))
        torch.testing.assert_close(got[2], whole(["One sentence"])[0])  # one sentence: the plain embedding
    with pytest.raises(UserError, match="long_text must be one of"):
        registry.build("encoder", "tiny_text", long_text="cut")
    clip = registry.build("encoder", "clip", long_text="truncate").eval()
    long = " ".join(["person"] * 80)
    with caplog.at_level(logging.WARNING, logger="n2n.models"), torch.no_grad():
        clip([long, "short", long])
        clip([long])
    warned = [r.getMessage() for r in caplog.records if "exceed the 77-token context" in r.getMessage()]
    assert warned == ["CLIP text encoder: 2 of 3 texts exceed the 77-token context and are cut at it "
                      "(long_text: truncate)"]
    sentences = registry.build("encoder", "clip").eval()
    assert sentences.long_text == "sentences"
    with torch.no_grad():
        assert sentences([two, None]).shape == (2, sentences.out_dim)
def test_barlow_twins_off_diagonal_term_and_bad_inputs():
    """Mutation survivors: the off-diagonal term at lambd 1 (0.0051 hides it), the input checks."""
    z1, z2 = torch.randn(16, 6), torch.randn(16, 6)
    loss = registry.build("loss", "barlow_twins", lambd=1.0, eps=1e-10)
    torch.testing.assert_close(loss(z1, z2), reference_barlow_twins(z1, z2, 1.0), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="one shape"):
        loss(z1, z2[:, :5])
    with pytest.raises(ValueError, match="at least 2"):
        loss(z1[:1], z2[:1])
