"""Two loss kinds with one rule (issue 32, docs/plugins.md "Losses and criteria"): a ``loss`` is
``(a, b) -> scalar``, a ``criterion`` is ``(net, batch) -> (loss, terms)``; a baseline names its
criterion and the registry hands it over."""
from __future__ import annotations

import inspect

import pytest
import torch

from fixtures import baseline_names
from n2n import registry
from n2n.errors import UserError
from n2n.policies import get_policy
from n2n.policies.gnm import GNMPolicy


def test_every_baseline_criterion_is_a_registered_criterion_and_no_loss():
    for name in baseline_names():
        policy = get_policy(name)
        assert policy.criterion in registry.names("criterion"), name
        assert policy.loss_class is registry.get("criterion", policy.criterion)
    assert {"vnt", "nomad", "citywalker"} <= set(registry.names("criterion"))
    assert not set(registry.names("criterion")) & set(registry.names("loss"))
    assert get_policy("gnm").criterion == get_policy("vint").criterion == "vnt"   # ViNT trains with GNM's


def test_the_two_contracts_are_what_their_kinds_say():
    a, b = torch.zeros(4, 5, 2), torch.ones(4, 5, 2)
    for name in registry.names("loss"):
        if name == "barlow_twins":
            a, b = torch.randn(4, 3), torch.randn(4, 3)
        assert registry.build("loss", name)(a, b).dim() == 0, name
    for name in registry.names("criterion"):   # (net, batch): the first two parameters of forward
        params = list(inspect.signature(registry.get("criterion", name).forward).parameters)
        assert params[1:3] == ["net", "batch"], name


def test_a_baseline_uses_the_criterion_it_names(monkeypatch):
    class Halved(torch.nn.Module):
        def __init__(self, alpha: float, min_action_distance: int, max_action_distance: int):
            super().__init__()
            self.alpha = alpha / 2

        def forward(self, net, batch):
            raise AssertionError("built, not run")

    registry.register("criterion", "halved", card={"description": "half alpha", "params": {
        "alpha": "a", "min_action_distance": "b", "max_action_distance": "c"}})(Halved)
    try:
        class Other(GNMPolicy):
            criterion = "halved"

        loss = Other().build_loss({"train": GNMPolicy.train.defaults()})
        assert isinstance(loss, Halved) and loss.alpha == GNMPolicy.train.defaults()["alpha"] / 2
    finally:
        registry._ENTRIES["criterion"].pop("halved")


def test_an_unknown_criterion_is_one_line_naming_the_nearest():
    class Typo(GNMPolicy):
        criterion = "vtn"

    with pytest.raises(UserError, match="unknown criterion 'vtn'; did you mean 'vnt'"):
        Typo().build_loss({"train": GNMPolicy.train.defaults()})
