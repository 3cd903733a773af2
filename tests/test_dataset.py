"""Windows, frame math, stride, goals, caches, bad data, plugins and the DataModule."""
from __future__ import annotations

import inspect
import json
import pickle
import typing
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from n2n import registry
from n2n.policies.loading import load_experiment
from n2n.ingest import gnm
from n2n.data.datamodule import EpochSampler, N2NDataModule, collate_samples
from n2n.data.dataset import DataWarning, GNMDataset
from n2n.errors import UserError

SIZE = 16


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("N2N_CACHE", str(tmp_path / "cache"))


def code(k: int, i: int) -> int:
    """The grey level of frame i of trajectory k: lets a test tell frames apart after JPEG."""
    return (40 * k + 4 * i) % 240 + 8


def frame_code(frame: torch.Tensor) -> int:
    return int(round(frame.float().mean().item()))


def make(root: Path, trajs: dict[str, tuple[np.ndarray, np.ndarray]], splits: dict[str, list[str]],
         narrations: dict[tuple[str, int], str] | None = None, scenarios: dict[str, str] | None = None,
         meta: dict | None = None) -> Path:
    for k, (name, (pos, yaw)) in enumerate(trajs.items()):
        frames = [np.full((SIZE, SIZE, 3), code(k, i), np.uint8) for i in range(len(pos))]
        gnm.write_trajectory(root, name, pos, yaw, frames)
    gnm.write_splits(root, splits)
    if narrations:
        (root / "narrations.jsonl").write_text("".join(
            json.dumps({"traj": t, "frame": f, "text": s}) + "\n" for (t, f), s in narrations.items()))
    if scenarios:
        (root / "scenarios.json").write_text(json.dumps(scenarios))
    if meta:
        (root / "dataset.yaml").write_text("".join(f"{k}: {v}\n" for k, v in meta.items()))
    return root


def line(T: int, heading: float, speed: float = 0.5, start=(3.0, -2.0)) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(T)[:, None]
    pos = np.asarray(start) + k * speed * np.array([np.cos(heading), np.sin(heading)])
    return pos, np.full(T, heading)


def arc(T: int, radius: float, step: float, theta0: float = 0.7, p0=(1.0, 2.0)) -> tuple[np.ndarray, np.ndarray]:
    """A left turn at constant curvature, rotated by theta0 and moved to p0."""
    phi = np.arange(T) * step
    local = np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], 1)
    c, s = np.cos(theta0), np.sin(theta0)
    return local @ np.array([[c, -s], [s, c]]).T + np.asarray(p0), phi + theta0


def random_walk(T: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(T, 2)), 0), rng.uniform(-np.pi, np.pi, T)


def small(tmp_path: Path, n_train: int = 3, n_test: int = 2, T: int = 14, **kw) -> Path:
    names = [f"crowd_{i:04d}" for i in range(n_train + n_test)]
    trajs = {n: random_walk(T, i) for i, n in enumerate(names)}
    return make(tmp_path / "ds", trajs, {"train": names[:n_train], "test": names[n_train:]}, **kw)


# ----------------------------------------------------------------------------- frame math

@pytest.mark.parametrize("heading", [0.0, np.pi / 3, -2.5])
def test_straight_line_along_a_yawed_heading(tmp_path, heading):
    root = make(tmp_path / "ds", {"a": line(13, heading)}, {"train": ["a"]})
    ds = GNMDataset(val_fraction=0, root=str(root), context=3, goal="horizon").split("train")
    assert len(ds) == 13 - 2 * 3
    s = ds[2]
    assert s["frame"] == 5 and s["traj"] == "a" and s["index"] == 2
    steps = 0.5 * np.arange(1, 4)
    np.testing.assert_allclose(s["future_waypoints"], np.stack([steps, 0 * steps], 1), atol=1e-5)
    np.testing.assert_allclose(s["past_waypoints"], np.stack([-steps[::-1], 0 * steps], 1), atol=1e-5)
    np.testing.assert_allclose(s["goal"], [1.5, 0.0], atol=1e-5)
    assert s["future_waypoints"].dtype == torch.float32 and s["goal"].shape == (2,)


def test_heading_north_means_forward_is_x(tmp_path):
    # moving +y in the world with yaw 90 deg: straight ahead; a point to the world -x is to the left
    pos = np.stack([np.zeros(7), np.arange(7.0)], 1)
    pos[6] = [-1.0, 5.0]
    root = make(tmp_path / "ds", {"a": (pos, np.full(7, np.pi / 2))}, {"train": ["a"]})
    s = GNMDataset(val_fraction=0, root=str(root), context=3, goal="horizon").split("train")[0]
    np.testing.assert_allclose(s["future_waypoints"], [[1, 0], [2, 0], [2, 1]], atol=1e-5)


def test_a_turn(tmp_path):
    R, w = 4.0, 0.2
    root = make(tmp_path / "ds", {"a": arc(20, R, w)}, {"train": ["a"]})
    ds = GNMDataset(val_fraction=0, root=str(root), context=5, goal="horizon").split("train")
    for i in (0, 4, 9):
        s = ds[i]
        k = np.arange(1, 6) * w
        np.testing.assert_allclose(s["future_waypoints"], np.stack([R * np.sin(k), R * (1 - np.cos(k))], 1), atol=1e-5)
        kp = -np.arange(5, 0, -1) * w
        np.testing.assert_allclose(s["past_waypoints"], np.stack([R * np.sin(kp), R * (1 - np.cos(kp))], 1), atol=1e-5)
    assert (ds[0]["future_waypoints"][:, 1] > 0).all()  # a left turn bends to +y


