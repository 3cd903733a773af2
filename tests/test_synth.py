"""The dataset generator, the narrator and the `n2n data synth/show` commands."""
from __future__ import annotations

import argparse
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from n2n.sim.template_narration import narrate
from n2n.sim.recording import record_episode
from n2n.sim.scenarios import make_episode
from n2n.sim.world import SCENARIOS
from n2n.sim.synth import load_record, synthesize, traj_name
from n2n.ingest.writer import split_names
from n2n.narration import commands as narration_commands
from n2n.sim import commands as sim_commands
from n2n.errors import UserError

SIZE = (24, 32)
KW = dict(image_size=SIZE, progress=False, max_seconds=6.0)


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth") / "tiny"
    s = synthesize(d, episodes_per_scenario=2, seed=3, **KW)
    return d, s


@pytest.fixture(scope="module")
def long_records():
    """Full-length recordings (no camera) to measure narration statistics on."""
    return [record_episode(make_episode(sc, seed))[0]
            for sc, seed in [("crowd", 0), ("crowd", 1), ("frontal_approach", 0), ("intersection", 1)]]


# ----------------------------------------------------------------------- format
def test_gnm_layout(tiny):
    d, summary = tiny
    names = [traj_name(sc, i) for sc in SCENARIOS for i in range(2)]
    assert summary.trajectories == 10 and summary.generated == 10 and summary.skipped == 0
    total = 0
    for name in names:
        t = d / name
        with open(t / "traj_data.pkl", "rb") as f:
            traj = pickle.load(f)
        assert isinstance(traj, dict) and set(traj) == {"position", "yaw"}
        T = len(traj["yaw"])
        assert traj["position"].dtype == np.float64 and traj["position"].shape == (T, 2)
        assert traj["yaw"].dtype == np.float64 and traj["yaw"].shape == (T,)
        assert T >= 11
        jpgs = sorted(t.glob("*.jpg"))
        assert len(jpgs) == T and {p.name for p in jpgs} == {f"{k}.jpg" for k in range(T)}
        with Image.open(t / "0.jpg") as im:
            assert im.size == (SIZE[1], SIZE[0]) and im.mode == "RGB"
        peds = np.load(t / "pedestrians.npz", allow_pickle=False)
        P = len(peds["radius"])
        assert peds["positions"].shape == (T, P, 2) and peds["velocities"].shape == (T, P, 2)
        pos, vel = peds["positions"], peds["velocities"]
        absent = np.isnan(pos[..., 0])
        assert (np.isnan(pos[..., 1]) == absent).all() and (np.isnan(vel).any(-1) == absent).all()  # NaN: absent
        assert np.isfinite(pos[~absent]).all() and np.isfinite(peds["radius"]).all() and (peds["radius"] > 0).all()
        assert P > 0 and (~absent).any(), name  # every scenario has people in view
        scene = json.loads((t / "scene.json").read_text())
        assert scene["scenario"] == name.rsplit("_", 1)[0] and len(scene["goal"]) == 2
        assert all(len(w) == 4 for w in scene["walls"]) and isinstance(scene["seed"], int)
        total += T
    train = (d / "data_splits/train/traj_names.txt").read_text().split()
    test = (d / "data_splits/test/traj_names.txt").read_text().split()
    assert not set(train) & set(test) and sorted(train + test) == sorted(names)
    for sc in SCENARIOS:
        assert any(n.startswith(sc) for n in train) and any(n.startswith(sc) for n in test)
    assert all((d / n / "traj_data.pkl").is_file() for n in train + test)
    lines = [json.loads(x) for x in (d / "narrations.jsonl").read_text().splitlines()]
    assert len(lines) == total == summary.frames
    assert {"traj", "frame", "text", "scene", "humans", "trajectory", "reasoning", "action"} <= set(lines[0])
    assert json.loads((d / "scenarios.json").read_text()) == {n: n.rsplit("_", 1)[0] for n in names}
    meta = yaml.safe_load((d / "dataset.yaml").read_text())
    assert meta["fps"] == 2 and meta["image_size"] == list(SIZE) and meta["seed"] == 3
    assert set(meta["camera"]) == {"fx", "fy", "cx", "cy", "height_m", "pitch_rad"}
    steps = []
    for n in names:
        with open(d / n / "traj_data.pkl", "rb") as f:
            steps.append(np.linalg.norm(np.diff(pickle.load(f)["position"], axis=0), axis=1))
    assert meta["metric_waypoint_spacing"] == pytest.approx(np.concatenate(steps).mean(), abs=1e-5)
    assert 0.2 < meta["metric_waypoint_spacing"] < 0.8


