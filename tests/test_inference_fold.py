"""The deployed step's fast copy (``NavigationNet.for_inference``): BatchNorms folded into the
convolutions (GNM, ViNT) and NHWC (GNM) give the unfolded network's outputs to float rounding,
and the network that trains is left as it was."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from fixtures import tiny_net
from n2n.models.baselines.common import fold_batch_norms, timm_backbone
from n2n.models.navnet import Observation


def _random_stats(net: nn.Module) -> nn.Module:
    """Trained-looking norms: with the init's (mean 0, var 1, weight 1, bias 0) a norm folded into
    the wrong convolution would go unnoticed."""
    g = torch.Generator().manual_seed(0)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.3)
    return net.eval()


def _obs(seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (2, 6, 3, 36, 48), generator=g, dtype=torch.uint8)
    goal = torch.randint(0, 256, (2, 3, 36, 48), generator=g, dtype=torch.uint8)
    return Observation(frames=frames, goal_image=goal)


@pytest.mark.parametrize("name", ["gnm", "vint"])
def test_the_fast_copy_gives_the_same_outputs(name):
    net = _random_stats(tiny_net(name))
    fast = net.for_inference()
    assert fast is not net
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in net.modules())   # the training net keeps its norms
    obs = _obs()
    with torch.inference_mode():
        (d0, a0), (d1, a1) = net.heads(obs), fast.heads(obs)
    torch.testing.assert_close(a1, a0, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(d1, d0, rtol=1e-4, atol=1e-4)


def test_gnm_deploys_nhwc_and_navigator_runs_the_fast_copy():
    from n2n.deploy.export import prepare_eager

    net = tiny_net("gnm").eval()
    fast = prepare_eager(net, "eager")
    assert fast is not net
    assert fast.obs_encoder.conv_stem.weight.is_contiguous(memory_format=torch.channels_last)
    assert net.obs_encoder.conv_stem.weight.is_contiguous()   # the original stays NCHW


def test_a_block_it_cannot_fold_is_an_error_not_a_silent_half_fold():
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    with pytest.raises(ValueError, match="cannot fold"):
        fold_batch_norms(model)


def test_folding_keeps_the_activation_after_the_norm():
    enc = _random_stats(timm_backbone("mobilenetv2_050", in_chans=3))
    folded = fold_batch_norms(enc)
    assert isinstance(folded.bn1[1], nn.ReLU6)
    x = torch.randn(1, 3, 32, 32)
    with torch.inference_mode():
        torch.testing.assert_close(folded(x), enc(x), rtol=1e-4, atol=1e-4)
