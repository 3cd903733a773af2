import inspect
import json
import subprocess
import sys
import textwrap

import pytest
import torch

from fixtures import install_entry_point
from n2n import registry
from n2n.errors import UserError


def test_core_kinds_have_plugins():
    for kind, expected in {"encoder": {"dinov2", "resnet50", "resnet18", "clip", "tiny_cnn", "tiny_text"},
                           "fusion": {"early", "interleaved", "grouped"},
                           "positional": {"learned", "sinusoidal"},
                           "loss": {"barlow_twins", "mse"}, "decoder": {"mlp"}}.items():
        assert expected <= set(registry.names(kind)), kind


@pytest.mark.parametrize("kind", registry.KINDS)
def test_every_card_documents_exactly_its_signature_and_restates_no_value(kind):
    import yaml

    for name in registry.names(kind):
        card = registry.entry(kind, name).card
        assert card.description, f"{kind}/{name} has no card description"
        assert card.source.endswith(f"{kind}/{name}.yaml"), f"{kind}/{name}: card not found ({card.source})"
        signature = registry.signature_params(kind, name)
        assert list(card.params) == list(signature), f"{kind}/{name}: card params differ from the signature's"
        with open(card.source) as fh:
            assert set(yaml.safe_load(fh)) == {"description", "params"}, f"{kind}/{name}: unexpected card keys"
        for param, doc in card.params.items():
            default = signature[param].default
            assert isinstance(doc, str) and len(doc.split()) >= 2, f"{kind}/{name}.{param}: doc is not a sentence"
            try:
                as_value = yaml.safe_load(doc)
            except yaml.YAMLError:  # prose with a colon: not a value
                continue
            # prose reads as a string (or, with "x: y", a mapping); a number, list or null is a value
            assert isinstance(as_value, (str, dict)), f"{kind}/{name}.{param}: the card gives a value ({doc!r})"
            if default is not inspect.Parameter.empty:
                assert as_value != default, f"{kind}/{name}.{param}: the card restates the default"


def test_card_with_a_value_is_refused():
    with pytest.raises(ValueError, match="defaults live in the constructor's signature"):
        registry.load_card("loss", "x", {"description": "d", "params": {"lambd": 0.1}})


def test_defaults_come_from_the_signature():
    assert registry.defaults("decoder", "mlp") == {"horizon": 5, "hidden": [256, 128], "dropout": 0.0}
    assert registry.defaults("dataset", "gnm").get("root", "absent") == "absent"  # required: no default


def test_build_uses_signature_defaults_and_overrides():
    loss = registry.build("loss", "barlow_twins")
    assert loss.lambd == pytest.approx(0.0051)
    assert registry.build("loss", "barlow_twins", lambd=0.1).lambd == 0.1
    assert list(loss.parameters()) == []


def test_cheap_plugins_build_from_their_cards():
    d = 16
    extra = {"fusion": {"d_model": d, "has_actions": True}, "positional": {"d_model": d},
             "decoder": {"d_model": d, "horizon": 5}}
    for kind in ("fusion", "positional", "decoder", "loss"):
        for name in registry.names(kind):
            assert registry.build(kind, name, **extra.get(kind, {})) is not None
    for name in ("tiny_cnn", "tiny_text", "resnet18"):
        assert registry.build("encoder", name) is not None


def test_unknown_name_suggests_nearest():
    with pytest.raises(UserError, match="did you mean 'early'"):
        registry.get("fusion", "eraly")


def test_duplicate_name_names_both_objects():
    @registry.register("loss", "test_dup_loss")
    class A(torch.nn.Module):
        def forward(self, a, b):
            return (a - b).abs().mean()

    with pytest.raises(ValueError, match=r"A.*B|already registered by .*A.*B"):
        @registry.register("loss", "test_dup_loss")
        class B(A):
            pass


def test_reregistering_same_object_is_harmless():
    src = textwrap.dedent("""
        import torch
        from n2n.registry import register
        @register("loss", "test_notebook_loss")
        class NotebookLoss(torch.nn.Module):
            def forward(self, a, b):
                return (a - b).abs().mean()
    """)
    namespace = {"__name__": "notebook_cell"}
    exec(compile(src, "<cell>", "exec"), namespace)
    exec(compile(src, "<cell>", "exec"), namespace)  # the cell runs twice: a new class object, same name
    assert "test_notebook_loss" in registry.names("loss")


def test_entry_point_discovery(tmp_path):
    pkg = tmp_path / "n2n_thirdparty_demo"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(textwrap.dedent("""
        import torch
        from n2n.registry import register

        @register("fusion", "thirdparty_sum", card={"description": "adds the streams", "params": {}})
        class SumFusion(torch.nn.Module):
            def __init__(self, d_model: int, has_actions: bool = True):
                super().__init__()

            def num_tokens(self, n_states):
                return n_states

            def forward(self, obs, act):
                return obs if act is None else obs + act
    """))
    install_entry_point(tmp_path, "n2n_thirdparty_demo", entry="demo")
    code = "from n2n import registry, cli; import json; print(json.dumps(registry.names('fusion')))"
    env_path = f"{tmp_path}"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**__import__('os').environ, "PYTHONPATH": env_path}, check=True)
    assert "thirdparty_sum" in json.loads(out.stdout.strip().splitlines()[-1])
