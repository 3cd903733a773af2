"""The four baselines: shapes, their losses learn, streaming, NoMaD's masking / scheduler / EMA,
and parameter counts at the published sizes against docs/baselines.md."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from n2n.errors import UserError
from fixtures import baseline_names, published_counts, published_row, tiny_loss, tiny_net
from n2n.models.baselines import CityWalkerNet, GNMNet, NoMaDNet
from n2n.models.baselines.common import count_parameters, group_norm_, path_headings, timm_backbone
from n2n.models.baselines.common import WeightEMA
from n2n.models.baselines.nomad import choose_sample, make_scheduler
from n2n.models.navnet import Observation

B, H, W = 3, 36, 48
DOCS = Path(__file__).resolve().parents[1] / "docs" / "baselines.md"


def tiny(name: str, **overrides) -> torch.nn.Module:
    return tiny_net(name, **overrides)


def tiny_model(name: str) -> dict:
    from n2n.policies import get_policy

    return dict(get_policy(name).tiny["model"])


def make_batch(seed: int = 0) -> dict:
    """A dataset batch by hand: 6 past frames, 5 future ones, goal 5..7 steps ahead, 8 future positions."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (B, 11, 3, H, W), generator=g, dtype=torch.uint8)
    steps = torch.rand(B, 8, 2, generator=g) * torch.tensor([1.0, 0.4]) + torch.tensor([0.5, -0.2])
    future = steps.cumsum(dim=1)
    past = -torch.arange(5, 0, -1).float()[None, :, None] * torch.tensor([0.8, 0.0])
    return {"past_frames": frames[:, :6], "future_frames": frames[:, 6:], "goal_image": frames[:, 10],
            "goal": future[:, 4].clone(), "past_waypoints": past.expand(B, 5, 2).clone(),
            "goal_offset": torch.tensor([5, 6, 7]), "future_actions": future,
            "future_waypoints": future[:, :5].clone()}


def seeded_loss(net, loss_fn, batch) -> float:
    torch.manual_seed(123)  # NoMaD's masks, noise and steps, CityWalker's input noise: the same each time
    with torch.no_grad():
        return loss_fn(net, batch)[0].item()


@pytest.mark.parametrize("name", baseline_names())
def test_shapes_and_a_few_steps_lower_the_loss(name):
    net, loss_fn, batch = tiny(name), tiny_loss(name), make_batch()
    assert count_parameters(net)["total"] < 5_000_000
    net.eval()
    with torch.no_grad():
        assert net.predict(Observation.from_batch(batch)).shape == (B, 5, 2)
    net.train()
    loss, terms = loss_fn(net, batch)
    assert loss.dim() == 0 and torch.isfinite(loss) and terms and all(t.dim() == 0 for t in terms.values())
    before = seeded_loss(net, loss_fn, batch)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-3)
    for step in range(8):
        torch.manual_seed(123)
        opt.zero_grad()
        loss_fn(net, batch)[0].backward()
        opt.step()
    assert seeded_loss(net, loss_fn, batch) < before


# Each baseline's training loss on make_batch(0), net init seed 0, loss seed 123, train mode:
# pinned by running the code of 6ef289f once (the nets' own training_loss; the same figures with
# 1 and 2 torch threads). The losses moved off the nets (issue 20, item 4) keep them.
PINNED_LOSSES = {
    "citywalker": (3.9998152256011963, {"waypoints_loss": 1.3908925, "arrived_loss": 0.7091669,
                                        "direction_loss": 0.3442405, "feature_loss": 1.7855333}),
    "gnm": (1.6778031587600708, {"dist_loss": 37.8818703, "action_loss": 2.9767876}),
    "nomad": (1.1019545793533325, {"dist_loss": 31.5651264, "diffusion_loss": 1.0989079,
                                   "goal_mask_rate": 0.6666667}),
    "vint": (1.6518876552581787, {"dist_loss": 37.6340485, "action_loss": 2.9274349}),
}


def pinned_case_loss(name: str) -> tuple[float, dict[str, float]]:
    """The loss (the policy's criterion at its published train options) and its terms of
    ``name``'s tiny net (init seed 0) on make_batch(0), seed 123."""
    torch.manual_seed(0)
    net = tiny(name).train()
    torch.manual_seed(123)
    with torch.no_grad():
        loss, terms = tiny_loss(name)(net, make_batch(0))
    return loss.item(), {k: v.item() for k, v in terms.items()}


