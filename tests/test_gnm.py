"""GNM-format reading: the restricted unpickler, split layouts, extras, trajectory scanning."""
from __future__ import annotations

import json
import os
import pickle
import subprocess

import numpy as np
import pytest

from n2n.ingest import gnm
from n2n.ingest.safe_pickle import load_traj_data, restricted_load
from n2n.errors import UserError


def frames(T: int, size: int = 16) -> list[np.ndarray]:
    return [np.full((size, size, 3), (7 * i) % 256, np.uint8) for i in range(T)]


def write_pkl(path, obj, protocol=pickle.DEFAULT_PROTOCOL):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


# ----------------------------------------------------------------------------- restricted unpickler

@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_numpy_dicts_load_under_every_protocol(tmp_path, protocol):
    obj = {"position": np.arange(10.0).reshape(5, 2), "yaw": np.linspace(0, 1, 5)[:, None],
           "scale": np.float64(0.5), "ids": [1, 2, (3, 4)], "name": "x"}
    data = load_traj_data(write_pkl(tmp_path / "traj_data.pkl", obj, protocol))
    assert data["position"].shape == (5, 2) and data["position"].dtype == np.float64
    assert data["yaw"].shape == (5,)  # (T, 1) is normalised
    assert data["scale"] == 0.5 and data["ids"] == [1, 2, (3, 4)]


def test_float32_lists_and_xyz_positions_are_normalised(tmp_path):
    obj = {"position": np.zeros((4, 3), np.float32), "yaw": [0.0, 0.1, 0.2, 0.3]}
    data = load_traj_data(write_pkl(tmp_path / "traj_data.pkl", obj))
    assert data["position"].shape == (4, 2) and data["yaw"].dtype == np.float64


class _SystemCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w').close()",))


class _PopenCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (subprocess.Popen, (["touch", str(self.marker)],))


@pytest.mark.parametrize("payload,refused", [(_SystemCall, "system"), (_EvalCall, "builtins.eval"),
                                             (_PopenCall, "subprocess.Popen")])
@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_malicious_pickle_is_refused_and_never_runs(tmp_path, payload, refused, protocol):
    marker = tmp_path / "pwned"
    path = write_pkl(tmp_path / "traj_data.pkl",
                     {"position": np.zeros((2, 2)), "yaw": np.zeros(2), "x": payload(marker)}, protocol)
    with pytest.raises(UserError) as err:
        load_traj_data(path)
    msg = str(err.value)
    assert str(path) in msg and "refused pickle global" in msg and refused in msg
    assert "\n" not in msg
    assert not marker.exists()


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="missing"):
        load_traj_data(tmp_path / "nope" / "traj_data.pkl")


def test_truncated_file(tmp_path):
    path = write_pkl(tmp_path / "traj_data.pkl", {"position": np.zeros((50, 2)), "yaw": np.zeros(50)})
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(UserError, match="truncated") as err:
        load_traj_data(path)
    assert str(path) in str(err.value)


def test_garbage_file(tmp_path):
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(b"this is not a pickle at all")
    with pytest.raises(UserError, match=str(path)):
        restricted_load(path)


@pytest.mark.parametrize("obj,match", [
    ({"pos": np.zeros((3, 2)), "yaw": np.zeros(3)}, "missing key.*'position'"),
    ({"position": np.zeros((3, 2))}, "missing key.*'yaw'"),
    ([1, 2, 3], "expected a dict"),
    ({"position": np.zeros(3), "yaw": np.zeros(3)}, r"shape \(T, 2\)"),
    ({"position": np.zeros((3, 2)), "yaw": np.zeros((3, 2))}, r"shape \(T,\)"),
    ({"position": np.zeros((3, 2)), "yaw": np.zeros(4)}, "3 rows but 'yaw' has 4"),
    ({"position": np.zeros((0, 2)), "yaw": np.zeros(0)}, "empty"),
    ({"position": np.array([[0, 0], [np.nan, 1], [2, 2]]), "yaw": np.zeros(3)}, "NaN.*row 1"),
    ({"position": np.array([[0, 0], [1, 1], [np.inf, 2]]), "yaw": np.zeros(3)}, "inf.*row 2"),
    ({"position": np.zeros((3, 2)), "yaw": np.array([0, np.nan, 0])}, "'yaw' has NaN"),
    ({"position": [["a", "b"]], "yaw": [0]}, "not numeric"),
])
def test_bad_contents(tmp_path, obj, match):
    path = write_pkl(tmp_path / "traj_data.pkl", obj)
    with pytest.raises(UserError, match=match) as err:
        load_traj_data(path)
    assert str(err.value).startswith(str(path))


# ----------------------------------------------------------------------------- splits

def test_splits_in_data_splits(tmp_path):
    gnm.write_splits(tmp_path, {"train": ["a", "b", "a", ""], "test": ["c"]})
    assert gnm.available_splits(tmp_path) == ["test", "train"]
    assert gnm.read_split(tmp_path, "train") == ["a", "b"]


def test_splits_visualnav_layout(tmp_path):
    root = tmp_path / "scand"
    for split, names in {"train": ["a"], "test": ["b"]}.items():
        d = root / "data_splits" / "scand" / split
        d.mkdir(parents=True)
        (d / "traj_names.txt").write_text("\n".join(names) + "\n")
    assert gnm.read_split(root, "test") == ["b"]
    # a dataset name other than the folder's, when it is the only one
    os.rename(root / "data_splits" / "scand", root / "data_splits" / "scand_v2")
    assert gnm.read_split(root, "train") == ["a"]


