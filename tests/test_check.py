"""`n2n data check`: every problem with its file and exit 2, or a summary and 0."""
from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from n2n.ingest import gnm
from n2n.ingest.check import check_dataset, run_check
from n2n.ingest.commands import add_commands
from n2n.errors import UserError


def build(root: Path, T: int = 14, narrate: bool = True) -> Path:
    names = {"crowd_0000": "crowd", "crowd_0001": "crowd", "frontal_approach_0000": "frontal_approach",
             "intersection_0000": "intersection"}
    for k, name in enumerate(names):
        pos = np.stack([np.arange(T) * 0.5, np.zeros(T)], 1)
        gnm.write_trajectory(root, name, pos, np.zeros(T), [np.full((16, 16, 3), 10 * k, np.uint8)] * T)
    gnm.write_splits(root, {"train": ["crowd_0000", "crowd_0001", "frontal_approach_0000"],
                            "test": ["intersection_0000"]})
    (root / "scenarios.json").write_text(json.dumps(names))
    (root / "dataset.yaml").write_text("fps: 2\nmetric_waypoint_spacing: 0.25\n")
    if narrate:
        (root / "narrations.jsonl").write_text("".join(
            json.dumps({"traj": "crowd_0000", "frame": f, "text": f"frame {f}"}) + "\n" for f in range(7)))
    return root


def run(root: Path) -> tuple[int | None, list[str], str | None]:
    lines: list[str] = []
    try:
        return run_check(root, out=lines.append), lines, None
    except UserError as exc:
        return None, lines, str(exc)


def test_clean_dataset_summary(tmp_path):
    root = build(tmp_path / "ds")
    rc, lines, err = run(root)
    assert rc == 0 and err is None
    text = "\n".join(lines)
    assert "no problems found" in text
    assert "train: 3 trajectories, 42 frames, 12 samples (context 5" in text  # 14 - 10 per trajectory
    assert "test: 1 trajectories, 14 frames, 4 samples" in text
    assert "crowd: 2 trajectories, 8 samples" in text and "frontal_approach: 1 trajectories, 4 samples" in text
    assert "narrations on 7/42 frames (16.7%)" in text and "narrations on 0/14 frames" in text
    assert "metric_waypoint_spacing 0.25" in text
    report = check_dataset(root, context=2, stride=2)
    assert report.ok and report.splits["train"].samples == 3 * (14 - 8)


def test_unlabeled_and_unlisted(tmp_path):
    root = build(tmp_path / "ds", narrate=False)
    (root / "scenarios.json").unlink()
    gnm.write_trajectory(root, "stray", np.zeros((3, 2)), np.zeros(3), [np.zeros((16, 16, 3), np.uint8)] * 3)
    _, lines, err = run(root)
    assert err is None
    text = "\n".join(lines)
    assert "unlabeled: 3 trajectories" in text and "1 trajectory folder(s) in no split, e.g. stray" in text


def test_every_problem_is_reported_with_its_file(tmp_path):
    root = build(tmp_path / "ds")
    t0, t1, f0, i0 = (root / n for n in ("crowd_0000", "crowd_0001", "frontal_approach_0000", "intersection_0000"))
    (t0 / "3.jpg").write_bytes(b"garbage")                          # corrupt image
    (t0 / "5.jpg").unlink()                                         # missing image
    (t1 / "traj_data.pkl").write_bytes((t1 / "traj_data.pkl").read_bytes()[:25])  # truncated pkl
    pos = np.zeros((14, 2))
    pos[4, 1] = np.inf
    (f0 / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(14)}))  # inf

    class Evil:
        def __reduce__(self):
            return (exec, ("import os",))

    (i0 / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((14, 2)), "yaw": np.zeros(14), "e": Evil()}))
    with open(root / "data_splits" / "test" / "traj_names.txt", "a") as fh:
        fh.write("no_such_traj\n")
    rc, lines, err = run(root)
    assert rc is None and err is not None and "\n" not in err and "problem(s)" in err
    text = "\n".join(lines)
    assert f"{t0 / '3.jpg'}: corrupt image" in text
    assert f"{t0 / 'traj_data.pkl'}: 14 poses but 13 images" in text and "5.jpg" in text
    assert f"{t1 / 'traj_data.pkl'}: truncated pickle" in text
    assert f"{f0 / 'traj_data.pkl'}: 'position' has inf values" in text
    assert f"{i0 / 'traj_data.pkl'}: refused pickle global 'builtins.exec'" in text
    assert f"{root / 'no_such_traj'}: trajectory folder listed in the split does not exist" in text


