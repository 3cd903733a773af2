"""One stage-config definition gives a stage section's schema and its defaults
(n2n/config/stages.py): policies state only what they change."""
from __future__ import annotations

import pytest

from n2n.config.schema import BOOL, Validator
from n2n.config.stages import COMMON, Option, StageConfig


def test_a_stage_states_only_its_changes_and_own_options():
    stage = StageConfig({"feature_cache": Option(BOOL, True)}, epochs=267, lr=1e-3)
    defaults = stage.defaults()
    assert list(defaults) == [*COMMON, "feature_cache"]
    assert defaults["epochs"] == 267 and defaults["lr"] == 1e-3 and defaults["feature_cache"] is True
    assert defaults["batch_size"] == COMMON["batch_size"].default and defaults["patience"] == 5
    assert set(stage.schema()) == set(defaults)
    # a variant keeps what it does not change
    assert stage.replace(epochs=3).defaults() == {**defaults, "epochs": 3}


def test_defaults_are_fresh_copies():
    stage = StageConfig({"betas": Option(BOOL, [0.9, 0.999])})
    stage.defaults()["betas"].append(1.0)
    assert stage.defaults()["betas"] == [0.9, 0.999]


def test_a_section_missing_a_key_validates_with_the_stages_default():
    """A config written before a key existed (or a hand-made one) still validates."""
    stage = StageConfig(epochs=7)
    section = {k: v for k, v in stage.defaults().items() if k != "epochs"}
    assert Validator("exp.yaml").mapping(stage.schema(), section, "teacher")["epochs"] == 7


def test_a_policy_authors_unknown_option_fails_at_import():
    with pytest.raises(ValueError, match="unknown option\\(s\\) epoch; valid: epochs"):
        StageConfig(epoch=3)


def test_the_shipped_policies_state_their_published_stage_options():
    from n2n.policies import get_policy

    train = get_policy("gnm").defaults()["train"]
    assert (train["optimizer"], train["lr"], train["betas"], train["batch_size"]) == ("adam", 7e-4, [0.9, 0.98], 400)
    teacher = get_policy("narrate2nav").defaults()["teacher"]
    assert (teacher["epochs"], teacher["weight_decay"], teacher["scheduler"], teacher["waypoint_dropout"]) == \
        (267, 0.01, "cosine", 0.0)
