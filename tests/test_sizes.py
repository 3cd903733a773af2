"""`size: tiny` selects a policy's CPU size (its ``tiny`` over n2n/config/sizes.yaml) under the
experiment file; one `n2n run` looks its policy up once and hands it down."""
from __future__ import annotations

from pathlib import Path

import pytest

from fixtures import baseline_overrides, make_gnm
from n2n.cli import main
from n2n.errors import UserError
from n2n.policies.loading import load_experiment

ROOT = Path(__file__).resolve().parents[1]
PAPER_GNM = ROOT / "experiments" / "baselines" / "gnm.yaml"
CPU_GNM = ROOT / "experiments" / "baselines" / "cpu" / "gnm.yaml"


def test_size_tiny_overlays_the_policys_tiny_and_the_cpu_layer():
    from n2n.policies import get_policy

    cfg = load_experiment(PAPER_GNM, ["size=tiny"]).cfg
    for key, value in get_policy("gnm").tiny["model"].items():
        assert cfg["model"][key] == value, key
    # the published-size card's own sections are above the size layer: its frames and GPU stay
    assert cfg["data"]["image_size"] == [120, 160] and cfg["trainer"]["accelerator"] == "gpu"
    cpu = load_experiment(ROOT / "experiments" / "cpu.yaml", ["policy.name=gnm"]).cfg   # no file of its own
    assert cpu["model"] == cfg["model"] and cpu["trainer"]["accelerator"] == "cpu" and cpu["data"]["image_size"] == [36, 48]
    assert "size" not in cfg   # read like `extends`: the resolved config holds the values


def test_the_file_and_overrides_win_over_the_size_and_the_size_over_the_policys_defaults():
    cfg = load_experiment(CPU_GNM, ["model.obs_encoding_size=96"]).cfg
    assert cfg["model"]["obs_encoding_size"] == 96            # an override over tiny's 128
    assert cfg["model"]["backbone"] == "mobilenetv2_050"      # tiny's over the published default
    assert cfg["data"]["image_size"] == [36, 48]              # sizes.yaml's over the dataset's default
    published = load_experiment(CPU_GNM, ["size=null"]).cfg   # null: the policy's defaults
    assert published["model"]["backbone"] == "mobilenetv2_100" and published["trainer"]["accelerator"] == "auto"


def test_a_cpu_card_is_its_policys_tiny_not_a_copy():
    """experiments/baselines/cpu/*.yaml and quickstart.yaml name no model size of their own."""
    from n2n.config import load_yaml_tree

    for card in [*sorted((ROOT / "experiments" / "baselines" / "cpu").glob("*.yaml")), ROOT / "experiments" / "quickstart.yaml"]:
        tree = load_yaml_tree(card)
        assert tree.get("size") == "tiny", card
        assert not set(tree.get("model") or {}) - {"sample_seed"}, card   # NoMaD's sampling seed is no size


@pytest.mark.parametrize("bad", ["size=huge", "size=3", "size=[tiny]"])
def test_an_unknown_size_is_one_line_naming_the_valid_ones(bad, capsys):
    assert main(["config", "show", str(PAPER_GNM), bad]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "size: unknown size" in err and "valid: tiny" in err


def test_a_size_is_refused_before_anything_is_built():
    with pytest.raises(UserError, match="size: unknown size 'Tiny'"):
        load_experiment(PAPER_GNM, ["size=Tiny"])


@pytest.mark.slow  # a whole run (train and eval): about 15 s on 2 shared cores
def test_one_run_looks_its_policy_up_once(tmp_path, monkeypatch):
    """`n2n run` -> train -> eval: the registry is asked for the policy once (when the experiment
    is loaded); the stages and the eval stage's load_policy are handed it."""
    from n2n import registry

    data = make_gnm(tmp_path / "gnm")
    registry.discover()
    real, asked = registry.get, []

    def counting(kind, name):
        if kind == "policy":
            asked.append(name)
        return real(kind, name)

    argv = ["run", str(CPU_GNM), *baseline_overrides(data, "gnm", epochs=1), "--out", str(tmp_path / "out")]
    monkeypatch.setattr(registry, "get", counting)
    assert main(argv) == 0
    assert asked == ["gnm"]
