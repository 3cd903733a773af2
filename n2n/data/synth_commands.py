"""`n2n data synth` and `n2n data show` (added to the `n2n data` sub-parser group)."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from n2n.data.safe_pickle import load_traj_data
from n2n.io import atomic_write
from n2n.errors import UserError, did_you_mean

FUTURE_FRAMES = 5   # 2.5 s at 2 Hz, the overlay the paper prompts its VLM with


def add_commands(data_subparsers: Any) -> None:
    """Add `synth` and `show` to the `n2n data` sub-parser group."""
    p = data_subparsers.add_parser(
        "synth", help="generate the embedded procedural social-navigation dataset",
        description="Simulate the five social scenarios with a socially aware expert and write "
                    "a GNM-format dataset with per-frame narrations.")
    p.add_argument("--out", type=Path, required=True, help="output directory (resumable)")
    p.add_argument("--episodes-per-scenario", type=int, default=8, metavar="N")
    p.add_argument("--seed", type=int, default=0, metavar="S")
    p.add_argument("--image-size", type=int, nargs=2, default=[72, 96], metavar=("H", "W"))
    p.add_argument("--workers", type=int, default=1, metavar="K")
    p.add_argument("--noise", type=float, default=0.0, metavar="P",
                   help="narration error rate (left/right swaps, distances, dropped sentences)")
    p.add_argument("--test-fraction", type=float, default=0.25, metavar="F")
    p.add_argument("--max-seconds", type=float, default=None, metavar="T",
                   help="cap each episode at T simulated seconds (quick tests)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_synth)

    s = data_subparsers.add_parser(
        "show", help="draw a frame with the next 2.5 s of waypoints and print its narration")
    s.add_argument("dir", type=Path, help="dataset directory")
    s.add_argument("--traj", required=True, help="trajectory name, e.g. crowd_0000")
    s.add_argument("--frame", type=int, required=True, metavar="K")
    s.add_argument("--out", type=Path, required=True, help="PNG to write")
    s.add_argument("--scale", type=int, default=None, help="upscaling factor (default: ~480 px wide)")
    s.set_defaults(func=run_show)


def run_synth(args: argparse.Namespace) -> int:
    from n2n.data.synth import synthesize
    s = synthesize(args.out, episodes_per_scenario=args.episodes_per_scenario, seed=args.seed,
                   image_size=tuple(args.image_size), workers=args.workers, noise=args.noise,
                   test_fraction=args.test_fraction, progress=not args.no_progress,
                   max_seconds=args.max_seconds)
    print(f"{s.out}: {s.trajectories} trajectories ({s.generated} generated, {s.skipped} already "
          f"complete), {s.frames} frames, train {s.train} / test {s.test}, "
          f"metric_waypoint_spacing {s.metric_waypoint_spacing:.3f} m, {s.seconds:.1f} s")
    return 0


def run_show(args: argparse.Namespace) -> int:
    text = show_frame(args.dir, args.traj, args.frame, args.out, scale=args.scale)
    print(f"wrote {args.out}")
    print(text)
    return 0


def _camera(data_dir: Path, traj_dir: Path, image_size: tuple[int, int]) -> Any:
    import yaml

    from n2n.data.sim import CameraModel
    meta_path = data_dir / "dataset.yaml"
    if meta_path.is_file():
        meta = yaml.safe_load(meta_path.read_text()) or {}
        if "camera" in meta:
            return CameraModel.from_dict(meta["camera"], image_size)
    scene_path = traj_dir / "scene.json"
    if scene_path.is_file():
        scene = json.loads(scene_path.read_text())
        if "camera" in scene:
            return CameraModel.from_dict(scene["camera"], image_size)
    return CameraModel.default(image_size)


def show_frame(data_dir: Path, traj: str, frame: int, out: Path, *, scale: int | None = None) -> str:
    """Draw frame `frame` of `traj`, upscaled, with the next 2.5 s of waypoints projected onto
    it; save a PNG at `out` and return the frame's narration (empty string if none)."""
    import numpy as np
    from PIL import Image, ImageDraw

    from n2n.data.sim.geometry import to_robot_frame
    data_dir, out = Path(data_dir), Path(out)
    if not data_dir.is_dir():
        raise UserError(f"dataset directory {data_dir} does not exist")
    traj_dir = data_dir / traj
    if not (traj_dir / "traj_data.pkl").is_file():
        names = sorted(p.name for p in data_dir.iterdir() if (p / "traj_data.pkl").is_file())
        raise UserError(f"no trajectory {traj!r} in {data_dir}; {did_you_mean(traj, names)}"
                        if len(names) <= 20 else
                        f"no trajectory {traj!r} in {data_dir} ({len(names)} trajectories, e.g. "
                        f"{', '.join(names[:3])})")
    data = load_traj_data(traj_dir / "traj_data.pkl")  # restricted unpickler: a dataset is untrusted
    pos = np.asarray(data["position"], float)
    yaw = np.asarray(data["yaw"], float)
    n = len(pos)
    if not 0 <= frame < n:
        raise UserError(f"frame {frame} out of range for {traj}: it has {n} frames (0..{n - 1})")
    img_path = traj_dir / f"{frame}.jpg"
    if not img_path.is_file():
        raise UserError(f"missing image {img_path}")
    try:
        img = Image.open(img_path).convert("RGB")
    except OSError as exc:
        raise UserError(f"{img_path}: unreadable image ({exc}); run `n2n data check {data_dir}`") from None
    w0, h0 = img.size
    k = scale if scale is not None else max(1, math.ceil(480 / w0))
    if k < 1:
        raise UserError(f"--scale must be a positive integer, got {k}")
    cam = _camera(data_dir, traj_dir, (h0, w0))
    pose = np.array([pos[frame, 0], pos[frame, 1], yaw[frame]])
    future = pos[frame + 1: frame + 1 + FUTURE_FRAMES]
    big = img.resize((w0 * k, h0 * k), Image.NEAREST)
    draw = ImageDraw.Draw(big)
    if len(future):
        local = to_robot_frame(future, pose)
        # start the path a little ahead of the robot (its own footprint is below the image)
        path = np.concatenate([[[0.35, 0.0]], local])
        uv, ok = cam.project(path)
        ok &= (path[:, 0] > 0.05)
        pts = [(float(u * k), float(v * k)) for (u, v), good in zip(uv, ok) if good]
        if len(pts) >= 2:
            draw.line(pts, fill=(255, 40, 40), width=max(2, k // 2))
        r = max(3, k)
        for j, ((u, v), good) in enumerate(zip(uv[1:], ok[1:])):
            if good:
                c = (255, int(220 * j / max(len(local) - 1, 1)), 40)
                draw.ellipse([u * k - r, v * k - r, u * k + r, v * k + r], fill=c, outline=(0, 0, 0))
    draw.text((4, 4), f"{traj}  frame {frame}/{n - 1}", fill=(255, 255, 255))
    try:
        atomic_write(out, lambda fh: big.save(fh, format=(out.suffix.lstrip(".") or "png").upper().replace("JPG", "JPEG")))
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"--out {out}: cannot write the image ({exc})") from None
    return _narration(data_dir, traj_dir, traj, frame)


def _narration(data_dir: Path, traj_dir: Path, traj: str, frame: int) -> str:
    for path in (traj_dir / "narrations.jsonl", data_dir / "narrations.jsonl"):
        if not path.is_file():
            continue
        with open(path) as f:
            for line in f:
                if not line.strip():
                    continue
                rec = json.loads(line)
                if rec.get("traj") == traj and int(rec.get("frame", -1)) == frame:
                    return str(rec.get("text", ""))
    return ""
