"""Procedural social-navigation dataset in the GNM layout (plus n2n extras).

Every trajectory is one simulated episode driven by the expert, recorded at 2 Hz, with a
template narration per frame. Trajectories are written into `DIR/.tmp-<traj>-<pid>` and renamed
into place when complete, so a killed run never leaves a half-written trajectory that looks
complete; a rerun skips the finished ones. Top-level files are rebuilt at the end from what is
on disk (temp file + os.replace). Output bytes depend only on the seed, not on `workers`.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from n2n.ingest.safe_pickle import load_traj_data
from n2n.ingest.writer import clean_stale, split_names
from n2n.errors import UserError
from n2n.io import atomic_write_bytes
from n2n.sim.defaults import EPISODES_PER_SCENARIO, IMAGE_SIZE
from n2n.sim.world import SCENARIOS

if TYPE_CHECKING:
    from n2n.sim.recording import EpisodeRecord

GENERATOR_VERSION = "1.2"   # 1.2: narrations fit CLIP's 77 tokens
MIN_FRAMES = 11
JPEG_QUALITY = 95
_SCENARIO_ORDER = SCENARIOS  # a scenario's index seeds its episodes: the order is part of the data


@dataclass(frozen=True)
class SynthSummary:
    out: Path
    trajectories: int
    generated: int
    skipped: int
    frames: int
    seconds: float
    metric_waypoint_spacing: float
    train: int
    test: int


@dataclass(frozen=True)
class _Job:
    out: str
    scenario: str
    index: int
    dataset_seed: int
    image_size: tuple[int, int]
    noise: float
    max_seconds: float | None

    @property
    def name(self) -> str:
        return traj_name(self.scenario, self.index)

    @property
    def generation(self) -> dict[str, Any]:
        """What must match for an existing trajectory to be reused."""
        return {"generator_version": GENERATOR_VERSION, "dataset_seed": self.dataset_seed,
                "index": self.index, "image_size": list(self.image_size), "noise": self.noise,
                "max_seconds": self.max_seconds}


def traj_name(scenario: str, index: int) -> str:
    return f"{scenario}_{index:04d}"


TRAIN_SEED_MIN = 2**24   # generated episodes use seeds >= this; smaller ones are never in a dataset


def episode_seed(seed: int, scenario: str, index: int) -> int:
    """A stable per-episode simulator seed from (dataset seed, scenario, index), always
    >= TRAIN_SEED_MIN so that evaluation can use small seeds no dataset contains."""
    ss = np.random.SeedSequence([int(seed), _SCENARIO_ORDER.index(scenario), int(index)])
    h = int(ss.generate_state(1, np.uint32)[0])
    return TRAIN_SEED_MIN + h % (2**32 - TRAIN_SEED_MIN)


# ------------------------------------------------------------------ writing
def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """np.savez, but byte-reproducible (fixed zip timestamps)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, arr in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            a = io.BytesIO()
            np.lib.format.write_array(a, np.asarray(arr), allow_pickle=False)
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def _jpeg_bytes(frame: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=JPEG_QUALITY, subsampling=0)
    return buf.getvalue()


def _is_complete(traj_dir: Path) -> bool:
    scene = traj_dir / "scene.json"
    if not scene.is_file():
        return False
    try:
        n = int(json.loads(scene.read_text())["num_frames"])
    except (ValueError, KeyError, json.JSONDecodeError):
        return False
    return all((traj_dir / f).is_file() for f in ("traj_data.pkl", "pedestrians.npz",
                                                   "narrations.jsonl", f"{n - 1}.jpg"))


