"""User-facing errors: one clear line, exit code 2, no traceback."""
from __future__ import annotations

import difflib
from typing import Iterable


class UserError(Exception):
    """A mistake the user can fix (config, data, CLI). The CLI prints it and exits 2."""

    exit_code = 2


def nearest(word: str, choices: Iterable[str]) -> str | None:
    """The closest valid choice to a misspelt word, or None when nothing is close."""
    found = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.5)
    return found[0] if found else None


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    choices = sorted(choices)
    hint = nearest(word, choices)
    valid = ", ".join(choices) if choices else "(none)"
    return (f"did you mean '{hint}'? " if hint else "") + f"valid: {valid}"


def listed(items: Iterable[object], limit: int = 8) -> str:
    """``"2, 5, 9"``, or ``"2, 5, 9, ... and 40 more"``: every index a message names, up to a limit."""
    items = list(items)
    head = ", ".join(map(str, items[:limit]))
    return head + (f" and {len(items) - limit} more" if len(items) > limit else "")
