"""MCAP recordings of closed-loop episodes: standard ROS 2 schemas, and the round trip through
`n2n data convert-bags` back to the simulator's poses and frames, then training on them."""
from __future__ import annotations

import io
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from fixtures import baseline_overrides
from n2n.cli import main
from n2n.deploy.closed_loop import ExpertDriver, run_episode
from n2n.deploy.mcap_recording import EpisodeRecorder
from n2n.errors import UserError
from n2n.ingest import gnm
from n2n.ingest.bags import convert_bags, options_for
from n2n.ingest.safe_pickle import load_traj_data
from n2n.sim.camera import CameraModel
from n2n.sim.world import STEPS_PER_FRAME

ROOT = Path(__file__).resolve().parents[1]
GNM_CARD = ROOT / "experiments" / "baselines" / "cpu" / "gnm.yaml"
TOPICS = {"/camera/image/compressed": "sensor_msgs/msg/CompressedImage", "/odom": "nav_msgs/msg/Odometry",
          "/cmd_vel": "geometry_msgs/msg/Twist", "/pedestrians": "visualization_msgs/msg/MarkerArray",
          "/goal_pose": "geometry_msgs/msg/PoseStamped", "/walls": "visualization_msgs/msg/MarkerArray"}


def mcap_records(path: Path) -> tuple[bytes, list[tuple[str, str]], set[str]]:
    """The file's profile, its schemas (name, encoding) and its channels' message encodings, read
    from the MCAP records themselves (the spec's Header, Schema and Channel records)."""
    import struct

    data = path.read_bytes()
    assert data[:8] == b"\x89MCAP0\r\n" and data[-8:] == b"\x89MCAP0\r\n"
    pos, profile, schemas, encodings = 8, b"", [], set()

    def string(b: bytes, at: int) -> tuple[str, int]:
        n = struct.unpack_from("<I", b, at)[0]
        return b[at + 4:at + 4 + n].decode(), at + 4 + n

    while pos < len(data) - 8:
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = data[pos + 9:pos + 9 + length]
        if op == 0x01:                      # Header: profile, library
            profile = string(body, 0)[0].encode()
        elif op == 0x03:                    # Schema: id, name, encoding, data
            name, at = string(body, 2)
            schemas.append((name, string(body, at)[0]))
        elif op == 0x04:                    # Channel: id, schema id, topic, message encoding, metadata
            _, at = string(body, 4)
            encodings.add(string(body, at)[0])
        pos += 9 + length
    return profile, schemas, encodings


def test_sim_record_writes_standard_ros2_schemas_that_foxglove_reads(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["sim", "--expert", "--scenario", "crowd", "--episodes", "1", "--max-time", "1.5",
                 "--record", str(out), "--no-progress"]) == 0
    assert f"MCAP recordings: {out}/" in capsys.readouterr().out
    bags = sorted(out.iterdir())
    assert [b.name for b in bags] == ["expert_crowd_10000"]          # named as the videos; no temp left
    bag = bags[0]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["relative_file_paths"] == ["expert_crowd_10000.mcap"]
    profile, schemas, encodings = mcap_records(bag / "expert_crowd_10000.mcap")
    assert profile == b"ros2" and encodings == {"cdr"}
    assert {e for _, e in schemas} == {"ros2msg"} and {n for n, _ in schemas} == set(TOPICS.values())

    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        counts = {c.topic: c.msgcount for c in reader.connections}
        stamps, people = [], []
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/odom":
                stamps.append(t)
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t and msg.header.frame_id == "odom"
            if conn.topic == "/pedestrians":
                people.append(msg.markers)
    # 15 steps of 0.1 s and the final pose; a frame every STEPS_PER_FRAME steps (0, 0.5, 1.0, 1.5 s);
    # simulated time from 0
    assert counts["/odom"] == 16 and counts["/cmd_vel"] == 15 and counts["/camera/image/compressed"] == 4
    assert stamps == [k * 100_000_000 for k in range(16)]
    assert people[0][0].action == 3 and all(m.type == 3 and m.scale.z > 1.0 for m in people[0][1:])


