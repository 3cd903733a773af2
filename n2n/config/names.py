"""The one rule for variant and run names: they become folder and file names under ``--out`` (and
log names, wandb run names), on any filesystem a store may be copied to."""
from __future__ import annotations

import re

from n2n.errors import UserError

MAX_NAME_LENGTH = 100  # well under the 255-byte file-name limit, with room for suffixes (".log")
_CHARS = re.compile(r"[A-Za-z0-9_.,=\[\]+-]+")
# Windows opens these as devices whatever the extension (`con.txt` too), in any case
_DEVICES = frozenset(["con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))])
NAME_RULE = (f"1 to {MAX_NAME_LENGTH} letters, digits and _ . , = + - [ ]; not starting with '-' or '.', "
             f"not ending with '.', no '..', not a Windows device name (con, prn, aux, nul, com0-9, lpt0-9)")


def name_problem(name: str) -> str | None:
    """Why ``name`` breaks the rule, or None when it keeps it."""
    if not name:
        return "it is empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"it has {len(name)} characters, more than {MAX_NAME_LENGTH}"
    if not _CHARS.fullmatch(name):
        bad = sorted({c for c in name if not _CHARS.fullmatch(c)})
        return f"it holds {', '.join(repr(c) for c in bad)}"
    if name[0] in "-.":
        return f"it starts with '{name[0]}' (read as an option, or a hidden file)"
    if name.endswith(".") or ".." in name:
        return "it ends with '.' or holds '..'"
    if name.split(".")[0].lower() in _DEVICES:
        return f"'{name.split('.')[0]}' is a Windows device name"
    return None


def check_name(name: str, what: str = "run name") -> None:
    """UserError (exit 2) naming the rule when ``name`` breaks it."""
    problem = name_problem(name)
    if problem:
        shown = name if len(name) <= 60 else f"{name[:40]}...({len(name)} characters)"
        raise UserError(f"{what} '{shown}': {problem}; names are {NAME_RULE}")
