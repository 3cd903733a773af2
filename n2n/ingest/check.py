"""``n2n data check DIR``: every problem of a GNM-format dataset with its file, or a summary.

Checks each trajectory of each split (traj_data.pkl through the restricted unpickler, finite
poses, one decodable frame per pose), the split files (names without a folder, a trajectory in
two splits, a recording in two), and the n2n extras (dataset.yaml, scenarios.json, narrations.jsonl,
recordings.json).
"""
from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from n2n.ingest import gnm
from n2n.ingest.gnm import Problem, Trajectory
from n2n.ingest.recordings import RECORDINGS, recording_of
from n2n.errors import UserError


@dataclass
class SplitSummary:
    trajectories: int = 0
    frames: int = 0
    samples: int = 0
    narrated_frames: int = 0
    scenarios: Counter = field(default_factory=Counter)         # trajectories per scenario
    scenario_samples: Counter = field(default_factory=Counter)  # samples per scenario


@dataclass
class CheckReport:
    root: Path
    problems: list[Problem]
    splits: dict[str, SplitSummary]
    context: int
    stride: int
    fps: float | None = None
    spacing: float | None = None
    unlisted: list[str] = field(default_factory=list)  # trajectory folders in no split
    # narrations longer than CLIP's context: (over, counted, longest in tokens, context), or a note
    long_narrations: tuple[int, int, int, int] | str | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary_lines(self) -> list[str]:
        reach = 2 * self.context * self.stride + 1
        lines = [f"{self.root}: no problems found",
                 f"  fps {self.fps if self.fps else 'unknown'}, metric_waypoint_spacing "
                 f"{self.spacing if self.spacing else f'unknown (set it in {gnm.META} or as a dataset option)'}"]
        for name, s in self.splits.items():
            coverage = 100.0 * s.narrated_frames / s.frames if s.frames else 0.0
            lines.append(f"  {name}: {s.trajectories} trajectories, {s.frames} frames, {s.samples} samples "
                         f"(context {self.context}, stride {self.stride}: windows of {reach} frames), "
                         f"narrations on {s.narrated_frames}/{s.frames} frames ({coverage:.1f}%)")
            for scen in sorted(s.scenarios):
                lines.append(f"    {scen}: {s.scenarios[scen]} trajectories, {s.scenario_samples[scen]} samples")
        if len(self.splits) > 1:
            tot = [sum(getattr(s, a) for s in self.splits.values()) for a in ("trajectories", "frames", "samples")]
            lines.append(f"  total: {tot[0]} trajectories, {tot[1]} frames, {tot[2]} samples")
        if self.unlisted:
            lines.append(f"  {len(self.unlisted)} trajectory folder(s) in no split, e.g. {self.unlisted[0]}")
        if isinstance(self.long_narrations, tuple):
            over, counted, longest, ctx = self.long_narrations
            hint = ("; the clip encoder encodes them sentence by sentence (long_text: sentences) or cuts them "
                    "(truncate)") if over else ""
            lines.append(f"  narrations over CLIP's {ctx}-token context: {over} of {counted} "
                         f"(longest {longest} tokens){hint}")
        elif self.long_narrations:
            lines.append(f"  narration lengths not checked: {self.long_narrations}")
        return lines


def narration_lengths(narrations: dict[str, dict[int, str]]) -> tuple[int, int, int, int] | str | None:
    """How many narrations exceed CLIP's context (open_clip's ViT-B-32 tokenizer, offline)."""
    texts = [t for frames in narrations.values() for t in frames.values()]
    if not texts:
        return None
    try:
        from n2n.models.text import clip_tokenizer, over_context

        tokenizer = clip_tokenizer()
    except Exception as exc:  # noqa: BLE001 - a summary line must not cost the check
        return f"open_clip's tokenizer is unavailable ({type(exc).__name__}: {exc})"
    over, counted, longest = over_context(texts, tokenizer)
    return over, counted, longest, int(tokenizer.context_length)


def recordings_across_splits(recordings: dict[str, str], owner: dict[str, str], root: Path) -> list[Problem]:
    """A recording with trajectories in two splits: one problem each (the pieces share a scene)."""
    splits: dict[str, dict[str, str]] = {}
    for traj, rec in recordings.items():
        if traj in owner:
            splits.setdefault(rec, {}).setdefault(owner[traj], traj)
    return [Problem(str(root / RECORDINGS) if rec.startswith("recording:") else str(root),
                    f"recording '{rec.split(':', 1)[1]}' has trajectories in "
                    f"{' and '.join(f'{s} ({t})' for s, t in sorted(where.items()))} (leaks between splits)")
            for rec, where in splits.items() if len(where) > 1]


