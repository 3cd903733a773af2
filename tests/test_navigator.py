"""Streaming Navigator: equals the batch model at every step (filling included); loading; bench keys."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from n2n.models.navnet import Observation

from n2n.deploy import Navigator
from n2n.deploy.navigator import prepare_image
from n2n.models.build import build_student
from n2n.artifacts import save_artifact
from fixtures import tiny_model, fake_run

N, H, W = 5, 24, 32


def tiny_cfg(**data):
    return {
        "data": {"name": "synthetic", "context": N, "image_size": [H, W], **data},
        "model": tiny_model(),
    }


def _student(cfg):
    return with_bn_statistics(build_student(cfg).eval())


def with_bn_statistics(net):
    """``net`` with non-trivial BatchNorm statistics, so eval-mode BN matters."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    return net


def _frames(k, size=(H, W), seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(k)]


def _batch_window(frames, t, size=(H, W)):
    """I_{t-n} .. I_t with the first frame repeated before the start (the documented filling)."""
    idx = [max(0, i) for i in range(t - N, t + 1)]
    return torch.stack([prepare_image(frames[i], size) for i in idx])[None]


@pytest.mark.parametrize("image_size", [(H, W), (48, 80)], ids=["native", "resized"])
def test_streaming_equals_batch_at_every_step(image_size):
    cfg = tiny_cfg()
    student = _student(cfg)
    nav = Navigator(student, cfg)
    frames = _frames(3 * N, image_size)
    goals = [None if t % 3 == 2 else (1.5 + 0.1 * t, -0.3 * t) for t in range(len(frames))]
    for t, (frame, goal) in enumerate(zip(frames, goals)):
        got = nav.step(frame, goal)
        assert got.shape == (N, 2) and got.dtype == np.float32
        assert nav.filling == (t < N)
        g = None if goal is None else torch.tensor([goal], dtype=torch.float32)
        ref = student.predict(Observation(frames=_batch_window(frames, t), goal=g))[0].detach().numpy()
        np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
        np.testing.assert_allclose(nav.recompute(goal), ref, atol=1e-5, rtol=0)
        assert torch.equal(nav.window_frames(), _batch_window(frames, t)[0])


def test_reset_restarts_filling_and_goal_modes_differ():
    cfg = tiny_cfg()
    nav = Navigator(_student(cfg), cfg)
    frames = _frames(8)
    first = nav.step(frames[0], (2.0, 0.0))
    for f in frames[1:]:
        nav.step(f, (2.0, 0.0))
    nav.reset()
    assert nav.frames_seen == 0 and nav.filling
    np.testing.assert_allclose(nav.step(frames[0], (2.0, 0.0)), first, atol=1e-6)
    assert not np.allclose(nav.replan(None), nav.replan((2.0, 0.0)))   # the mask embedding is used


