"""CityWalker's frozen encoder through the frozen-feature cache: a training step from the cache
equals the step that runs the encoder (loss, gradients, updated weights), the cache is keyed by
the encoder's weights, and it is off where the encoder trains or the option says so."""
from __future__ import annotations

import copy

import pytest
import torch

from fixtures import baseline_overrides, make_gnm, policy_card


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("N2N_CACHE", str(tmp_path / "cache"))


def _setup(tmp_path, *over: str):
    from n2n.policies import get_policy
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    root = make_gnm(tmp_path / "ds", n_train=3, n_test=1, T=12)
    cfg = load_experiment(str(policy_card("citywalker")), [*baseline_overrides(root, "citywalker", batch_size=4), *over]).cfg
    policy = get_policy("citywalker")
    dataset = build_dataset(cfg)
    module = policy.module("train", cfg, {})
    policy.prepare("train", cfg, module, dataset)
    return cfg, policy, dataset, module


def _step(module, batch, seed: int = 7):
    """One optimiser step (SGD: the update is the gradient, so equal weights mean equal gradients)."""
    torch.manual_seed(seed)   # the loss's input noise: the same draw both ways
    module.net.train()
    opt = torch.optim.SGD([p for p in module.net.parameters() if p.requires_grad], lr=0.1)
    opt.zero_grad()
    loss, terms = module.loss_fn(module.net, batch)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in module.net.named_parameters() if p.requires_grad}
    opt.step()
    return loss.detach(), terms, grads, {n: p.detach().clone() for n, p in module.net.named_parameters()}


def test_a_step_from_the_cache_equals_the_step_through_the_encoder(tmp_path):
    from n2n.data.datamodule import N2NDataModule
    from n2n.policies.citywalker import frame_feature_sources

    cfg, policy, dataset, module = _setup(tmp_path)
    assert cfg["train"]["feature_cache"] is True and module.loss_fn.batch_needs == ("future_feats",)
    dm = policy.datamodule("train", cfg, module, dataset, {})
    assert dm.load_frames == "past" and set(dm.features) == {"past_vision", "vision"}
    # one batch with the frames and the cached rows: the same samples both ways
    both = N2NDataModule(dataset, batch_size=4, load_frames="both", num_workers=0,
                         features=frame_feature_sources(module.net, dataset))
    batch = next(iter(both.train_dataloader()))
    assert batch["past_feats"].shape[-1] == module.net.d and batch["future_feats"].shape[1] >= module.net.frames_read
    uncached = {k: v for k, v in batch.items() if k not in ("past_feats", "future_feats")}
    twin = copy.deepcopy(module)
    calls = []
    for m in (module, twin):
        m.net.encoder.register_forward_hook(lambda mod, args, out, m=m: calls.append(m is module))
    a, terms_a, grads_a, after_a = _step(module, batch)
    assert calls == []                       # the cached step never ran the encoder
    b, terms_b, grads_b, after_b = _step(twin, uncached)
    assert calls == [False, False]           # the other ran it on the past and the future frames
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert terms_a["feature_loss"] > 0
    torch.testing.assert_close(terms_a["feature_loss"], terms_b["feature_loss"], rtol=1e-5, atol=1e-7)
    assert grads_a.keys() == grads_b.keys() and not any(n.startswith("encoder.") for n in grads_a)
    for name in grads_a:
        torch.testing.assert_close(grads_a[name], grads_b[name], rtol=1e-4, atol=1e-6, msg=name)
    for name in after_a:
        torch.testing.assert_close(after_a[name], after_b[name], rtol=1e-5, atol=1e-6, msg=name)


def test_the_key_follows_the_encoder_weights_and_each_split_is_built_once(tmp_path):
    from n2n.policies.citywalker import frame_feature_sources

    _, _, dataset, module = _setup(tmp_path)
    sources = frame_feature_sources(module.net, dataset)
    first = sources["vision"]("train")
    assert sources["past_vision"]("train") is first          # one table for the past and future rows
    again = frame_feature_sources(module.net, dataset)["vision"]("train")
    assert again.key == first.key and again.meta["file"]["sha256"] == first.meta["file"]["sha256"]
    with torch.no_grad():
        next(module.net.encoder.parameters()).add_(0.01)       # other weights: another table
    other = frame_feature_sources(module.net, dataset)["vision"]("train")
    assert other.key != first.key
    assert not module.net.encoder.training                     # the cache left the frozen encoder in eval


@pytest.mark.parametrize("over", ["train.feature_cache=false", "model.freeze_encoder=false"])
def test_no_cache_when_off_or_when_the_encoder_trains(tmp_path, over):
    cfg, policy, dataset, module = _setup(tmp_path, over)
    dm = policy.datamodule("train", cfg, module, dataset, {})
    assert dm.features == {} and dm.load_frames == "both"
    assert module.loss_fn.batch_needs == ("future_frames",)