def test_missing_pkl_nan_and_mismatch(tmp_path):
    root = build(tmp_path / "ds")
    (root / "crowd_0000" / "traj_data.pkl").unlink()
    pos = np.zeros((14, 2))
    pos[2] = np.nan
    (root / "crowd_0001" / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(14)}))
    (root / "frontal_approach_0000" / "traj_data.pkl").write_bytes(
        pickle.dumps({"position": np.zeros((14, 2)), "yaw": np.zeros(12)}))
    _, lines, err = run(root)
    text = "\n".join(lines)
    assert err and "3 problem(s) in 3 file(s)" in err
    assert f"{root / 'crowd_0000' / 'traj_data.pkl'}: missing" in text
    assert "'position' has NaN values in 1 row(s), first at row 2" in text
    assert "'position' has 14 rows but 'yaw' has 12" in text


def test_split_overlap_bad_extras_and_orphan_narrations(tmp_path):
    root = build(tmp_path / "ds")
    (root / "data_splits" / "test" / "traj_names.txt").write_text("intersection_0000\ncrowd_0001\n")
    (root / "dataset.yaml").write_text("fps: [\n")
    with open(root / "narrations.jsonl", "a") as fh:
        fh.write(json.dumps({"traj": "crowd_0000", "frame": 99, "text": "beyond the end"}) + "\n")
    _, lines, err = run(root)
    text = "\n".join(lines)
    assert err is not None
    assert "trajectory 'crowd_0001' is in both 'test' and 'train'" in text or \
        "trajectory 'crowd_0001' is in both 'train' and 'test'" in text
    assert f"{root / 'dataset.yaml'}: not valid YAML" in text
    assert f"{root / 'narrations.jsonl'}: 1 narration(s) for frames that do not exist" in text


def test_no_splits(tmp_path):
    root = tmp_path / "ds"
    gnm.write_trajectory(root, "a", np.zeros((3, 2)), np.zeros(3), [np.zeros((16, 16, 3), np.uint8)] * 3)
    _, lines, err = run(root)
    assert err and any("no splits found" in line for line in lines)
    with pytest.raises(UserError, match="not a folder"):
        run_check(tmp_path / "nope")


def test_cli_subcommand(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="n2n data")
    add_commands(parser.add_subparsers(dest="action"))
    args = parser.parse_args(["check", str(build(tmp_path / "ds")), "--context", "2"])
    assert args.func(args) == 0
    assert "no problems found" in capsys.readouterr().out
    (tmp_path / "ds" / "crowd_0000" / "0.jpg").write_bytes(b"")
    args = parser.parse_args(["check", str(tmp_path / "ds")])
    with pytest.raises(UserError):
        args.func(args)


def test_n2n_main_exits_2(tmp_path, capsys):
    cli = pytest.importorskip("n2n.cli")
    root = build(tmp_path / "ds")
    assert cli.main(["data", "check", str(root)]) == 0
    (root / "crowd_0000" / "0.jpg").write_bytes(b"\x00" * 10)
    assert cli.main(["data", "check", str(root)]) == 2
    captured = capsys.readouterr()
    assert str(root / "crowd_0000" / "0.jpg") in captured.out
    assert captured.err.startswith("n2n: error:") and captured.err.count("\n") == 1


def test_narrations_over_clips_context_are_counted_exactly(tmp_path):
    """CLIP's context is 77 tokens including start and end: 75 one-token words fit, 76 do not."""
    from n2n.models.text import clip_tokenizer, over_context, split_sentences, token_count

    tok = clip_tokenizer()
    assert tok.context_length == 77 and token_count(tok, "person") == 3
    fits, over = " ".join(["person"] * 75), " ".join(["person"] * 76)
    assert token_count(tok, fits) == 77 and token_count(tok, over) == 78
    assert over_context([fits, over, None, "a person ahead.", over + " " + over]) == (2, 4, 2 * 76 + 2)
    assert split_sentences("A person ahead. They walk left!  Keep right") == ["A person ahead.", "They walk left!",
                                                                              "Keep right"]
    assert split_sentences(None) == [""]
    root = build(tmp_path / "ds")
    with open(root / "narrations.jsonl", "a") as fh:
        for f, text in ((7, fits), (8, over), (9, over)):
            fh.write(json.dumps({"traj": "crowd_0000", "frame": f, "text": text}) + "\n")
    rc, lines, _ = run(root)
    line = next(x for x in lines if "CLIP's 77-token context" in x)
    assert "2 of 10 (longest 78 tokens)" in line and "long_text: sentences" in line
    report = check_dataset(build(tmp_path / "plain", narrate=False))
    assert report.long_narrations is None


