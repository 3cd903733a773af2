"""Every compatibility rule of n2n in one module, as timm keeps its deprecations in one place: what
n2n still reads from configs, checkpoints and stores written before something moved, and the
one-line refusal of an experiment that sets a key where it used to be.

Each rule is applied where the old thing is read, never to what is hashed, so no stored stage's
hash depends on this module. The declarations stay with their owner (a policy's ``moved``, as a
timm model module declares its deprecated names) and the mechanism lives here. A rule leaves this
module, once, when n2n stops reading the old form. The rules, and who applies them:

- keys a policy moved (``Policy.moved``: a baseline's loss options ``model.<k>`` -> ``train.<k>``):
  ``refuse_moved`` for an experiment (config.loader), ``move_keys`` for a stored config
  (``Policy.upgrade``, which ``load_policy`` reads through);
- a config that names no policy (written before policies were plugins): ``UNNAMED_POLICY``;
- a config without ``model.student_fusion`` (the Student used ``model.fusion``): ``student_fusion``
  (models.build);
- a NoMaD checkpoint with diffusers' EMAModel state (before ``WeightEMA`` owned its buffers):
  ``ema_from_diffusers`` (training.modules);
- a training record from before the ``diverged`` stop: ``ends_unscored`` (analysis.training_totals);
- a checkpoint that recorded no ``data_info`` (the camera): the closed loop looks for the dataset on
  this machine (deploy.closed_loop.camera_for; it needs the dataset plugin, above this layer).

Light: the standard library only at import (the config layer and the CLI import it).
"""
from __future__ import annotations

import copy
from typing import Any, Callable, Mapping, Sequence

from n2n.errors import UserError

#: the policy of a config that names none: every experiment before policies were plugins
UNNAMED_POLICY = "narrate2nav"

_ABSENT = object()


def refuse_moved(user: Mapping[str, Any], source: str, moved: Mapping[str, str]) -> None:
    """A key the policy moved (old dotted path -> new), set where it was, is one line naming
    where it went: validation alone would call it unknown and leave the reader to find it."""
    for old, new in moved.items():
        node: Any = user
        for part in old.split("."):
            node = node.get(part, _ABSENT) if isinstance(node, dict) else _ABSENT
        if node is not _ABSENT:
            raise UserError(f"{source}: {old}: moved to {new} (a training option, not the network's); "
                            f"set {new}: {node!r} instead")


def move_keys(cfg: Mapping[str, Any], moved: Mapping[str, str]) -> dict[str, Any]:
    """A config stored before keys moved, with them at their new paths (a copy); a value already
    at the new path is kept."""
    out = copy.deepcopy(dict(cfg))
    for old, new in moved.items():
        *parents, key = old.split(".")
        node: Any = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict) or key not in node:
            continue
        value = node.pop(key)
        *new_parents, new_key = new.split(".")
        target = out
        for part in new_parents:
            target = target.setdefault(part, {})
        target.setdefault(new_key, value)
    return out


def student_fusion(model: Mapping[str, Any]) -> tuple[Any, str]:
    """The Student's fusion slot and its config path: ``model.student_fusion``, or in a config
    from before it existed, ``model.fusion``."""
    if model.get("student_fusion"):
        return model["student_fusion"], "model.student_fusion"
    return model["fusion"], "model.fusion"


def ema_from_diffusers(checkpoint: dict[str, Any], names: Sequence[str], key: Callable[[str], str]) -> None:
    """A checkpoint from before ``WeightEMA`` owned its averages as buffers kept diffusers'
    ``EMAModel.state_dict()`` under ``"ema"``; it becomes the module state Lightning loads next
    (``ema.<key(name)>`` per parameter ``names``, and ``ema.updates``), so such a run resumes too.
    In place; a checkpoint with ``ema.`` state already is left alone."""
    state = checkpoint.get("state_dict", {})
    if "ema" not in checkpoint or any(k.startswith("ema.") for k in state):
        return
    import torch

    old = checkpoint.pop("ema")
    shadow = list(old["shadow_params"])
    if len(shadow) != len(names):
        raise ValueError(f"EMA state has {len(shadow)} averages for {len(names)} parameters")
    state.update({f"ema.{key(name)}": t for name, t in zip(names, shadow)})
    state["ema.updates"] = torch.tensor(int(old.get("optimization_step", 0)), dtype=torch.long)


def ends_unscored(training: Mapping[str, Any]) -> bool:
    """A record from before the ``diverged`` stop: its last validation has no value (a NaN is kept
    as null) after scored ones. That was Lightning's stop on a non-finite value, read as a plateau."""
    values = [p.get("value") for p in training.get("curve") or [] if isinstance(p, Mapping)]
    return bool(values) and values[-1] is None and any(v is not None for v in values)
