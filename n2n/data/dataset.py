"""The ``gnm`` and ``synthetic`` dataset plugins: a folder in the GNM layout, scanned per split.

Frame stores live in ``n2n.data.frames``, the windows and the sample dict in ``n2n.data.windows``.
Plugins read nothing in ``__init__`` (configs are validated before any data is read); a split is
scanned on first use, and the scan (which trajectories are usable) is cached under
``cache_dir()/index`` so later runs skip the image check. The stride follows dataset.yaml's fps
(the paper's 2 Hz step) unless given.
"""
from __future__ import annotations

import logging
import os
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from n2n.hashing import content_hash
from n2n.ingest import gnm
from n2n.data.frames import FRAMES_VERSION, DecodedFrames, MemmapFrames, build_frame_cache, decode_workers
from n2n.ingest.gnm import Problem, Trajectory
from n2n.ingest.recordings import recording_of
from n2n.data.paths import cache_dir, cache_subdir
from n2n.data.scenes import FolderScenes
from n2n.data.validation import DEFAULT_FRACTION, VAL, Carve, TooFewToCarve, carve_validation
from n2n.io import atomic_write_json, file_lock, read_json_or_none
from n2n.data.windows import (GOALS, LOAD_FRAMES, DatasetInfo, Sampling, SplitIndex, WindowDataset, check_goal,
                              stride_for_fps, window_starts)
from n2n.errors import UserError
from n2n.registry import register
from n2n.sim.defaults import EPISODES_PER_SCENARIO, IMAGE_SIZE

__all__ = ["DataWarning", "DatasetInfo", "GNMDataset", "GOALS", "LOAD_FRAMES", "SplitIndex", "SyntheticDataset",
           "WindowDataset"]

log = logging.getLogger("n2n.data")

INDEX_VERSION = 1


class DataWarning(UserWarning):
    """Data problems that were worked around (skipped trajectories, an assumed frame rate)."""



# ----------------------------------------------------------------------------- plugins