def three_bad_trajectories(root: Path) -> dict[str, str]:
    """A real GNM folder (tests/fixtures.make_gnm) with one trajectory of each kind of bad data."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from fixtures import make_gnm

    make_gnm(root, n_train=6, n_test=2, T=16)
    names = (root / "data_splits" / "train" / "traj_names.txt").read_text().split()
    nan, hole, short = names[1], names[2], names[3]
    data = pickle.loads((root / nan / "traj_data.pkl").read_bytes())
    data["position"][[5, 9]] = np.nan
    (root / nan / "traj_data.pkl").write_bytes(pickle.dumps(data, protocol=4))
    (root / hole / "7.jpg").unlink()                           # an image missing mid-trajectory
    data = pickle.loads((root / short / "traj_data.pkl").read_bytes())
    (root / short / "traj_data.pkl").write_bytes(pickle.dumps(
        {"position": data["position"][:13], "yaw": data["yaw"][:13]}, protocol=4))  # 13 poses, 16 images
    return {"nan": nan, "hole": hole, "short": short}


def test_bad_gnm_data_is_named_by_check_and_refused_or_skipped_by_training(tmp_path, capsys):
    import math

    from fixtures import tiny_overrides
    from n2n.cli import main
    from n2n.data.dataset import DataWarning

    root = tmp_path / "gnm"
    bad = three_bad_trajectories(root)
    assert main(["data", "check", str(root)]) == 2
    captured = capsys.readouterr()
    out = captured.out
    assert (f"{root / bad['nan'] / 'traj_data.pkl'}: 'position' has NaN values in 2 row(s), first at row 5 "
            f"(rows 5, 9)") in out
    assert (f"{root / bad['hole'] / 'traj_data.pkl'}: 16 poses but 15 images (missing 1 frame(s), first "
            f"{root / bad['hole'] / '7.jpg'} (frames 7))") in out
    assert (f"{root / bad['short'] / 'traj_data.pkl'}: 13 poses but 16 images (3 frame(s) beyond the last pose, "
            f"first 13.jpg (frames 13, 14, 15: 'position' is shorter than the images))") in out
    assert "3 problem(s) in 3 file(s)" in captured.err and captured.err.count("\n") == 1

    quick = ["run", str(Path(__file__).parent.parent / "experiments" / "quickstart.yaml"), *tiny_overrides(root),
             "stages=[finetune,eval]", "finetune.epochs=1", "--out", str(tmp_path / "out")]
    assert main([*quick, "data.strict=true"]) == 2                # refused: one line, nothing trained
    err = capsys.readouterr().err
    # (of the six training trajectories one good one is carved into validation: five remain in train)
    assert err.count("\n") == 1 and "3 of 5 trajectories with problems in split 'train'" in err
    assert "set strict: false to skip them" in err and not list((tmp_path / "out").rglob("model.pt"))
    with pytest.warns(DataWarning, match="skipped 3 of 5 trajectories with problems in split 'train'"):
        assert main(quick) == 0                                   # skipped, with a warning
    finetune = [f for f in (tmp_path / "out" / "stages").glob("finetune-*") if (f / "metrics.json").is_file()]
    metrics = json.loads((finetune[0] / "metrics.json").read_text())
    scalars = [v for v in metrics.values() if isinstance(v, float)]
    assert scalars and all(math.isfinite(v) for v in scalars)  # never a NaN loss
    assert any("loss" in k for k in metrics)


def test_a_bad_or_split_straddling_recordings_file_is_a_problem(tmp_path):
    from n2n.ingest.recordings import RECORDINGS

    root = build(tmp_path / "ds")
    (root / RECORDINGS).write_text(json.dumps({"crowd_0000": "walk1", "crowd_0001": "walk1",
                                               "intersection_0000": "walk1"}))
    _, lines, err = run(root)
    text = "\n".join(lines)
    assert err is not None and RECORDINGS in text
    assert "recording 'walk1' has trajectories in test (intersection_0000) and train (crowd_0000)" in text
    (root / RECORDINGS).write_text(json.dumps({"crowd_0000": "walk1", "crowd_0001": "walk1"}))
    assert run(root)[2] is None  # one split: fine
    (root / RECORDINGS).write_text("[1]")
    _, lines, err = run(root)
    assert err is not None and "expected a JSON object {trajectory: recording}" in "\n".join(lines)