def test_frames_and_frame_ids(tmp_path):
    root = make(tmp_path / "ds", {"a": line(12, 0.0), "b": line(13, 1.0)}, {"train": ["a", "b"]})
    ds = GNMDataset(val_fraction=0, root=str(root), context=2, goal="horizon").split("train")
    assert ds.num_frames == 25 and len(ds) == (12 - 4) + (13 - 4)
    s = ds[len(ds) - 1]  # last window of b: t = 10
    assert s["traj"] == "b" and s["frame"] == 10
    assert s["past_frames"].shape == (3, 3, SIZE, SIZE) and s["past_frames"].dtype == torch.uint8
    assert s["future_frames"].shape == (2, 3, SIZE, SIZE)
    assert s["past_frame_ids"].tolist() == [12 + 8, 12 + 9, 12 + 10]
    assert s["future_frame_ids"].tolist() == [12 + 11, 12 + 12]
    assert [frame_code(f) for f in s["past_frames"]] == [code(1, i) for i in (8, 9, 10)]
    assert [frame_code(f) for f in s["future_frames"]] == [code(1, i) for i in (11, 12)]
    assert ds.locate(23) == ("b", 11)
    got = ds.frames([0, 23])
    assert [frame_code(f) for f in got] == [code(0, 0), code(1, 11)]


def test_stride_turns_4hz_into_2hz(tmp_path):
    pos, yaw = random_walk(41, seed=3)
    src = make(tmp_path / "hz4", {"a": (pos, yaw)}, {"train": ["a"]})
    # the same trajectory recorded at 2 Hz: every second pose and frame
    dst = tmp_path / "hz2"
    gnm.write_trajectory(dst, "a", pos[::2], yaw[::2],
                         [np.full((SIZE, SIZE, 3), code(0, i), np.uint8) for i in range(0, 41, 2)])
    gnm.write_splits(dst, {"train": ["a"]})
    four = GNMDataset(val_fraction=0, root=str(src), context=5, stride=2, goal="horizon").split("train")
    two = GNMDataset(val_fraction=0, root=str(dst), context=5, stride=1, goal="horizon").split("train")
    assert len(four) == 41 - 2 * 10 and len(two) == 21 - 10
    for j in range(len(two)):
        a, b = four[2 * j], two[j]
        assert a["frame"] == 2 * b["frame"]
        for key in ("future_waypoints", "past_waypoints", "goal"):
            np.testing.assert_allclose(a[key], b[key], atol=1e-5)
        assert [frame_code(f) for f in a["past_frames"]] == [frame_code(f) for f in b["past_frames"]]
        assert [frame_code(f) for f in a["future_frames"]] == [frame_code(f) for f in b["future_frames"]]
    s = four[0]  # t = 10
    assert s["past_frame_ids"].tolist() == [0, 2, 4, 6, 8, 10] and s["future_frame_ids"].tolist() == [12, 14, 16, 18, 20]


def test_normalize_divides_by_spacing_times_stride(tmp_path):
    root = make(tmp_path / "ds", {"a": line(30, 0.4, speed=0.25)}, {"train": ["a"]}, meta={"metric_waypoint_spacing": 0.25})
    s = GNMDataset(val_fraction=0, root=str(root), context=2, stride=2, normalize=True, goal="horizon").split("train")[0]
    np.testing.assert_allclose(s["future_waypoints"], [[1, 0], [2, 0]], atol=1e-5)
    np.testing.assert_allclose(s["goal"], [2, 0], atol=1e-5)
    np.testing.assert_allclose(s["future_actions"], s["future_waypoints"], atol=1e-6)  # normalised alike
    # an explicit option wins over dataset.yaml
    s = GNMDataset(val_fraction=0, root=str(root), context=2, normalize=True, metric_waypoint_spacing=0.5).split("train")[0]
    np.testing.assert_allclose(s["future_waypoints"], [[0.5, 0], [1.0, 0]], atol=1e-5)
    (root / "dataset.yaml").unlink()
    with pytest.raises(UserError, match="metric_waypoint_spacing"):
        GNMDataset(val_fraction=0, root=str(root), normalize=True).split("train")


def test_random_goal_is_a_future_pose_seeded_per_epoch_and_sample(tmp_path):
    pos, yaw = line(40, 0.3)
    root = make(tmp_path / "ds", {"a": (pos, yaw)}, {"train": ["a"]})
    ds = GNMDataset(val_fraction=0, root=str(root), context=3, goal="random", goal_max_offset=8).split("train")
    offsets = set()
    for i in range(len(ds)):
        s = ds[(i, 0)]
        g = s["goal"].numpy()
        steps = g[0] / 0.5
        assert abs(g[1]) < 1e-5 and abs(steps - round(steps)) < 1e-4
        assert 1 <= round(steps) <= min(8, 39 - s["frame"])
        offsets.add(round(steps))
        np.testing.assert_array_equal(g, ds[(i, 0)]["goal"].numpy())  # deterministic
    assert len(offsets) > 3
    e0 = torch.stack([ds[(i, 0)]["goal"] for i in range(len(ds))])
    e1 = torch.stack([ds[(i, 1)]["goal"] for i in range(len(ds))])
    assert not torch.equal(e0, e1)  # a new goal each epoch
    assert torch.equal(e0, torch.stack([ds[i]["goal"] for i in range(len(ds))]))  # plain index = epoch 0
    other = GNMDataset(val_fraction=0, root=str(root), context=3, goal="random", goal_max_offset=8, seed=1).split("train")
    assert not torch.equal(e0, torch.stack([other[(i, 0)]["goal"] for i in range(len(ds))]))


