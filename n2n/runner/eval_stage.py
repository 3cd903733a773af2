"""The runner's own stage: evaluate a policy's deployable network; and building the dataset."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from n2n import registry


def build_dataset(cfg: dict[str, Any]) -> Any:
    return registry.build_slot("dataset", cfg["data"])


def plan_fingerprint(cfg: dict[str, Any]) -> tuple[str, str | None]:
    """The data fingerprint a plan (``--dry-run``) hashes its stages with, reading no data and
    generating none, and a line saying so when it is provisional (data not generated yet)."""
    dataset = build_dataset(cfg)
    planned = getattr(dataset, "plan_fingerprint", None)
    if planned is None:  # a dataset plugin without a cheap answer: its real fingerprint
        return dataset.fingerprint(), None
    fingerprint, provisional = planned()
    if not provisional:
        return fingerprint, None
    where = dataset.target() if hasattr(dataset, "target") else "its folder"
    return fingerprint, (f"data: dataset {cfg['data']['name']} is not generated yet ({where}); a run generates it "
                         f"first, and the stage hashes below are provisional (from the generator's parameters)")


def evaluate_stage(cfg: dict[str, Any], dataset: Any, upstream: Path, folder: Path, policy: Any) -> dict[str, Any]:
    """The run's policy's deployable network (``upstream``'s artifact) scored on the eval split."""
    from n2n.analysis.evaluate import evaluate
    from n2n.device import device_for_accelerator
    from n2n.policies import load_policy

    loaded = load_policy(upstream, policy=policy)
    device = device_for_accelerator(cfg["trainer"].get("accelerator"))
    return evaluate(loaded.net, cfg, dataset, split=cfg["eval"]["split"], metrics=tuple(cfg["eval"]["metrics"]),
                    batch_size=cfg["eval"]["batch_size"], device=device,
                    save_predictions=folder / "predictions.npz")
