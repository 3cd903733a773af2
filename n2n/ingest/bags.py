"""Robot bags (ROS1 ``.bag`` files, ROS2 bag folders) to the GNM layout, with ``rosbags``.

What visualnav-transformer's ``process_bags.py`` does, with a pure-Python reader: walk the image
and odometry messages in time order, keep the latest of each and emit a pair every 1/rate
seconds; yaw from the quaternion; centre-crop each frame to 4:3 and resize; cut the run at every
step that does not move forward; drop pieces shorter than ``min_frames``.

Each bag becomes trajectories ``<bag>_<k>``. A bag is converted into ``OUT/.tmp-<bag>-<pid>``
and its trajectories are renamed into place one by one, then ``OUT/.bags/<bag>.json`` records
what it produced; a rerun skips every bag with such a record, and a bag that fails leaves nothing
behind. ``dataset.yaml`` and the splits are rebuilt at the end from the records on disk.
"""
from __future__ import annotations

import io
import json
import math
import os
import pickle
import re
import shutil
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from n2n.ingest import gnm
from n2n.ingest.recordings import bag_records, by_bag, record_path
from n2n.ingest.writer import clean_stale, split_names
from n2n.errors import UserError, did_you_mean, nearest
from n2n.io import atomic_write, atomic_write_json, atomic_write_text

CONVERTER_VERSION = "1"
JPEG_QUALITY = 95
BACKWARDS_EPS = 1e-5      # m; visualnav-transformer's threshold: a step must move forward

# Topics of SCAND's two robots (from its bags); `scand` takes whichever a bag has.
PRESETS: dict[str, dict[str, list[str]]] = {
    "scand-spot": {"image": ["/image_raw/compressed"], "odom": ["/odom"]},
    "scand-jackal": {"image": ["/camera/rgb/image_raw/compressed"],
                     "odom": ["/jackal_velocity_controller/odom"]},
}
PRESETS["scand"] = {k: PRESETS["scand-spot"][k] + PRESETS["scand-jackal"][k] for k in ("image", "odom")}
# n2n's own MCAP recordings (n2n sim --record, n2n deploy ros --record; n2n.deploy.mcap_recording)
PRESETS["n2n"] = {"image": ["/camera/image/compressed"], "odom": ["/odom"]}

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
#: raw sensor_msgs/Image encodings decode_image reads, and their channels (n2n deploy ros reads the same)
RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
ODOM_TYPES = ("nav_msgs/msg/Odometry",)


class BagsFailed(UserError):
    """No bag converted: the CLI lists every failed bag (``failed``) above this one line."""

    def __init__(self, message: str, failed: list["BagResult"]):
        super().__init__(message)
        self.failed = failed


class BagProblem(Exception):
    """Why one bag cannot be converted; the bag is skipped and reported."""