@pytest.mark.parametrize("name", sorted(PINNED_LOSSES))
def test_each_baseline_loss_keeps_its_pinned_value(name):
    loss, terms = pinned_case_loss(name)
    want, want_terms = PINNED_LOSSES[name]
    assert loss == pytest.approx(want, rel=1e-5)
    assert {k: terms[k] for k in want_terms} == pytest.approx(want_terms, rel=1e-5, abs=1e-6)


def test_every_built_in_baseline_has_a_pinned_loss():
    from n2n import registry

    built_in = [n for n in baseline_names() if registry.get("policy", n).__module__.startswith("n2n.")]
    assert sorted(PINNED_LOSSES) == sorted(built_in)  # a new one pins its own (test plugins aside)


@pytest.mark.parametrize("name", ["vint", "nomad", "citywalker"])
def test_streaming_equals_predict(name):
    net = tiny(name, sample_seed=7) if name == "nomad" else tiny(name)
    net.eval()
    obs = Observation.from_batch(make_batch())
    assert net.streaming
    with torch.no_grad():
        frames = obs.frames[:, -(net.context + 1):]
        feats = net.frame_features(frames)
        assert feats.shape == (B, net.context + 1, net.feature_dim)
        torch.testing.assert_close(net.decode(feats, obs), net.predict(obs))


def test_gnm_stacks_frames_and_does_not_stream():
    net = tiny("gnm").eval()
    assert not net.streaming and net.context == 5
    with pytest.raises(NotImplementedError):
        net.frame_features(make_batch()["past_frames"])


def test_predictions_scale_with_action_scale():
    net, obs = tiny("vint").eval(), Observation.from_batch(make_batch())
    with torch.no_grad():
        base = net.predict(obs)
        net.action_scale.fill_(2.5)
        torch.testing.assert_close(net.predict(obs), 2.5 * base)
    assert "action_scale" in net.state_dict()


@pytest.mark.parametrize("name", ["gnm", "vint"])
def test_the_goal_image_steers_gnm_and_vint(name):
    """Each sample given another sample's goal image (rolled across the batch, so none keeps its
    own): every prediction changes. A net that encodes the current frame as the goal fails this."""
    net, batch = tiny(name).eval(), make_batch()
    rolled = {**batch, "goal_image": batch["goal_image"].roll(1, dims=0)}
    with torch.no_grad():
        own, other = net.predict(Observation.from_batch(batch)), net.predict(Observation.from_batch(rolled))
        again = net.predict(Observation.from_batch(batch))
    torch.testing.assert_close(own, again)     # deterministic: what changes is the goal's doing
    change = (own - other).abs().amax(dim=(1, 2))
    # untrained, ViNT's goal token moves its outputs by ~1e-4 of their size (measured 8e-5 to 2e-4);
    # a net that never reads the goal image gives bit-identical outputs (0)
    assert (change > 1e-5 * own.abs().amax()).all(), change


def test_nomad_unnormalise_inverts_normalise_on_a_curved_path():
    """Positions -> [-1, 1] deltas -> positions: the identity on a turning path (unnormalise sums
    the deltas; returning them unsummed, or scaled wrongly, breaks it)."""
    net = tiny("nomad")
    steps = torch.arange(1, 9, dtype=torch.float32)
    heading = 0.25 * steps                                           # turning left a bit more each step
    path = torch.stack([torch.cos(heading), torch.sin(heading)], -1).mul(0.8).cumsum(0)[None]
    path = torch.cat([path, path * torch.tensor([1.0, -1.0])])      # and its mirror, turning right
    norm = net.normalise(path)
    assert norm.abs().max() <= 1 and not torch.allclose(norm[:, 1:], norm[:, :-1])
    torch.testing.assert_close(net.unnormalise(norm), path, atol=1e-5, rtol=1e-5)


def test_nomad_goal_mask_selects_the_exploration_path():
    net = tiny("nomad").eval()
    batch = make_batch()
    other = batch["goal_image"].flip(0)
    with torch.no_grad():
        feats = net.frame_features(batch["past_frames"][:, -4:])
        obs = Observation.from_batch(batch)
        swapped = Observation.from_batch({**batch, "goal_image": other})
        masked = torch.ones(B, dtype=torch.bool)
        torch.testing.assert_close(net.condition(feats, obs, masked), net.condition(feats, swapped, masked))
        assert not torch.allclose(net.condition(feats, obs, ~masked), net.condition(feats, swapped, ~masked))
        # through predict: explore everywhere ignores the goal; no goal image at all means exploring
        net.sample_seed = 3
        explore = Observation(frames=obs.frames, goal_image=batch["goal_image"], explore=masked)
        none = Observation(frames=obs.frames)
        torch.testing.assert_close(net.predict(explore), net.predict(none))
        assert not torch.allclose(net.predict(obs), net.predict(swapped))


