"""Which trajectories came from one recording, so that no split cuts a recording in two.

Trajectories cut from one recording share its scene, people and light: one piece in train and
another in validation (or test) would score the model on what it trained on. Two sources say so:

- ``convert-bags``' records, ``OUT/.bags/<bag>.json``: each lists the trajectories
  (``<bag>_<k>``) its bag became. The test split is drawn over these bags (n2n.ingest.bags).
- ``recordings.json`` at the dataset root: ``{traj: recording}``, for folders made otherwise.
  It wins over the bag records for the trajectories it lists.

A trajectory neither names is a recording of its own.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

from n2n.errors import UserError
from n2n.io import read_json_file

RECORDS = ".bags"
RECORDINGS = "recordings.json"


def record_path(out: Path, name: str) -> Path:
    """Where convert-bags records what bag ``name`` became."""
    return Path(out) / RECORDS / f"{name}.json"


def bag_records(out: Path) -> Iterator[tuple[Path, dict[str, Any] | None]]:
    """Every bag record under ``out`` with its parsed content (None: not a bag record)."""
    for path in sorted((Path(out) / RECORDS).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            rec = None
        ok = isinstance(rec, dict) and isinstance(rec.get("name"), str) and isinstance(rec.get("trajectories"), list) \
            and all(isinstance(t, str) for t in rec["trajectories"])
        yield path, rec if ok else None


def by_bag(records: list[dict[str, Any]]) -> dict[str, list[str]]:
    """bag -> its trajectories, from convert-bags' records."""
    return {r["name"]: list(r["trajectories"]) for r in records}


def recording_of(root: Path) -> dict[str, str]:
    """traj -> the recording it came from, for the trajectories the folder groups (see above).
    A bag record or a ``recordings.json`` that cannot be read is a UserError naming the file."""
    root = Path(root)
    out: dict[str, str] = {}
    for path, rec in bag_records(root):
        if rec is None:
            raise UserError(f"{path}: not a convert-bags record (a JSON object with 'name' and a 'trajectories' list "
                            f"of names); rerun `n2n data convert-bags` into this folder to rewrite it, or delete it")
        out.update({t: f"bag:{rec['name']}" for t in rec["trajectories"]})
    path = root / RECORDINGS
    if path.is_file():
        data = read_json_file(path, dict, "a JSON object {trajectory: recording}")
        bad = next(((k, v) for k, v in data.items() if not isinstance(v, str) or not v.strip()), None)
        if bad is not None:
            raise UserError(f"{path}: trajectory {bad[0]!r} has recording {bad[1]!r}; each value must be a non-empty "
                            f"string naming the recording the trajectory was cut from")
        out.update({str(k): f"recording:{v}" for k, v in data.items()})
    return out