@dataclass(frozen=True)
class Camera:
    """What the user knows about the source camera; turned into output intrinsics per bag."""

    intrinsics: tuple[float, float, float, float] | None = None   # fx, fy, cx, cy (source pixels)
    hfov_deg: float = 90.0          # used when intrinsics are not given
    height_m: float = 0.5
    pitch_rad: float = 0.0

    def output(self, src_w: int, src_h: int, size: tuple[int, int]) -> dict[str, Any]:
        """Intrinsics of the cropped, resized frame (``size`` = (H, W)), as CameraModel.to_dict."""
        x0, y0, cw, _ = crop_box(src_w, src_h)
        s = size[1] / cw
        if self.intrinsics is not None:
            fx, fy, cx, cy = self.intrinsics
            source = "given"
        else:
            fx = fy = (src_w / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
            cx, cy = src_w / 2.0, src_h / 2.0
            source = f"assumed from a {self.hfov_deg:g} deg horizontal field of view"
        return {"fx": fx * s, "fy": fy * s, "cx": (cx - x0) * s, "cy": (cy - y0) * s,
                "height_m": self.height_m, "pitch_rad": self.pitch_rad, "source": source}


@dataclass(frozen=True)
class ConvertOptions:
    image_topics: tuple[str, ...]
    odom_topics: tuple[str, ...]
    rate: float = 4.0
    image_size: tuple[int, int] = (120, 160)     # (H, W)
    min_frames: int = 11
    max_gap: float = 0.25        # s: an image pairs only with odometry at most this far in time
    camera: Camera = field(default_factory=Camera)
    preset: str | None = None

    def settings(self) -> dict[str, Any]:
        """What must match for a converted bag to be reused."""
        return json.loads(json.dumps({"converter_version": CONVERTER_VERSION, "image_topics": list(self.image_topics),
                "odom_topics": list(self.odom_topics), "rate": self.rate,
                "image_size": list(self.image_size), "min_frames": self.min_frames,
                "max_gap": self.max_gap, "camera": asdict(self.camera)}))   # as a record reads back


@dataclass(frozen=True)
class BagJob:
    path: str
    name: str
    out: str
    options: ConvertOptions


@dataclass(frozen=True)
class BagResult:
    name: str
    path: str
    trajectories: list[str]
    frames: int
    dropped_pieces: int = 0
    camera: dict[str, Any] | None = None
    error: str | None = None


@dataclass(frozen=True)
class ConvertSummary:
    out: Path
    bags: int
    converted: int
    skipped: int
    failed: list[BagResult]
    trajectories: int
    frames: int
    train: int
    test: int
    metric_waypoint_spacing: float
    seconds: float


def options_for(preset: str | None, image_topic: str | None, odom_topic: str | None,
                **kwargs: Any) -> ConvertOptions:
    """Topics from a preset or the two options (an option overrides the preset's topic)."""
    if preset is not None and preset not in PRESETS:
        raise UserError(f"unknown --preset '{preset}'; {did_you_mean(preset, PRESETS)}")
    topics = PRESETS.get(preset or "", {"image": [], "odom": []})
    images = [image_topic] if image_topic else topics["image"]
    odoms = [odom_topic] if odom_topic else topics["odom"]
    if not images or not odoms:
        raise UserError("say which topics to read: --preset scand|scand-spot|scand-jackal, or "
                        "--image-topic TOPIC and --odom-topic TOPIC")
    opts = ConvertOptions(image_topics=tuple(images), odom_topics=tuple(odoms), preset=preset, **kwargs)
    _validate(opts)
    return opts


def _validate(o: ConvertOptions) -> None:
    if not (o.rate > 0 and math.isfinite(o.rate)):
        raise UserError(f"--rate must be a positive number of Hz, got {o.rate}")
    if len(o.image_size) != 2 or not all(8 <= s <= 2048 for s in o.image_size):
        raise UserError(f"bad --image-size {list(o.image_size)}: give H W, each between 8 and 2048")
    if o.min_frames < 2:
        raise UserError(f"--min-frames must be at least 2, got {o.min_frames}")
    if not o.max_gap > 0:
        raise UserError(f"--max-gap must be positive seconds, got {o.max_gap}")
    c = o.camera
    if c.intrinsics is not None and (len(c.intrinsics) != 4 or min(c.intrinsics[:2]) <= 0):
        raise UserError(f"--intrinsics must be FX FY CX CY with positive focal lengths, got {c.intrinsics}")
    if not 1.0 <= c.hfov_deg < 179.0:
        raise UserError(f"--hfov must be in [1, 179) degrees, got {c.hfov_deg}")


# ------------------------------------------------------------------ finding bags
def find_bags(src: Path) -> list[Path]:
    """ROS1 ``.bag`` files and ROS2 bag folders (holding ``metadata.yaml``) at or under ``src``."""
    src = Path(os.path.expanduser(str(src)))
    if not src.exists():
        raise UserError(f"{src}: no such file or folder (give a .bag file, a ROS2 bag folder, or a "
                        f"folder of bags)")
    if src.is_file():
        if src.suffix == ".mcap":   # the storage file of a ROS 2 bag: the bag is its folder
            if (src.parent / "metadata.yaml").is_file():
                return [src.parent]
            raise UserError(f"{src}: an MCAP file without the metadata.yaml of its ROS 2 bag beside it; put it "
                            f"in a folder of its own and write one with `ros2 bag reindex FOLDER -s mcap`")
        if src.suffix != ".bag":
            raise UserError(f"{src}: not a ROS1 bag (expected a .bag file, a ROS 2 bag's .mcap file or a folder)")
        return [src]
    if (src / "metadata.yaml").is_file():
        return [src]
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(src):
        d = Path(dirpath)
        if "metadata.yaml" in filenames:
            found.append(d)
            dirnames[:] = []          # a ROS2 bag's storage files are not bags of their own
            continue
        dirnames[:] = sorted(n for n in dirnames if not n.startswith("."))
        found += [d / f for f in sorted(filenames) if f.endswith(".bag")]
    if not found:
        raise UserError(f"{src}: no bags found (looked for *.bag files and ROS2 folders with "
                        f"metadata.yaml, recursively)")
    return sorted(found)


def bag_names(paths: list[Path], root: Path) -> list[str]:
    """A trajectory-safe name per bag: its path under ``root`` without suffix, '/' -> '__'."""
    root = Path(root)
    names = []
    for p in paths:
        rel = p.relative_to(root) if root.is_dir() and p != root else Path(p.name)
        stem = str(rel.with_suffix("") if rel.suffix == ".bag" else rel)
        names.append(re.sub(r"[^A-Za-z0-9_.-]+", "_", stem.replace(os.sep, "__")).strip("._") or "bag")
    return names


# ------------------------------------------------------------------ reading one bag
def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def crop_box(w: int, h: int) -> tuple[int, int, int, int]:
    """(x0, y0, width, height) of the centred 4:3 crop of a w x h frame."""
    if w * 3 > h * 4:            # too wide: crop the sides
        cw, ch = int(round(h * 4 / 3)), h
    else:
        cw, ch = w, int(round(w * 3 / 4))
    return (w - cw) // 2, (h - ch) // 2, cw, ch


def decode_image(msg: Any, msgtype: str) -> np.ndarray:
    """An RGB uint8 (H, W, 3) frame from a CompressedImage or a raw Image message."""
    from PIL import Image
    if msgtype.endswith("CompressedImage"):
        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB"))
        except (OSError, ValueError, Image.DecompressionBombError) as exc:
            raise BagProblem(f"an image does not decode ({type(exc).__name__}: {exc})") from None
    enc = str(msg.encoding).lower()
    channels = RAW_ENCODINGS
    if enc not in channels:
        raise BagProblem(f"raw image encoding '{msg.encoding}' is not supported "
                         f"(valid: {', '.join(channels)})")
    h, w, c, step = int(msg.height), int(msg.width), channels[enc], int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if h <= 0 or w <= 0 or step < w * c or len(data) < h * step:
        raise BagProblem(f"a raw image does not decode ({w}x{h} {enc}, step {step}, {len(data)} bytes)")
    arr = data[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)
    if c == 1:
        arr = np.repeat(arr, 3, axis=2)
    elif enc.startswith("bgr"):
        arr = arr[:, :, 2::-1]
    return np.ascontiguousarray(arr[:, :, :3])


def crop_resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image
    h, w = frame.shape[:2]
    x0, y0, cw, ch = crop_box(w, h)
    im = Image.fromarray(frame[y0:y0 + ch, x0:x0 + cw])
    return np.asarray(im.resize((size[1], size[0]), Image.BILINEAR))


def _pick_topic(wanted: Iterable[str], topics: dict[str, str], types: tuple[str, ...], what: str) -> str:
    wanted = list(wanted)
    for t in wanted:
        if t in topics:
            if topics[t] not in types:
                raise BagProblem(f"{what} topic {t} has type {topics[t]}, expected {' or '.join(types)}")
            return t
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
    hint = nearest(wanted[0], topics)
    near = f"; nearest: {hint}" if hint else ""
    raise BagProblem(f"no {what} topic {' or '.join(wanted)}{near}; the bag has: {listing}")


@dataclass
class _Pairs:
    times: list[float] = field(default_factory=list)
    positions: list[tuple[float, float]] = field(default_factory=list)
    yaws: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    source_size: tuple[int, int] | None = None     # (W, H) of the first frame


def sample_bag(path: Path, opts: ConvertOptions) -> _Pairs:
    """Image/odometry pairs at ``opts.rate``, decoded and cropped, in time order."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    pairs = _Pairs()
    period_ns = int(round(1e9 / opts.rate))
    gap_ns = int(round(opts.max_gap * 1e9))
    with AnyReader([path], default_typestore=store) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        img_t = _pick_topic(opts.image_topics, topics, IMAGE_TYPES, "image")
        odom_t = _pick_topic(opts.odom_topics, topics, ODOM_TYPES, "odometry")
        conns = [c for c in reader.connections if c.topic in (img_t, odom_t)]
        image = odom = None        # latest (t_ns, raw, msgtype) / (t_ns, x, y, yaw)
        last = None
        seen: dict[str, list[int]] = {img_t: [], odom_t: []}     # first and last stamp per topic
        for conn, t_ns, raw in reader.messages(connections=conns):
            if conn.topic == odom_t:
                msg = reader.deserialize(raw, conn.msgtype)
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                odom = (t_ns, float(p.x), float(p.y), yaw_from_quaternion(q.x, q.y, q.z, q.w))
            else:
                image = (t_ns, raw, conn.msgtype)     # decoded only when it is emitted
            seen[conn.topic][1 if seen[conn.topic] else 0:] = [t_ns]
            if image is None or odom is None or (last is not None and t_ns - last < period_ns):
                continue
            if abs(image[0] - odom[0]) > gap_ns:
                continue
            frame = decode_image(reader.deserialize(image[1], image[2]), image[2])
            if pairs.source_size is None:
                pairs.source_size = (frame.shape[1], frame.shape[0])
            pairs.frames.append(crop_resize(frame, opts.image_size))
            pairs.times.append(t_ns / 1e9)
            pairs.positions.append((odom[1], odom[2]))
            pairs.yaws.append(odom[3])
            last = t_ns
    if not pairs.frames:
        def span(ts: list[int]) -> str:
            return f"{ts[0] / 1e9:.2f}..{ts[-1] / 1e9:.2f} s" if ts else "no messages"
        raise BagProblem(f"no image with odometry within {opts.max_gap:g} s (images {img_t}: "
                         f"{span(seen[img_t])}, odometry {odom_t}: {span(seen[odom_t])})")
    if not np.isfinite(np.array(pairs.positions)).all() or not np.isfinite(pairs.yaws).all():
        raise BagProblem("odometry holds NaN or inf poses")
    return pairs


def forward_pieces(position: np.ndarray, yaw: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the runs whose every step moves forward (visualnav's rule:
    step i is backwards when (p_i - p_{i-1}) . heading(yaw_{i-1}) < 1e-5 m; standing still counts)."""
    d = np.diff(position, axis=0)
    fwd = d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1]) >= BACKWARDS_EPS
    pieces, start = [], None
    for i, ok in enumerate(fwd):          # step i joins frames i and i + 1
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            pieces.append((start, i + 1))
            start = None
    if start is not None:
        pieces.append((start, len(position)))
    return pieces


