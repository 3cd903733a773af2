"""An experiment loaded for the policy it names: the one place ``policy.name`` is looked up in
the registry, so the config layer below is handed the policy instead of calling up for it."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from n2n.config import Experiment, read_experiment, resolve_experiment
from n2n.errors import UserError, did_you_mean
from n2n.policies.base import Policy


def policy_named(name: Any, source: str) -> Policy:
    """The policy plugin ``name`` names; a missing or unknown one is a one-line error on
    ``policy.name`` listing the valid ones."""
    from n2n import registry

    valid = registry.names("policy")
    if name is None:
        raise UserError(f"{source}: policy.name: missing required value; valid: {', '.join(valid)}")
    if name not in valid:
        raise UserError(f"{source}: policy.name: unknown policy '{name}'; {did_you_mean(name, valid)}")
    return registry.get("policy", name)()


def load_experiment(path: str | Path | None, overrides: Sequence[str] = (),
                    base: dict[str, Any] | None = None) -> Experiment:
    """Resolve and validate an experiment file (or only defaults + overrides when ``path`` is None).

    Layers, lowest first: n2n's defaults, the policy's defaults, ``base``, the file with its
    ``extends`` chain, the overrides. The policy ``policy.name`` selects is looked up once, here."""
    draft = read_experiment(path, overrides, base)
    return resolve_experiment(draft, policy_named(draft.policy_name(), draft.source))