def test_default_goal_lies_beyond_the_horizon(tmp_path):
    """The default goal is never the last ground-truth waypoint: k in n+1..4n steps ahead, clamped
    to the trajectory, seeded per (seed, epoch, sample); windows without a step past the horizon
    are dropped."""
    T, n = 30, 3
    root = make(tmp_path / "ds", {"a": line(T, 0.3)}, {"train": ["a"]}, meta={"fps": 2})
    ds = GNMDataset(val_fraction=0, root=str(root), context=n).split("train")
    assert ds.goal == "beyond" and len(ds) == T - n - (n + 1)  # t in n .. T-1-(n+1)
    offsets = set()
    for i in range(len(ds)):
        s = ds[(i, 0)]
        k = int(s["goal_offset"])
        assert s["goal_offset"].dtype == torch.int64
        assert n + 1 <= k <= min(4 * n, T - 1 - s["frame"])
        np.testing.assert_allclose(s["goal"], [0.5 * k, 0.0], atol=1e-5)  # the pose k steps ahead
        assert not torch.allclose(s["goal"], s["future_waypoints"][-1])
        assert int(s["goal_frame_id"]) == s["frame"] + k
        assert frame_code(s["goal_image"]) == code(0, s["frame"] + k) and s["goal_image"].shape == (3, SIZE, SIZE)
        assert s["goal_image"].dtype == torch.uint8
        offsets.add(k)
    assert offsets == set(range(n + 1, 4 * n + 1))  # the whole range is drawn
    e0 = torch.stack([ds[(i, 0)]["goal"] for i in range(len(ds))])
    assert torch.equal(e0, torch.stack([ds[i]["goal"] for i in range(len(ds))]))  # evaluation: epoch 0, reproducible
    assert not torch.equal(e0, torch.stack([ds[(i, 1)]["goal"] for i in range(len(ds))]))  # fresh goals per epoch
    last = ds[len(ds) - 1]  # one step past the horizon is all that is left
    assert int(last["goal_offset"]) == n + 1
    wide = GNMDataset(val_fraction=0, root=str(root), context=n, goal_max_offset=5).split("train")
    assert {int(wide[i]["goal_offset"]) for i in range(len(wide))} == {4, 5}
    horizon = GNMDataset(val_fraction=0, root=str(root), context=n, goal="horizon").split("train")[0]
    assert torch.allclose(horizon["goal"], horizon["future_waypoints"][-1]) and int(horizon["goal_offset"]) == n
    with pytest.raises(UserError, match="goal_max_offset must be > context"):
        GNMDataset(val_fraction=0, root=str(root), context=n, goal_max_offset=n)
    with pytest.raises(UserError, match="goal must be one of beyond, horizon, random"):
        GNMDataset(val_fraction=0, root=str(root), goal="final")


def test_future_actions_are_edge_padded(tmp_path):
    T, n = 12, 2
    root = make(tmp_path / "ds", {"a": line(T, 0.0)}, {"train": ["a"]}, meta={"fps": 2})
    ds = GNMDataset(val_fraction=0, root=str(root), context=n, action_horizon=6).split("train")
    s = ds[len(ds) - 1]  # t = T-1-(n+1) = 8: poses 9, 10, 11 exist, then the last is repeated
    assert s["frame"] == 8 and s["future_actions"].shape == (6, 2) and s["future_actions"].dtype == torch.float32
    np.testing.assert_allclose(s["future_actions"][:, 0], 0.5 * np.array([1, 2, 3, 3, 3, 3]), atol=1e-5)
    np.testing.assert_allclose(s["future_actions"][:n], s["future_waypoints"], atol=1e-6)
    default = GNMDataset(val_fraction=0, root=str(root), context=n).split("train")[0]
    assert default["future_actions"].shape == (n, 2)
    with pytest.raises(UserError, match="action_horizon"):
        GNMDataset(val_fraction=0, root=str(root), action_horizon=0)


@pytest.mark.parametrize("fps, stride", [(4, 2), (2, 1), (8.0, 4)])
def test_stride_follows_the_frame_rate(tmp_path, fps, stride):
    root = make(tmp_path / "ds", {"a": line(40, 0.0)}, {"train": ["a"]}, meta={"fps": fps})
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2, goal="horizon")
    assert plugin.stride == stride and plugin.info.sample_fps == 2.0
    s = plugin.split("train")[0]
    assert (np.diff(s["future_frame_ids"].numpy()) == stride).all()
    assert GNMDataset(val_fraction=0, root=str(root), context=2, stride=1).stride == 1  # an explicit stride wins


def test_a_rate_that_cannot_give_2hz_is_refused(tmp_path):
    root = make(tmp_path / "ds", {"a": line(40, 0.0)}, {"train": ["a"]}, meta={"fps": 3})
    with pytest.raises(UserError, match="fps 3 cannot give the 2 Hz step rate"):
        GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    assert len(GNMDataset(val_fraction=0, root=str(root), context=2, stride=1).split("train"))  # explicit: the user's choice
    (root / "dataset.yaml").unlink()
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    with pytest.warns(DataWarning, match="no fps; assuming 2 Hz"):
        assert plugin.stride == 1