def test_short_cap_still_gives_eleven_frames(tmp_path):
    synthesize(tmp_path / "d", episodes_per_scenario=1, seed=0, image_size=SIZE, progress=False,
               max_seconds=1.0, scenarios=["crowd"])
    with open(tmp_path / "d/crowd_0000/traj_data.pkl", "rb") as f:
        assert len(pickle.load(f)["yaw"]) == 11


# ------------------------------------------------------------------ determinism
def test_same_seed_same_bytes_any_workers(tiny, tmp_path):
    d, _ = tiny
    again = tmp_path / "again"
    synthesize(again, episodes_per_scenario=2, seed=3, workers=2, **KW)
    a, b = _files(d), _files(again)
    a = {k: v for k, v in a.items() if k != "dataset.yaml"}
    b = {k: v for k, v in b.items() if k != "dataset.yaml"}
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    other = tmp_path / "other"
    synthesize(other, episodes_per_scenario=1, seed=4, scenarios=["crowd", "intersection"], **KW)
    for name in ("crowd_0000", "intersection_0000"):
        assert (other / name / "traj_data.pkl").read_bytes() != (d / name / "traj_data.pkl").read_bytes()
        assert (other / name / "0.jpg").read_bytes() != (d / name / "0.jpg").read_bytes()


# ------------------------------------------------------------- resume, atomicity
def test_resume_skips_and_stale_temp_is_cleaned(tiny, tmp_path):
    src, _ = tiny
    d = tmp_path / "copy"
    shutil.copytree(src, d)
    before = _files(d)
    mtimes = {p: p.stat().st_mtime_ns for p in d.rglob("*.jpg")}
    s = synthesize(d, episodes_per_scenario=2, seed=3, **KW)
    assert s.skipped == 10 and s.generated == 0
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())
    # a killed run: the trajectory is half-written in a temp folder, never renamed
    shutil.rmtree(d / "crowd_0001")
    stale = d / ".tmp-crowd_0001-99999999"
    stale.mkdir()
    (stale / "0.jpg").write_bytes(b"partial")
    (stale / "traj_data.pkl").write_bytes(b"")
    s = synthesize(d, episodes_per_scenario=2, seed=3, **KW)
    assert s.generated == 1 and s.skipped == 9
    assert not list(d.glob(".tmp-*"))
    assert ".tmp" not in (d / "data_splits/train/traj_names.txt").read_text()
    assert _files(d) == before


def test_settings_mismatch_and_bad_input_are_user_errors(tiny, tmp_path):
    d, _ = tiny
    with pytest.raises(UserError, match="different settings"):
        synthesize(d, episodes_per_scenario=2, seed=9, **KW)
    with pytest.raises(UserError, match="image size"):
        synthesize(tmp_path / "x", image_size=(0, 5), progress=False)
    with pytest.raises(UserError, match="noise"):
        synthesize(tmp_path / "x", noise=1.5, progress=False)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(UserError, match="not a directory"):
        synthesize(f, progress=False)


def test_split_rules():
    names = {sc: [traj_name(sc, i) for i in range(4)] for sc in SCENARIOS}
    train, test = split_names(names, 0.25)
    assert len(test) == 5 and all(any(n.startswith(sc) for n in test) for sc in SCENARIOS)
    one = {sc: [traj_name(sc, 0)] for sc in SCENARIOS}
    train, test = split_names(one, 0.25)
    assert len(test) == 1 and len(train) == 4 and not set(train) & set(test)


# ----------------------------------------------------------------------- narrator
def test_narration_parts(long_records):
    rec = long_records[0]
    n = narrate(rec, 10)
    assert set(n) == {"text", "scene", "humans", "trajectory", "reasoning", "action", "errors"}
    assert n["errors"] == [] and n["scene"]["scenario"] == "crowd"
    assert isinstance(n["humans"], list) and n["action"]["label"]
    assert all({"distance_m", "side", "intention", "motion", "prediction"} <= set(h) for h in n["humans"])
    assert n["text"] == narrate(rec, 10)["text"]          # deterministic


