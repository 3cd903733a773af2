"""Policies: whole navigation model families (Narrate2Nav and the field's baselines) as plugins.

``policy_for(cfg)`` gives the plugin a config names; ``load_policy(path)`` a deployable network
from a run folder, a stage folder or a checkpoint file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from n2n.compat import UNNAMED_POLICY
from n2n.policies.base import LoadedPolicy, Policy, StageSpec

DEFAULT_POLICY = UNNAMED_POLICY  # what a config naming none runs (n2n.compat)


def policy_name(cfg: Mapping[str, Any]) -> str:
    return str((cfg.get("policy") or {}).get("name") or DEFAULT_POLICY)


def get_policy(name: str) -> Policy:
    from n2n import registry

    return registry.get("policy", name)()


def policy_for(cfg: Mapping[str, Any]) -> Policy:
    return get_policy(policy_name(cfg))


def load_policy(path: str | Path, stage: str | None = None, policy: Policy | None = None) -> LoadedPolicy:
    """The deployable network of a run (its final stage), a stage folder or a checkpoint file, in
    eval mode, with its config and artifact. ``policy``: the one the caller already holds (the
    runner's eval stage: the run's); None: the one the stored config names."""
    from n2n.artifacts import load_artifact
    from n2n.errors import UserError

    art = load_artifact(path, stage)
    cfg = dict(art.config)
    cfg.setdefault("policy", {"name": DEFAULT_POLICY})
    policy = policy if policy is not None else policy_for(cfg)
    cfg = policy.upgrade(cfg)  # a run stored before keys moved (a baseline's loss options)
    try:
        spec = policy.stage(art.stage)
    except KeyError:
        spec = None
    if spec is None or not spec.deployable:
        deployable = ", ".join(s.name for s in policy.stages if s.deployable)
        raise UserError(f"{art.path}: a '{art.stage}' checkpoint of policy '{policy_name(cfg)}' holds no deployable "
                        f"network; give a run or a stage of: {deployable}")
    net = policy.build_net(cfg)
    try:
        net.load_state_dict(art.state_dict)
    except RuntimeError as exc:
        raise UserError(f"{art.path}: its weights do not fit the network its config builds "
                        f"({str(exc).splitlines()[0]})") from None
    return LoadedPolicy(net=net.eval(), cfg=cfg, artifact=art, policy=policy)


__all__ = ["DEFAULT_POLICY", "LoadedPolicy", "Policy", "StageSpec", "get_policy", "load_policy", "policy_for",
           "policy_name"]
