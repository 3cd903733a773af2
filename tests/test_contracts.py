"""Every plugin kind has a written contract (n2n.contracts) that the registry checks when a plugin
registers: each missing piece is a one-line UserError naming the plugin, the kind and the piece."""
import pytest

from n2n import contracts, registry
from n2n.errors import UserError


def _method(self, *args, **kwargs):
    return None


def valid_namespace(kind: str, modality: str = "vision") -> dict:
    """A class body that satisfies ``kind``'s contract: each attribute given a valid value, each
    method implemented, the injected constructor parameters taken."""
    protocol = contracts.ENCODERS[modality] if kind == "encoder" else contracts.CONTRACTS[kind]
    attrs, methods = contracts.members(protocol)
    values = {"modality": modality, "direction": "lower", "aggregation": "mean", "table1": True, "order": 5,
              "unit": "metres", "symbol": "m", "label": "X", "title": "X (m)", "name": "", "stages": ()}
    ns: dict = {a: values.get(a, 1) for a in attrs}
    ns.update({m: _method for m in methods})
    injected = contracts.INJECTED.get(kind, ())
    if injected:
        exec(f"def __init__(self, {', '.join(injected)}): pass", ns)  # noqa: S102 - a fixed test body
    return ns


CASES = [(kind, "vision") for kind in contracts.CONTRACTS] + [("encoder", "text")]


@pytest.mark.parametrize("kind,modality", CASES)
def test_a_complete_plugin_of_each_kind_registers(kind, modality):
    cls = type(f"Good_{kind}", (), valid_namespace(kind, modality))
    registry.register(kind, f"test_good_{kind}_{modality}", card={"description": "x", "params": {}})(cls)
    try:
        assert registry.get(kind, f"test_good_{kind}_{modality}") is cls
    finally:
        registry._ENTRIES[kind].pop(f"test_good_{kind}_{modality}")


def missing_cases():
    for kind, modality in CASES:
        protocol = contracts.ENCODERS[modality] if kind == "encoder" else contracts.CONTRACTS[kind]
        attrs, methods = contracts.members(protocol)
        for a in attrs:
            if not (kind == "encoder" and a == "modality"):  # without it the encoder is a vision one
                yield kind, modality, a, f"attribute '{a}'"
        for m in methods:
            yield kind, modality, m, f"method '{m}'"
        for p in contracts.INJECTED.get(kind, ()):
            yield kind, modality, f"__init__:{p}", f"constructor parameter '{p}'"