def test_noise_swaps_left_right_at_the_given_rate(long_records):
    for p in (0.0, 0.3):
        sides = swapped = drops = sentences = 0
        for rec in long_records:
            for t in range(rec.num_frames):
                n = narrate(rec, t, noise=p, max_tokens=None)  # every sentence is a candidate to drop
                for h in n["humans"]:
                    if h["side_true"] in ("left", "right"):
                        sides += 1
                        swapped += h["side"] != h["side_true"]
                drops += sum(e.startswith("drop:") for e in n["errors"])
                sentences += 4 + len(n["humans"])
        assert sides > 150
        rate = swapped / sides
        assert abs(rate - p) < 0.07, (p, rate, sides)
        assert abs(drops / sentences - p) < 0.07
    rec = long_records[1]
    clean = narrate(rec, 12)
    noisy = narrate(rec, 12, noise=1.0)
    assert noisy["errors"] and noisy["text"] != clean["text"]


def test_wording_varies(long_records):
    rec = long_records[2]
    texts = {narrate(rec, 8, seed=s)["text"] for s in range(8)}
    assert len(texts) >= 5
    openings = {narrate(r, t)["text"].split(" ")[:2].__str__() for r in long_records
                for t in range(0, r.num_frames, 3)}
    assert len(openings) >= 4
    all_texts = [narrate(r, t, max_tokens=None)["text"] for r in long_records for t in range(r.num_frames)]
    assert len(set(all_texts)) == len(all_texts)


def test_narrations_describe_the_situation(long_records):
    motions, causes = set(), set()
    for rec in long_records:
        for t in range(rec.num_frames):
            n = narrate(rec, t)
            motions |= {h["motion"] for h in n["humans"]}
            causes.add(n["reasoning"]["cause"])
    assert {"crossing", "approaching", "standing"} <= motions
    assert {"clear", "oncoming"} <= causes and len(causes) >= 4


def test_load_record_round_trip(tiny):
    d, _ = tiny
    rec = load_record(d / "crowd_0000")
    saved = json.loads((d / "crowd_0000" / "narrations.jsonl").read_text().splitlines()[3])
    assert narrate(rec, 3)["text"] == saved["text"]


# ----------------------------------------------------------------------- commands
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="n2n data")
    sub = ap.add_subparsers(dest="cmd")
    sim_commands.add_commands(sub)
    narration_commands.add_commands(sub)
    return ap


def test_synth_command_parses(tmp_path):
    a = _parser().parse_args(["synth", "--out", str(tmp_path / "o"), "--episodes-per-scenario", "3",
                              "--seed", "2", "--image-size", "24", "32", "--workers", "2",
                              "--noise", "0.1"])
    assert a.image_size == [24, 32] and a.workers == 2 and a.noise == 0.1 and callable(a.func)


def test_show_command(tiny, tmp_path, capsys):
    d, _ = tiny
    out = tmp_path / "f.png"
    a = _parser().parse_args(["show", str(d), "--traj", "crowd_0000", "--frame", "2", "--out", str(out)])
    assert a.func(a) == 0
    with Image.open(out) as im:
        assert im.size[0] >= 480 and im.size[0] % SIZE[1] == 0
    printed = capsys.readouterr().out
    saved = json.loads((d / "crowd_0000" / "narrations.jsonl").read_text().splitlines()[2])
    assert saved["text"] in printed
    for args, msg in [(["--traj", "crowd_9", "--frame", "0"], "no trajectory"),
                      (["--traj", "crowd_0000", "--frame", "999"], "out of range")]:
        a = _parser().parse_args(["show", str(d), *args, "--out", str(out)])
        with pytest.raises(UserError, match=msg):
            a.func(a)
    a = _parser().parse_args(["show", str(tmp_path / "missing"), "--traj", "x", "--frame", "0",
                              "--out", str(out)])
    with pytest.raises(UserError, match="does not exist"):
        a.func(a)
