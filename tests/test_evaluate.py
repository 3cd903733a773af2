"""Evaluation: predictions -> metrics.json, the .npz round trip, units, pedestrians, `n2n eval`."""
import json
import math
import os

import numpy as np
import pytest
import torch
import yaml

from n2n import registry
from n2n.analysis.evaluate import (evaluate, format_metrics_table, metrics_from_predictions, robot_frame)
from n2n.analysis.predictions import load_predictions
from n2n.cli import main
from n2n.ingest import gnm
from n2n.models.build import build_student
from n2n.artifacts import save_artifact
from n2n.models.navnet import NavigationNet, Observation
from fixtures import Counting, tiny_model

N, H, W = 5, 24, 32
SPACING = 0.4
CAMERA = {"fx": 16.0, "fy": 16.0, "cx": 16.0, "cy": 12.0, "height_m": 0.55, "pitch_rad": 0.1}


def make_dataset(root, T=16, seed=0):
    """Test split: two crowd, two frontal_approach (one heading +y), one unlabeled without
    pedestrians.npz; train split: another unlabeled one. Pedestrian 0 walks the robot's path towards it; pedestrian 1 is far, absent at first."""
    rng = np.random.default_rng(seed)
    names = ["crowd_0000", "crowd_0001", "frontal_approach_0000", "frontal_approach_0001", "walk_0000", "walk_0001"]
    for k, name in enumerate(names):
        yaw0 = math.pi / 2 if name == "frontal_approach_0001" else 0.1 * k
        t = np.arange(T)
        heading = np.array([math.cos(yaw0), math.sin(yaw0)])
        pos = np.outer(t * SPACING, heading) + np.array([k * 10.0, 0.0])
        yaw = np.full(T, yaw0)
        frames = rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)
        gnm.write_trajectory(root, name, pos, yaw, frames)
        if not name.startswith("walk"):
            ped0 = pos[-1] - np.outer(t * SPACING, heading)              # meets the robot mid-way
            ped1 = pos + np.array([0.0, 30.0])
            peds = np.stack([ped0, ped1], axis=1)
            peds[:3, 1] = np.nan
            np.savez(root / name / "pedestrians.npz", positions=peds, velocities=np.zeros_like(peds),
                     radius=np.array([0.3, 0.25]))
    gnm.write_splits(root, {"train": names[5:], "test": names[:5]})
    (root / "scenarios.json").write_text(json.dumps({n: n.rsplit("_", 1)[0] for n in names[:4]}))
    (root / "dataset.yaml").write_text(yaml.safe_dump({"fps": 2, "metric_waypoint_spacing": SPACING,
                                                       "image_size": [H, W], "camera": CAMERA}))
    return root


def tiny_cfg(root, normalize=False):
    return {
        "data": {"name": "gnm", "root": str(root), "context": N, "stride": 1, "normalize": normalize,
                 "cache_frames": False},
        "model": tiny_model(),
        "eval": {"split": "test", "batch_size": 8, "metrics": ["ade", "fde", "aoe", "collision"]},
    }


def dataset_of(cfg):
    params = dict(cfg["data"])
    return registry.build("dataset", params.pop("name"), **params)


def save_run(run_dir, cfg, student, name="n2n", variant="n2n", seed=0):
    """A run folder as the runner lays it out: run.json and finetune/model.pt."""
    run_dir.mkdir(parents=True, exist_ok=True)
    save_artifact(run_dir / "finetune" / "model.pt", stage="finetune", stage_hash="test", config=cfg,
                  state_dict=student.state_dict())
    (run_dir / "run.json").write_text(json.dumps({"name": name, "variant": variant, "seed": seed,
                                                  "stages": {"finetune": "finetune", "eval": "eval"}}))
    return run_dir


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("gnm"))


def test_evaluate_writes_metrics_and_round_trips(data_root, tmp_path):
    cfg = tiny_cfg(data_root)
    student = build_student(cfg).eval()
    npz = tmp_path / "pred.npz"
    result = evaluate(student, cfg, dataset_of(cfg), "test", batch_size=4, save_predictions=npz,
                      metrics_path=tmp_path / "metrics.json")
    windows = 5 * (16 - 2 * N - 1)
    assert result["all"]["n"] == windows
    assert set(result) >= {"all", "crowd", "frontal_approach", "unlabeled", "_conventions"}
    assert result["crowd"]["n"] == 2 * (16 - 2 * N - 1)
    assert result["_conventions"]["aoe"].startswith("radians, mean over waypoints, min_gt_norm=1 ")
    assert result["_conventions"]["units"] == "metres"
    for key in ("ade", "fde", "aoe", "collision"):
        assert isinstance(result["all"][key], float) and math.isfinite(result["all"][key])
    assert 0 <= result["all"]["aoe"] <= math.pi
    # the trajectory without pedestrians.npz counts as no collision, and is counted
    assert result["all"]["collision_no_ped_data"] == 16 - 2 * N - 1
    assert result["unlabeled"]["collision"] == 0.0
    # the file alone reproduces every figure, and so does metrics.json
    assert metrics_from_predictions(npz) == result
    assert json.loads((tmp_path / "metrics.json").read_text()) == json.loads(json.dumps(result))
    data = load_predictions(npz)
    assert data.pred.shape == data.gt.shape == (windows, N, 2)
    assert data.scenario.shape == data.traj.shape == data.frame.shape == (windows,)
    assert data.ped_future.shape[:2] == (windows, N) and data.ped_future.shape[3] == 2
    assert "collision" in format_metrics_table(result)