def test_texts_scenarios_and_unlabeled(tmp_path):
    root = make(tmp_path / "ds", {"a": line(8, 0.0), "b": line(8, 0.0)}, {"train": ["a", "b"]},
                narrations={("a", 3): "a person ahead", ("b", 4): "clear"}, scenarios={"a": "crowd"})
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    ds = plugin.split("train")
    by = {(s["traj"], s["frame"]): s for s in (ds[i] for i in range(len(ds)))}
    assert by[("a", 3)]["text"] == "a person ahead" and by[("a", 2)]["text"] is None
    assert by[("a", 3)]["scenario"] == "crowd" and by[("b", 4)]["scenario"] == "unlabeled"
    texts = ds.frame_texts()
    assert len(texts) == 16 and texts[3] == "a person ahead" and texts[8 + 4] == "clear"
    assert plugin.info.scenarios == ("crowd", "unlabeled")


def test_load_frames_modes(tmp_path):
    plugin = GNMDataset(val_fraction=0, root=str(small(tmp_path)), context=2)
    keys = {m: set(plugin.split("train", load_frames=m)[0]) for m in ("both", "past", "future", "none")}
    assert {"past_frames", "future_frames"} <= keys["both"]
    assert "past_frames" in keys["past"] and "future_frames" not in keys["past"]
    assert "future_frames" in keys["future"] and "past_frames" not in keys["future"]
    assert not keys["none"] & {"past_frames", "future_frames"} and "future_waypoints" in keys["none"]
    # the goal image goes with the observation (past frames); every mode has its frame id
    assert "goal_image" in keys["both"] and "goal_image" in keys["past"]
    assert not (keys["future"] | keys["none"]) & {"goal_image"}
    assert all({"goal_frame_id", "goal_offset", "future_actions"} <= k for k in keys.values())
    with pytest.raises(UserError, match="load_frames"):
        plugin.split("train", load_frames="all")


def test_image_size_resizes_on_load(tmp_path):
    root = small(tmp_path)
    for cache in (True, False):
        s = GNMDataset(val_fraction=0, root=str(root), context=2, image_size=[8, 12], cache_frames=cache).split("train")[0]
        assert s["past_frames"].shape == (3, 3, 8, 12)


def test_too_short_and_empty_splits(tmp_path):
    root = make(tmp_path / "ds", {"a": line(6, 0.0)}, {"train": ["a"], "test": []})
    with pytest.raises(UserError, match="no window of 11 frames"):
        GNMDataset(val_fraction=0, root=str(root), context=5, goal="horizon").split("train")
    with pytest.raises(UserError, match="no window of 12 frames"):  # beyond needs a step past the horizon
        GNMDataset(val_fraction=0, root=str(root), context=5).split("train")
    with pytest.raises(UserError, match="lists no trajectories"):
        GNMDataset(val_fraction=0, root=str(root), context=1).split("test")


# ----------------------------------------------------------------------------- decoded-frame cache

def test_frame_cache_matches_decoding_and_is_reused(tmp_path, monkeypatch):
    root = small(tmp_path)
    cached = GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    plain = GNMDataset(val_fraction=0, root=str(root), context=2, cache_frames=False).split("train")
    for i in (0, len(cached) - 1):
        assert torch.equal(cached[i]["past_frames"], plain[i]["past_frames"])
        assert torch.equal(cached[i]["future_frames"], plain[i]["future_frames"])
    frames_dir = tmp_path / "cache" / "frames"
    assert len(list(frames_dir.glob("*.u8"))) == 1 and len(list(frames_dir.glob("*.json"))) == 1
    assert not list(frames_dir.glob(".*tmp*"))  # written atomically: no temp files left

    def boom(*a, **k):
        raise AssertionError("decoded a JPEG although the frame cache exists")

    monkeypatch.setattr(gnm, "decode_image", boom)
    monkeypatch.setattr(gnm, "verify_image", boom)  # the scan is cached too
    again = GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    assert torch.equal(again[0]["past_frames"], cached[0]["past_frames"])


def test_frame_cache_is_keyed_by_content_and_size(tmp_path):
    root = small(tmp_path)
    GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    GNMDataset(val_fraction=0, root=str(root), context=2, image_size=[8, 8]).split("train")
    GNMDataset(val_fraction=0, root=str(root), context=3).split("train")  # same frames: no new cache
    assert len(list((tmp_path / "cache" / "frames").glob("*.u8"))) == 2
    frame = np.full((SIZE, SIZE, 3), 200, np.uint8)
    from PIL import Image

    Image.fromarray(frame).save(root / "crowd_0000" / "0.jpg")
    ds = GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    assert frame_code(ds.frames([0])[0]) == 200
    assert len(list((tmp_path / "cache" / "frames").glob("*.u8"))) == 3


def test_dataloader_workers_reopen_the_memmap(tmp_path):
    dm = N2NDataModule(GNMDataset(val_fraction=0, root=str(small(tmp_path)), context=2), batch_size=4, num_workers=2)
    batches = list(dm.train_dataloader())
    assert sum(len(b["traj"]) for b in batches) == len(dm.split_dataset("train"))


# ----------------------------------------------------------------------------- bad data

