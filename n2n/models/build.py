"""Assemble the Teacher and the Student from a validated experiment config."""
from __future__ import annotations

from typing import Any

from torch import nn

from n2n import registry
from n2n.compat import student_fusion
from n2n.config.context import context_of
from n2n.errors import UserError
from n2n.models.networks import Student, Teacher
from n2n.models.transformer import CrossModalTransformer


def build_slot(kind: str, slot: dict[str, Any], path: str, **injected: Any) -> Any:
    """Build the plugin a config slot names; user errors get the slot's key path."""
    try:
        return registry.build_slot(kind, slot, **injected)
    except UserError as exc:
        msg = str(exc)
        raise UserError(f"{path}.{msg}" if msg.startswith("pretrained:") else f"{path}: {msg}") from None


def _transformer_and_positional(cfg: dict[str, Any], n_tokens: int, has_extra: bool, who: str):
    m = cfg["model"]
    d = m["d_model"]
    try:
        transformer = CrossModalTransformer(d, **m["transformer"])
    except ValueError as exc:
        raise UserError(f"model.transformer: {exc}") from None
    positional = build_slot("positional", m["positional"], "model.positional", d_model=d)
    length = CrossModalTransformer.length(n_tokens, has_extra)
    table = getattr(positional, "table", None)
    if table is not None and length > table.shape[0]:
        raise UserError(f"model.positional.max_len: the {who} needs {length} tokens, more than max_len "
                        f"{table.shape[0]}; set model.positional.max_len >= {length}")
    return transformer, positional


def build_teacher(cfg: dict[str, Any], waypoint_dropout: float = 0.0) -> Teacher:
    """The Teacher ``cfg["model"]`` describes; ``waypoint_dropout`` (the teacher stage's option)
    adds the learnt mask token its training replaces dropped waypoints with."""
    # n: the Teacher sees n future frames and waypoints, the Student n+1 past frames
    m, n = cfg["model"], context_of(cfg)
    d = m["d_model"]
    vision = build_slot("encoder", m["vision"], "model.vision")
    text = build_slot("encoder", m["text"], "model.text") if m["text"] is not None else None
    fusion = build_slot("fusion", m["fusion"], "model.fusion", d_model=d, has_actions=True)
    transformer, positional = _transformer_and_positional(cfg, fusion.num_tokens(n), text is not None, "teacher")
    decoder = build_slot("decoder", m["decoder"], "model.decoder", d_model=d, horizon=n)
    return Teacher(vision, text, fusion, positional, transformer, decoder, d, waypoint_dropout=waypoint_dropout)


def build_student(cfg: dict[str, Any]) -> Student:
    m, n = cfg["model"], context_of(cfg)
    d = m["d_model"]
    vision = build_slot("encoder", m["student_vision"], "model.student_vision")
    slot, path = student_fusion(m)  # the Student's own observation path (older configs: model.fusion)
    fusion = build_slot("fusion", slot, path, d_model=d, has_actions=False)
    transformer, positional = _transformer_and_positional(cfg, fusion.num_tokens(n + 1), True, "student")
    decoder = build_slot("decoder", m["decoder"], "model.decoder", d_model=d, horizon=n)
    return Student(vision, fusion, positional, transformer, decoder, d, m["goal_mask_prob"], context=n, horizon=n)


def build_projector(d_in: int, dims: list[int]) -> nn.Module:
    """Barlow Twins projector as in the reference: (Linear no bias, BN, ReLU) x k, then Linear."""
    layers: list[nn.Module] = []
    widths = [d_in, *dims]
    for a, b in zip(widths[:-2], widths[1:-1]):
        layers += [nn.Linear(a, b, bias=False), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(widths[-2], widths[-1], bias=False))
    return nn.Sequential(*layers)