@pytest.mark.parametrize("kind,modality,piece,says", list(missing_cases()))
def test_each_missing_piece_is_one_line_naming_plugin_kind_and_piece(kind, modality, piece, says):
    ns = valid_namespace(kind, modality)
    if piece.startswith("__init__:"):
        rest = [p for p in contracts.INJECTED[kind] if p != piece.split(":")[1]]
        exec(f"def __init__(self, {', '.join(rest)}): pass", ns)  # noqa: S102
    else:
        del ns[piece]
    cls = type("Broken", (), ns)
    with pytest.raises(UserError) as err:
        registry.register(kind, "test_broken", card={"description": "x", "params": {}})(cls)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{kind} 'test_broken' (") and f"the {kind} contract" in msg and says in msg
    assert "test_broken" not in registry._ENTRIES[kind]  # nothing half-registered


def test_an_annotation_declares_an_instance_attribute():
    ns = valid_namespace("narrator")
    del ns["signature"]
    ns["__annotations__"] = {"signature": "str"}   # set in __init__, declared on the class
    contracts.check("narrator", "x", type("Annotated", (), ns))


def test_a_base_class_placeholder_does_not_count():
    from n2n.models.fusion import Fusion

    class NoTokens(Fusion):   # forward given, num_tokens left to the base's abstract stand-in
        def forward(self, obs, act):
            return obs

    with pytest.raises(UserError, match=r"fusion 'half' .* lacks method 'num_tokens'$"):
        contracts.check("fusion", "half", NoTokens)

    import torch

    class NoForward(torch.nn.Module):   # nn.Module's own forward is a stand-in too
        pass

    with pytest.raises(UserError, match="lacks method 'forward'"):
        contracts.check("loss", "bare", NoForward)


def test_a_constructor_taking_kwargs_takes_the_injected_parameters():
    ns = valid_namespace("decoder")
    exec("def __init__(self, **kw): pass", ns)  # noqa: S102
    contracts.check("decoder", "kw", type("Kw", (), ns))


@pytest.mark.parametrize("attr,value,says", [
    ("direction", "down", "'direction' one of lower, higher (it has 'down')"),
    ("direction", "Lower", "'direction' one of lower, higher"),
    ("aggregation", "median", "'aggregation' one of mean (it has 'median')"),
    ("label", "", "a non-empty 'label' (it has '')"),
    ("title", " ", "a non-empty 'title'"),
    ("unit", None, "a non-empty 'unit' (it has None)"),
    ("symbol", 3, "a non-empty 'symbol' (it has 3)"),
    ("table1", "yes", "'table1' a bool (it has 'yes')"),
    ("order", 1.5, "'order' an int (it has 1.5)"),
    ("order", True, "'order' an int (it has True)"),
    ("name", "other", "'name' equal to its registered name 'mine' (it says 'other')"),
])
def test_a_metric_states_valid_values(attr, value, says):
    ns = valid_namespace("metric")
    ns[attr] = value
    with pytest.raises(UserError) as err:
        contracts.check("metric", "mine", type("M", (), ns))
    assert says in str(err.value) and "\n" not in str(err.value)


def test_metric_subclass_must_state_what_the_base_leaves_open():
    from n2n.analysis.metrics import Metric, MetricResult

    class Bare(Metric):
        def compute(self, data):
            return MetricResult(data.pred[:, 0, 0], {})

    with pytest.raises(UserError) as err:
        contracts.check("metric", "bare", Bare)
    msg = str(err.value)
    # the base annotates them (so they are declared) and leaves them unset
    for piece in ("a non-empty 'symbol' (it has None)", "a non-empty 'label' (it has None)",
                  "a non-empty 'title' (it has None)", "'direction' one of lower, higher (it has None)",
                  "a non-empty 'unit' (it has '')"):
        assert piece in msg


def test_an_encoder_states_a_known_modality():
    ns = valid_namespace("encoder", "text")
    ns["modality"] = "audio"
    with pytest.raises(UserError, match="'modality' one of vision, text"):
        contracts.check("encoder", "mic", type("Mic", (), ns))


def test_a_factory_takes_the_injected_parameters_itself():
    cls = type("Dec", (), {"forward": _method})   # built by the factory, not from YAML

    def linear(d_model: int, horizon: int) -> cls:  # type: ignore[valid-type]
        return cls()

    def no_horizon(d_model: int) -> cls:  # type: ignore[valid-type]
        return cls()

    contracts.check("decoder", "f", linear)
    with pytest.raises(UserError, match="lacks constructor parameter 'horizon'$"):
        contracts.check("decoder", "f", no_horizon)


def test_a_factory_is_checked_through_its_return_annotation():
    good = type("Good", (), valid_namespace("launcher"))
    broken = type("Broken", (), {})

    def make_good() -> good:  # type: ignore[valid-type]
        return good()

    def make_broken() -> broken:  # type: ignore[valid-type]
        return broken()

    def unannotated():
        return good()

    contracts.check("launcher", "f", make_good)
    with pytest.raises(UserError, match="lacks method 'launch'"):
        contracts.check("launcher", "f", make_broken)
    with pytest.raises(UserError, match="a factory must annotate its return type"):
        contracts.check("launcher", "f", unannotated)


def test_every_builtin_plugin_satisfies_its_contract():
    for kind in registry.kinds():
        for name in registry.names(kind):
            assert contracts.problems(kind, name, registry.get(kind, name)) == [], (kind, name)


def test_every_kind_has_a_contract_and_the_docs_state_it():
    from pathlib import Path

    assert set(contracts.CONTRACTS) == set(registry.KINDS)
    doc = (Path(__file__).resolve().parent.parent / "docs" / "plugins.md").read_text()
    for kind in registry.KINDS:
        protocols = contracts.ENCODERS.values() if kind == "encoder" else [contracts.CONTRACTS[kind]]
        for protocol in protocols:
            assert f"`{protocol.__name__}`" in doc, protocol.__name__
            attrs, methods = contracts.members(protocol)
            section = doc.split(f"`{protocol.__name__}`", 1)[1].split("\n#", 1)[0]
            for piece in [*attrs, *methods]:
                assert f"`{piece}" in section, (protocol.__name__, piece)


def test_the_worked_examples_of_docs_plugins_register_and_work(tmp_path):
    """Each kind's example in docs/plugins.md ("The contract of each kind") satisfies its contract
    and does what its text says."""
    import re
    from pathlib import Path

    import numpy as np
    import torch
    from torch import nn

    from n2n.analysis.metrics import Metric, MetricResult
    from n2n.data.dataset import GNMDataset
    from n2n.models.encoders import VisionEncoder
    from n2n.models.weights import resolve_weights
    from n2n.registry import register

    doc = (Path(__file__).resolve().parent.parent / "docs" / "plugins.md").read_text()
    section = doc.split("## The contract of each kind", 1)[1].split("The registry follows timm's shape", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    ns = {"np": np, "torch": torch, "nn": nn, "Metric": Metric, "MetricResult": MetricResult, "register": register,
          "GNMDataset": GNMDataset, "VisionEncoder": VisionEncoder, "resolve_weights": resolve_weights}
    names = {"encoder": "flat", "positional": "none", "decoder": "linear", "loss": "l1", "criterion": "waypoints_l1", "dataset": "my_lab",
             "metric": "goal_cosine", "logger": "stdout", "launcher": "serial", "narrator": "silent"}
    try:
        for block in blocks:
            exec(compile(block, "docs/plugins.md", "exec"), ns)  # noqa: S102 - the repository's own docs
        for kind, name in names.items():
            assert name in registry.names(kind), (kind, name)
        x = torch.rand(2, 4, 8)
        assert torch.equal(registry.build("positional", "none", d_model=8)(x), x)
        assert registry.build("decoder", "linear", d_model=8, horizon=5)(x[:, 0]).shape == (2, 5, 2)
        assert float(registry.build("loss", "l1")(torch.ones(3), torch.zeros(3))) == 1.0
        loss, terms = registry.build("criterion", "waypoints_l1")(lambda b: torch.zeros(2, 5, 2),
                                                                  {"actions": torch.ones(2, 5, 4)})
        assert float(loss) == 1.0 and set(terms) == {"l1"}
        assert registry.build("encoder", "flat")(torch.rand(2, 3, 3, 8, 8)).shape == (2, 3, 3)
        assert registry.build("launcher", "serial").launch([]) == []
        assert registry.build("narrator", "silent").signature == "silent"
        assert registry.build("dataset", "my_lab", root=str(tmp_path)).root == tmp_path
        gt = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
        data = type("P", (), {"pred": np.array([[[2.0, 0.0]], [[1.0, 0.0]]]), "gt": gt})()
        assert np.allclose(registry.build("metric", "goal_cosine").compute(data).values, [1.0, 0.0])
    finally:
        for kind, name in names.items():
            registry._ENTRIES[kind].pop(name, None)


def test_an_encoder_without_a_modality_is_told_so_once():
    ns = valid_namespace("encoder", "vision")
    del ns["modality"]
    with pytest.raises(UserError) as err:
        contracts.check("encoder", "anon", type("Anon", (), ns))
    assert str(err.value).endswith("it lacks attribute 'modality'")
