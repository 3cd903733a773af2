"""The GNM / ViNT / NoMaD on-disk format, plus n2n's optional extras.

Layout (``DIR`` is one dataset)::

    DIR/<traj>/0.jpg .. <T-1>.jpg        frames
    DIR/<traj>/traj_data.pkl             {"position": (T, 2) metres, "yaw": (T,) radians}
    DIR/data_splits/<split>/traj_names.txt
    DIR/narrations.jsonl                 (n2n) {"traj", "frame", "text", ...} per line
    DIR/scenarios.json                   (n2n) {traj: scenario}; missing -> "unlabeled"
    DIR/dataset.yaml                     (n2n) fps, metric_waypoint_spacing, ...

visualnav-transformer keeps splits as ``data_splits/<dataset_name>/<split>/traj_names.txt``; that
layout, and an explicit ``split_dir``, are accepted too. Reading here is cheap and never decodes a
frame except in ``scan_trajectory(decode=True)``; windowing lives in ``n2n.data.dataset``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import yaml
from PIL import Image, ImageFile

from n2n.ingest.safe_pickle import load_traj_data
from n2n.errors import UserError, listed
from n2n.hashing import update_with_file
from n2n.io import read_json_file

TRAJ_DATA = "traj_data.pkl"
SPLITS_DIR = "data_splits"
SPLIT_FILE = "traj_names.txt"
NARRATIONS = "narrations.jsonl"
SCENARIOS = "scenarios.json"
META = "dataset.yaml"
UNLABELED = "unlabeled"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset, tied to the file that shows it."""

    path: str
    message: str
    traj: str | None = None

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "message": self.message, "traj": self.traj}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Problem":
        return cls(str(d["path"]), str(d["message"]), d.get("traj"))


@dataclass
class Trajectory:
    """One trajectory: poses in the odometry frame and its frames on disk."""

    name: str
    positions: np.ndarray            # float64 (T, 2), metres
    yaw: np.ndarray                  # float64 (T,), radians
    image_paths: list[Path]
    scenario: str = UNLABELED
    texts: dict[int, str] = field(default_factory=dict)  # narration per frame index
    frame_size: tuple[int, int] | None = None             # (H, W) of the frames on disk

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def folder(self) -> Path | None:
        """The trajectory's folder (where n2n extras such as scene.json live)."""
        return self.image_paths[0].parent if self.image_paths else None


# ----------------------------------------------------------------------------- splits

def _split_bases(root: Path, split_dir: str | Path | None) -> list[Path]:
    """Folders that may hold ``<split>/traj_names.txt``, most specific first."""
    if split_dir is not None:
        return [Path(os.path.expanduser(str(split_dir)))]
    base = root / SPLITS_DIR
    candidates = [base, base / root.name, root.parent / SPLITS_DIR / root.name]
    if base.is_dir():  # data_splits/<dataset_name>/ with a name other than the folder's
        subs = [d for d in sorted(base.iterdir()) if d.is_dir() and not (d / SPLIT_FILE).is_file()
                and any((s / SPLIT_FILE).is_file() for s in d.iterdir() if s.is_dir())]
        if len(subs) == 1:
            candidates.append(subs[0])
    return candidates


def _splits_in(base: Path) -> list[str]:
    if not base.is_dir():
        return []
    return sorted(d.name for d in base.iterdir() if (d / SPLIT_FILE).is_file())


def split_base(root: Path, split_dir: str | Path | None = None) -> Path | None:
    """The folder whose subfolders are the splits, or None when there is none."""
    for base in _split_bases(Path(root), split_dir):
        if _splits_in(base):
            return base
    return None


def available_splits(root: Path, split_dir: str | Path | None = None) -> list[str]:
    base = split_base(Path(root), split_dir)
    return _splits_in(base) if base else []


def split_file(root: Path, split: str, split_dir: str | Path | None = None) -> Path:
    """The ``traj_names.txt`` of ``split``; UserError listing the valid splits when missing."""
    root = Path(root)
    base = split_base(root, split_dir)
    if base is None:
        where = (f"split_dir {split_dir}" if split_dir is not None
                 else f"{root / SPLITS_DIR}/<split>/{SPLIT_FILE}")
        raise UserError(f"{root}: no splits found (looked for {where}); "
                        f"write one trajectory name a line into data_splits/train/{SPLIT_FILE}")
    path = base / split / SPLIT_FILE
    if not path.is_file():
        raise UserError(f"{root}: no split '{split}' in {base}; valid: {', '.join(_splits_in(base))}")
    return path


