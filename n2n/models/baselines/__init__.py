"""The field's baselines as NavigationNets: GNM, ViNT, NoMaD (visualnav-transformer) and CityWalker.

Each class's constructor keywords, with their defaults, are the policy's model options at the
published sizes. Everything else about a baseline (its published optimiser, CPU size, bench
cases, published parameter count) is its policy's, in n2n/policies/<name>.py. See docs/baselines.md.
"""
from __future__ import annotations

from n2n.models.baselines.citywalker import CityWalkerNet
from n2n.models.baselines.gnm import GNMNet
from n2n.models.baselines.nomad import NoMaDNet
from n2n.models.baselines.vint import ViNTNet

__all__ = ["CityWalkerNet", "GNMNet", "NoMaDNet", "ViNTNet"]
