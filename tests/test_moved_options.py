"""A baseline's loss options live in ``train``, not ``model`` (issue 20, item 4): an experiment that
still sets ``model.<key>`` is one line naming ``train.<key>``, the new options are range-checked,
and a run stored with them under ``model`` still loads in eval, export, the Navigator and
``load_policy``."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from fixtures import make_gnm, policy_card
from n2n.cli import main
from n2n.policies import get_policy

#: the keys that moved, each baseline's (built-ins: what n2n kept under ``model`` before)
MOVED = {"gnm": ("alpha", "min_action_distance", "max_action_distance"),
         "vint": ("alpha", "min_action_distance", "max_action_distance"),
         "nomad": ("goal_mask_prob", "alpha", "min_action_distance", "max_action_distance"),
         "citywalker": ("direction_loss_weight", "feature_loss_weight", "arrived_threshold", "input_noise")}


def tiny_config(name: str, *overrides: str) -> dict:
    """``name``'s validated CPU-size config (8 future actions: NoMaD's, every baseline takes them)."""
    policy = get_policy(name)
    return policy.config(policy.tiny, overrides=["data.action_horizon=8", *overrides])


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


#: training-only options that moved beside the loss's: NoMaD's EMA power
TRAINING_ONLY = {"nomad": ("ema_power",)}
#: loss options added in `train` after the move: no `model.` key ever held them
ADDED = {"nomad": ("noise_samples",)}


def test_each_baseline_moves_exactly_its_loss_options():
    for name, keys in MOVED.items():
        policy = get_policy(name)
        assert set(policy.loss_options()) == set(keys) | set(ADDED.get(name, ()))
        every = (*keys, *TRAINING_ONLY.get(name, ()))
        assert policy.moved == {f"model.{k}": f"train.{k}" for k in every}
        assert not set(every) & set(tiny_config(name)["model"])


@pytest.mark.parametrize("name,key", [(n, k) for n, keys in MOVED.items() for k in (*keys, *TRAINING_ONLY.get(n, ()))])
def test_an_old_model_key_is_one_line_naming_its_train_key(name, key, capsys):
    assert main(["config", "show", str(policy_card(name)), f"model.{key}=1"]) == 2
    err = one_line_error(capsys)
    assert f"model.{key}: moved to train.{key}" in err and f"set train.{key}: 1 instead" in err


@pytest.mark.parametrize("name,override,message", [
    ("nomad", "train.goal_mask_prob=2", "train.goal_mask_prob: must be at most 1, got 2"),
    ("gnm", "train.alpha=-0.5", "train.alpha: must be at least 0, got -0.5"),
    ("vint", "train.min_action_distance=1.5", "train.min_action_distance: expected int, got float 1.5"),
    ("nomad", "train.max_action_distance=-1", "train.max_action_distance: must be at least 0, got -1"),
    ("nomad", "train.noise_samples=0", "train.noise_samples: must be at least 1, got 0"),
    ("citywalker", "train.input_noise=-0.1", "train.input_noise: must be at least 0, got -0.1"),
    ("citywalker", "train.arrived_threshold=abc", "train.arrived_threshold: expected int, got str 'abc'"),
    ("citywalker", "train.feature_loss_weight=-1", "train.feature_loss_weight: must be at least 0, got -1"),
])
def test_bad_train_loss_options_are_one_line(name, override, message, capsys):
    assert main(["config", "show", str(policy_card(name)), override]) == 2
    assert message in one_line_error(capsys)


def test_the_train_options_reach_the_loss():
    loss = get_policy("nomad").build_loss(tiny_config("nomad", "train.goal_mask_prob=0.25", "train.alpha=0.5"))
    assert (loss.goal_mask_prob, loss.alpha, loss.action_range) == (0.25, 0.5, (3, 20))


def test_nomads_ema_power_is_a_train_option_its_module_trains_with():
    policy = get_policy("nomad")
    module = policy.module("train", tiny_config("nomad", "train.ema_power=0.5"), {})
    assert module.ema is not None and module.ema.power == 0.5
    assert not hasattr(module.net, "ema_power")   # the net holds what inference needs, not the EMA
    assert policy.module("train", tiny_config("nomad"), {}).ema.power == 0.75   # the published power
    assert get_policy("gnm").module("train", tiny_config("gnm"), {}).ema is None


def test_upgrade_moves_old_keys_into_a_copy_and_keeps_a_newer_value():
    policy = get_policy("gnm")
    old = {"model": {"alpha": 0.3, "context_size": 5}, "train": {"lr": 1e-3, "max_action_distance": 7},
           "policy": {"name": "gnm"}}
    frozen = copy.deepcopy(old)
    new = policy.upgrade({**old, "model": {**old["model"], "max_action_distance": 9}})
    assert new["model"] == {"context_size": 5}
    assert new["train"] == {"lr": 1e-3, "alpha": 0.3, "max_action_distance": 7}
    assert old == frozen
    assert get_policy("narrate2nav").upgrade(old) == old  # a policy that moved nothing


def old_style_run(folder: Path, name: str, data: Path) -> Path:
    """A finished run of ``name`` as n2n wrote it before the move: its loss options under
    ``model`` in the stored config, none under ``train``."""
    from n2n.artifacts import save_artifact

    cfg = tiny_config(name, "data.name=gnm", f"data.root={data}", "data.image_size=null")
    net = get_policy(name).build_net(cfg)
    for key in MOVED[name]:
        cfg["model"][key] = cfg["train"].pop(key)
    save_artifact(folder / "train" / "model.pt", stage="train", stage_hash="old", config=cfg,
                  state_dict=net.state_dict())
    (folder / "run.json").write_text(json.dumps({"policy": name, "status": "done", "final": "train",
                                                 "stages": {"train": "train"}}))
    return folder


@pytest.fixture(scope="module")
def gnm_data(tmp_path_factory) -> Path:
    return make_gnm(tmp_path_factory.mktemp("moved") / "gnm")


@pytest.mark.parametrize("name", sorted(MOVED))
def test_a_run_stored_with_the_old_keys_loads(name, gnm_data, tmp_path):
    from n2n.deploy import Navigator
    from n2n.policies import load_policy

    run = old_style_run(tmp_path / "run", name, gnm_data)
    loaded = load_policy(run)
    assert {k: loaded.cfg["train"][k] for k in MOVED[name]} == \
        {k: loaded.artifact.config["model"][k] for k in MOVED[name]}
    assert not set(MOVED[name]) & set(loaded.cfg["model"])
    assert load_policy(run / "train").cfg == loaded.cfg  # the stage folder alone, as eval and sim take it
    assert Navigator.from_checkpoint(run).net is not None


def test_a_gnm_run_stored_with_the_old_keys_evaluates_and_exports(gnm_data, tmp_path):
    run = old_style_run(tmp_path / "run", "gnm", gnm_data)
    assert main(["eval", str(run), "--out", str(tmp_path / "eval")]) == 0
    assert main(["export", str(run), "--format", "torchscript", "--image-size", "24", "32",
                 "--out", str(tmp_path / "x" / "gnm.pt")]) == 0
    assert (tmp_path / "x" / "gnm.pt").is_file() and (tmp_path / "x" / "gnm.json").is_file()



def test_docs_baselines_md_lists_each_loss_option_at_its_default():
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "baselines.md").read_text()
    for name, keys in MOVED.items():
        row = next(line for line in text.splitlines() if line.startswith(f"| {name} | `"))
        documented = {k: float(v) for k, v in re.findall(r"`(\w+)` ([-+.\de]+)", row)}
        defaults = get_policy(name).train.defaults()
        assert documented == {k: float(defaults[k]) for k in (*keys, *ADDED.get(name, ()))}, name


def test_a_loss_option_the_train_section_lacks_is_named():
    from n2n.models.baselines import VNTLoss
    from n2n.policies.gnm import GNMPolicy

    class Weighted(VNTLoss):
        def __init__(self, alpha: float, min_action_distance: int, max_action_distance: int, weight: float):
            super().__init__(alpha, min_action_distance, max_action_distance)

    class Careless(GNMPolicy):
        loss_class = Weighted

    with pytest.raises(ValueError, match="Weighted takes weight, which the policy's `train` StageConfig"):
        Careless().build_loss({"train": GNMPolicy.train.defaults()})
