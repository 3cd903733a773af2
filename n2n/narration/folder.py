"""``n2n data narrate DIR``: a narration for every frame of a GNM folder, resumable.

Every K-th frame of each trajectory is sent to the narrator (the others reuse the nearest one and
say so in ``source_frame``). Each answer is appended to a journal as it arrives
(``DIR/.narrate/<signature>.jsonl``), so a killed run loses nothing and a rerun sends only the
frames that have none. At the end ``narrations.jsonl`` is rebuilt atomically, one line per frame,
in the embedded generator's format (``{"traj", "frame", "text", ...}``) plus the ``narrator``
signature. Frames that kept failing go to ``narrations.failed.jsonl``, never as empty narrations.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from n2n import registry
from n2n.ingest import gnm
from n2n.narration.plugins import NarrationFailed
from n2n.narration.overlay import Frame, dataset_camera, future_waypoints, horizon_frames
from n2n.ingest.safe_pickle import load_traj_data
from n2n.errors import UserError
from n2n.io import atomic_write_text
from n2n.progress import progress_bar

JOURNALS = ".narrate"
FAILED = "narrations.failed.jsonl"
PREVIOUS = "narrations.previous.jsonl"


@dataclass(frozen=True)
class NarrateSummary:
    root: Path
    narrator: str
    frames: int            # frames in the dataset's splits
    requested: int         # frames sent to the narrator this run
    resumed: int           # frames narrated by an earlier run
    failed: list[dict[str, Any]]
    written: int           # lines in narrations.jsonl
    seconds: float


@dataclass(frozen=True)
class _Traj:
    name: str
    folder: Path
    position: np.ndarray
    yaw: np.ndarray


def _trajectories(root: Path) -> list[_Traj]:
    names: list[str] = []
    for split in gnm.available_splits(root):
        names += [n for n in gnm.read_split(root, split) if n not in names]
    if not names:
        raise UserError(f"{root}: no trajectories (expected {gnm.SPLITS_DIR}/<split>/{gnm.SPLIT_FILE}); "
                        f"run `n2n data check {root}`")
    out = []
    for n in names:
        data = load_traj_data(root / n / gnm.TRAJ_DATA)
        out.append(_Traj(n, root / n, data["position"], data["yaw"]))
    return out


def source_frame(frame: int, every: int, length: int) -> int:
    """The narrated frame a frame reuses: the nearest multiple of ``every`` inside the trajectory."""
    last = (length - 1) // every * every
    return min(last, int(round(frame / every)) * every)


def _journal_path(root: Path, signature: str) -> Path:
    tag = hashlib.sha256(signature.encode()).hexdigest()[:12]
    return root / JOURNALS / f"{tag}.jsonl"


def _read_lines(path: Path) -> list[dict[str, Any]]:
    """JSON objects of a JSON-lines file; a last line cut by a crash is ignored."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and "traj" in rec and "frame" in rec and rec.get("text"):
            out.append(rec)
    return out