def test_normalised_runs_convert_to_metres():
    cfg = tiny_cfg(normalize=True, metric_waypoint_spacing=0.4, stride=2)
    student = _student(cfg)
    nav = Navigator(student, cfg)
    assert nav.spec.metres_per_unit == pytest.approx(0.8) and nav.spec.frame_period_s == pytest.approx(1.0)
    frame = _frames(1)[0]
    got = nav.step(frame, (1.6, 0.8))
    ref = student.predict(Observation(frames=_batch_window([frame], 0), goal=torch.tensor([[2.0, 1.0]])))[0].detach().numpy() * 0.8
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_bad_inputs_are_clear():
    cfg = tiny_cfg()
    nav = Navigator(_student(cfg), cfg)
    with pytest.raises(ValueError, match="RGB image"):
        nav.step(np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        nav.step(np.zeros((H, W, 3), np.float32))
    with pytest.raises(ValueError, match="goal"):
        nav.step(np.zeros((H, W, 3), np.uint8), (1.0, float("nan")))


def test_from_checkpoint_accepts_run_stage_and_file(tmp_path):
    cfg = tiny_cfg()
    student = _student(cfg)
    run = tmp_path / "run"
    fake_run(run, cfg, student.state_dict())
    frame = _frames(1)[0]
    ref = Navigator(student, cfg).step(frame, (1.0, 0.0))
    for path in (run, run / "finetune", run / "finetune" / "model.pt"):
        nav = Navigator.from_run(path)
        np.testing.assert_allclose(nav.step(frame, (1.0, 0.0)), ref, atol=1e-6)
    assert Navigator.from_checkpoint(run).spec.context == N


def test_bench_reports_the_documented_keys():
    from n2n.deploy.bench_sizes import bench_student, tensor_mb

    cfg = tiny_cfg()

    def heavy():  # a Student holding 64 MiB more: the reported peak must see it
        student = _student(cfg)
        student.register_buffer("ballast", torch.ones(16 * 2**20))
        return student, cfg

    rep = bench_student("tiny", heavy, steps=3, warmup=1).to_json()
    for key in ("stream_ms", "recompute_ms", "encoder_ms"):
        assert set(rep[key]) == {"median", "p95"} and rep[key]["median"] > 0
    assert rep["gflops"] > 0 and rep["gflops_per_s"] > 0
    assert 64 <= rep["peak_mem_mb"] < 1024, rep["peak_mem_mb"]
    assert 64 <= tensor_mb(heavy()[0]) < 65


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="Linux peak-RSS reset")
def test_peak_rss_resets_and_sees_a_new_allocation():
    # A fresh interpreter: a long test session may hold freed heap that an allocation reuses.
    code = """
import torch
from n2n.deploy.bench_sizes import _peak_rss_mb, _reset_peak_rss, _status_mb
big = torch.ones(32 * 2**20); del big          # a high-water mark from before the reset
rss0 = _status_mb("VmRSS"); assert _reset_peak_rss()
before = _peak_rss_mb(True) - rss0
x = torch.ones(16 * 2**20); del x              # 64 MiB touched and freed
print(before, _peak_rss_mb(True) - rss0)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    before, after = map(float, out.stdout.split())
    assert before < 32 and 60 <= after < 120, (before, after)


def test_normalized_run_deploys_from_the_checkpoint_alone(tmp_path):
    """A run trained on normalised waypoints records its spacing: the file alone converts to metres."""
    cfg = tiny_cfg(normalize=True)
    student = _student(cfg)
    path = save_artifact(tmp_path / "model.pt", stage="finetune", stage_hash="x", config=cfg,
                         state_dict=student.state_dict(),
                         extra={"data_info": {"metric_waypoint_spacing": 0.4, "sample_fps": 2.0}})
    nav = Navigator.from_checkpoint(path)
    assert nav.spec.metres_per_unit == pytest.approx(0.4)
    assert nav.spec.frame_period_s == pytest.approx(0.5)
    frames = _frames(1)
    out = nav.step(frames[0])
    raw = student.predict(Observation(frames=_batch_window(frames, 0), goal=None))
    np.testing.assert_allclose(out, raw[0].detach().numpy() * 0.4, atol=1e-5)


def test_int8_and_channels_last_backends_stay_close_to_eager():
    """The speed options change the numbers little (int8) or not at all (channels_last)."""
    cfg = tiny_cfg()
    student = _student(cfg)
    navs = {b: Navigator(student, cfg, backend=b) for b in ("eager", "int8", "channels_last")}
    for frame in _frames(N + 2, seed=4):
        ref = navs["eager"].step(frame, (2.0, 0.5))
        np.testing.assert_allclose(navs["channels_last"].step(frame, (2.0, 0.5)), ref, atol=1e-5)
        got = navs["int8"].step(frame, (2.0, 0.5))
        assert np.abs(got - ref).max() < 0.1 * (np.abs(ref).max() + 1e-3) and not np.array_equal(got, ref)


def test_a_copy_shares_the_network_and_keeps_its_own_window():
    import copy

    from fixtures import tiny_net

    for nav in (Navigator(_student(tiny_cfg()), tiny_cfg()), Navigator(tiny_net("gnm").eval(), tiny_cfg())):
        frames = _frames(6, seed=1)
        goal_image = frames[0] if "goal_image" in nav.net.needs else None
        for f in frames[:3]:
            nav.step(f, (2.0, 0.5), goal_image=goal_image)
        twin = copy.deepcopy(nav)
        assert twin.net is nav.net and twin.frames_seen == nav.frames_seen
        assert torch.equal(twin.window_frames(), nav.window_frames())
        kept = nav.window_frames().clone()
        twin.step(frames[5], (2.0, 0.5), goal_image=goal_image)   # the copy moves on alone
        assert torch.equal(nav.window_frames(), kept) and nav.frames_seen == 3
        a = nav.step(frames[3], (2.0, 0.5), goal_image=goal_image)
        b = copy.deepcopy(nav).step(frames[4], (2.0, 0.5), goal_image=goal_image)
        c = nav.step(frames[4], (2.0, 0.5), goal_image=goal_image)
        assert np.array_equal(b, c) and not np.array_equal(a, c)