def test_splits_from_explicit_split_dir(tmp_path):
    split_dir = tmp_path / "elsewhere" / "mydata"
    (split_dir / "train").mkdir(parents=True)
    (split_dir / "train" / "traj_names.txt").write_text("# comment\nx\n")
    assert gnm.read_split(tmp_path / "ds", "train", split_dir=split_dir) == ["x"]


def test_unknown_split_lists_valid_ones(tmp_path):
    gnm.write_splits(tmp_path, {"train": ["a"], "test": ["b"]})
    with pytest.raises(UserError, match="no split 'val'.*valid: test, train"):
        gnm.read_split(tmp_path, "val")


def test_no_splits_at_all(tmp_path):
    with pytest.raises(UserError, match="no splits found"):
        gnm.read_split(tmp_path, "train")


# ----------------------------------------------------------------------------- extras

def test_narrations_scenarios_meta(tmp_path):
    lines = [{"traj": "a", "frame": 0, "text": "hello", "parts": {"x": 1}}, {"traj": "a", "frame": 2, "text": "bye"},
             {"traj": "b", "frame": 1, "text": "b1"}, {"traj": "a", "frame": 0, "text": "hello again"}]
    (tmp_path / "narrations.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n\n")
    (tmp_path / "scenarios.json").write_text(json.dumps({"a": "crowd"}))
    (tmp_path / "dataset.yaml").write_text("fps: 2\nmetric_waypoint_spacing: 0.4\n")
    assert gnm.read_narrations(tmp_path) == {"a": {0: "hello again", 2: "bye"}, "b": {1: "b1"}}
    assert gnm.read_narrations(tmp_path, keep=["b"]) == {"b": {1: "b1"}}
    assert gnm.read_scenarios(tmp_path) == {"a": "crowd"}
    assert gnm.read_meta(tmp_path)["metric_waypoint_spacing"] == 0.4


def test_extras_are_optional(tmp_path):
    assert gnm.read_narrations(tmp_path) == {} and gnm.read_scenarios(tmp_path) == {} and gnm.read_meta(tmp_path) == {}


def test_bad_narration_line_names_file_and_line(tmp_path):
    (tmp_path / "narrations.jsonl").write_text('{"traj": "a", "frame": 0, "text": "ok"}\n{"traj": "a"}\n')
    with pytest.raises(UserError, match=r"narrations.jsonl:2: bad narration line"):
        gnm.read_narrations(tmp_path)


def test_bad_scenarios_and_meta(tmp_path):
    (tmp_path / "scenarios.json").write_text("[1, 2]")
    (tmp_path / "dataset.yaml").write_text("fps: [unclosed\n")
    with pytest.raises(UserError, match="scenarios.json: expected a mapping"):
        gnm.read_scenarios(tmp_path)
    with pytest.raises(UserError, match="dataset.yaml: not valid YAML"):
        gnm.read_meta(tmp_path)


# ----------------------------------------------------------------------------- trajectories

def test_write_and_load_trajectory(tmp_path):
    pos = np.cumsum(np.ones((6, 2)), axis=0)
    gnm.write_trajectory(tmp_path, "crowd_0000", pos, np.zeros(6), frames(6))
    traj = gnm.load_trajectory(tmp_path, "crowd_0000", scenario="crowd", texts={1: "t"})
    assert len(traj) == 6 and traj.scenario == "crowd" and traj.texts == {1: "t"}
    assert [p.name for p in traj.image_paths] == [f"{i}.jpg" for i in range(6)]
    np.testing.assert_array_equal(traj.positions, pos)
    img = gnm.decode_image(traj.image_paths[3])
    assert img.shape == (3, 16, 16) and img.dtype == np.uint8 and abs(int(img.mean()) - 21) <= 2
    assert gnm.decode_image(traj.image_paths[3], (8, 12)).shape == (3, 8, 12)


def test_scan_finds_corrupt_missing_and_extra_images(tmp_path):
    gnm.write_trajectory(tmp_path, "t", np.zeros((5, 2)), np.zeros(5), frames(5))
    ok, problems = gnm.scan_trajectory(tmp_path, "t")
    assert ok is not None and problems == []
    (tmp_path / "t" / "2.jpg").write_bytes(b"not a jpeg")
    data = (tmp_path / "t" / "3.jpg").read_bytes()
    (tmp_path / "t" / "3.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "t" / "4.jpg").unlink()
    traj, problems = gnm.scan_trajectory(tmp_path, "t")
    assert traj is None
    by_path = {p.path: p.message for p in problems}
    assert "corrupt image" in by_path[str(tmp_path / "t" / "2.jpg")]
    assert "corrupt image" in by_path[str(tmp_path / "t" / "3.jpg")]  # truncated
    assert "5 poses but 4 images" in by_path[str(tmp_path / "t" / "traj_data.pkl")]
    # presence-only scan does not decode
    _, quick = gnm.scan_trajectory(tmp_path, "t", decode=False)
    assert [p.path for p in quick] == [str(tmp_path / "t" / "traj_data.pkl")]


def test_scan_missing_folder_and_pkl(tmp_path):
    traj, problems = gnm.scan_trajectory(tmp_path, "ghost")
    assert traj is None and "does not exist" in problems[0].message
    gnm.write_trajectory(tmp_path, "t", np.zeros((3, 2)), np.zeros(3), frames(3))
    (tmp_path / "t" / "traj_data.pkl").unlink()
    traj, problems = gnm.scan_trajectory(tmp_path, "t")
    assert traj is None and problems[0].path.endswith("traj_data.pkl") and "missing" in problems[0].message