def record(tmp_path: Path, seed: int, max_time: float, cam: CameraModel) -> tuple[Path, np.ndarray, list[np.ndarray]]:
    """An expert episode recorded to MCAP, with its poses and the frames the simulator rendered."""

    class Keeping(EpisodeRecorder):
        frames: list[np.ndarray] = []

        def step(self, ep, driver, v, w):
            if ep.steps % STEPS_PER_FRAME == 0:
                self.frames.append(ep.render(self.camera))
            super().step(ep, driver, v, w)

        def finish(self, ep):
            if ep.steps % STEPS_PER_FRAME == 0:
                self.frames.append(ep.render(self.camera))
            return super().finish(ep)

    rec = Keeping(tmp_path / "bags" / f"ep{seed}", cam)
    rec.frames = []
    res = run_episode(ExpertDriver(), "frontal_approach", seed, max_time=max_time, camera=cam, recorder=rec)
    return rec.path, res.trajectory, rec.frames


@pytest.mark.slow
def test_round_trip_sim_to_mcap_to_gnm_to_training(tmp_path):
    cam = CameraModel.default((36, 48))
    episodes = [record(tmp_path, seed, 8.0, cam) for seed in (10000, 10001, 10002)]
    out = tmp_path / "gnm"
    opts = options_for("n2n", None, None, rate=2.0, image_size=(36, 48), max_gap=0.05)
    s = convert_bags(tmp_path / "bags", out, opts, test_fraction=0.34, progress=False)
    assert s.converted == 3 and not s.failed
    for path, traj, frames in episodes:
        (piece,) = [p for p in out.iterdir() if p.name.startswith(path.name + "_")]
        data = load_traj_data(piece / gnm.TRAJ_DATA)
        n = len(data["position"])
        assert n == len(frames) == 17      # 0..8 s at 2 Hz: the robot drove forward all along
        sim = traj[::STEPS_PER_FRAME][:n]
        np.testing.assert_allclose(data["position"], sim[:, :2], rtol=0, atol=1e-9)   # float64 all the way
        np.testing.assert_allclose(np.angle(np.exp(1j * (data["yaw"] - sim[:, 2]))), 0, atol=1e-9)
        for i in (0, n // 2, n - 1):       # twice JPEG (95): the recording's and the converter's
            got = np.asarray(Image.open(piece / f"{i}.jpg").convert("RGB"), dtype=float)
            assert got.shape == frames[i].shape
            assert np.abs(got - frames[i]).mean() < 4.0
    # and a policy trains on it
    assert main(["run", str(GNM_CARD), *baseline_overrides(out, "gnm", epochs=1, batch_size=8),
                 "--out", str(tmp_path / "runs")]) == 0
    assert list((tmp_path / "runs").rglob("model.pt"))


def test_convert_bags_takes_a_recordings_mcap_file_and_explains_a_bare_one(tmp_path):
    cam = CameraModel.default((36, 48))
    path, traj, _ = record(tmp_path, 10000, 6.0, cam)
    opts = options_for("n2n", None, None, rate=2.0, image_size=(36, 48), max_gap=0.05)
    s = convert_bags(path / f"{path.name}.mcap", tmp_path / "gnm", opts, test_fraction=0.0, progress=False)
    assert s.converted == 1 and s.frames == 13
    bare = tmp_path / "bare.mcap"
    shutil.copy(path / f"{path.name}.mcap", bare)
    with pytest.raises(UserError, match="without the metadata.yaml .* `ros2 bag reindex FOLDER -s mcap`"):
        convert_bags(bare, tmp_path / "gnm2", opts, progress=False)


def test_a_recording_is_never_overwritten_and_an_aborted_one_leaves_nothing(tmp_path):
    cam = CameraModel.default((36, 48))
    rec = EpisodeRecorder(tmp_path / "r", cam)
    rec.abort()
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "r").mkdir()
    with pytest.raises(UserError, match="exists already"):
        EpisodeRecorder(tmp_path / "r", cam)


def test_a_policys_episode_records_its_plans(tmp_path):
    from fixtures import fake_run
    from test_navigator import _student, tiny_cfg

    cfg = tiny_cfg()
    run = fake_run(tmp_path / "tiny-run", cfg, _student(cfg).state_dict())
    assert main(["sim", str(run), "--scenario", "crowd", "--episodes", "1", "--max-time", "1.5", "--capture", "0",
                 "--record", str(tmp_path / "rec"), "--no-progress", "--threads", "1"]) == 0
    from rosbags.highlevel import AnyReader

    with AnyReader([tmp_path / "rec" / "tiny-run_crowd_10000"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        plans = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == "/n2n/plan"]
    assert counts["/n2n/plan"] == 3 and counts["/camera/image/compressed"] == 4   # plans at 0, 0.5, 1.0 s
    assert all(len(p.poses) == 5 and p.header.frame_id == "odom" for p in plans)