def read_split(root: Path, split: str, split_dir: str | Path | None = None) -> list[str]:
    """Trajectory names of a split, in file order; blank lines, '#' comments and repeats dropped."""
    names: list[str] = []
    seen: set[str] = set()
    for line in split_file(root, split, split_dir).read_text().splitlines():
        name = line.strip()
        if name and not name.startswith("#") and name not in seen:
            seen.add(name)
            names.append(name)
    return names


# ----------------------------------------------------------------------------- extras

def read_narrations(root: Path, keep: Iterable[str] | None = None) -> dict[str, dict[int, str]]:
    """``{traj: {frame: text}}`` from ``narrations.jsonl`` (empty when absent; later lines win)."""
    path = Path(root) / NARRATIONS
    if not path.is_file():
        return {}
    wanted = set(keep) if keep is not None else None
    out: dict[str, dict[int, str]] = {}
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                traj, frame, text = str(rec["traj"]), int(rec["frame"]), rec["text"]
            except (ValueError, KeyError, TypeError) as exc:
                raise UserError(f"{path}:{lineno}: bad narration line ({type(exc).__name__}: {exc}); "
                                f'expected {{"traj": ..., "frame": <int>, "text": ...}}') from None
            if wanted is None or traj in wanted:
                out.setdefault(traj, {})[frame] = None if text is None else str(text)
    return {t: {f: s for f, s in d.items() if s is not None} for t, d in out.items()}


def read_scenarios(root: Path) -> dict[str, str]:
    path = Path(root) / SCENARIOS
    if not path.is_file():
        return {}
    data = read_json_file(path, dict, "a mapping {traj: scenario}")
    return {str(k): str(v) for k, v in data.items()}


def read_meta(root: Path) -> dict[str, Any]:
    """``dataset.yaml`` as a dict (empty when absent)."""
    path = Path(root) / META
    if not path.is_file():
        return {}
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a mapping, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- frames

def image_files(traj_dir: Path) -> dict[int, Path]:
    """``{index: path}`` of the frames named ``<index>.jpg`` (or .jpeg/.png) in a trajectory folder."""
    out: dict[int, Path] = {}
    with os.scandir(traj_dir) as it:
        for entry in it:
            stem, dot, ext = entry.name.rpartition(".")
            if dot and stem.isdigit() and f".{ext.lower()}" in IMAGE_SUFFIXES:
                idx = int(stem)
                if idx not in out or ext.lower() == "jpg":  # prefer .jpg when both exist
                    out[idx] = Path(entry.path)
    return out