def _generate(job: _Job) -> tuple[str, int]:
    """Simulate, render, narrate and write one trajectory. Returns (name, frames)."""
    from n2n.sim.template_narration import narrate
    from n2n.sim.camera import CameraModel
    from n2n.sim.scenarios import make_episode
    from n2n.sim.world import ROBOT_RADIUS
    from n2n.sim.recording import record_episode

    out = Path(job.out)
    final = out / job.name
    tmp = out / f".tmp-{job.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    cam = CameraModel.default(job.image_size)
    seed = episode_seed(job.dataset_seed, job.scenario, job.index)
    rec, frames = record_episode(make_episode(job.scenario, seed), cam, max_time=job.max_seconds,
                                 min_frames=MIN_FRAMES)
    for k, frame in enumerate(frames):
        (tmp / f"{k}.jpg").write_bytes(_jpeg_bytes(frame))
    traj = {"position": rec.position.astype(np.float64), "yaw": rec.yaw.astype(np.float64)}
    (tmp / "traj_data.pkl").write_bytes(pickle.dumps(traj, protocol=4))
    (tmp / "pedestrians.npz").write_bytes(_npz_bytes({
        "positions": rec.ped_pos.astype(np.float64), "velocities": rec.ped_vel.astype(np.float64),
        "radius": rec.radius.astype(np.float64), "height": rec.height.astype(np.float64),
        "intention": np.array(rec.intention, dtype="<U16"), "group": rec.group.astype(np.int64)}))
    scene = {
        "scenario": rec.scenario, "seed": rec.seed, "num_frames": rec.num_frames, "fps": rec.fps,
        "walls": rec.walls.tolist(), "goal": rec.goal.tolist(), "route": rec.route.tolist(),
        "bottlenecks": rec.bottlenecks, "place": rec.place, "corridor_width": rec.corridor_width,
        "robot_radius": ROBOT_RADIUS, "image_size": list(job.image_size), "camera": cam.to_dict(),
        "generation": job.generation,
        "expert": {"reached_goal": rec.reached_goal, "min_clearance_m": rec.min_clearance,
                   "forced_yields": rec.forced_yields, "duration_s": rec.duration,
                   "v": rec.v.tolist(), "w": rec.w.tolist(), "mode": rec.mode,
                   "leader": rec.leader.tolist()},
    }
    (tmp / "scene.json").write_text(json.dumps(scene, indent=1))
    lines = []
    for t in range(rec.num_frames):
        n = narrate(rec, t, noise=job.noise)
        lines.append(json.dumps({"traj": job.name, "frame": t, **n}))
    (tmp / "narrations.jsonl").write_text("\n".join(lines) + "\n")
    if final.exists():          # another run finished it meanwhile
        shutil.rmtree(tmp)
    else:
        os.rename(tmp, final)
    return job.name, rec.num_frames


# ------------------------------------------------------------------- reading
def load_record(traj_dir: Path) -> EpisodeRecord:
    """Rebuild the EpisodeRecord of a generated trajectory (e.g. to narrate it again)."""
    from n2n.sim.recording import EpisodeRecord
    traj_dir = Path(traj_dir)
    scene = json.loads((traj_dir / "scene.json").read_text())
    traj = load_traj_data(traj_dir / "traj_data.pkl")  # restricted unpickler: never plain pickle.load
    peds = np.load(traj_dir / "pedestrians.npz", allow_pickle=False)
    ex = scene["expert"]
    return EpisodeRecord(
        scenario=scene["scenario"], seed=int(scene["seed"]), place=scene["place"],
        corridor_width=scene["corridor_width"], walls=np.array(scene["walls"], float).reshape(-1, 4),
        goal=np.array(scene["goal"], float), route=np.array(scene["route"], float),
        bottlenecks=scene["bottlenecks"], position=np.asarray(traj["position"], float),
        yaw=np.asarray(traj["yaw"], float), v=np.array(ex["v"], float), w=np.array(ex["w"], float),
        ped_pos=peds["positions"], ped_vel=peds["velocities"], radius=peds["radius"],
        height=peds["height"], intention=[str(s) for s in peds["intention"]],
        group=peds["group"].astype(int), mode=list(ex["mode"]), leader=np.array(ex["leader"], int),
        reached_goal=bool(ex["reached_goal"]), min_clearance=float(ex["min_clearance_m"]),
        forced_yields=int(ex["forced_yields"]), duration=float(ex["duration_s"]),
        fps=float(scene["fps"]))


def _check_existing(final: Path, job: _Job) -> None:
    gen = json.loads((final / "scene.json").read_text()).get("generation", {})
    if gen != job.generation:
        diff = ", ".join(f"{k}={gen.get(k)!r} (now {v!r})" for k, v in job.generation.items()
                         if gen.get(k) != v)
        raise UserError(f"{final} was generated with different settings: {diff}; "
                        f"use a fresh --out directory or delete it")


def _validate(episodes_per_scenario: int, image_size: Iterable[int], workers: int, noise: float,
              test_fraction: float, seed: int = 0) -> tuple[int, int]:
    size = tuple(int(x) for x in image_size)
    if len(size) != 2 or not all(8 <= s <= 2048 for s in size):
        raise UserError(f"bad image size {list(image_size)}: give H W, each between 8 and 2048")
    if seed < 0:
        raise UserError(f"--seed must be a non-negative integer, got {seed}")
    if episodes_per_scenario < 1:
        raise UserError(f"--episodes-per-scenario must be at least 1, got {episodes_per_scenario}")
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    if not 0.0 <= noise <= 1.0:
        raise UserError(f"--noise is a probability in [0, 1], got {noise}")
    if not 0.0 <= test_fraction < 1.0:
        raise UserError(f"test fraction must be in [0, 1), got {test_fraction}")
    return size[0], size[1]


