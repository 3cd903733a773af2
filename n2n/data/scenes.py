"""What evaluation needs of a dataset beyond its samples: each trajectory's poses and the people
around it (docs/data_format.md). A dataset hands these out through ``scenes()`` (the dataset
contract, n2n.contracts.DatasetPlugin), so evaluation never reads a dataset's files itself; a GNM
folder's come from ``<traj>/traj_data.pkl`` and ``<traj>/pedestrians.npz``."""
from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from n2n.errors import UserError
from n2n.ingest.gnm import TRAJ_DATA

PEDESTRIANS = "pedestrians.npz"
DEFAULT_RADIUS = 0.3   # metres, a person without a stated radius


@dataclass
class Pedestrians:
    positions: np.ndarray   # float (T, P, 2) world frame, NaN where absent
    radius: np.ndarray      # float (P,)


def load_pedestrians(root: str | Path, traj: str) -> Pedestrians | None:
    """``<root>/<traj>/pedestrians.npz`` or None when the trajectory has none."""
    path = Path(root) / traj / PEDESTRIANS
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            pos = np.asarray(npz["positions"], dtype=np.float64)
            radius = np.asarray(npz["radius"], dtype=np.float64) if "radius" in npz.files \
                else np.full(pos.shape[1] if pos.ndim == 3 else 0, DEFAULT_RADIUS)
    except KeyError:
        raise UserError(f"{path}: no 'positions' array (expected positions (T, P, 2), velocities, radius (P,))") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:   # zlib: a damaged member
        raise UserError(f"{path}: not a readable .npz ({exc})") from None
    if pos.ndim != 3 or pos.shape[-1] != 2 or radius.shape != (pos.shape[1],):
        raise UserError(f"{path}: positions must be (T, P, 2) and radius (P,); got {pos.shape} and {radius.shape}")
    return Pedestrians(pos, radius)


class FolderScenes:
    """A GNM folder's scenes, each file read once: ``poses(traj)`` -> (position (T, 2), yaw (T,))
    in the world frame, ``pedestrians(traj)`` -> Pedestrians or None, ``where(traj)`` names the
    file a mismatch is reported against."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._peds: dict[str, Pedestrians | None] = {}

    def poses(self, traj: str) -> tuple[np.ndarray, np.ndarray]:
        if traj not in self._poses:
            from n2n.ingest.safe_pickle import load_traj_data

            data = load_traj_data(self.root / traj / TRAJ_DATA)
            self._poses[traj] = (data["position"], data["yaw"])
        return self._poses[traj]

    def pedestrians(self, traj: str) -> Pedestrians | None:
        if traj not in self._peds:
            self._peds[traj] = load_pedestrians(self.root, traj)
        return self._peds[traj]

    def where(self, traj: str) -> str:
        return str(self.root / traj / PEDESTRIANS)
