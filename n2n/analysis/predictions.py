"""The predictions file: every array the metrics and plots need, per sample, as one .npz.

``save_predictions_npz`` writes it atomically (strings as unicode arrays, ``info`` as JSON, no
pickles); ``load_predictions`` reads it back, so metrics can be recomputed from the file alone.
"""
from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from n2n.errors import UserError
from n2n.io import atomic_write

PREDICTIONS_VERSION = 1


@dataclass
class Predictions:
    """Everything the metrics and plots need, per sample, in metres in the robot frame at t.

    ``ped_*`` are NaN-padded to the largest pedestrian count; ``has_peds`` is False for samples
    whose trajectory has no ``pedestrians.npz``.
    """

    pred: np.ndarray          # float32 (N, n, 2)
    gt: np.ndarray            # float32 (N, n, 2)
    scenario: np.ndarray      # str (N,)
    traj: np.ndarray          # str (N,)
    frame: np.ndarray         # int64 (N,)
    past: np.ndarray          # float32 (N, n, 2) robot positions at t-n .. t-1
    goal: np.ndarray          # float32 (N, 2)
    ped_now: np.ndarray       # float32 (N, P, 2) pedestrians at t
    ped_future: np.ndarray    # float32 (N, n, P, 2) pedestrians at t+1 .. t+n (same steps as gt)
    ped_radius: np.ndarray    # float32 (N, P)
    has_peds: np.ndarray      # bool (N,)
    info: dict[str, Any] = field(default_factory=dict)  # split, dataset, metric names and params

    def __len__(self) -> int:
        return len(self.pred)

    def subset(self, idx: np.ndarray | Sequence[int]) -> "Predictions":
        idx = np.asarray(idx)
        return Predictions(**{f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "info"},
                           info=dict(self.info))

    def find(self, traj: str, frame: int) -> int | None:
        hits = np.flatnonzero((self.traj == traj) & (self.frame == int(frame)))
        return int(hits[0]) if len(hits) else None


ARRAY_FIELDS = tuple(f.name for f in fields(Predictions) if f.name != "info")


def save_predictions_npz(data: Predictions, path: str | Path) -> Path:
    """Write ``data`` as a compressed .npz (atomically); strings are stored as unicode arrays."""
    arrays = {name: getattr(data, name) for name in ARRAY_FIELDS}
    arrays["scenario"] = np.asarray(data.scenario, dtype=str)
    arrays["traj"] = np.asarray(data.traj, dtype=str)
    arrays["info"] = np.asarray(json.dumps(data.info, sort_keys=True, default=str))
    arrays["version"] = np.asarray(PREDICTIONS_VERSION)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return atomic_write(path, lambda fh: fh.write(buffer.getvalue()))


def load_predictions(path: str | Path) -> Predictions:
    """Read a predictions .npz written by ``evaluate(save_predictions=...)``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in (*ARRAY_FIELDS, "info") if k not in npz.files]
            if missing:
                raise UserError(f"{path}: not an n2n predictions file (missing {', '.join(missing)})")
            arrays = {k: npz[k] for k in ARRAY_FIELDS}
            info = json.loads(str(npz["info"]))
    except FileNotFoundError:
        raise UserError(f"predictions file '{path}' not found") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:   # zlib: a damaged member
        raise UserError(f"{path}: not a readable .npz ({exc})") from None
    return Predictions(**arrays, info=info)
