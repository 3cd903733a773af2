"""The field's baselines as NavigationNets: GNM, ViNT, NoMaD (visualnav-transformer) and CityWalker.

Each net class's constructor keywords, with their defaults, are the policy's model options at the
published sizes; each loss (a criterion called with the net and a batch) sits beside its net and
takes the policy's ``train`` options. Everything else about a baseline (its published optimiser, CPU size, bench
cases, published parameter count) is its policy's, in n2n/policies/<name>.py. See docs/baselines.md.
"""
from __future__ import annotations

from n2n.models.baselines.citywalker import CityWalkerLoss, CityWalkerNet
from n2n.models.baselines.gnm import GNMNet, VNTLoss
from n2n.models.baselines.nomad import NoMaDLoss, NoMaDNet
from n2n.models.baselines.vint import ViNTNet

__all__ = ["CityWalkerLoss", "CityWalkerNet", "GNMNet", "NoMaDLoss", "NoMaDNet", "VNTLoss", "ViNTNet"]
