"""Export round trips: TorchScript always, ONNX when installed; the exported pair streams like
the Navigator; a missing ONNX extra is a one-line user error."""
import importlib.util
import json
import sys

import numpy as np
import pytest
import torch

from n2n.cli import main
from n2n.deploy import Navigator
from n2n.deploy.export import ONNX_HINT, export_policy, load_exported, output_paths
from n2n.errors import UserError
from n2n.models.build import build_student
from fixtures import fake_run
from test_navigator import H, N, W, _frames, _student, tiny_cfg, with_bn_statistics

HAS_ONNX = all(importlib.util.find_spec(m) for m in ("onnx", "onnxruntime", "onnxscript"))


def _stream_exported(runners, frames, goals):
    """A minimal deployment loop on the exported graphs: ring buffer of encoder outputs."""
    buf, out = [], []
    for frame, goal in zip(frames, goals):
        img = torch.from_numpy(frame).permute(2, 0, 1)[None].contiguous()
        feat = torch.from_numpy(runners["encoder"](img))
        buf = [feat] * (N + 1) if not buf else buf[1:] + [feat]
        g = torch.tensor([goal if goal is not None else (0.0, 0.0)], dtype=torch.float32)
        flag = torch.tensor([0.0 if goal is None else 1.0])
        out.append(runners["head"](torch.cat(buf)[None], g, flag)[0])
    return out


def _check_against_navigator(student, cfg, result):
    runners = load_exported(result.files, result.format)
    frames = _frames(N + 3, seed=3)
    goals = [(2.0, 0.3 * t) if t % 2 else None for t in range(len(frames))]
    nav = Navigator(student, cfg)
    for got, frame, goal in zip(_stream_exported(runners, frames, goals), frames, goals):
        np.testing.assert_allclose(got, nav.step(frame, goal), atol=1e-5)


def test_torchscript_round_trip(tmp_path):
    cfg = tiny_cfg()
    student = _student(cfg)
    res = export_policy(student, cfg, "torchscript", tmp_path / "nav.pt")
    assert set(res.max_abs_diff) == {"encoder", "head", "head_explore"} and res.worst < 1e-5
    assert res.files["head"].name == "nav.head.pt" and res.files["meta"].name == "nav.json"
    meta = json.loads(res.files["meta"].read_text())
    assert meta["spec"]["context"] == N and meta["spec"]["image_size"] == [H, W]
    _check_against_navigator(student, cfg, res)


@pytest.mark.skipif(not HAS_ONNX, reason="the onnx extra is not installed")
def test_onnx_round_trip(tmp_path):
    cfg = tiny_cfg(normalize=True, metric_waypoint_spacing=0.5)   # scaling baked into the head graph
    student = _student(cfg)
    res = export_policy(student, cfg, "onnx", tmp_path / "nav.onnx")
    assert res.worst < 1e-4, res.max_abs_diff
    assert output_paths(tmp_path / "nav.onnx", "onnx")["head"].is_file()
    _check_against_navigator(student, cfg, res)


def test_cli_export_reports_the_difference(tmp_path, capsys):
    cfg = tiny_cfg()
    run = tmp_path / "run"
    fake_run(run, cfg, build_student(cfg).state_dict())
    assert main(["export", str(run), "--format", "torchscript", "--out", str(tmp_path / "out" / "nav.pt"),
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert max(rep["max_abs_diff"].values()) < 1e-5
    assert all((tmp_path / "out" / f).is_file() for f in ("nav.pt", "nav.head.pt", "nav.json"))
    assert main(["export", str(tmp_path / "missing"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_missing_onnx_extra_names_the_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)   # import now raises ImportError
    cfg = tiny_cfg()
    with pytest.raises(UserError, match=ONNX_HINT.replace("[", r"\[").replace("]", r"\]")):
        export_policy(build_student(cfg), cfg, "onnx", tmp_path / "nav.onnx")


def test_runs_without_a_recorded_image_size_need_one(tmp_path):
    cfg = tiny_cfg()
    cfg["data"]["image_size"] = None
    student = _student(cfg)
    with pytest.raises(UserError, match="--image-size"):
        export_policy(student, cfg, "torchscript", tmp_path / "nav.pt")
    res = export_policy(student, cfg, "torchscript", tmp_path / "nav.pt", image_size=(H, W))
    assert res.spec.image_size == (H, W) and res.worst < 1e-5


def _backend_case(name):
    """A policy's deployable network at its CPU size (``Policy.tiny``) on N-step synthetic data,
    with non-trivial BatchNorm statistics (so eval-mode BN matters), and its config."""
    from n2n import registry
    from n2n.policies import get_policy

    registry.discover()
    policy = get_policy(name)
    cfg = policy.config({"data": {"name": "synthetic", "context": N}}, size="tiny")
    return with_bn_statistics(policy.build_net(cfg).eval()), cfg


@pytest.mark.skipif(not HAS_ONNX, reason="the ONNX extra is not installed")
@pytest.mark.parametrize("name, explores", [("narrate2nav", True), ("gnm", False), ("citywalker", False)],
                         ids=["streaming", "stacked", "past-positions"])
def test_backends_step_like_eager(name, explores):
    """TorchScript and ONNX Runtime Navigators equal eager PyTorch within 1e-4 at every step
    (filling, exploration and goal modes; a stacked policy; one that reads past positions)."""
    net, cfg = _backend_case(name)
    navs = {b: Navigator(net, cfg, backend=b) for b in ("eager", "torchscript", "onnx")}
    rng = np.random.default_rng(1)
    for t in range(N + 3):
        frame = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
        kw = {"goal_image": rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)} if "goal_image" in net.needs else {}
        if "past_waypoints" in net.needs:
            kw["past_waypoints"] = rng.normal(size=(net.context, 2))
        goal = None if explores and t % 3 == 2 else (1.0 + 0.2 * t, -0.4)
        ref = navs["eager"].step(frame, goal, **kw)
        for b in ("torchscript", "onnx"):
            np.testing.assert_allclose(navs[b].step(frame, goal, **kw), ref, atol=1e-4, rtol=0, err_msg=f"{b} t={t}")


def test_unknown_backend_is_a_user_error():
    cfg = tiny_cfg()
    with pytest.raises(UserError, match="backend 'tensorrt': valid: eager, torchscript, onnx"):
        Navigator(build_student(cfg), cfg, backend="tensorrt")
