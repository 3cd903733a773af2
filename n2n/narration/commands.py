"""`n2n data show` and `n2n data narrate` (added to the `n2n data` sub-parser group)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from n2n.errors import UserError, did_you_mean
from n2n.progress import add_progress_flag

def add_commands(data_subparsers: Any) -> None:
    """Add `show` and `narrate` to the `n2n data` sub-parser group."""
    s = data_subparsers.add_parser(
        "show", help="draw a frame with the next 2.5 s of waypoints, its narration beside it")
    s.add_argument("dir", type=Path, help="dataset directory")
    s.add_argument("--traj", required=True, help="trajectory name, e.g. crowd_0000")
    s.add_argument("--frame", type=int, required=True, metavar="K")
    s.add_argument("--out", type=Path, required=True, help="PNG to write")
    s.add_argument("--scale", type=int, default=None, help="upscaling factor (default: ~480 px wide)")
    s.set_defaults(func=run_show)

    n = data_subparsers.add_parser(
        "narrate", help="narrate every frame of a GNM folder with a VLM (or the templates)",
        description="Draw each frame's next 2.5 s of waypoints onto it, ask the narrator, and write "
                    "narrations.jsonl. Resumable: a rerun sends only frames with no narration yet. "
                    "The API key is read from the environment variable --api-key-env names.")
    n.add_argument("dir", type=Path, help="dataset folder")
    n.add_argument("--narrator", default="openai", help="narrator plugin (openai, template, ...)")
    n.add_argument("--base-url", default=None, help="OpenAI-compatible server, e.g. http://127.0.0.1:8000/v1")
    n.add_argument("--model", default=None, help="model name the server knows")
    n.add_argument("--api-key-env", default=None, metavar="VAR",
                   help="environment variable holding the API key (default OPENAI_API_KEY)")
    n.add_argument("--prompt", default=None, metavar="FILE", help="prompt file (default: the registry's)")
    n.add_argument("--timeout", type=float, default=None, metavar="S", help="per-request timeout")
    n.add_argument("--retries", type=int, default=None, help="retries on timeouts, 429 and 5xx")
    n.add_argument("--concurrency", type=int, default=4, metavar="N", help="requests in flight")
    n.add_argument("--every", type=int, default=1, metavar="K",
                   help="narrate every K-th frame; the others reuse the nearest narrated one")
    n.add_argument("--limit", type=int, default=None, metavar="N", help="send at most N requests")
    n.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any other narrator parameter (see registry/narrator/<name>.yaml)")
    add_progress_flag(n)
    n.set_defaults(func=run_narrate)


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

    from n2n.ingest import gnm
    from n2n.ingest.safe_pickle import load_traj_data
    from n2n.io import atomic_write
    from n2n.narration.overlay import dataset_camera, draw_overlay, future_waypoints, horizon_frames, scale_for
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


def _narrator_params(args: argparse.Namespace) -> dict[str, Any]:
    import yaml
    params: dict[str, Any] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set {item!r}: expected KEY=VALUE")
        params[key] = yaml.safe_load(value)
    for key, value in (("base_url", args.base_url), ("model", args.model), ("api_key_env", args.api_key_env),
                       ("prompt", args.prompt), ("timeout", args.timeout), ("retries", args.retries)):
        if value is not None:
            params[key] = value
    return params


def run_narrate(args: argparse.Namespace) -> int:
    from n2n import registry
    from n2n.narration.folder import FAILED, narrate_dataset
    params = _narrator_params(args)
    accepted = registry.signature_params("narrator", args.narrator)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise UserError(f"narrator {args.narrator} takes no parameter {unknown[0]!r}; "
                        f"valid: {', '.join(sorted(accepted))}")
    s = narrate_dataset(args.dir, args.narrator, params, concurrency=args.concurrency, every=args.every,
                        limit=args.limit, progress=not args.no_progress)
    print(f"{s.root}: {s.requested} frame(s) narrated now, {s.resumed} from earlier runs, "
          f"{len(s.failed)} failed; narrations.jsonl has {s.written} of {s.frames} frames "
          f"({s.narrator}), {s.seconds:.1f} s")
    if s.failed:
        first = s.failed[0]
        print(f"failed frames are listed in {s.root / FAILED} (first: {first['traj']} frame "
              f"{first['frame']}: {first['error']}); rerun to retry them")
    return 0
