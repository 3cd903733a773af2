"""The benchmark's context, read from a validated config."""
from __future__ import annotations

from typing import Any, Mapping


def context_of(cfg: Mapping[str, Any]) -> int:
    """``data.context`` = n: the past frames a policy may read beyond the newest, and the number
    of future waypoints every policy is scored on (the benchmark's horizon)."""
    return int(cfg["data"]["context"])
