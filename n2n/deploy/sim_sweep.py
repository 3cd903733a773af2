"""``n2n sim SWEEP_DIR``: every run of a sweep driven on the same simulator episodes, one job a run.

A sweep folder (a folder without run.json that holds run folders, as ``n2n sweep`` writes
``DIR/runs/<variant>-s<seed>``) expands into its seed runs (tuning trials left out); a run folder
names its variant and training seed in run.json; a stage folder or model.pt is a variant of its own
with seed 0. The jobs run one after another or in a spawn pool (``--parallel``); each loads its
policy and drives every scenario's episodes with the same simulator seeds, so the rows form a
crossed design (training seeds x episodes; n2n.analysis.closed_loop_study). The result is written
atomically as ``SWEEP_DIR/sim/closed_loop.json`` (n2n.analysis.closed_loop_table.SIM_RESULTS),
which ``n2n compare SWEEP_DIR`` tabulates.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from n2n.errors import UserError
from n2n.progress import NO_BAR, Bar


@dataclass(frozen=True)
class SimJob:
    """One run to drive, and how."""

    path: str
    variant: str
    train_seed: str
    run: str
    scenarios: tuple[str, ...]
    episodes: int
    seed: int
    loop: dict[str, Any]          # radius, max_time, video_dir
    capture_m: float | None
    device: str = "cpu"
    threads: int | None = None
    oracle: bool = False           # drive the oracle through this run's loop instead of its policy


def _label(path: Path) -> str:
    """A row name for a run without run.json: the run folder's name (a model.pt names its stage's run)."""
    p = path
    if p.suffix == ".pt":
        p = p.parent
    if not (p / "run.json").is_file() and (p.parent / "run.json").is_file():
        p = p.parent
    return p.name or str(path)


def expand_runs(paths: Sequence[str]) -> tuple[list[tuple[str, str, str, str]], list[Path]]:
    """(path, variant, training seed, run name) per run to drive, and the sweep folders among ``paths``."""
    from n2n.analysis.compare import find_runs, read_run

    out: list[tuple[str, str, str, str]] = []
    sweeps: list[Path] = []
    for raw in paths:
        p = Path(raw.rstrip("/"))
        if p.is_dir() and not (p / "run.json").is_file() and not (p / "model.pt").is_file() \
                and not any(p.glob("*.ckpt")):
            runs = [r for r in find_runs(p) if r.trial is None]
            if not runs:
                raise UserError(f"sim: '{p}' holds no run folder (run.json) and no checkpoint; give a sweep folder, "
                                "run folders, stage folders or model.pt files")
            sweeps.append(p)
            out += [(str(r.path), r.variant, r.seed, r.name) for r in runs]
        elif (p / "run.json").is_file():
            r = read_run(p)   # a run.json without a variant names its own row (its name or folder)
            out.append((str(p), r.variant, r.seed, p.name))
        else:
            out.append((str(p), _label(p), "0", _label(p)))
    seen: set[tuple[str, str]] = set()
    unique = []
    for path, variant, seed, name in out:
        while (variant, seed) in seen:   # the same run twice, or two runs with the same folder name
            variant += "'"
        seen.add((variant, seed))
        unique.append((path, variant, seed, name))
    return unique, sweeps


def run_job(job: SimJob, bar: Bar = NO_BAR) -> list[Any]:
    """Drive one run's episodes (a module-level function: the spawn pool pickles it); ``bar``
    advances an episode at a time."""
    from n2n.deploy.closed_loop import LoopParams, OracleDriver, camera_for, run_closed_loop
    from n2n.deploy.navigator import Navigator

    if job.threads is not None:
        import torch

        torch.set_num_threads(job.threads)
    nav = Navigator.from_checkpoint(job.path, device=job.device)
    params = LoopParams(capture_m=job.capture_m)
    camera = camera_for(nav, nav.cfg)
    policy: Any = OracleDriver(nav, camera, params=params) if job.oracle else nav
    name = "oracle" if job.oracle else job.variant
    res = run_closed_loop(policy, list(job.scenarios), job.episodes, job.seed, name=name, params=params,
                          camera=camera, variant=name, train_seed=job.train_seed, run=job.run, bar=bar, **job.loop)
    return res.episodes


def checkpoint_record(path: str) -> dict[str, str]:
    """The checkpoint a run's episodes were driven with and its digest, so `n2n compare` can tell
    when the run has been trained again since (n2n.analysis.closed_loop_table.stale_runs)."""
    from n2n.artifacts import resolve_artifact
    from n2n.hashing import file_digest

    file = resolve_artifact(path)
    return {"checkpoint": str(Path(file).resolve()), "digest": file_digest(file)}


def write_results(results: Any, path: Path, conditions: dict[str, Any]) -> Path:
    """``closed_loop.json``: the schema, the conditions, results.to_json() (the study, the metric
    definitions, every episode)."""
    from n2n.analysis.closed_loop_table import SCHEMA
    from n2n.io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    data = _finite({"schema": SCHEMA, "conditions": conditions, **results.to_json()})
    return atomic_write_text(path, json.dumps(data, allow_nan=False))


def _finite(x: Any) -> Any:
    """JSON has no NaN or infinity: a value that is not defined is null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x