def test_other_parameters_give_other_conventions(data_root, tmp_path):
    cfg = tiny_cfg(data_root)
    npz = tmp_path / "pred.npz"
    base = evaluate(build_student(cfg), cfg, dataset_of(cfg), save_predictions=npz)
    strict = metrics_from_predictions(npz, metric_params={"aoe": {"min_gt_norm": 100.0}, "collision": {"radius": 50.0}})
    assert strict["all"]["aoe"] is None and strict["all"]["aoe_n"] == 0  # every sample excluded, no NaN in JSON
    assert "min_gt_norm=100 " in strict["_conventions"]["aoe"]
    assert strict["all"]["collision"] >= base["all"]["collision"]
    assert strict["all"]["ade"] == base["all"]["ade"]


def test_waypoints_are_metres_in_the_robot_frame(data_root, tmp_path):
    cfg, cfg_norm = tiny_cfg(data_root), tiny_cfg(data_root, normalize=True)
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    evaluate(build_student(cfg), cfg, dataset_of(cfg), save_predictions=a)
    evaluate(build_student(cfg_norm), cfg_norm, dataset_of(cfg_norm), save_predictions=b)
    da, db = load_predictions(a), load_predictions(b)
    np.testing.assert_allclose(da.gt, db.gt, atol=1e-5)
    # the robot drives straight ahead at SPACING metres a frame, whatever its heading
    expected = np.stack([SPACING * np.arange(1, N + 1), np.zeros(N)], axis=1)
    np.testing.assert_allclose(da.gt, np.broadcast_to(expected, da.gt.shape), atol=1e-4)
    # the heading-+y trajectory: pedestrian 0 walks down the robot's path, so it lies on the x axis
    i = da.find("frontal_approach_0001", 7)
    pos_t = 7 * SPACING
    ped_at = lambda f: (15 - f) * SPACING  # ped0 distance along the path at frame f
    np.testing.assert_allclose(da.ped_future[i, :, 0, 0], [ped_at(7 + k) - pos_t for k in range(1, N + 1)], atol=1e-4)
    np.testing.assert_allclose(da.ped_future[i, :, 0, 1], 0.0, atol=1e-4)
    assert np.isfinite(da.ped_now[da.find("crowd_0000", 5), 1]).all()  # pedestrian 1 appears at frame 3
    j = da.find("walk_0000", 5)
    assert not da.has_peds[j] and np.isnan(da.ped_future[j]).all()


def test_robot_frame_rotates_by_minus_yaw():
    np.testing.assert_allclose(robot_frame(np.array([[1.0, 3.0]]), np.array([1.0, 1.0]), math.pi / 2), [[2.0, 0.0]],
                               atol=1e-12)


