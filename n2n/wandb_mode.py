"""Whether n2n's wandb runs go online: the ``auto`` mode's rule (online only with an API key,
else offline, so nothing fails on a machine without network). One home for the stage loggers
(n2n.runner.loggers) and `n2n compare --wandb` (n2n.analysis.dashboards), which sit in packages
that must not import each other."""
from __future__ import annotations

import netrc
import os


def wandb_key_configured() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def resolve_wandb_mode(mode: str) -> str:
    """``auto`` becomes ``online`` with an API key and ``offline`` without; any other mode stays."""
    if mode == "auto":
        return "online" if wandb_key_configured() else "offline"
    return mode