def _looks_like_traj(path: Path) -> bool:
    return path.is_dir() and (path / gnm.TRAJ_DATA).exists()


def check_dataset(root: Path | str, split_dir: str | Path | None = None, context: int = 5,
                  stride: int = 1) -> CheckReport:
    """Check a dataset folder; the report lists every problem found (none means usable)."""
    root = Path(os.path.expanduser(str(root)))
    if not root.is_dir():
        raise UserError(f"{root}: not a folder")
    problems: list[Problem] = []

    def guarded(fn, default):
        try:
            return fn()
        except UserError as exc:
            problems.append(Problem(*_split_message(str(exc), root)))
            return default

    meta = guarded(lambda: gnm.read_meta(root), {})
    scenarios = guarded(lambda: gnm.read_scenarios(root), {})
    narrations = guarded(lambda: gnm.read_narrations(root), {})
    recordings = guarded(lambda: recording_of(root), {})

    order = {"train": 0, "val": 1, "test": 2}
    split_names = sorted(gnm.available_splits(root, split_dir), key=lambda s: (order.get(s, 3), s))
    if not split_names:
        where = Path(split_dir) if split_dir is not None else root / gnm.SPLITS_DIR
        problems.append(Problem(str(where), f"no splits found (expected <split>/{gnm.SPLIT_FILE})"))
    members: dict[str, list[str]] = {s: gnm.read_split(root, s, split_dir) for s in split_names}
    for s, names in members.items():
        if not names:
            problems.append(Problem(str(gnm.split_file(root, s, split_dir)), f"split '{s}' lists no trajectories"))

    owner: dict[str, str] = {}
    for s, names in members.items():
        for n in names:
            if n in owner:
                problems.append(Problem(str(gnm.split_file(root, s, split_dir)),
                                        f"trajectory '{n}' is in both '{owner[n]}' and '{s}' (leaks between splits)", n))
            else:
                owner[n] = s
    problems += recordings_across_splits(recordings, owner, root)

    names = list(owner)
    with ThreadPoolExecutor(max(1, min(8, os.cpu_count() or 1))) as pool:
        scanned = dict(zip(names, pool.map(lambda n: gnm.scan_trajectory(
            root, n, decode=True, scenario=scenarios.get(n, gnm.UNLABELED), texts=narrations.get(n)), names)))
    good: dict[str, Trajectory] = {}
    for n in names:
        traj, probs = scanned[n]
        problems.extend(probs)
        if traj is not None:
            good[n] = traj

    # narrations for trajectories or frames that do not exist
    orphans = [(t, f) for t, frames in narrations.items() for f in frames
               if t in good and not 0 <= f < len(good[t])]
    orphans += [(t, next(iter(frames))) for t, frames in narrations.items()
                if t not in owner and not (root / t).is_dir()]
    if orphans:
        t, f = orphans[0]
        problems.append(Problem(str(root / gnm.NARRATIONS),
                                f"{len(orphans)} narration(s) for frames that do not exist, first traj '{t}' frame {f}"))

    reach = context * stride
    splits: dict[str, SplitSummary] = {}
    for s, members_s in members.items():
        summary = SplitSummary()
        for n in members_s:
            traj = good.get(n)
            if traj is None or owner.get(n) != s:
                continue
            samples = max(0, len(traj) - 2 * reach)
            summary.trajectories += 1
            summary.frames += len(traj)
            summary.samples += samples
            summary.narrated_frames += sum(1 for f in traj.texts if 0 <= f < len(traj))
            summary.scenarios[traj.scenario] += 1
            summary.scenario_samples[traj.scenario] += samples
        splits[s] = summary
    unlisted = sorted(d.name for d in root.iterdir() if d.name not in owner and _looks_like_traj(d))
    fps, spacing = meta.get("fps"), meta.get("metric_waypoint_spacing")
    return CheckReport(root, problems, splits, context, stride, fps, spacing, unlisted,
                       narration_lengths(narrations) if not problems else None)


def _split_message(message: str, root: Path) -> tuple[str, str]:
    """``"path: reason"`` -> (path, reason); messages are written that way throughout."""
    path, sep, reason = message.partition(": ")
    return (path, reason) if sep and (path.startswith(str(root)) or os.sep in path) else (str(root), message)


def run_check(root: Path | str, split_dir: str | Path | None = None, context: int = 5, stride: int = 1,
              out=print) -> int:
    """Print the problems (then raise UserError, exit 2) or the summary (return 0)."""
    report = check_dataset(root, split_dir, context, stride)
    if report.problems:
        for problem in report.problems:
            out(str(problem))
        files = len({p.path for p in report.problems})
        raise UserError(f"{report.root}: {len(report.problems)} problem(s) in {files} file(s), listed above")
    for line in report.summary_lines():
        out(line)
    return 0