def test_eval_command_accepts_run_stage_and_file(data_root, tmp_path, capsys):
    cfg = tiny_cfg(data_root)
    run = save_run(tmp_path / "run", cfg, build_student(cfg))
    for target in (run, run / "finetune", run / "finetune" / "model.pt"):
        out = tmp_path / f"out_{target.name}"
        assert main(["eval", str(target), "--out", str(out), "--device", "cpu"]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["all"]["n"] == 5 * (16 - 2 * N - 1)
    assert "ade" in capsys.readouterr().out
    # --data: the gnm plugin on another folder (here the same data), with CityWalker's exclusion
    out = tmp_path / "out_data"
    assert main(["eval", str(run), "--data", str(data_root), "--out", str(out), "--min-gt-norm", "step",
                 "--radius", "0.7", "--save-predictions", str(tmp_path / "p.npz")]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["_conventions"]["aoe"].startswith(f"radians, mean over waypoints, min_gt_norm={SPACING:g} ")
    assert metrics_from_predictions(tmp_path / "p.npz") == metrics


def test_eval_command_user_errors(data_root, tmp_path, capsys):
    cfg = tiny_cfg(data_root)
    run = save_run(tmp_path / "run", cfg, build_student(cfg))
    assert main(["eval", str(tmp_path / "nope")]) == 2
    assert main(["eval", str(run), "--split", "val", "--out", str(tmp_path)]) == 2
    assert main(["eval", str(run), "--data", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2
    assert main(["eval", str(run), "--metrics", "ade,nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("n2n: error:") == 4 and "Traceback" not in err


# ----------------------------------------------------------------------------- units, with a known answer

def evaluate_net(net, cfg, split="test"):
    """Evaluation of any NavigationNet on the config's dataset (one place to repoint)."""
    return evaluate(net, cfg, dataset_of(cfg), split, metrics=["ade", "fde"], batch_size=4)


class Oracle(NavigationNet):
    """Answers each window with its true future waypoints (in the dataset's units) plus ``offset``:
    it scores exactly |offset| in metres when evaluation converts units right."""

    def __init__(self, samples, offset):
        super().__init__()
        self.truth = {s["past_frames"].numpy().tobytes(): s["future_waypoints"] for s in samples}
        assert len(self.truth) == len(samples)  # every window's frames are its own
        self.offset = torch.as_tensor(offset, dtype=torch.float32)

    def predict(self, obs, goal=None):
        frames = obs.frames if isinstance(obs, Observation) else obs
        return torch.stack([self.truth[f.cpu().numpy().tobytes()] for f in frames]) + self.offset


@pytest.mark.parametrize("normalize", [False, True])
def test_a_perfect_prediction_scores_zero_and_an_offset_scores_its_length_in_metres(data_root, normalize):
    cfg = tiny_cfg(data_root, normalize=normalize)
    samples = dataset_of(cfg).split("test", load_frames="past")
    units = SPACING if normalize else 1.0  # metres per dataset unit
    assert evaluate_net(Oracle(samples, [0.0, 0.0]), cfg)["all"]["ade"] == pytest.approx(0.0, abs=1e-6)
    off = evaluate_net(Oracle(samples, [0.3 / units, 0.4 / units]), cfg)["all"]  # 0.5 m
    assert off["ade"] == pytest.approx(0.5, abs=1e-5) and off["fde"] == pytest.approx(0.5, abs=1e-5)


class Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_eval_refuses_a_malicious_checkpoint_and_runs_none_of_it(data_root, tmp_path, capsys):
    marker = tmp_path / "PWNED"
    evil = tmp_path / "model.pt"
    torch.save({"stage": "finetune", "config": tiny_cfg(data_root), "state_dict": {}, "x": Payload(marker)}, evil)
    assert main(["eval", str(evil), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "not a loadable checkpoint" in err
    assert not marker.exists()


def test_evaluate_counts_its_samples_on_the_bar(data_root):
    cfg = tiny_cfg(data_root)
    bar = Counting()
    result = evaluate(build_student(cfg), cfg, dataset_of(cfg), metrics=["ade"], batch_size=4, bar=bar)
    assert bar.total == bar.done == result["all"]["n"]


def test_eval_reaches_scenes_through_the_dataset_not_its_files(data_root, tmp_path):
    """A dataset whose scenes() answers from memory: evaluation scores collisions against what it
    says (every person moved onto the robot's path), not against the folder's pedestrians.npz."""
    from n2n.data.scenes import FolderScenes, Pedestrians

    cfg = tiny_cfg(data_root)
    student = build_student(cfg).eval()
    files = evaluate(student, cfg, dataset_of(cfg), "test", batch_size=4, metrics=["collision"])

    class OnThePath(FolderScenes):
        def pedestrians(self, traj):
            position, _ = self.poses(traj)
            return Pedestrians(np.asarray(position, dtype=np.float64)[:, None, :], np.array([50.0]))

    dataset = dataset_of(cfg)
    dataset.scenes = lambda: OnThePath(data_root)
    memory = evaluate(student, cfg, dataset, "test", batch_size=4, metrics=["collision"])
    assert files["all"]["collision_no_ped_data"] > 0 and memory["all"]["collision_no_ped_data"] == 0
    assert memory["all"]["collision"] == 1.0 > files["all"]["collision"]


def test_a_predictions_file_damaged_inside_its_compressed_data_is_one_line(tmp_path):
    """Every byte of a deflated member flipped in turn: whatever zlib or the zip layer says, the
    reader answers with the file's name (a user error), never a zlib traceback."""
    import zipfile

    from n2n.analysis.predictions import Predictions, load_predictions, save_predictions_npz
    from n2n.errors import UserError

    rng = np.random.default_rng(0)
    n = 64
    data = Predictions(pred=rng.normal(size=(n, 5, 2)), gt=rng.normal(size=(n, 5, 2)),
                       scenario=np.array(["crowd"] * n), traj=np.array(["t0"] * n), frame=np.arange(n),
                       past=rng.normal(size=(n, 5, 2)), goal=rng.normal(size=(n, 2)),
                       ped_now=np.zeros((n, 0, 2)), ped_future=np.zeros((n, 5, 0, 2)),
                       ped_radius=np.zeros((n, 0)), has_peds=np.zeros(n, bool))
    path = save_predictions_npz(data, tmp_path / "p.npz")
    blob = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        member = zf.infolist()[0]
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    failures = 0
    for offset in range(start, start + member.compress_size, max(1, member.compress_size // 40)):
        broken = bytearray(blob)
        broken[offset] ^= 0xFF
        path.write_bytes(bytes(broken))
        try:
            load_predictions(path)
        except UserError as exc:
            failures += 1
            assert str(exc).startswith(str(path))
    assert failures > 0
