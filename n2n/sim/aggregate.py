"""DAgger's aggregate dataset in the GNM layout: the training data it starts from, and one short
trajectory per state the learner visited, labelled by the expert.

A visited state becomes a trajectory of ``n + 1 + F`` frames at the data's rate: the ``n + 1``
frames the learner saw up to the state (its window, the first frame repeated before it filled,
as the Navigator does) and the ``F`` frames the expert drives on from the state in a copy of the
world (``n + 1`` under ``goal: beyond``, ``n`` otherwise). The loader cuts exactly one sample from
it, at frame ``n``: the learner's view, the expert's future waypoints as the label, the goal on
the expert's path (``F`` steps ahead) and the template narration of that frame. Future frames are
kept too, for the stages that read them (the Teacher, CityWalker's feature loss).

Every trajectory is written into ``.tmp-<name>-<pid>`` and renamed into place; the index files
(splits, narrations, scenarios) are rewritten whole and atomically after each round, so a killed
round leaves the aggregate as the last round left it (n2n.ingest.writer.clean_stale removes the
temp folders).
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from n2n.ingest import gnm
from n2n.ingest.writer import clean_stale
from n2n.io import atomic_write_text
from n2n.sim.recording import EpisodeRecord, FrameState

MANIFEST = "aggregate.json"   # in the stage folder: every aggregate file's size and SHA-256


@dataclass(frozen=True)
class LabelledState:
    """A visited state as written: its trajectory's name, scenario and narration line."""

    name: str
    scenario: str
    narration: dict[str, Any]
    learner_drove: bool        # the learner's plan was executed from it (not the expert's)


def future_frames(context: int, goal: str) -> int:
    """Frames the expert is rolled on for a label: the horizon, and one more where goals lie beyond it."""
    return context + (1 if goal == "beyond" else 0)


def write_state(root: Path, name: str, past: Sequence[tuple[FrameState, np.ndarray]],
                future: Sequence[tuple[FrameState, np.ndarray]], record: EpisodeRecord, noise: float = 0.0,
                learner_drove: bool = True) -> LabelledState:
    """One visited state as a GNM trajectory under ``root`` (atomically), narrated at its frame."""
    from n2n.sim.template_narration import narrate

    states = [s for s, _ in (*past, *future)]
    frames = [f for _, f in (*past, *future)]
    poses = np.array([s.pose for s in states])
    tmp = f".tmp-{name}-{os.getpid()}"
    if (root / tmp).exists():
        shutil.rmtree(root / tmp)
    gnm.write_trajectory(root, tmp, poses[:, :2], poses[:, 2], frames)
    t = len(past) - 1
    line = {"traj": name, "frame": t, **narrate(record, t, noise=noise)}
    if (root / name).exists():   # a rerun of a killed round wrote it already
        shutil.rmtree(root / name)
    os.rename(root / tmp, root / name)
    return LabelledState(name, record.scenario, line, learner_drove)


def start_aggregate(root: Path, source: Path, splits: dict[str, list[str]]) -> None:
    """The aggregate's first contents: ``splits``' trajectories of the ``source`` dataset (hard
    links where the file system allows, else copies), its dataset.yaml, narrations and scenarios."""
    root.mkdir(parents=True, exist_ok=True)
    clean_stale(root)
    for names in splits.values():
        for name in names:
            if not (root / name).is_dir():
                tmp = root / f".tmp-{name}-{os.getpid()}"
                shutil.copytree(source / name, tmp, copy_function=_link_or_copy, dirs_exist_ok=True)
                os.rename(tmp, root / name)
    keep = {n for names in splits.values() for n in names}
    narr = gnm.read_narrations(source, keep)
    lines = [{"traj": t, "frame": f, "text": s} for t, d in narr.items() for f, s in sorted(d.items())]
    scen = {k: v for k, v in gnm.read_scenarios(source).items() if k in keep}
    meta = gnm.read_meta(source)
    write_index(root, splits, lines, scen, meta)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def read_index(root: Path) -> tuple[dict[str, list[str]], list[dict[str, Any]], dict[str, str]]:
    """The aggregate's splits, narration lines and scenarios, as the last round left them."""
    splits = {s: gnm.read_split(root, s) for s in gnm.available_splits(root)}
    path = root / gnm.NARRATIONS
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []
    return splits, lines, gnm.read_scenarios(root)


def append_states(root: Path, states: Sequence[LabelledState], split: str = "train") -> int:
    """Add a round's labelled states to ``split`` and the index files; the split's new size."""
    splits, lines, scen = read_index(root)
    have = set(splits.get(split, []))
    new = [s for s in states if s.name not in have]
    splits[split] = [*splits.get(split, []), *(s.name for s in new)]
    lines += [s.narration for s in new]
    scen.update({s.name: s.scenario for s in new})
    write_index(root, splits, lines, scen, gnm.read_meta(root))
    return len(splits[split])


def write_index(root: Path, splits: dict[str, list[str]], lines: list[dict[str, Any]], scenarios: dict[str, str],
                meta: dict[str, Any]) -> None:
    import yaml

    for split, names in splits.items():
        path = root / gnm.SPLITS_DIR / split / gnm.SPLIT_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, "".join(f"{n}\n" for n in names))
    atomic_write_text(root / gnm.NARRATIONS, "".join(json.dumps(x) + "\n" for x in lines))
    atomic_write_text(root / gnm.SCENARIOS, json.dumps(scenarios, indent=1))
    atomic_write_text(root / gnm.META, yaml.safe_dump(meta, sort_keys=False))