def verify_image(path: Path) -> tuple[tuple[int, int] | None, str | None]:
    """``((H, W), None)`` when the frame decodes, else ``(None, reason)``.

    Decodes in JPEG draft mode (DCT scaling): several times faster, and a truncated or corrupt
    stream still fails.
    """
    ImageFile.LOAD_TRUNCATED_IMAGES = False  # another library may have turned this on
    try:
        with Image.open(path) as im:
            size = (im.height, im.width)
            im.draft("RGB", (max(1, im.width // 8), max(1, im.height // 8)))
            im.load()
        return size, None
    except FileNotFoundError:
        return None, "missing image"
    except Exception as exc:  # PIL raises many types for bad data
        return None, f"corrupt image ({type(exc).__name__}: {exc})"


def decode_image(path: Path, size: Sequence[int] | None = None) -> np.ndarray:
    """A frame as uint8 (3, H, W), resized (bilinear) to ``size = (H, W)`` when given."""
    with Image.open(path) as im:
        if size is not None:
            h, w = int(size[0]), int(size[1])
            if im.height >= 2 * h and im.width >= 2 * w:
                im.draft("RGB", (w, h))  # decode at a reduced scale first: much faster
            im = im.convert("RGB")
            if (im.height, im.width) != (h, w):
                im = im.resize((w, h), Image.BILINEAR)
        else:
            im = im.convert("RGB")
        arr = np.asarray(im, dtype=np.uint8)
    return np.ascontiguousarray(arr.transpose(2, 0, 1))


# ----------------------------------------------------------------------------- trajectories

def _strip(path: Path, message: str) -> str:
    prefix = f"{path}: "
    return message[len(prefix):] if message.startswith(prefix) else message


def scan_trajectory(root: Path, name: str, decode: bool = True, scenario: str = UNLABELED,
                    texts: Mapping[int, str] | None = None) -> tuple[Trajectory | None, list[Problem]]:
    """Read one trajectory and list what is wrong with it; the trajectory only when nothing is.

    ``decode`` checks that every frame decodes (catches corrupt and truncated JPEGs) and that all
    frames share one size; without it only their presence is checked.
    """
    root = Path(root)
    tdir = root / name
    if not tdir.is_dir():
        return None, [Problem(str(tdir), "trajectory folder listed in the split does not exist", name)]
    problems: list[Problem] = []
    pkl = tdir / TRAJ_DATA
    try:
        data = load_traj_data(pkl)
    except UserError as exc:
        problems.append(Problem(str(pkl), _strip(pkl, str(exc)), name))
        data = None
    images = image_files(tdir)
    if data is not None:
        T = len(data["position"])
        missing = [i for i in range(T) if i not in images]
        extra = sorted(i for i in images if i >= T)
        if missing or extra:
            detail = []
            if missing:
                detail.append(f"missing {len(missing)} frame(s), first {tdir / f'{missing[0]}.jpg'} "
                              f"(frames {listed(missing)})")
            if extra:
                detail.append(f"{len(extra)} frame(s) beyond the last pose, first {images[extra[0]].name} "
                              f"(frames {listed(extra)}: 'position' is shorter than the images)")
            problems.append(Problem(str(pkl), f"{T} poses but {len(images)} images ({'; '.join(detail)})", name))
        paths = [images[i] for i in range(T) if i in images]
    else:  # still check the frames, so one run of `n2n data check` reports everything
        paths = [images[i] for i in sorted(images)]
    frame_size: tuple[int, int] | None = None
    if decode:
        sizes: set[tuple[int, int]] = set()
        for path in paths:
            size, reason = verify_image(path)
            if reason:
                problems.append(Problem(str(path), reason, name))
            else:
                sizes.add(size)  # type: ignore[arg-type]
        if len(sizes) > 1:
            problems.append(Problem(str(tdir), f"frames of different sizes {sorted(sizes)} in one trajectory", name))
        frame_size = next(iter(sizes)) if len(sizes) == 1 else None
    if problems or data is None:
        return None, problems
    return Trajectory(name, data["position"], data["yaw"], paths, scenario, dict(texts or {}), frame_size), []


def load_trajectory(root: Path, name: str, scenario: str = UNLABELED,
                    texts: Mapping[int, str] | None = None) -> Trajectory:
    """Read one trajectory (no frame decoding); UserError naming the first problem."""
    traj, problems = scan_trajectory(root, name, decode=False, scenario=scenario, texts=texts)
    if traj is None:
        raise UserError(str(problems[0]))
    return traj


# ----------------------------------------------------------------------------- identity

def frames_digest(root: Path, split_path: Path, names: Sequence[str]) -> str:
    """Identity of a split's poses and frames: the split file, each traj_data.pkl's bytes, and the
    name, size and mtime of every other file in the trajectory folders."""
    h = hashlib.sha256()
    update_with_file(h, split_path)
    for name in names:
        tdir = Path(root) / name
        h.update(b"\0traj\0" + name.encode())
        try:
            entries = sorted(os.scandir(tdir), key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            h.update(b"<missing>")
            continue
        for e in entries:
            if e.name == TRAJ_DATA:
                update_with_file(h, Path(e.path))
            else:
                st = e.stat()
                h.update(f"{e.name}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()[:20]


def extras_digest(root: Path, files: Sequence[str] = (NARRATIONS, SCENARIOS, META)) -> str:
    """Identity of the dataset-level extra files (their bytes)."""
    h = hashlib.sha256()
    for name in files:
        update_with_file(h, Path(root) / name)
    return h.hexdigest()[:20]


# ----------------------------------------------------------------------------- writing

def write_trajectory(root: Path, name: str, positions: np.ndarray, yaw: np.ndarray,
                     frames: Sequence[np.ndarray], quality: int = 95) -> Path:
    """Write one trajectory in the GNM layout: ``<i>.jpg`` from uint8 (H, W, 3) frames and a
    ``traj_data.pkl``. For converting other data to this format (and for tests)."""
    import pickle

    positions = np.asarray(positions, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    if len(frames) != len(positions) or len(yaw) != len(positions):
        raise ValueError(f"{name}: {len(frames)} frames, {len(positions)} positions, {len(yaw)} yaws")
    tdir = Path(root) / name
    tdir.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        Image.fromarray(np.asarray(frame, dtype=np.uint8)).save(tdir / f"{i}.jpg", quality=quality)
    with open(tdir / TRAJ_DATA, "wb") as fh:
        pickle.dump({"position": positions, "yaw": yaw}, fh)
    return tdir


def write_splits(root: Path, splits: Mapping[str, Sequence[str]]) -> None:
    """Write ``data_splits/<split>/traj_names.txt`` for each split."""
    for split, names in splits.items():
        d = Path(root) / SPLITS_DIR / split
        d.mkdir(parents=True, exist_ok=True)
        (d / SPLIT_FILE).write_text("".join(f"{n}\n" for n in names))
