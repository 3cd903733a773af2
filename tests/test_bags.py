"""`n2n data convert-bags`: small bags written with rosbags' own writers, converted and checked
against the odometry they were written from."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from n2n import registry
from n2n.cli import main
from n2n.ingest import gnm
from n2n.ingest.bags import Camera, convert_bags, crop_box, forward_pieces, options_for
from n2n.ingest.check import check_dataset
from n2n.ingest.safe_pickle import load_traj_data
from n2n.errors import UserError

rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

IMG, ODOM = "/image_raw/compressed", "/odom"
DT = 0.05          # odometry and images at 20 Hz; sampled down to 4 Hz


def trajectory(seconds: float, back: tuple[float, float] | None = None, w: float = 0.1):
    """Unicycle poses every DT: 1 m/s forward, -0.5 m/s inside `back`, turning at w rad/s."""
    x = y = yaw = 0.0
    out = []
    for k in range(int(round(seconds / DT))):
        t = k * DT
        out.append((t, x, y, yaw))
        v = -0.5 if back and back[0] <= t < back[1] else 1.0
        x, y, yaw = x + v * math.cos(yaw) * DT, y + v * math.sin(yaw) * DT, yaw + w * DT
    return out


def _jpeg(value: int, size=(64, 36)) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(np.full((size[1], size[0], 3), value, np.uint8)).save(buf, "JPEG")
    return np.frombuffer(buf.getvalue(), np.uint8)


class _Msgs:
    def __init__(self, ros2: bool):
        self.ros2 = ros2
        self.ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        self.T = self.ts.types

    def header(self, t: float):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)))
        if self.ros2:
            return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom")
        return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="odom")

    def odom(self, t, x, y, yaw):
        T = self.T
        v3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t), child_frame_id="base",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=v3, angular=v3), covariance=np.zeros(36)))

    def compressed(self, t, data):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t), format="jpeg", data=data)

    def raw_bgr(self, t, rgb, size=(64, 36)):
        arr = np.zeros((size[1], size[0], 3), np.uint8)
        arr[:] = rgb[::-1]
        return self.T["sensor_msgs/msg/Image"](header=self.header(t), height=size[1], width=size[0],
                                                encoding="bgr8", is_bigendian=0, step=size[0] * 3,
                                                data=arr.reshape(-1))

    def ser(self, msg, typ):
        return self.ts.serialize_cdr(msg, typ) if self.ros2 else self.ts.serialize_ros1(msg, typ)


def write_bag(path: Path, poses, *, ros2=False, image_topic=IMG, raw=False, odom_shift=0.0, bad_image_at=None):
    m = _Msgs(ros2)
    path.parent.mkdir(parents=True, exist_ok=True)
    if ros2:
        from rosbags.rosbag2 import Writer
        writer = Writer(path, version=9)
    else:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    img_type = "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage"
    t0 = 1000.0
    with writer as w:
        kw = {"typestore": m.ts}
        ci = w.add_connection(image_topic, img_type, **kw)
        co = w.add_connection(ODOM, "nav_msgs/msg/Odometry", **kw)
        for k, (t, x, y, yaw) in enumerate(poses):
            w.write(co, int((t0 + t + odom_shift) * 1e9), m.ser(m.odom(t0 + t, x, y, yaw), "nav_msgs/msg/Odometry"))
            if raw:
                img = m.raw_bgr(t0 + t, (200, 10, 10))
            else:
                data = np.frombuffer(b"not a jpeg", np.uint8) if k == bad_image_at else _jpeg(40 + k % 200)
                img = m.compressed(t0 + t, data)
            w.write(ci, int((t0 + t) * 1e9) + 1_000_000, m.ser(img, img_type))   # 1 ms after the pose
    return path


def run_cli(*args) -> int:
    return main(["data", "convert-bags", *map(str, args), "--no-progress"])


def test_conversion_matches_the_odometry_and_splits_at_backwards_motion(tmp_path):
    poses = trajectory(10.0, back=(4.0, 5.5))
    write_bag(tmp_path / "bags" / "walk.bag", poses)
    s = convert_bags(tmp_path / "bags", tmp_path / "out", options_for("scand-spot", None, None), progress=False)
    assert s.converted == 1 and not s.failed and s.trajectories == 2
    # 4 Hz from 20 Hz: every 5th pose, each image paired with the pose written 1 ms before it
    sampled = np.array(poses[::5])
    pieces = forward_pieces(sampled[:, 1:3], sampled[:, 3])
    assert len(pieces) == 2
    for k, (a, b) in enumerate(pieces):
        data = load_traj_data(tmp_path / "out" / f"walk_{k}" / gnm.TRAJ_DATA)
        np.testing.assert_allclose(data["position"], sampled[a:b, 1:3], atol=1e-9)
        np.testing.assert_allclose(data["yaw"], sampled[a:b, 3], atol=1e-9)
        assert len(gnm.image_files(tmp_path / "out" / f"walk_{k}")) == b - a
    # the cut is at the reversal: the first piece ends at t = 4 s, the second starts at 5.5 s
    assert sampled[pieces[0][1] - 1, 0] == pytest.approx(4.0) and sampled[pieces[1][0], 0] == pytest.approx(5.5)
    # every step of every piece moves forward
    for k in range(2):
        d = load_traj_data(tmp_path / "out" / f"walk_{k}" / gnm.TRAJ_DATA)
        step = np.diff(d["position"], axis=0)
        assert (step[:, 0] * np.cos(d["yaw"][:-1]) + step[:, 1] * np.sin(d["yaw"][:-1]) > 0).all()
    with Image.open(tmp_path / "out" / "walk_0" / "0.jpg") as im:
        assert im.size == (160, 120)


def test_yaw_from_quaternion_handles_every_quadrant():
    from n2n.ingest.bags import yaw_from_quaternion
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert yaw_from_quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw)


def test_raw_images_and_ros2_bags(tmp_path):
    poses = trajectory(4.0)
    write_bag(tmp_path / "bags" / "raw.bag", poses, raw=True)
    write_bag(tmp_path / "bags" / "ros2_run", poses, ros2=True)
    s = convert_bags(tmp_path / "bags", tmp_path / "out", options_for("scand", None, None), progress=False)
    assert not s.failed and s.converted == 2
    raw = np.asarray(Image.open(tmp_path / "out" / "raw_0" / "0.jpg"), float)
    assert raw[..., 0].mean() > 150 and raw[..., 2].mean() < 60         # bgr8 read as RGB
    d2 = load_traj_data(tmp_path / "out" / "ros2_run_0" / gnm.TRAJ_DATA)
    np.testing.assert_allclose(d2["position"], np.array(poses[::5])[:, 1:3], atol=1e-9)


def test_dataset_yaml_splits_rerun_check_and_gnm_plugin(tmp_path):
    for i in range(3):
        write_bag(tmp_path / "bags" / f"run{i}.bag", trajectory(3.5, w=0.05 * i))
    opts = options_for(None, IMG, ODOM, camera=Camera(intrinsics=(50.0, 50.0, 32.0, 18.0)))
    s = convert_bags(tmp_path / "bags", tmp_path / "out", opts, workers=2, progress=False)
    assert s.converted == 3 and s.train == 2 and s.test == 1
    out = tmp_path / "out"
    meta = yaml.safe_load((out / "dataset.yaml").read_text())
    assert meta["fps"] == 4.0
    steps = [np.linalg.norm(np.diff(load_traj_data(out / f"run{i}_0" / gnm.TRAJ_DATA)["position"], axis=0), axis=1)
             for i in range(3)]
    assert meta["metric_waypoint_spacing"] == pytest.approx(np.concatenate(steps).mean(), abs=1e-6)
    assert meta["metric_waypoint_spacing"] == pytest.approx(0.25, abs=0.01)      # 1 m/s at 4 Hz
    # 64x36 -> 48x36 centre crop (x0 = 8) -> 160x120: scale 10/3
    x0, _, cw, _ = crop_box(64, 36)
    assert (x0, cw) == (8, 48)
    assert meta["camera"]["fx"] == pytest.approx(50 * 160 / 48) and meta["camera"]["cx"] == pytest.approx((32 - 8) * 160 / 48)
    train, test = gnm.read_split(out, "train"), gnm.read_split(out, "test")
    assert not set(train) & set(test) and len(train) + len(test) == 3
    assert check_dataset(out).ok
    ds = registry.build("dataset", "gnm", root=str(out), context=2, normalize=True)
    assert ds.info.fps == 4.0 and ds.info.metric_waypoint_spacing == meta["metric_waypoint_spacing"]
    train_set = ds.split("train")
    assert len(train_set) > 0 and train_set[0] is not None
    # a rerun skips every converted bag and touches none of its files
    stamp = (out / "run0_0" / "0.jpg").stat().st_mtime_ns
    again = convert_bags(tmp_path / "bags", out, opts, progress=False)
    assert again.converted == 0 and again.skipped == 3
    assert (out / "run0_0" / "0.jpg").stat().st_mtime_ns == stamp
    with pytest.raises(UserError, match="different settings"):
        convert_bags(tmp_path / "bags", out, options_for(None, IMG, ODOM, rate=2.0), progress=False)


def test_limit_converts_the_first_bags(tmp_path):
    for i in range(3):
        write_bag(tmp_path / "bags" / f"b{i}.bag", trajectory(3.0))
    s = convert_bags(tmp_path / "bags", tmp_path / "out", options_for("scand", None, None), limit=2, progress=False)
    assert s.bags == 2 and sorted(p.name for p in (tmp_path / "out").glob("b*")) == ["b0_0", "b1_0"]


def test_bad_bags_are_skipped_and_reported(tmp_path, capsys):
    bags = tmp_path / "bags"
    good = write_bag(bags / "a_good.bag", trajectory(3.0))
    write_bag(bags / "b_topic.bag", trajectory(3.0), image_topic="/image_raw/compresed")
    write_bag(bags / "c_far.bag", trajectory(3.0), odom_shift=100.0)
    write_bag(bags / "d_badjpeg.bag", trajectory(3.0), bad_image_at=10)   # a sampled frame (every 5th)
    data = good.read_bytes()
    (bags / "e_truncated.bag").write_bytes(data[: len(data) // 2])
    (bags / "f_garbage.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    s = convert_bags(bags, tmp_path / "out", options_for("scand-spot", None, None), progress=False)
    errors = {r.name: r.error for r in s.failed}
    assert s.converted == 1 and set(errors) == {"b_topic", "c_far", "d_badjpeg", "e_truncated", "f_garbage"}
    assert "nearest: /image_raw/compresed" in errors["b_topic"] and "/odom (nav_msgs/msg/Odometry)" in errors["b_topic"]
    assert "no image with odometry within" in errors["c_far"]
    assert "does not decode" in errors["d_badjpeg"]
    assert "truncated or corrupt" in errors["e_truncated"] and "truncated or corrupt" in errors["f_garbage"]
    assert not list((tmp_path / "out").glob("b_topic*")) and not list((tmp_path / "out").glob(".tmp-*"))
    assert check_dataset(tmp_path / "out").ok
    # the CLI reports each skipped bag and exits 0; --strict exits 2 and keeps what was converted
    assert run_cli(bags, "--out", tmp_path / "out", "--preset", "scand-spot") == 0
    assert "skipped" in capsys.readouterr().out
    assert run_cli(bags, "--out", tmp_path / "out", "--preset", "scand-spot", "--strict") == 2
    assert "--strict" in capsys.readouterr().err
    assert (tmp_path / "out" / "a_good_0" / gnm.TRAJ_DATA).is_file()


def test_when_no_bag_converts_every_bad_bag_is_named_and_no_dataset_is_written(tmp_path, capsys):
    bags = tmp_path / "bags"
    write_bag(bags / "b_topic.bag", trajectory(3.0), image_topic="/image_raw/compresed")
    write_bag(bags / "c_far.bag", trajectory(3.0), odom_shift=100.0)
    (bags / "f_garbage.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    assert run_cli(bags, "--out", tmp_path / "out", "--preset", "scand-spot") == 2
    captured = capsys.readouterr()
    for name in ("b_topic", "c_far", "f_garbage"):
        assert f"skipped {bags / name}.bag: " in captured.out
    assert captured.err.count("\n") == 1 and "no bag could be converted (3 tried, each listed above" in captured.err
    assert not (tmp_path / "out" / gnm.META).exists() and not (tmp_path / "out" / gnm.SPLITS_DIR).exists()


@pytest.mark.parametrize("args, message", [
    ([], "say which topics"),
    (["--preset", "scand", "--rate", "0"], "--rate"),
    (["--preset", "scand", "--image-size", "4", "4"], "--image-size"),
    (["--preset", "scand", "--workers", "0"], "--workers"),
    (["--preset", "scand", "--hfov", "200"], "--hfov"),
])
def test_bad_options_exit_2(tmp_path, capsys, args, message):
    write_bag(tmp_path / "a.bag", trajectory(3.0))
    assert run_cli(tmp_path / "a.bag", "--out", tmp_path / "out", *args) == 2
    assert message in capsys.readouterr().err


def test_missing_input_and_no_bags_exit_2(tmp_path, capsys):
    assert run_cli(tmp_path / "nope", "--out", tmp_path / "out", "--preset", "scand") == 2
    (tmp_path / "empty").mkdir()
    assert run_cli(tmp_path / "empty", "--out", tmp_path / "out", "--preset", "scand") == 2
    assert "no bags found" in capsys.readouterr().err
