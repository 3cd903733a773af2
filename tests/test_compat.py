"""n2n.compat: every compatibility rule in one module (issue 32), each read of an old form checked
here; end to end, tests/test_moved_options.py (moved keys) and test_policies.py (NoMaD's diffusers
EMA checkpoint) run them through the commands."""
from __future__ import annotations

import pytest
import torch

from n2n import compat
from n2n.errors import UserError

MOVED = {"model.alpha": "train.alpha", "model.deep.k": "train.k"}


def test_a_moved_key_set_where_it_was_is_one_line_naming_where_it_went():
    with pytest.raises(UserError, match=r"^exp.yaml: model.alpha: moved to train.alpha \(a training option, not the "
                                        r"network's\); set train.alpha: 0.5 instead$"):
        compat.refuse_moved({"model": {"alpha": 0.5}}, "exp.yaml", MOVED)
    with pytest.raises(UserError, match="set train.alpha: None instead"):   # set to null is still set
        compat.refuse_moved({"model": {"alpha": None}}, "exp.yaml", MOVED)
    compat.refuse_moved({"model": {"deep": 3}, "train": {"alpha": 1}}, "exp.yaml", MOVED)   # not there: fine


def test_a_stored_config_is_read_with_its_keys_moved_into_a_copy():
    old = {"model": {"alpha": 0.5, "deep": {"k": 2}, "width": 8}}
    new = compat.move_keys(old, MOVED)
    assert new == {"model": {"deep": {}, "width": 8}, "train": {"alpha": 0.5, "k": 2}}
    assert old["model"]["alpha"] == 0.5   # the stored config is not changed
    kept = compat.move_keys({"model": {"alpha": 0.5}, "train": {"alpha": 0.9}}, MOVED)
    assert kept == {"model": {}, "train": {"alpha": 0.9}}   # a value at the new path wins


def test_a_config_from_before_the_students_own_fusion_uses_model_fusion():
    assert compat.student_fusion({"fusion": {"name": "grouped"}, "student_fusion": {"name": "early"}}) == \
        ({"name": "early"}, "model.student_fusion")
    for model in ({"fusion": {"name": "grouped"}}, {"fusion": {"name": "grouped"}, "student_fusion": None}):
        assert compat.student_fusion(model) == ({"name": "grouped"}, "model.fusion")


def test_a_config_naming_no_policy_runs_narrate2nav():
    from n2n.policies import DEFAULT_POLICY, policy_name

    assert compat.UNNAMED_POLICY == DEFAULT_POLICY == policy_name({}) == "narrate2nav"


def test_diffusers_ema_state_becomes_the_modules_buffers():
    names, key = ["a.w", "b"], lambda n: "s_" + n.replace(".", "_")
    shadow = [torch.ones(2), torch.zeros(3)]
    ckpt = {"state_dict": {"net.a.w": torch.ones(2)}, "ema": {"shadow_params": shadow, "optimization_step": 7}}
    compat.ema_from_diffusers(ckpt, names, key)
    assert "ema" not in ckpt and set(ckpt["state_dict"]) == {"net.a.w", "ema.s_a_w", "ema.s_b", "ema.updates"}
    assert int(ckpt["state_dict"]["ema.updates"]) == 7 and ckpt["state_dict"]["ema.s_b"] is shadow[1]
    current = {"state_dict": {"ema.s_b": torch.zeros(3)}, "ema": {"shadow_params": shadow}}
    compat.ema_from_diffusers(current, names, key)
    assert "ema" in current and set(current["state_dict"]) == {"ema.s_b"}   # already converted: left alone
    with pytest.raises(ValueError, match="EMA state has 1 averages for 2 parameters"):
        compat.ema_from_diffusers({"state_dict": {}, "ema": {"shadow_params": shadow[:1]}}, names, key)


@pytest.mark.parametrize("values, unscored", [
    ([1.0, None], True),          # Lightning's stop on a NaN, recorded before the diverged stop
    ([1.0, None, None], True),
    ([None], False),              # never scored: not a divergence
    ([1.0, None, 0.5], False),    # ended scored
    ([], False),
])
def test_a_record_from_before_the_diverged_stop_reads_as_diverged(values, unscored):
    assert compat.ends_unscored({"curve": [{"value": v} for v in values]}) is unscored