def test_nomad_scheduler_round_trips_a_known_noise():
    sched = make_scheduler(10)
    sched.set_timesteps(10)
    x0 = torch.rand(4, 8, 2) * 1.8 - 0.9  # inside [-1, 1]: clip_sample leaves it alone
    noise = torch.randn(4, 8, 2)
    for t in sched.timesteps:
        noisy = sched.add_noise(x0, noise, t.repeat(4))
        out = sched.step(noise, t, noisy)
        torch.testing.assert_close(out.pred_original_sample, x0, atol=1e-4, rtol=1e-4)


def test_nomad_sampling_is_reproducible_with_a_seed_and_chooses_as_documented():
    net = tiny("nomad", sample_seed=11).eval()
    obs = Observation.from_batch(make_batch())
    with torch.no_grad():
        torch.testing.assert_close(net.predict(obs), net.predict(obs))
        g = torch.Generator().manual_seed(5)
        assert not torch.allclose(net.predict(obs, generator=g), net.predict(obs))
    samples = torch.tensor([[[[0.0, 0.0]], [[1.0, 0.0]], [[1.1, 0.0]], [[1.2, 0.0]], [[5.0, 0.0]]]])  # (1, 5, 1, 2)
    torch.testing.assert_close(choose_sample(samples, "first"), samples[:, 0])
    torch.testing.assert_close(choose_sample(samples, "mean"), torch.tensor([[[1.66, 0.0]]]))
    torch.testing.assert_close(choose_sample(samples, "medoid"), samples[:, 2])


@pytest.mark.parametrize("card", ["cpu/nomad.yaml", "nomad.yaml"])
def test_nomad_evaluates_and_deploys_its_first_sample_by_default(tmp_path, monkeypatch, card):
    """NoMaD's default choice among its diffusion samples is sample 0 (its navigate.py's), drawn
    alone: not the mean, the medoid or another index. Built as eval and deploy build it, from the
    experiment's config; the denoising loop is replaced by samples with known values."""
    from fixtures import baseline_overrides
    from n2n.policies import policy_for
    from n2n.policies.loading import load_experiment

    root = Path(__file__).resolve().parents[1] / "experiments" / "baselines"
    cfg = load_experiment(root / card, baseline_overrides(tmp_path, "nomad")).cfg
    cfg["model"] = {**cfg["model"], **tiny_model("nomad")}  # the card's choices, at test size
    net = policy_for(cfg).build_net(cfg).eval()
    values = torch.tensor([-0.9, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.9])  # sample 0 far from the others' mean and medoid
    drawn = []

    def known_samples(cond, num_samples, generator=None):
        drawn.append(num_samples)
        return values[:num_samples].view(1, -1, 1, 1).expand(cond.shape[0], num_samples, net.len_traj_pred, 2).clone()

    monkeypatch.setattr(net, "sample", known_samples)
    with torch.no_grad():
        out = net.predict(Observation.from_batch(make_batch()))
    first = net.to_units(net.unnormalise(torch.full((B, net.len_traj_pred, 2), -0.9))[:, :net.horizon])
    torch.testing.assert_close(out, first)
    assert drawn == [1]  # the other samples would cost denoising passes and change nothing


def test_nomad_noise_samples_reuse_one_encoding_and_lower_the_losss_variance():
    net = tiny("nomad")
    batch = make_batch()
    seen = {"encoder": [], "noise_net": []}
    net.obs_encoder.register_forward_hook(lambda m, i, o: seen["encoder"].append(i[0].shape[0]))
    net.noise_net.register_forward_hook(lambda m, i, o: seen["noise_net"].append(i[0].shape[0]))

    def diffusion_losses(draws: int) -> torch.Tensor:
        loss_fn = tiny_loss("nomad", goal_mask_prob=0.0, noise_samples=draws)
        out = []
        for seed in range(12):
            torch.manual_seed(seed)
            with torch.no_grad():
                out.append(loss_fn(net, batch)[1]["diffusion_loss"])
        return torch.stack(out)

    one, eight = diffusion_losses(1), diffusion_losses(8)
    # one encoding a sample (frames of the context and the current one) whatever the draws; the U-Net sees each draw
    assert set(seen["encoder"]) == {B * (net.context + 1)}
    assert seen["noise_net"] == [B] * 12 + [8 * B] * 12
    # the same objective, estimated from 8 draws a sample: its spread over the RNG falls (1/sqrt(8) in the limit)
    assert eight.std() < 0.6 * one.std()
    assert abs(eight.mean() - one.mean()) < 3 * one.std() / 12 ** 0.5