def _damage(root: Path, name: str, kind: str) -> None:
    tdir = root / name
    pkl = tdir / "traj_data.pkl"
    T = len(list(tdir.glob("*.jpg")))
    if kind == "corrupt_image":
        (tdir / "2.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    elif kind == "truncated_image":
        data = (tdir / "2.jpg").read_bytes()
        (tdir / "2.jpg").write_bytes(data[: len(data) // 2])
    elif kind == "missing_image":
        (tdir / "2.jpg").unlink()
    elif kind == "missing_pkl":
        pkl.unlink()
    elif kind == "truncated_pkl":
        pkl.write_bytes(pkl.read_bytes()[:30])
    elif kind == "nan_positions":
        pos = np.zeros((T, 2))
        pos[3] = np.nan
        pkl.write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(T)}))
    elif kind == "length_mismatch":
        pkl.write_bytes(pickle.dumps({"position": np.zeros((T + 2, 2)), "yaw": np.zeros(T + 2)}))
    elif kind == "malicious_pkl":
        class Evil:
            def __reduce__(self):
                return (print, ("pwned",))

        pkl.write_bytes(pickle.dumps({"position": np.zeros((T, 2)), "yaw": np.zeros(T), "x": Evil()}))
    else:
        raise ValueError(kind)


BAD_KINDS = ["corrupt_image", "truncated_image", "missing_image", "missing_pkl", "truncated_pkl",
             "nan_positions", "length_mismatch", "malicious_pkl"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_trajectories_are_skipped_with_a_warning(tmp_path, kind):
    root = small(tmp_path, n_train=5, n_test=1)
    for name in ("crowd_0001", "crowd_0003"):
        _damage(root, name, kind)
    with pytest.warns(DataWarning, match=r"skipped 2 of 5 trajectories with problems.*n2n data check"):
        ds = GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    assert {t.name for t in ds.trajectories} == {"crowd_0000", "crowd_0002", "crowd_0004"}
    assert {ds[i]["traj"] for i in range(len(ds))} == {"crowd_0000", "crowd_0002", "crowd_0004"}
    assert ds.num_frames == 3 * 14
    with pytest.warns(DataWarning, match="skipped 2 of 5"):  # warned again from the cached scan
        GNMDataset(val_fraction=0, root=str(root), context=2).split("train")


@pytest.mark.parametrize("kind", ["corrupt_image", "nan_positions", "malicious_pkl"])
def test_strict_refuses_bad_trajectories(tmp_path, kind):
    root = small(tmp_path, n_train=4, n_test=1)
    _damage(root, "crowd_0002", kind)
    with pytest.raises(UserError, match=r"1 of 4 trajectories with problems.*crowd_0002.*n2n data check"):
        GNMDataset(val_fraction=0, root=str(root), context=2, strict=True).split("train")


def test_missing_trajectory_folder_is_skipped(tmp_path):
    root = small(tmp_path)
    (root / "data_splits" / "train" / "traj_names.txt").write_text("crowd_0000\nghost\n")
    with pytest.warns(DataWarning, match="skipped 1 of 2"):
        ds = GNMDataset(val_fraction=0, root=str(root), context=2).split("train")
    assert [t.name for t in ds.trajectories] == ["crowd_0000"]


def test_all_bad_is_an_error(tmp_path):
    root = small(tmp_path, n_train=1, n_test=1)
    _damage(root, "crowd_0000", "missing_pkl")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        with pytest.raises(UserError, match="no usable trajectory"):
            GNMDataset(val_fraction=0, root=str(root), context=2).split("train")


# ----------------------------------------------------------------------------- no leakage

def test_no_test_trajectory_leaks_into_training(tmp_path):
    root = small(tmp_path, n_train=3, n_test=2)
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    train, test = plugin.split("train"), plugin.split("test")
    train_names = set(gnm.read_split(root, "train"))
    test_names = set(gnm.read_split(root, "test"))
    seen = {train[i]["traj"] for i in range(len(train))}
    assert seen == train_names and not seen & test_names
    assert {test[i]["traj"] for i in range(len(test))} == test_names
    # every train frame comes from a train trajectory (frame codes of test trajectories never show up)
    test_codes = {code(k, i) for k in (3, 4) for i in range(14)} - {code(k, i) for k in (0, 1, 2) for i in range(14)}
    train_codes = {frame_code(f) for f in train.frames(np.arange(train.num_frames))}
    assert not train_codes & test_codes
    with pytest.raises(UserError, match="no validation split.*never validates on test"):
        N2NDataModule(plugin, batch_size=5).val_split  # val_fraction 0, no val folder: no stage may validate
    carved = GNMDataset(root=str(root), context=2)
    dm = N2NDataModule(carved, batch_size=5)
    assert dm.val_split == "val"
    val = {t for b in dm.val_dataloader() for t in b["traj"]}
    fit = {t for b in dm.train_dataloader() for t in b["traj"]}
    assert val and fit and not val & fit and not (val | fit) & test_names and val | fit == train_names


def test_validation_is_carved_from_whole_training_trajectories_seeded_and_recorded(tmp_path):
    from n2n.data.validation import carve_validation

    root = small(tmp_path, n_train=8, n_test=2)
    train_names = gnm.read_split(root, "train")
    a, b = GNMDataset(root=str(root), context=2), GNMDataset(root=str(root), context=2)
    assert a.has_split("val") and a.split_names("val") == b.split_names("val")      # seeded: the same twice
    assert sorted(a.split_names("train") + a.split_names("val")) == sorted(train_names)
    assert not set(a.split_names("train")) & set(a.split_names("val"))
    other = GNMDataset(root=str(root), context=2, seed=5)
    assert other.fingerprint() != a.fingerprint()                                  # the carve is part of the data
    record = a.validation_source()
    assert record["source"] == "carved" and record["trajectories"] == a.split_names("val")
    assert "carved from train" in record["text"]
    # every scenario with two or more trajectories is validated; a single one stays in training
    carve = carve_validation([f"s{i}" for i in range(6)] + ["lonely"], {**{f"s{i}": "crowd" for i in range(3)},
                             **{f"s{i}": "intersection" for i in range(3, 6)}, "lonely": "frontal"}, 0.2, 0)
    scen = {n: ("crowd" if n in ("s0", "s1", "s2") else "intersection" if n.startswith("s") else "frontal")
            for n in carve.train + carve.val}
    assert {scen[n] for n in carve.val} == {"crowd", "intersection"} and "lonely" in carve.train
    # the folder's own val split wins, and a single training trajectory leaves no validation at all
    gnm.write_splits(root, {"val": [train_names[0]], "train": train_names[1:]})
    assert GNMDataset(root=str(root), context=2).validation_source()["source"] == "folder"
    one = small(tmp_path / "one", n_train=1, n_test=1)
    assert not GNMDataset(root=str(one), context=2).has_split("val")


BAGS = {"walk_a": 4, "walk_b": 3, "walk_c": 2, "walk_d": 1, "walk_e": 2}  # bag -> pieces (convert-bags' <bag>_<k>)


def bag_pieces() -> dict[str, str]:
    return {f"{bag}_{k}": bag for bag, n in BAGS.items() for k in range(n)}


def test_the_carve_keeps_each_recording_on_one_side():
    from n2n.data.validation import carve_validation

    pieces = bag_pieces()
    names = list(pieces)
    split_a_bag = 0
    for seed in range(20):
        carve = carve_validation(names, {}, 0.3, seed, recordings=pieces)
        val_bags = {pieces[n] for n in carve.val}
        assert not val_bags & {pieces[n] for n in carve.train}, seed          # no bag on both sides
        assert len(val_bags) == round(len(BAGS) * 0.3) == carve.recordings   # the fraction counts recordings
        plain = carve_validation(names, {}, 0.3, seed)                        # by trajectory, as before
        split_a_bag += bool({pieces[n] for n in plain.val} & {pieces[n] for n in plain.train})
    assert split_a_bag >= 10  # without the recordings, most seeds cut a bag in two
    assert "whole recordings (2 in val)" in carve.describe()
    # a recording counts under its first trajectory's scenario, and moves whole
    scen = {"walk_a_0": "crowd", "walk_a_1": "intersection", "walk_b_0": "crowd", "walk_c_0": "crowd"}
    vals = {carve_validation(["walk_a_0", "walk_a_1", "walk_b_0", "walk_c_0"], scen, 0.3, seed,
                             recordings={"walk_a_0": "a", "walk_a_1": "a"}).val for seed in range(10)}
    assert vals == {("walk_a_0", "walk_a_1"), ("walk_b_0",), ("walk_c_0",)}  # crowd: 3 recordings, one to val
    with pytest.raises(UserError, match="3 training trajectories from 1 recording: too few"):
        carve_validation(["x_0", "x_1", "x_2"], {}, 0.3, 0, recordings={f"x_{k}": "x" for k in range(3)})


def test_a_folder_without_recordings_carves_as_before():
    """Trajectories no recording names are their own: the carve (so the data fingerprint and every
    stored stage's hash) of such a folder is what it was before recordings were read."""
    from n2n.data.validation import carve_validation

    names = [f"t{i}" for i in range(10)]
    scen = {n: ("crowd" if i < 6 else "intersection") for i, n in enumerate(names)}
    carve = carve_validation(names, scen, 0.3, 7)
    assert carve.val == ("t3", "t5", "t7") and carve.recordings == 0
    assert carve_validation(names, scen, 0.3, 7, recordings={"t3": "t3"}) == carve
    assert carve.describe().endswith("whole trajectories, per scenario)")


def test_the_dataset_carves_by_convert_bags_records_and_recordings_json(tmp_path):
    from dataclasses import asdict

    from n2n.ingest.bags import BagResult
    from n2n.ingest.recordings import RECORDINGS, record_path

    pieces = bag_pieces()
    names = list(pieces)
    root = make(tmp_path / "ds", {n: random_walk(14, i) for i, n in enumerate(names)}, {"train": names})
    record_path(root, "x").parent.mkdir()
    for bag, n in BAGS.items():  # what convert_bag writes: its BagResult, with settings
        result = BagResult(bag, f"/bags/{bag}.bag", [f"{bag}_{k}" for k in range(n)], 14 * n)
        record_path(root, bag).write_text(json.dumps({**asdict(result), "settings": {}, "source_size": [640, 480]}))
    for seed in range(6):
        ds = GNMDataset(root=str(root), context=2, seed=seed)
        val, fit = ds.split_names("val"), ds.split_names("train")
        assert val and fit and not {pieces[n] for n in val} & {pieces[n] for n in fit}, seed
    assert "whole recordings" in ds.validation_source()["text"]
    # recordings.json groups what no bag record does, and wins over them for what it lists
    (root / RECORDINGS).write_text(json.dumps({"walk_d_0": "day1", "walk_e_0": "day1", "walk_e_1": "day1"}))
    for seed in range(6):
        ds = GNMDataset(root=str(root), context=2, seed=seed)
        val = set(ds.split_names("val"))
        assert {"walk_d_0", "walk_e_0", "walk_e_1"} <= val or not {"walk_d_0", "walk_e_0", "walk_e_1"} & val, seed


@pytest.mark.parametrize("content, message", [
    ("{not json", "not valid JSON"),
    ('["walk_a_0"]', "expected a JSON object {trajectory: recording}"),
    ('{"walk_a_0": 3}', "trajectory 'walk_a_0' has recording 3"),
    ('{"walk_a_0": " "}', "each value must be a non-empty string"),
])
def test_a_bad_recordings_file_is_a_user_error_naming_it(tmp_path, content, message):
    from n2n.ingest.recordings import RECORDINGS

    names = list(bag_pieces())[:4]
    root = make(tmp_path / "ds", {n: random_walk(14, i) for i, n in enumerate(names)}, {"train": names})
    (root / RECORDINGS).write_text(content)
    with pytest.raises(UserError, match=f"{RECORDINGS}: .*{message}"):
        GNMDataset(root=str(root), context=2).split_names("val")


def test_a_damaged_bag_record_is_a_user_error_naming_it(tmp_path):
    from n2n.ingest.recordings import record_path

    names = list(bag_pieces())[:4]
    root = make(tmp_path / "ds", {n: random_walk(14, i) for i, n in enumerate(names)}, {"train": names})
    record_path(root, "walk_a").parent.mkdir()
    record_path(root, "walk_a").write_text('{"name": "walk_a", "trajectories": "walk_a_0"}')
    with pytest.raises(UserError, match=r"walk_a\.json: not a convert-bags record"):
        GNMDataset(root=str(root), context=2).split_names("val")


def test_a_trajectory_in_train_and_test_is_refused(tmp_path):
    root = small(tmp_path, n_train=3, n_test=2)
    (root / "data_splits" / "test" / "traj_names.txt").write_text("crowd_0001\ncrowd_0004\n")
    with pytest.raises(UserError, match="both split 'train' and split 'test'.*crowd_0001"):
        GNMDataset(val_fraction=0, root=str(root), context=2).split("train")


# ----------------------------------------------------------------------------- plugins

def test_plugins_are_registered_with_typed_constructors():
    assert {"gnm", "synthetic"} <= set(registry.names("dataset"))
    for name in ("gnm", "synthetic"):
        cls = registry.get("dataset", name)
        hints = typing.get_type_hints(cls.__init__)
        params = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
        assert all(p in hints for p in params), name
        assert set(registry.defaults("dataset", name)) <= set(params)
        assert registry.entry("dataset", name).card.description


def test_constructor_reads_no_data(tmp_path):
    plugin = registry.build("dataset", "gnm", root=str(tmp_path / "does-not-exist"))
    with pytest.raises(UserError, match="no splits found"):
        plugin.split("train")
    with pytest.raises(UserError, match="data.root: missing required value for dataset 'gnm'"):
        load_experiment(None, ["data.name=gnm"])  # the schema checks it, before any plugin is built
    with pytest.raises(UserError, match="context"):
        GNMDataset(val_fraction=0, root="x", context=0)
    with pytest.raises(UserError, match="image_size"):
        GNMDataset(val_fraction=0, root="x", image_size=[16])


def test_fingerprint_tracks_content_and_params(tmp_path):
    root = small(tmp_path, narrations={("crowd_0000", 3): "hi"})
    fp = GNMDataset(val_fraction=0, root=str(root)).fingerprint()
    assert GNMDataset(val_fraction=0, root=str(root)).fingerprint() == fp
    assert GNMDataset(val_fraction=0, root=str(root), context=3).fingerprint() != fp
    assert GNMDataset(val_fraction=0, root=str(root), normalize=True, metric_waypoint_spacing=0.3).fingerprint() != fp
    (root / "narrations.jsonl").write_text(json.dumps({"traj": "crowd_0000", "frame": 3, "text": "ho"}) + "\n")
    fp2 = GNMDataset(val_fraction=0, root=str(root)).fingerprint()
    assert fp2 != fp
    pos, yaw = random_walk(14, 99)
    (root / "crowd_0001" / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": yaw}))
    assert GNMDataset(val_fraction=0, root=str(root)).fingerprint() != fp2


def test_info(tmp_path):
    root = small(tmp_path, meta={"fps": 4, "metric_waypoint_spacing": 0.25}, scenarios={"crowd_0000": "crowd"})
    info = GNMDataset(val_fraction=0, root=str(root), context=5, stride=2).info
    assert info.fps == 4 and info.sample_fps == 2 and info.metric_waypoint_spacing == 0.25
    assert info.splits == ("test", "train") and info.scenarios == ("crowd", "unlabeled") and info.horizon == 5


def test_synthetic_plugin_generates_into_the_cache_dir(tmp_path, monkeypatch):
    synth = pytest.importorskip("n2n.sim.synth", reason="the generator is not part of this build yet")
    calls = []
    real = synth.synthesize

    def short(**kw):  # the plugin's call, with episodes capped so the test stays fast
        calls.append(kw)
        return real(**kw, max_seconds=2.0)

    monkeypatch.setattr(synth, "synthesize", short)
    plugin = registry.build("dataset", "synthetic", episodes_per_scenario=1, image_size=[16, 16], context=2, workers=1)
    assert plugin.target().parent == tmp_path / "cache" / "datasets"
    assert plugin.target().name.startswith("synthetic-")
    ds = plugin.split("train")
    assert plugin.root == plugin.target() and (plugin.root / "dataset.yaml").is_file()
    s = ds[0]
    assert s["past_frames"].shape[-2:] == (16, 16)
    assert len(calls) == 1 and calls[0]["out"] == plugin.target() and calls[0]["image_size"] == (16, 16)
    again = registry.build("dataset", "synthetic", episodes_per_scenario=1, image_size=[16, 16], context=2)
    assert again.split("train")[0]["traj"] == s["traj"] and len(calls) == 1  # generated once
    other = registry.build("dataset", "synthetic", episodes_per_scenario=2, image_size=[16, 16])
    assert other.target() != plugin.target()
    with pytest.raises(UserError, match="generated with episodes_per_scenario=1"):
        registry.build("dataset", "synthetic", episodes_per_scenario=2, image_size=[16, 16],
                       root=str(plugin.root)).split("train")


# ----------------------------------------------------------------------------- DataModule

def test_collate_keeps_strings_and_none_texts():
    samples = [{"goal": torch.zeros(2), "text": None, "traj": "a", "frame": 3},
               {"goal": torch.ones(2), "text": "hi", "traj": "b", "frame": 4}]
    batch = collate_samples(samples)
    assert batch["goal"].shape == (2, 2) and batch["text"] == [None, "hi"] and batch["traj"] == ["a", "b"]
    assert batch["frame"].tolist() == [3, 4] and batch["frame"].dtype == torch.int64


def test_datamodule_batches(tmp_path):
    root = small(tmp_path, narrations={("crowd_0000", 2): "someone"})
    dm = N2NDataModule({"name": "gnm", "root": str(root), "context": 2}, batch_size=4)
    assert dm.num_workers == (0 if not torch.cuda.is_available() else dm.num_workers)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["past_frames"].shape == (4, 3, 3, SIZE, SIZE) and batch["future_waypoints"].shape == (4, 2, 2)
    assert isinstance(batch["text"], list) and len(batch["text"]) == 4
    assert isinstance(batch["scenario"], list) and batch["index"].dtype == torch.int64
    val = next(iter(dm.val_dataloader()))
    assert set(val["traj"]) <= set(gnm.read_split(root, "train")) - set(dm.dataset.split_names("train"))
    # a val split, when present, is used for validation
    gnm.write_splits(root, {"val": ["crowd_0004"], "test": ["crowd_0003"]})
    dm2 = N2NDataModule(GNMDataset(val_fraction=0, root=str(root), context=2), batch_size=4, load_frames="none")
    assert dm2.val_split == "val"
    b = next(iter(dm2.val_dataloader()))
    assert set(b["traj"]) == {"crowd_0004"} and "past_frames" not in b


def _same_batch(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key, want in b.items():
        got = a[key]
        if isinstance(want, torch.Tensor):
            assert got.dtype == want.dtype and got.shape == want.shape and torch.equal(got, want), key
            assert got.is_contiguous(), key
        else:
            assert got == want, key


@pytest.mark.parametrize("load_frames", ["both", "past", "future", "none"])
@pytest.mark.parametrize("goal", ["beyond", "horizon", "random"])
def test_a_batch_fetched_at_once_equals_its_samples_collated(tmp_path, load_frames, goal):
    """The DataLoader's batched fetch (one frame read, vectorised poses) is the per-sample path."""
    root = small(tmp_path, n_train=4, T=24, narrations={("crowd_0001", 9): "someone left"})
    ds = GNMDataset(val_fraction=0, root=str(root), context=2, stride=2, goal=goal, action_horizon=4,
                    metric_waypoint_spacing=0.5).split("train", load_frames=load_frames)
    keys = [(len(ds) - 1, 3), 0, (5, 1), (2, 0), (5, 2)]
    _same_batch(ds.__getitems__(keys), collate_samples([ds[k] for k in keys]))
    with pytest.raises(IndexError, match="out of range"):
        ds.__getitems__([0, len(ds)])


def test_batched_fetch_attaches_feature_tables_and_sample_rows(tmp_path):
    from n2n.data.cache import FeatureTable
    from n2n.data.datamodule import WithFeatures
    from n2n.data.tables import WithSampleRows

    root = small(tmp_path, n_train=3, T=16)
    base = GNMDataset(val_fraction=0, root=str(root), context=2).split("train", load_frames="past")
    rng = np.random.default_rng(0)
    tables = {}
    for name in ("vision", "past_vision", "text"):
        path = tmp_path / f"{name}.npy"
        np.save(path, rng.normal(size=(base.num_frames, 3)).astype(np.float16))
        tables[name] = FeatureTable(path, name, "train", "vision", {"shape": [base.num_frames, 3]})
    rows = rng.normal(size=(len(base), 4)).astype(np.float32)
    ds = WithSampleRows(WithFeatures(base, tables), "teacher_ctx", rows)
    keys = [4, (1, 2), 0]
    batch = ds.__getitems__(keys)
    _same_batch(batch, collate_samples([ds[k] for k in keys]))
    assert batch["future_feats"].shape == (3, 2, 3) and batch["text_feats"].shape == (3, 3)
    # the DataLoader takes the batched path, and its batches are the per-sample ones
    dm = N2NDataModule(GNMDataset(val_fraction=0, root=str(root), context=2), batch_size=4)
    loader = dm.train_dataloader()
    fetched = next(iter(loader))
    keys = list(next(iter(loader.batch_sampler)))
    _same_batch(fetched, collate_samples([dm.split_dataset("train")[k] for k in keys]))


def test_epoch_sampler_is_seeded_and_follows_epochs():
    s = EpochSampler(10, shuffle=True, seed=3)
    first = list(s)
    assert sorted(i for i, _ in first) == list(range(10)) and {e for _, e in first} == {0}
    assert list(EpochSampler(10, shuffle=True, seed=3)) == first
    s.set_epoch(1)
    second = list(s)
    assert {e for _, e in second} == {1} and [i for i, _ in second] != [i for i, _ in first]
    fixed = EpochSampler(4, shuffle=False, per_epoch=False)
    fixed.set_epoch(5)
    assert list(fixed) == [(0, 0), (1, 0), (2, 0), (3, 0)]
