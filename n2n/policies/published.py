"""docs/baselines.md's per-policy tables, generated from the registry: a baseline's parameter
counts at its published defaults against the published ones (``Policy.published``), and its loss's
``train`` options with their defaults. A new baseline gets its rows by regenerating, never by
writing them: ``python -m n2n.policies.published docs/baselines.md`` rewrites each table between
its markers (``<!-- registry:NAME -->`` ... ``<!-- /registry:NAME -->``); ``--check`` exits 1
naming the table that differs (tests/test_published_tables.py runs the check).
"""
from __future__ import annotations

import argparse
import functools
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from n2n.policies.baselines import BaselinePolicy

BUILT_IN = "n2n.policies."  # the package whose policies docs/baselines.md documents


@dataclass(frozen=True)
class PublishedCounts:
    """A baseline's network at its published defaults: our counts, and the published code's
    (ours plus the parameters it registers and never uses, ``Policy.unpublished_params``)."""

    total: int
    trainable: int
    published_code: int


def published_counts(policy: BaselinePolicy) -> PublishedCounts:
    return _counts(type(policy))


@functools.lru_cache(maxsize=None)  # a policy class's published defaults do not change in a process
def _counts(cls: type[BaselinePolicy]) -> PublishedCounts:
    import torch

    from n2n.models.networks import count_parameters

    policy = cls()
    with torch.device("meta"):  # count only: no memory, no init time
        net = policy.net_class()
    ours = count_parameters(net)
    return PublishedCounts(ours["total"], ours["trainable"], ours["total"] + policy.unpublished_params(net))


def counts_row(policy: BaselinePolicy) -> str:
    c = published_counts(policy)
    assert policy.published is not None
    return f"| {policy.name} | {c.total:,} | {c.trainable:,} | {c.published_code:,} | {policy.published.params_m:.2f}M |"


def loss_options_row(policy: BaselinePolicy) -> str:
    defaults = policy.train.defaults()
    return f"| {policy.name} | " + ", ".join(f"`{k}` {defaults[k]!r}" for k in policy.loss_options()) + " |"


#: table name -> (its header lines, the row of one policy, which policies have a row)
TABLES: dict[str, tuple[tuple[str, ...], Callable[[BaselinePolicy], str], Callable[[BaselinePolicy], bool]]] = {
    "published-counts": (("| policy | total | trainable | published code | published |", "|---|---|---|---|---|"),
                         counts_row, lambda p: p.published is not None),
    "loss-options": (("| policy | `train` loss options (defaults) |", "|---|---|"), loss_options_row, lambda p: True),
}


def baselines(built_in_only: bool = True) -> list[BaselinePolicy]:
    """Every registered baseline policy (built into n2n only, by default), in registry order."""
    from n2n import registry

    registry.discover()
    out = []
    for name in registry.names("policy"):
        cls = registry.get("policy", name)
        if issubclass(cls, BaselinePolicy) and (not built_in_only or cls.__module__.startswith(BUILT_IN)):
            out.append(cls())
    return out


def table(name: str, policies: Sequence[BaselinePolicy]) -> str:
    header, row, has_row = TABLES[name]
    return "\n".join([*header, *(row(p) for p in policies if has_row(p))])


def _block(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- registry:{re.escape(name)} -->\n)(.*?)(\n<!-- /registry:{re.escape(name)} -->)", re.S)


def regenerate(text: str, policies: Sequence[BaselinePolicy]) -> tuple[str, list[str]]:
    """``text`` with every marked table regenerated, and the names of the tables that changed."""
    changed = []
    for name in TABLES:
        block = _block(name)
        match = block.search(text)
        if match is None:
            raise ValueError(f"no <!-- registry:{name} --> ... <!-- /registry:{name} --> block")
        fresh = table(name, policies)
        if match.group(2) != fresh:
            changed.append(name)
            text = text[:match.start(2)] + fresh + text[match.end(2):]
    return text, changed


def main(argv: Sequence[str] | None = None) -> int:
    from n2n.io import atomic_write_text

    parser = argparse.ArgumentParser(prog="python -m n2n.policies.published", description=__doc__.split("\n\n")[0])
    parser.add_argument("doc", type=Path, help="the markdown file holding the marked tables (docs/baselines.md)")
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table differs")
    args = parser.parse_args(argv)
    text, changed = regenerate(args.doc.read_text(encoding="utf-8"), baselines())
    if args.check:
        for name in changed:
            print(f"{args.doc}: table {name} differs from the registry; regenerate it with "
                  f"python -m n2n.policies.published {args.doc}", file=sys.stderr)
        return 1 if changed else 0
    if changed:
        atomic_write_text(args.doc, text)
    print(f"{args.doc}: {', '.join(changed) or 'no table'} regenerated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