def _check_positive(name: str, value: Any, kind: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
        raise UserError(f"dataset {kind}: {name} must be a positive number, got {value!r}")


def _image_size(value: Sequence[int] | None, kind: str, name: str = "image_size") -> tuple[int, int] | None:
    if value is None:
        return None
    if isinstance(value, (str, bytes)) or len(value) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        raise UserError(f"dataset {kind}: {name} must be [H, W] (two positive ints) or null, got {value!r}")
    return int(value[0]), int(value[1])


@register("dataset", "gnm")
class GNMDataset:
    """A dataset folder in the GNM layout (plus optional n2n extras)."""

    kind = "gnm"

    def __init__(self, root: str, context: int = 5, stride: int | None = None, normalize: bool = False,
                 goal: Literal["beyond", "horizon", "random"] = "beyond", goal_max_offset: int | None = None,
                 action_horizon: int | None = None,
                 image_size: Sequence[int] | None = None, strict: bool = False,
                 metric_waypoint_spacing: float | None = None, split_dir: str | None = None,
                 cache_frames: bool = True, seed: int = 0, val_fraction: float = DEFAULT_FRACTION):
        if root in (None, "", "???") and self.kind == "gnm":
            raise UserError("dataset gnm: root is required (the folder holding <traj>/traj_data.pkl and data_splits/)")
        for name, value in (("context", context), ("stride", stride), ("action_horizon", action_horizon)):
            if name != "context" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UserError(f"dataset {self.kind}: {name} must be an int >= 1{'' if name == 'context' else ' or null'}, "
                                f"got {value!r}")
        check_goal(goal, context, goal_max_offset, self.kind)
        if metric_waypoint_spacing is not None:
            _check_positive("metric_waypoint_spacing", metric_waypoint_spacing, self.kind)
        self._root = Path(os.path.expanduser(str(root))) if root not in (None, "", "???") else None
        self.context, self.normalize = context, bool(normalize)
        self._stride = stride  # None: from dataset.yaml's fps, on first use (reading data waits for it)
        self.goal, self.goal_max_offset, self.action_horizon = goal, goal_max_offset, action_horizon
        self.image_size = _image_size(image_size, self.kind)
        self.strict, self.cache_frames, self.seed = bool(strict), bool(cache_frames), seed
        self.metric_waypoint_spacing = metric_waypoint_spacing
        self.split_dir = split_dir
        if isinstance(val_fraction, bool) or not isinstance(val_fraction, (int, float)) or not 0 <= val_fraction < 1:
            raise UserError(f"dataset {self.kind}: val_fraction must be a number in [0, 1), got {val_fraction!r}")
        self.val_fraction = float(val_fraction)
        self._carve: Carve | None = None
        self._indexes: dict[str, SplitIndex] = {}
        self._datasets: dict[str, WindowDataset] = {}
        self._fingerprint: str | None = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self._root)!r}, context={self.context}, stride={self._stride})"

    @property
    def stride(self) -> int:
        """Source frames per sample step: as given, or what turns dataset.yaml's fps into 2 Hz."""
        if self._stride is None:
            fps = gnm.read_meta(self.root).get("fps")
            stride, note = stride_for_fps(float(fps) if fps else None, f"dataset {self.kind} {self.root}")
            if note:
                warnings.warn(note, DataWarning, stacklevel=2)
            self._stride = stride
        return self._stride

    # --- identity
    @property
    def root(self) -> Path:
        assert self._root is not None
        return self._root

    def load_params(self) -> dict[str, Any]:
        """The parameters that shape samples (part of the fingerprint)."""
        return {"context": self.context, "stride": self.stride, "normalize": self.normalize, "goal": self.goal,
                "goal_max_offset": self.goal_max_offset, "action_horizon": self.action_horizon,
                "image_size": list(self.image_size) if self.image_size else None,
                "metric_waypoint_spacing": self.metric_waypoint_spacing, "seed": self.seed,
                "split_dir": str(self.split_dir) if self.split_dir is not None else None,
                "val_fraction": self.val_fraction}

    def scenes(self) -> FolderScenes:
        """Each trajectory's poses and pedestrians (what evaluation scores collisions with), read
        from the folder once each."""
        if getattr(self, "_scenes", None) is None or self._scenes.root != self.root:
            self._scenes = FolderScenes(self.root)
        return self._scenes

    def fingerprint(self) -> str:
        """Content identity (split files, traj_data bytes, every frame's name/size/mtime, the extras)
        together with the loading parameters."""
        if self._fingerprint is None:
            root = self.root
            content = {s: gnm.frames_digest(root, self._split_source(s), self.split_names(s))
                       for s in self.splits()}
            self._fingerprint = content_hash({"kind": self.kind, "content": content, "extras": gnm.extras_digest(root),
                                         "params": self.load_params()})
        return self._fingerprint

    def plan_fingerprint(self) -> tuple[str, bool]:
        """(fingerprint, provisional) for a plan (``--dry-run``): here the real one, since the data
        exists; a dataset generated on first use answers without generating it."""
        return self.fingerprint(), False

    def frames_fingerprint(self, split: str) -> str:
        """Identity of the frames table of ``split`` (its poses, frames and loaded size), for caches
        that depend on pixels only: loading parameters such as context or goal don't change it."""
        return self.index(split).frames_key

    def texts_fingerprint(self, split: str) -> str:
        """``frames_fingerprint`` plus the narrations."""
        return self.index(split).texts_key

    # --- metadata
    def folder_splits(self) -> list[str]:
        """The splits the folder lists (``data_splits/<split>/traj_names.txt``)."""
        return gnm.available_splits(self.root, self.split_dir)

    def splits(self) -> list[str]:
        """The folder's splits, plus ``val`` when it is carved from ``train``."""
        have = self.folder_splits()
        return have + [VAL] if self.carves_validation(have) else have

    def has_split(self, name: str) -> bool:
        return name in self.splits()

    def carves_validation(self, have: Sequence[str] | None = None) -> bool:
        """True when ``val`` is carved from ``train``: the folder has none, ``val_fraction`` > 0 and
        train has at least two trajectories (with one, there is no validation split at all)."""
        have = self.folder_splits() if have is None else have
        return VAL not in have and "train" in have and self.val_fraction > 0 and self.carve() is not None

    def carve(self) -> Carve | None:
        """The seeded train/val partition of the folder's ``train`` trajectories (None: too few)."""
        if self._carve is None:
            train = gnm.read_split(self.root, "train", self.split_dir)
            try:
                self._carve = carve_validation(train, gnm.read_scenarios(self.root), self.val_fraction, self.seed,
                                               f"dataset {self.kind} {self.root}", recording_of(self.root))
            except TooFewToCarve:
                self._carve = False  # type: ignore[assignment]
        return self._carve or None

    def split_names(self, split: str) -> list[str]:
        """Trajectory names of ``split``, with a carved validation taken out of ``train``."""
        carve = self.carve() if self.carves_validation() and split in ("train", VAL) else None
        if carve is not None:
            return list(carve.train if split == "train" else carve.val)
        return gnm.read_split(self.root, split, self.split_dir)

    def _split_source(self, split: str) -> Path:
        """The split file a split's names come from (a carved ``val`` comes from train's)."""
        return gnm.split_file(self.root, "train" if split == VAL and self.carves_validation() else split,
                              self.split_dir)

    def validation_source(self) -> dict[str, Any]:
        """Where validation comes from, for the run's records and the report."""
        if VAL in self.folder_splits():
            return {"source": "folder", "text": "validation: the folder's own val split"}
        if not self.carves_validation():
            return {"source": "none", "text": "no validation split (val_fraction 0 and no val split in the folder)"}
        carve = self.carve()
        assert carve is not None
        return {"source": "carved", "text": carve.describe(), "fraction": carve.fraction, "seed": carve.seed,
                "trajectories": list(carve.val)}

    @property
    def info(self) -> DatasetInfo:
        root = self.root
        meta = gnm.read_meta(root)
        fps = meta.get("fps")
        scen = gnm.read_scenarios(root)
        listed = {n for s in self.splits() for n in self.split_names(s)}
        scenarios = sorted({scen.get(n, gnm.UNLABELED) for n in listed})
        return DatasetInfo(fps=float(fps) if fps else None, sample_fps=float(fps) / self.stride if fps else None,
                           metric_waypoint_spacing=self._spacing(meta), scenarios=tuple(scenarios),
                           splits=tuple(self.splits()), context=self.context, stride=self.stride, meta=meta)

    def _spacing(self, meta: dict[str, Any]) -> float | None:
        if self.metric_waypoint_spacing is not None:  # an explicit option wins over dataset.yaml
            return float(self.metric_waypoint_spacing)
        value = meta.get("metric_waypoint_spacing")
        return float(value) if value else None

    # --- splits
    def split(self, name: str, load_frames: str = "both") -> WindowDataset:
        """The samples of split ``name``; ``load_frames`` picks which frames are decoded."""
        if load_frames not in LOAD_FRAMES:
            raise UserError(f"load_frames must be one of {', '.join(LOAD_FRAMES)}, got {load_frames!r}")
        if name not in self._datasets:
            self._datasets[name] = self._make_dataset(name)
        ds = self._datasets[name]
        return ds if load_frames == ds.load_frames else ds.with_load_frames(load_frames)

    def _make_dataset(self, name: str) -> WindowDataset:
        index = self.index(name)
        scale = 1.0
        if self.normalize:
            spacing = self._spacing(gnm.read_meta(self.root))
            if spacing is None:
                raise UserError(f"dataset {self.kind}: normalize: true needs metric_waypoint_spacing; "
                                f"set it in {self.root / gnm.META} or as the dataset option metric_waypoint_spacing")
            scale = 1.0 / (spacing * self.stride)  # GNM: one step of the strided trajectory ~ 1 unit
        paths = [p for traj in index.trajectories for p in traj.image_paths]
        size = index.frame_size
        if self.cache_frames:
            store: DecodedFrames | MemmapFrames = build_frame_cache(paths, size, index.frames_key)
        else:
            store = DecodedFrames(paths, self.image_size)
        return WindowDataset(index, store, self.sampling(scale))

    def sampling(self, scale: float = 1.0) -> Sampling:
        return Sampling(context=self.context, stride=self.stride, scale=scale, goal=self.goal,
                        goal_max_offset=self.goal_max_offset, action_horizon=self.action_horizon, seed=self.seed)

    def index(self, split: str) -> SplitIndex:
        """Scan ``split`` (cached on disk by content), skipping or refusing trajectories with problems."""
        if split not in self._indexes:
            self._indexes[split] = self._build_index(split)
        return self._indexes[split]

    def _build_index(self, split: str) -> SplitIndex:
        root = self.root
        names = self.split_names(split)
        if not names:
            raise UserError(f"{self._split_source(split)}: split '{split}' lists no trajectories")
        self._refuse_leaks(split, names)
        digest = gnm.frames_digest(root, self._split_source(split), names)
        scenarios = gnm.read_scenarios(root)
        texts = gnm.read_narrations(root, keep=names)
        usable, problems, sizes = self._scan(split, names, digest, scenarios, texts)
        if problems:
            bad = len({p.traj or p.path for p in problems})
            where = f"{bad} of {len(names)} trajectories with problems in split '{split}'"
            if self.strict:
                raise UserError(f"{root}: {where} (first: {problems[0]}); run `n2n data check {root}` "
                                f"for the list, or set strict: false to skip them")
            warnings.warn(f"skipped {where}; run `n2n data check {root}` (first: {problems[0]})",
                          DataWarning, stacklevel=3)
        if not usable:
            raise UserError(f"{root}: no usable trajectory in split '{split}'; run `n2n data check {root}`")
        if self.image_size is not None:
            frame_size = self.image_size
        else:
            distinct = sorted({tuple(sizes[t.name]) for t in usable})
            if len(distinct) != 1:
                raise UserError(f"{root}: frames in split '{split}' have different sizes {distinct}; "
                                f"set the dataset option image_size: [H, W]")
            frame_size = (int(distinct[0][0]), int(distinct[0][1]))
        lengths = np.array([len(t) for t in usable], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        windows = window_starts(lengths, self.context, self.stride, self.goal)
        if not len(windows):
            need = (2 * self.context + (self.goal == "beyond")) * self.stride + 1
            raise UserError(f"{root}: split '{split}' has no window of {need} frames (context {self.context}, "
                            f"stride {self.stride}, goal {self.goal}); longest trajectory has {lengths.max()}")
        frames_key = content_hash({"frames": digest, "size": list(frame_size), "version": FRAMES_VERSION}, 20)
        texts_key = content_hash({"frames": frames_key, "narrations": gnm.extras_digest(root, (gnm.NARRATIONS,))}, 20)
        return SplitIndex(split, usable, offsets, windows, problems,
                          len(names), frame_size, frames_key, texts_key)

    def _refuse_leaks(self, split: str, names: list[str]) -> None:
        """A trajectory in two splits would let test data into training: refuse it, even when not strict."""
        held_out = ("test", "val")
        others = [s for s in self.splits() if s != split and (s in held_out or split in held_out)]
        for other in others:
            shared = sorted(set(names) & set(self.split_names(other)))
            if shared:
                raise UserError(f"{self.root}: {len(shared)} trajector{'y is' if len(shared) == 1 else 'ies are'} "
                                f"in both split '{split}' and split '{other}' (first: {shared[0]}); "
                                f"remove them from one of {gnm.SPLIT_FILE} files")

    def _scan(self, split: str, names: list[str], digest: str, scenarios: dict[str, str],
              texts: dict[str, dict[int, str]]) -> tuple[list[Trajectory], list[Problem], dict[str, list[int]]]:
        """Usable trajectories, problems and frame sizes; the full (decoding) check runs once per content."""
        key = content_hash({"frames": digest, "root": str(self.root.resolve()), "version": INDEX_VERSION}, 20)
        path = cache_subdir("index") / f"{key}.json"
        cached = read_json_or_none(path)
        if not cached or cached.get("version") != INDEX_VERSION:
            with file_lock(path.with_suffix(".lock")):
                cached = read_json_or_none(path)
                if not cached or cached.get("version") != INDEX_VERSION:
                    cached = self._full_scan(split, names)
                    cached["version"] = INDEX_VERSION
                    atomic_write_json(path, cached)
        problems = [Problem.from_json(p) for p in cached["problems"]]
        usable = []
        for name in cached["usable"]:
            traj = gnm.load_trajectory(self.root, name, scenarios.get(name, gnm.UNLABELED), texts.get(name))
            traj.frame_size = tuple(cached["sizes"][name])
            usable.append(traj)
        return usable, problems, cached["sizes"]

    def _full_scan(self, split: str, names: list[str]) -> dict[str, Any]:
        log.info("checking %d trajectories of split '%s' in %s", len(names), split, self.root)
        with ThreadPoolExecutor(decode_workers()) as pool:
            results = list(pool.map(lambda n: gnm.scan_trajectory(self.root, n, decode=True), names))
        usable = [t.name for t, _ in results if t is not None]
        sizes = {t.name: list(t.frame_size or ()) for t, _ in results if t is not None}
        problems = [p.to_json() for _, probs in results for p in probs]
        return {"usable": usable, "problems": problems, "sizes": sizes, "listed": len(names)}


@register("dataset", "synthetic")
class SyntheticDataset(GNMDataset):
    """The procedural social-navigation dataset, generated on first use into
    ``cache_dir()/datasets/synthetic-<hash of the generator params>`` (or ``root`` when given)."""

    kind = "synthetic"

    def __init__(self, episodes_per_scenario: int = EPISODES_PER_SCENARIO, seed: int = 0,
                 image_size: Sequence[int] = IMAGE_SIZE,
                 noise: float = 0.0, root: str | None = None, context: int = 5, stride: int | None = None,
                 normalize: bool = False, goal: Literal["beyond", "horizon", "random"] = "beyond",
                 goal_max_offset: int | None = None, action_horizon: int | None = None, strict: bool = False,
                 metric_waypoint_spacing: float | None = None, split_dir: str | None = None,
                 cache_frames: bool = True, workers: int = 0, val_fraction: float = DEFAULT_FRACTION):
        size = _image_size(image_size, "synthetic")
        if size is None:
            raise UserError("dataset synthetic: image_size must be [H, W]")
        if isinstance(episodes_per_scenario, bool) or not isinstance(episodes_per_scenario, int) \
                or episodes_per_scenario < 1:
            raise UserError(f"dataset synthetic: episodes_per_scenario must be an int >= 1, got {episodes_per_scenario!r}")
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or noise < 0:
            raise UserError(f"dataset synthetic: noise must be a number >= 0, got {noise!r}")
        # frames are rendered at image_size, so loading needs no resize
        super().__init__(root=root, context=context, stride=stride, normalize=normalize, goal=goal,
                         goal_max_offset=goal_max_offset, action_horizon=action_horizon, image_size=None, strict=strict,
                         metric_waypoint_spacing=metric_waypoint_spacing, split_dir=split_dir,
                         cache_frames=cache_frames, seed=seed, val_fraction=val_fraction)
        self.generator = {"episodes_per_scenario": episodes_per_scenario, "seed": seed,
                          "image_size": list(size), "noise": float(noise)}
        self.workers = workers
        self._explicit_root = root is not None
        self._ready = False

    def generator_key(self) -> str:
        """Short hash of what the generated data depends on (params and generator version)."""
        from n2n.sim import synth

        return content_hash({**self.generator, "version": getattr(synth, "GENERATOR_VERSION", None)}, 10)

    def target(self) -> Path:
        """Where the data lives (generated or not yet)."""
        if self._root is not None:
            return self._root
        return cache_dir() / "datasets" / f"synthetic-{self.generator_key()}"

    def plan_fingerprint(self) -> tuple[str, bool]:
        """Not generated yet: a provisional fingerprint from the generator's parameters and the
        loading options as given (the real one hashes the generated files, so it differs)."""
        if self._ready or (self.target() / gnm.META).is_file():
            return self.fingerprint(), False
        params = {"context": self.context, "stride": self._stride, "normalize": self.normalize, "goal": self.goal,
                  "goal_max_offset": self.goal_max_offset, "action_horizon": self.action_horizon,
                  "metric_waypoint_spacing": self.metric_waypoint_spacing, "seed": self.seed}
        return content_hash({"kind": self.kind, "not_generated": self.generator_key(), "params": params}), True

    @property
    def root(self) -> Path:
        if not self._ready:
            self._root = self._ensure_generated(self.target())
            self._ready = True
        return self._root  # type: ignore[return-value]

    def _ensure_generated(self, target: Path) -> Path:
        if not (target / gnm.META).is_file():  # dataset.yaml is the generator's last write
            from n2n.sim.synth import synthesize

            target.parent.mkdir(parents=True, exist_ok=True)
            with file_lock(target.parent / f".{target.name}.lock"):  # one generator per target
                if not (target / gnm.META).is_file():
                    log.info("generating the synthetic dataset into %s", target)
                    # the generator resumes a killed run and renames each trajectory into place
                    synthesize(out=target, episodes_per_scenario=self.generator["episodes_per_scenario"],
                               seed=self.generator["seed"], image_size=tuple(self.generator["image_size"]),
                               workers=self.workers or max(1, min(4, os.cpu_count() or 1)),
                               noise=self.generator["noise"], progress=sys.stderr.isatty())
        self._check_generated(target)
        return target

    def _check_generated(self, target: Path) -> None:
        """An explicit root may hold data generated with other parameters: refuse it."""
        meta = gnm.read_meta(target)
        for key, want in self.generator.items():
            have = meta.get(key)
            if have is not None and (list(have) if isinstance(have, (list, tuple)) else have) != want:
                raise UserError(f"dataset synthetic: {target} was generated with {key}={have!r}, not {want!r}; "
                                f"set root to another folder (or null for the cache directory)")

    def load_params(self) -> dict[str, Any]:
        return {**super().load_params(), "generator": self.generator}

    def __repr__(self) -> str:
        return f"SyntheticDataset({self.generator}, context={self.context}, stride={self._stride})"