# ------------------------------------------------------------------ writing one bag
def _jpeg(frame: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def convert_bag(job: BagJob) -> BagResult:
    """Convert one bag; a problem with it comes back as ``BagResult.error`` (never raised)."""
    out = Path(job.out)
    tmp = out / f".tmp-{job.name}-{os.getpid()}"
    try:
        pairs = sample_bag(Path(job.path), job.options)
        pos, yaw = np.array(pairs.positions, np.float64), np.array(pairs.yaws, np.float64)
        pieces = forward_pieces(pos, yaw)
        kept = [(a, b) for a, b in pieces if b - a >= job.options.min_frames]
        if not kept:
            longest = max((b - a for a, b in pieces), default=0)
            raise BagProblem(f"no forward piece of at least {job.options.min_frames} frames "
                             f"({len(pos)} samples, {len(pieces)} forward piece(s), longest {longest})")
        if tmp.exists():
            shutil.rmtree(tmp)
        names = []
        for k, (a, b) in enumerate(kept):
            traj = f"{job.name}_{k}"
            d = tmp / traj
            d.mkdir(parents=True)
            for i in range(a, b):
                (d / f"{i - a}.jpg").write_bytes(_jpeg(pairs.frames[i]))
            # plain numpy arrays in a dict, protocol 4: what visualnav-transformer writes and reads
            data = {"position": pos[a:b].copy(), "yaw": yaw[a:b].copy()}
            (d / gnm.TRAJ_DATA).write_bytes(pickle.dumps(data, protocol=4))
            names.append(traj)
        for traj in names:
            final = out / traj
            if final.exists():                 # left by an earlier, interrupted conversion
                shutil.rmtree(final)
            os.rename(tmp / traj, final)
        shutil.rmtree(tmp, ignore_errors=True)
        assert pairs.source_size is not None
        cam = job.options.camera.output(*pairs.source_size, job.options.image_size)
        result = BagResult(job.name, job.path, names, sum(b - a for a, b in kept),
                           len(pieces) - len(kept), cam)
        atomic_write_json(record_path(out, job.name),
                          {**asdict(result), "settings": job.options.settings(),
                           "source_size": list(pairs.source_size)})
        return result
    except BagProblem as exc:
        error = str(exc)
    except (OSError, EOFError, ValueError, KeyError, IndexError, AssertionError, struct.error) as exc:
        error = _reader_error(exc)
    except Exception as exc:  # rosbags' reader errors share no base class
        if not type(exc).__module__.startswith("rosbags"):
            raise
        error = _reader_error(exc)
    shutil.rmtree(tmp, ignore_errors=True)
    return BagResult(job.name, job.path, [], 0, error=error)


def _reader_error(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return f"unreadable bag, truncated or corrupt ({type(exc).__name__}: {text})"


# ------------------------------------------------------------------ the whole folder
def _done(out: Path, job: BagJob) -> bool:
    """True when the bag was converted before with the same settings and its trajectories exist."""
    path = record_path(out, job.name)
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
    except ValueError:
        return False
    if rec.get("settings") != job.options.settings():
        diff = ", ".join(f"{k}={rec.get('settings', {}).get(k)!r} (now {v!r})"
                         for k, v in job.options.settings().items() if rec.get("settings", {}).get(k) != v)
        raise UserError(f"{path}: bag {job.name} was converted with different settings: {diff}; "
                        f"use a fresh --out folder or delete {out}")
    return all((out / t / gnm.TRAJ_DATA).is_file() for t in rec.get("trajectories", []))


def convert_bags(src: Path, out: Path, opts: ConvertOptions, *, workers: int = 1, limit: int | None = None,
                 strict: bool = False, test_fraction: float = 0.2, progress: bool = True) -> ConvertSummary:
    """Convert every bag at or under ``src`` into the GNM folder ``out`` (resumable)."""
    t0 = time.perf_counter()
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    if limit is not None and limit < 1:
        raise UserError(f"--limit must be at least 1, got {limit}")
    if not 0.0 <= test_fraction < 1.0:
        raise UserError(f"--test-fraction must be in [0, 1), got {test_fraction}")
    src, out = Path(os.path.expanduser(str(src))), Path(os.path.expanduser(str(out)))
    paths = find_bags(src)[:limit]
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    clean_stale(out)
    names = bag_names(paths, src)
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise UserError(f"bags {sorted(dupes)[0]!r} would share one name; rename one of them")
    jobs = [BagJob(str(p), n, str(out), opts) for p, n in zip(paths, names)]
    todo = [j for j in jobs if not _done(out, j)]
    failed: list[BagResult] = []
    from n2n.parallel import run_jobs
    results = run_jobs(convert_bag, todo, workers, progress, "bags")
    try:
        for r in results:
            if r.error is not None:
                failed.append(r)
                if strict:
                    break
    finally:
        results.close()
    totals = write_top_level(out, opts, test_fraction)
    summary = ConvertSummary(out, len(jobs), len(todo) - len(failed), len(jobs) - len(todo), failed,
                             totals["trajectories"], totals["frames"], totals["train"], totals["test"],
                             totals["spacing"], time.perf_counter() - t0)
    if failed and not summary.trajectories:
        r = failed[0]
        raise BagsFailed(f"no bag could be converted ({len(failed)} tried, each listed above; first, "
                         f"{r.path}: {r.error})", failed)
    if strict and failed:
        r = failed[0]
        raise UserError(f"{r.path}: {r.error} (--strict; {summary.converted} bag(s) converted before "
                        f"are kept in {out})")
    return summary


def _records(out: Path) -> Iterator[dict[str, Any]]:
    """The bag records whose trajectories are all in place (a damaged one is converted again)."""
    for _, rec in bag_records(out):
        if rec is not None and all((out / t / gnm.TRAJ_DATA).is_file() for t in rec["trajectories"]):
            yield rec


def write_top_level(out: Path, opts: ConvertOptions, test_fraction: float) -> dict[str, Any]:
    """Splits (by bag) and dataset.yaml from every bag converted into ``out`` so far."""
    import yaml

    from n2n.ingest.safe_pickle import load_traj_data
    recs = list(_records(out))
    if not recs:  # nothing converted: no splits and no dataset.yaml, so the folder is no dataset
        return {"trajectories": 0, "frames": 0, "spacing": 0.0, "train": 0, "test": 0}
    bags = by_bag(recs)
    train_bags, test_bags = split_names({"bags": sorted(bags)}, test_fraction)
    splits = {"train": [t for b in train_bags for t in bags[b]],
              "test": [t for b in test_bags for t in bags[b]]}
    steps, frames = [], 0
    for trajs in bags.values():
        for t in trajs:
            pos = load_traj_data(out / t / gnm.TRAJ_DATA)["position"]
            frames += len(pos)
            steps.append(np.linalg.norm(np.diff(pos, axis=0), axis=1))
    spacing = float(np.concatenate(steps).mean()) if steps else 0.0
    for split, ns in splits.items():
        path = out / gnm.SPLITS_DIR / split / gnm.SPLIT_FILE
        if ns:
            atomic_write_text(path, "".join(f"{n}\n" for n in ns))
        elif path.exists():       # an empty split is an error to `n2n data check`; one bag has no test
            path.unlink()
    cams = [r["camera"] for r in recs if r.get("camera")]
    meta: dict[str, Any] = {
        "fps": opts.rate, "metric_waypoint_spacing": round(spacing, 6),
        "source": "rosbags", "converter_version": CONVERTER_VERSION, "preset": opts.preset,
        "image_topics": list(opts.image_topics), "odom_topics": list(opts.odom_topics),
        "image_size": list(opts.image_size), "num_bags": len(recs),
        "num_trajectories": sum(len(v) for v in bags.values()), "num_frames": frames,
        "test_fraction": test_fraction, "splits_by": "bag"}
    if cams:
        # bags of one robot share a camera; with several, the first is the dataset's
        meta["camera"] = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in cams[0].items()}
    atomic_write(out / gnm.META, lambda fh: fh.write(yaml.safe_dump(meta, sort_keys=False)), mode="w")
    return {"trajectories": meta["num_trajectories"], "frames": frames, "spacing": spacing,
            "train": len(splits["train"]), "test": len(splits["test"])}