def test_nomad_ema_averages_and_restores():
    net = tiny("nomad")
    ema = WeightEMA(net, power=0.75)   # NoMaD's policy's train.ema_power default
    name = next(iter(dict(net.named_parameters())))
    ema.step(net)  # the first update copies (decay 0 in the warm-up)
    own = net.state_dict()[name].clone()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    ema.step(net)
    moved = net.state_dict()[name].clone()
    with ema.weights(net):
        # decay at the second update is 1 - 2^-0.75 ~ 0.41: the average lies between old and new
        torch.testing.assert_close(net.state_dict()[name], own + (1 - 0.4054), atol=1e-3, rtol=0)
    torch.testing.assert_close(net.state_dict()[name], moved)
    assert int(ema.state_dict()["updates"]) == 2


def test_nomad_ema_matches_diffusers_ema_model_step_for_step():
    """The EMA keeps diffusers' EMAModel(power=0.75) arithmetic (what NoMaD trained with), frozen
    parameters copied; its averages are buffers, so they move with .to() and sit in its state_dict."""
    from diffusers.training_utils import EMAModel

    net = tiny("nomad")
    net.dist_head.requires_grad_(False)
    ema = WeightEMA(net, power=0.75)   # NoMaD's policy's train.ema_power default
    ref = EMAModel(list(net.parameters()), decay=0.9999, use_ema_warmup=True, power=0.75)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn(p.shape, generator=g))
        ema.step(net)
        ref.step(list(net.parameters()))
    for mine, theirs in zip(ema.shadow(), ref.shadow_params):
        torch.testing.assert_close(mine, theirs)
    assert {n for n, _ in ema.named_buffers()} == set(ema.state_dict())
    assert len(ema.state_dict()) == len(list(net.parameters())) + 1  # the averages and the update count


def test_nomad_group_norm_keeps_the_activation():
    from timm.layers import BatchNormAct2d, GroupNormAct

    model = group_norm_(timm_backbone("test_efficientnet", 3))
    assert not any(isinstance(m, (BatchNormAct2d, torch.nn.BatchNorm2d)) for m in model.modules())
    assert isinstance(model.bn2, GroupNormAct) and isinstance(model.bn2.act, torch.nn.SiLU)


def test_path_headings_follow_the_travel_direction():
    path = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 1.0]]])  # forward, stop, then left
    cos_sin = path_headings(path)
    torch.testing.assert_close(cos_sin, torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["gnm", "vint", "nomad"])
def test_gradcam_layer_gives_a_4d_map(name):
    net = tiny(name, sample_seed=0) if name == "nomad" else tiny(name)
    net.eval()
    seen = []
    handle = net.gradcam_layer().register_forward_hook(lambda m, i, o: seen.append(o.shape))
    with torch.no_grad():
        net.predict(Observation.from_batch(make_batch()))
    handle.remove()
    assert seen and len(seen[0]) == 4


def test_citywalker_has_a_frozen_encoder_and_no_attention_layer():
    net = tiny("citywalker").train()
    assert not any(p.requires_grad for p in net.encoder.parameters()) and not net.encoder.training
    with pytest.raises(NotImplementedError, match="frozen ViT"):
        net.gradcam_layer()
    batch = make_batch()
    with pytest.raises(ValueError, match="future frames"):
        tiny_loss("citywalker")(net, {**batch, "future_frames": batch["future_frames"][:, :2]})


@pytest.mark.parametrize("bad", [
    lambda: GNMNet(**tiny_model("gnm"), horizon=6),
    lambda: GNMNet(**{**tiny_model("gnm"), "image_size": [36]}),
    lambda: NoMaDNet(**tiny_model("nomad"), sample_choice="best"),
    lambda: NoMaDNet(**tiny_model("nomad"), len_traj_pred=6),
    lambda: NoMaDNet(**{**tiny_model("nomad"), "mha_num_attention_heads": 5}),
    lambda: CityWalkerNet(**tiny_model("citywalker"), context_size=0),
    lambda: GNMNet(backbone="no_such_backbone"),
])
def test_bad_model_options_are_user_errors(bad):
    with pytest.raises(UserError):
        bad()


@pytest.mark.parametrize("name", baseline_names())
def test_parameter_counts_at_published_defaults_match_the_docs(name):
    """Millions counted from the published code (REFERENCE.md; CityWalker: docs/baselines.md),
    as each policy records them (``Policy.published``)."""
    from n2n.policies import get_policy

    published = get_policy(name).published
    total, _, with_unused = published_counts(name)
    assert round(with_unused / 1e6, 2) == published.params_m and total == published.ours
    assert published_row(name) in DOCS.read_text()