def narrate_dataset(root: Path | str, narrator: str = "openai", params: dict[str, Any] | None = None, *,
                    concurrency: int = 4, every: int = 1, limit: int | None = None,
                    progress: bool = True) -> NarrateSummary:
    """Narrate the frames of ``root`` that have no narration from this narrator yet."""
    t0 = time.perf_counter()
    root = Path(os.path.expanduser(str(root)))
    if not root.is_dir():
        raise UserError(f"{root}: not a folder")
    if concurrency < 1:
        raise UserError(f"--concurrency must be at least 1, got {concurrency}")
    if every < 1:
        raise UserError(f"--every must be at least 1, got {every}")
    if limit is not None and limit < 1:
        raise UserError(f"--limit must be at least 1, got {limit}")
    nar = registry.build("narrator", narrator, **(params or {}))
    sig = str(nar.signature)
    trajs = _trajectories(root)
    horizon = horizon_frames(gnm.read_meta(root).get("fps"))

    journal = _journal_path(root, sig)
    previous = _read_lines(root / gnm.NARRATIONS)
    done: dict[tuple[str, int], dict[str, Any]] = {}
    for rec in previous + _read_lines(journal):
        if rec.get("narrator") == sig and "source_frame" not in rec:
            done[(str(rec["traj"]), int(rec["frame"]))] = rec
    wanted = [(t, f) for t in trajs for f in range(0, len(t.position), every)]
    todo = [(t, f) for t, f in wanted if (t.name, f) not in done][:limit]
    resumed = sum(1 for t, f in wanted if (t.name, f) in done)

    failed = _run(nar, sig, todo, root, horizon, journal, done, concurrency, progress)
    written = _write_narrations(root, trajs, every, done, sig, previous)
    if failed:
        atomic_write_text(root / FAILED, "".join(json.dumps(r) + "\n" for r in failed))
    elif (root / FAILED).exists():
        (root / FAILED).unlink()
    return NarrateSummary(root, sig, sum(len(t.position) for t in trajs), len(todo), resumed, failed,
                          written, time.perf_counter() - t0)


def _frame(t: _Traj, f: int, root: Path, horizon: int) -> Frame:
    from PIL import Image
    path = t.folder / f"{f}.jpg"
    try:
        with Image.open(path) as im:
            size = (im.size[1], im.size[0])
    except OSError as exc:
        raise NarrationFailed(f"{path}: unreadable image ({exc})") from None
    return Frame(t.name, f, path, future_waypoints(t.position, t.yaw, f, horizon),
                 dataset_camera(root, t.folder, size))


def _run(nar: Any, sig: str, todo: list[tuple[_Traj, int]], root: Path, horizon: int, journal: Path,
         done: dict[tuple[str, int], dict[str, Any]], concurrency: int, progress: bool) -> list[dict[str, Any]]:
    if not todo:
        return []
    journal.parent.mkdir(parents=True, exist_ok=True)

    def one(item: tuple[_Traj, int]) -> dict[str, Any]:
        t, f = item
        return nar.narrate(_frame(t, f, root, horizon))

    failed: list[dict[str, Any]] = []
    pool = ThreadPoolExecutor(concurrency)
    try:
        with open(journal, "a", encoding="utf-8") as jf, progress_bar("narrate", len(todo), progress) as bar:
            pending = {pool.submit(one, item): item for item in todo}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    t, f = pending.pop(fut)
                    try:
                        result = fut.result()
                    except NarrationFailed as exc:
                        failed.append({"traj": t.name, "frame": f, "error": str(exc), "attempts": exc.attempts,
                                       "narrator": sig})
                    else:
                        rec = {"traj": t.name, "frame": f, **result, "narrator": sig}
                        jf.write(json.dumps(rec) + "\n")
                        jf.flush()
                        done[(t.name, f)] = rec
                    bar.advance()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)   # a fatal error stops what has not started
    return sorted(failed, key=lambda r: (r["traj"], r["frame"]))


def _write_narrations(root: Path, trajs: list[_Traj], every: int, done: dict[tuple[str, int], dict[str, Any]],
                      sig: str, previous: list[dict[str, Any]]) -> int:
    """Rebuild narrations.jsonl from this narrator's results (the old file is kept aside once
    when it held narrations of another narrator)."""
    if any(r.get("narrator") != sig for r in previous) and not (root / PREVIOUS).exists():
        os.replace(root / gnm.NARRATIONS, root / PREVIOUS)
    lines = []
    for t in trajs:
        for f in range(len(t.position)):
            src = source_frame(f, every, len(t.position))
            rec = done.get((t.name, src))
            if rec is None:
                continue
            line = {**rec, "traj": t.name, "frame": f}
            if src != f:
                line["source_frame"] = src
            lines.append(json.dumps(line) + "\n")
    atomic_write_text(root / gnm.NARRATIONS, "".join(lines))
    return len(lines)
