"""The deployed step's traced submodules (``ScaledActionsNet.traced_modules``, ``TracedOnFirstCall``):
bitwise the eager modules' outputs, one trace per input signature, eager where gradients flow."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from fixtures import baseline_names, tiny_net
from n2n.models.baselines.common import TracedOnFirstCall, without_traces
from n2n.models.navnet import Observation


def _obs(batch: int, seed: int) -> Observation:
    g = torch.Generator().manual_seed(seed)
    return Observation(frames=torch.randint(0, 256, (batch, 6, 3, 36, 48), generator=g, dtype=torch.uint8),
                       goal=torch.randn(batch, 2, generator=g),
                       goal_image=torch.randint(0, 256, (batch, 3, 36, 48), generator=g, dtype=torch.uint8),
                       past_waypoints=torch.randn(batch, 5, 2, generator=g))


def _predict(net: nn.Module, obs: Observation) -> torch.Tensor:
    if net.policy == "nomad":   # the same sampling noise for both networks
        return net.predict(obs, torch.Generator().manual_seed(7))
    return net.predict(obs)


def test_the_baselines_trace_their_deployed_modules():
    traced = {name for name in baseline_names() if type(tiny_net(name)).traced_modules}
    assert traced == {"gnm", "vint", "nomad", "citywalker"}


@pytest.mark.parametrize("name", ["gnm", "vint", "nomad", "citywalker"])
def test_the_traced_copy_is_bitwise_the_eager_one(name):
    fast = tiny_net(name).eval().for_inference()
    assert all(isinstance(getattr(fast, m), TracedOnFirstCall) for m in type(fast).traced_modules)
    plain = without_traces(fast)
    assert not any(isinstance(m, TracedOnFirstCall) for m in plain.modules())
    with torch.inference_mode():
        # three calls a signature: TorchScript's executor profiles the first runs and may optimise after them
        for seed, batch in [(0, 1), (1, 1), (2, 1), (3, 2), (4, 2), (5, 1)]:
            obs = _obs(batch, seed)
            assert torch.equal(_predict(fast, obs), _predict(plain, obs)), (name, seed, batch)
    traces = [len(getattr(fast, m)._traces) for m in type(fast).traced_modules]
    assert max(traces) >= 2   # batch 1 and batch 2 each got a trace of their own


def test_one_trace_per_signature_and_the_eager_module_past_the_cap(monkeypatch):
    monkeypatch.setattr(TracedOnFirstCall, "MAX_TRACES", 2)
    lin = nn.Linear(4, 3).eval()
    wrapped = TracedOnFirstCall(lin)
    with torch.no_grad():
        for rows in (1, 1, 2, 3, 3):
            x = torch.randn(rows, 4)
            assert torch.equal(wrapped(x), lin(x))
    assert len(wrapped._traces) == 2   # rows 1 and 2; rows 3 ran eager


def test_gradients_run_the_eager_module_and_stay_differentiable():
    lin = nn.Linear(4, 3)
    wrapped = TracedOnFirstCall(lin)
    x = torch.randn(2, 4, requires_grad=True)
    wrapped(x).sum().backward()
    assert x.grad is not None and not wrapped._traces


def test_moving_the_module_drops_its_traces_and_attributes_pass_through():
    lin = nn.Linear(4, 3)
    wrapped = TracedOnFirstCall(lin)
    with torch.no_grad():
        wrapped(torch.randn(1, 4))
    assert len(wrapped._traces) == 1
    wrapped.to(torch.float64)
    assert not wrapped._traces
    assert wrapped.in_features == 4 and wrapped.weight is lin.weight
    with torch.no_grad():
        x = torch.randn(1, 4, dtype=torch.float64)
        assert torch.equal(wrapped(x), lin(x))


def test_a_traced_network_pickles_and_a_copy_traces_anew():
    import copy
    import io
    import pickle

    fast = tiny_net("gnm").eval().for_inference()
    obs = _obs(1, 0)
    with torch.inference_mode():
        before = fast.predict(obs)
    torch.save(fast, io.BytesIO())   # what a process pool or a whole-module save does: no TorchScript in it
    assert pickle.dumps(fast.goal_encoder)
    again = copy.deepcopy(fast)   # through the same __getstate__ as pickling
    assert not again.obs_encoder._traces and len(fast.obs_encoder._traces) == 1
    with torch.inference_mode():
        assert torch.equal(again.predict(obs), before)
    assert len(again.obs_encoder._traces) == 1


def test_a_module_the_tracer_refuses_runs_eager():
    class WithNone(nn.Module):
        def forward(self, x):
            return x * 2, None   # the tracer outputs tensors only

    wrapped = TracedOnFirstCall(WithNone())
    with torch.no_grad():
        out = wrapped(torch.ones(2))
    assert torch.equal(out[0], torch.full((2,), 2.0))
    assert list(wrapped._traces.values()) == [wrapped.module]   # kept, so it is not retried every call
