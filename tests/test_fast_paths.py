"""The CPU training fast paths compute what torch's own modules do: the dropout mask, the
pre-norm encoder layer's written-out training forward, tiny_text's one weighted bag."""
import pytest
import torch
from torch import nn

from n2n import registry
from n2n.models.dropout import drop_rate, dropout, keep_mask
from n2n.models.encoders import TextEncoder
from n2n.models.transformer import CrossModalTransformer, PreNormEncoderLayer


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_keep_mask_keeps_at_one_minus_p(p):
    torch.manual_seed(0)
    n = 400_000
    kept = keep_mask((n,), p).float().mean().item()
    sigma = (p * (1 - p) / n) ** 0.5
    assert abs(kept - (1 - drop_rate(p))) < 5 * sigma
    assert abs(drop_rate(p) - p) <= 0.5 / 65536


def test_keep_mask_elements_are_independent_of_their_neighbours():
    # four elements share one 64-bit draw: the 16-bit slices must not agree more than chance
    torch.manual_seed(1)
    m = keep_mask((200_000, 4), 0.5).float()
    both = (m[:, 0] * m[:, 1]).mean().item()
    assert abs(both - 0.25) < 0.01
    assert abs(m[:, 3].mean().item() - 0.5) < 0.01   # the top slice, whose sign bit random_ sets too


def test_dropout_scales_kept_values_zeroes_the_rest_and_backpropagates_the_mask():
    torch.manual_seed(2)
    x = torch.randn(64, 8, 128, requires_grad=True)
    y = dropout(x, 0.3)
    kept = y != 0
    scale = 1 / (1 - drop_rate(0.3))
    torch.testing.assert_close(y[kept], x[kept] * scale)
    y.sum().backward()
    torch.testing.assert_close(x.grad, kept.float() * scale)


def test_dropout_is_identity_in_eval_or_at_zero_and_reproducible_under_a_seed():
    x = torch.randn(10, 20)
    assert dropout(x, 0.5, training=False) is x
    assert dropout(x, 0.0) is x
    assert torch.count_nonzero(dropout(x, 1.0)) == 0
    torch.manual_seed(3)
    a = dropout(x, 0.5)
    torch.manual_seed(3)
    assert torch.equal(a, dropout(x, 0.5))
    assert not torch.equal(a, dropout(x, 0.5))


def reference_layer(d=32, heads=4, ff=64, p=0.0):
    return nn.TransformerEncoderLayer(d, heads, ff, p, activation="gelu", batch_first=True, norm_first=True)


def test_encoder_layer_trains_as_torchs_layer_with_its_state_dict():
    torch.manual_seed(4)
    ref = reference_layer()
    layer = PreNormEncoderLayer(32, 4, 64, 0.0)
    assert layer.state_dict().keys() == ref.state_dict().keys()
    layer.load_state_dict(ref.state_dict())
    x = torch.randn(5, 7, 32, requires_grad=True)
    ref.train(), layer.train()
    a, b = ref(x), layer(x)
    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    ga = torch.autograd.grad(a.square().sum(), [x, *ref.parameters()])
    gb = torch.autograd.grad(b.square().sum(), [x, *layer.parameters()])
    for u, v in zip(ga, gb):
        torch.testing.assert_close(v, u, atol=1e-4, rtol=1e-4)
    ref.eval(), layer.eval()
    with torch.no_grad():
        torch.testing.assert_close(layer(x), ref(x))


def test_encoder_layer_drops_in_training_only():
    torch.manual_seed(5)
    layer = PreNormEncoderLayer(32, 4, 64, 0.5).train()
    x = torch.randn(4, 6, 32)
    assert not torch.equal(layer(x), layer(x))
    layer.eval()
    assert torch.equal(layer(x), layer(x))


def test_cross_modal_transformer_builds_the_fast_layer():
    t = CrossModalTransformer(d_model=32, layers=2, heads=4, ff_mult=2, dropout=0.1)
    assert all(isinstance(m, PreNormEncoderLayer) for m in t.encoder.layers)


@pytest.mark.parametrize("long_text", ["sentences", "truncate"])
def test_tiny_text_weighted_bag_equals_the_sentence_mean(long_text):
    torch.manual_seed(6)
    enc = registry.build("encoder", "tiny_text", long_text=long_text, out_dim=16)
    texts = ["A man walks left. The robot waits!", "", None, "hello world", "Stop. . Go now.", "one"]
    want = TextEncoder.forward(enc, texts)   # a bag a sentence, averaged back per narration
    got = enc(texts)
    torch.testing.assert_close(got, want)
    gw = torch.autograd.grad(want.square().sum(), enc.bag.weight)[0]
    gg = torch.autograd.grad(got.square().sum(), enc.bag.weight)[0]
    torch.testing.assert_close(gg, gw)


def test_frozen_tiny_text_takes_no_gradient():
    enc = registry.build("encoder", "tiny_text", frozen=True)
    assert not enc(["a robot"]).requires_grad
