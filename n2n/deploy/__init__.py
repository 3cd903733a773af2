"""Deployment: the streaming Navigator, Pure Pursuit, export, closed-loop simulation, bench."""
from __future__ import annotations

import importlib

# Every name loads on first use: `import n2n.deploy` (the CLI's parser does it) pulls no torch.
_HOMES = {"Navigator": "n2n.deploy.navigator", "NavigatorSpec": "n2n.deploy.spec",
          "PurePursuit": "n2n.deploy.pure_pursuit", "PurePursuitParams": "n2n.deploy.pure_pursuit",
          "run_closed_loop": "n2n.deploy.closed_loop", "export_policy": "n2n.deploy.export"}
__all__ = list(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'n2n.deploy' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)
