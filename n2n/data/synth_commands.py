"""`n2n data synth` and `n2n data show` (added to the `n2n data` sub-parser group)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from n2n.errors import UserError, did_you_mean
from n2n.progress import add_progress_flag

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
    add_progress_flag(p)
    p.set_defaults(func=run_synth)

    s = data_subparsers.add_parser(
        "show", help="draw a frame with the next 2.5 s of waypoints, its narration beside it")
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


def show_frame(data_dir: Path, traj: str, frame: int, out: Path, *, scale: int | None = None) -> str:
    """Draw frame `frame` of `traj`, upscaled, with the next 2.5 s of waypoints projected onto
    it and, beside it, its narration; save the image at `out` and return the narration (empty
    string if none)."""
    import numpy as np
    from PIL import Image

    from n2n.data import gnm
    from n2n.data.safe_pickle import load_traj_data
    from n2n.io import atomic_write
    from n2n.data.overlay import dataset_camera, draw_overlay, future_waypoints, horizon_frames, scale_for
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
    k = scale if scale is not None else scale_for(w0, 480)
    if k < 1:
        raise UserError(f"--scale must be a positive integer, got {k}")
    cam = dataset_camera(data_dir, traj_dir, (h0, w0))
    local = future_waypoints(pos, yaw, frame, horizon_frames(gnm.read_meta(data_dir).get("fps")))
    big = draw_overlay(img, local, cam, k, label=f"{traj}  frame {frame}/{n - 1}")
    text = _narration(data_dir, traj_dir, traj, frame)
    if text:
        big = _beside(big, text)
    try:
        atomic_write(out, lambda fh: big.save(fh, format=(out.suffix.lstrip(".") or "png").upper().replace("JPG", "JPEG")))
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"--out {out}: cannot write the image ({exc})") from None
    return text


def _beside(img, text: str):
    """``img`` with a panel on its right holding ``text``, wrapped to the panel's width."""
    import textwrap

    from PIL import Image, ImageDraw
    w, h = img.size
    panel_w = max(320, w // 2)
    lines = [ln for para in text.splitlines() for ln in (textwrap.wrap(para, width=panel_w // 7) or [""])]
    line_h = 14
    canvas = Image.new("RGB", (w + panel_w, max(h, 8 + line_h * len(lines))), (24, 24, 28))
    canvas.paste(img, (0, 0))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
        draw.text((w + 8, 4 + i * line_h), line, fill=(235, 235, 235))
    return canvas


def _narration(data_dir: Path, traj_dir: Path, traj: str, frame: int) -> str:
    for path in (data_dir / "narrations.jsonl", traj_dir / "narrations.jsonl"):  # as the reader does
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