def synthesize(out: Path, episodes_per_scenario: int = EPISODES_PER_SCENARIO, seed: int = 0,
               image_size: tuple[int, int] = IMAGE_SIZE, workers: int = 1, noise: float = 0.0,
               test_fraction: float = 0.25, progress: bool = True, *,
               max_seconds: float | None = None,
               scenarios: Iterable[str] = _SCENARIO_ORDER) -> SynthSummary:
    """Generate (or complete) the dataset in `out`. `max_seconds` caps each episode (tests);
    every trajectory still has at least MIN_FRAMES frames."""
    t0 = time.perf_counter()
    size = _validate(episodes_per_scenario, image_size, workers, noise, test_fraction, seed)
    scenarios = list(scenarios)
    bad = [s for s in scenarios if s not in _SCENARIO_ORDER]
    if bad:
        raise UserError(f"unknown scenario {bad[0]!r}; valid: {', '.join(_SCENARIO_ORDER)}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    clean_stale(out)
    jobs = [_Job(str(out), sc, i, int(seed), size, float(noise),
                 None if max_seconds is None else float(max_seconds))
            for sc in scenarios for i in range(episodes_per_scenario)]
    todo = []
    for job in jobs:
        final = out / job.name
        if final.exists() and _is_complete(final):
            _check_existing(final, job)
        else:
            if final.exists():       # not ours or damaged: regenerate
                shutil.rmtree(final)
            todo.append(job)
    _run_jobs(todo, workers, progress)
    summary = _write_top_level(out, jobs, int(seed), size, noise, episodes_per_scenario,
                               test_fraction, scenarios)
    return SynthSummary(out=out, trajectories=len(jobs), generated=len(todo),
                        skipped=len(jobs) - len(todo), frames=summary["frames"],
                        seconds=time.perf_counter() - t0,
                        metric_waypoint_spacing=summary["spacing"], train=summary["train"],
                        test=summary["test"])


def _run_jobs(todo: list[_Job], workers: int, progress: bool) -> None:
    from n2n.parallel import run_jobs
    for _ in run_jobs(_generate, todo, workers, progress, "synth"):
        pass


def _write_top_level(out: Path, jobs: list[_Job], seed: int, size: tuple[int, int], noise: float,
                     episodes: int, test_fraction: float, scenarios: list[str]) -> dict[str, Any]:
    import yaml

    from n2n.sim.camera import CameraModel
    names: dict[str, list[str]] = {sc: [] for sc in scenarios}
    steps, frames, lines = [], 0, []
    for job in jobs:
        d = out / job.name
        names[job.scenario].append(job.name)
        pos = np.asarray(load_traj_data(d / "traj_data.pkl")["position"])
        frames += len(pos)
        steps.append(np.linalg.norm(np.diff(pos, axis=0), axis=1))
        lines.append((d / "narrations.jsonl").read_text())
    spacing = float(np.concatenate(steps).mean()) if steps else 0.0
    train, test = split_names(names, test_fraction)
    for split, ns in (("train", train), ("test", test)):
        d = out / "data_splits" / split
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(d / "traj_names.txt", "".join(f"{n}\n" for n in ns).encode())
    atomic_write_bytes(out / "narrations.jsonl", "".join(lines).encode())
    atomic_write_bytes(out / "scenarios.json",
                  json.dumps({j.name: j.scenario for j in jobs}, indent=1).encode())
    cam = CameraModel.default(size)
    meta = {"fps": 2, "metric_waypoint_spacing": round(spacing, 6),
            "generator_version": GENERATOR_VERSION, "seed": seed, "image_size": list(size),
            "camera": cam.to_dict(), "scenarios": scenarios, "episodes_per_scenario": episodes,
            "noise": noise, "test_fraction": test_fraction, "num_trajectories": len(jobs),
            "num_frames": frames}
    atomic_write_bytes(out / "dataset.yaml", yaml.safe_dump(meta, sort_keys=False).encode())
    return {"frames": frames, "spacing": spacing, "train": len(train), "test": len(test)}


def summary_dict(s: SynthSummary) -> dict[str, Any]:
    d = asdict(s)
    d["out"] = str(s.out)
    return d
