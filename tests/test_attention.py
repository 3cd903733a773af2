import re
"""Attention maps, the Figure-4 grid, camera projection and sample choice."""
import math

import numpy as np
import pytest
import torch

from n2n.models.navnet import Observation
from PIL import Image

from n2n.analysis.attention import activation, attention_maps, gradcam
from n2n.analysis.attention_figure import figure_size
from n2n.analysis.attention_samples import Candidate, check_sample, choose_samples, score_candidates
from n2n.analysis.evaluate import split_samples
from n2n.analysis.plots import project_ground_points
from n2n.cli import main
from n2n.errors import UserError
from n2n.models.build import build_student

try:  # helpers shared with the evaluation tests
    from test_evaluate import H, N, W, dataset_of, make_dataset, save_run, tiny_cfg
except ImportError:  # tests run as a package
    from tests.test_evaluate import H, N, W, dataset_of, make_dataset, save_run, tiny_cfg


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("gnm"))


def _frames(kind):
    if kind == "blank":
        img = torch.full((3, H, W), 128, dtype=torch.uint8)
    else:  # a busy scene: a bright blob on a checkerboard
        yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        img = (((yy // 4 + xx // 4) % 2) * 200).to(torch.uint8).expand(3, H, W).clone()
        img[:, 4:12, 20:28] = 255
    return img.expand(N + 1, 3, H, W)[None].contiguous()


@pytest.mark.parametrize("method", ["gradcam", "activation"])
def test_heat_map_responds_to_the_image(data_root, method):
    student = build_student(tiny_cfg(data_root)).eval()
    goal = torch.tensor([[2.0, 0.0]])
    blank = attention_maps(student, Observation(frames=_frames("blank"), goal=goal), method)
    busy = attention_maps(student, Observation(frames=_frames("busy"), goal=goal), method)
    for res in (blank, busy):
        assert res.heat.shape == (1, H, W) and res.pred.shape == (1, N, 2)
        assert res.heat.min() >= 0 and res.heat.max() <= 1
    assert busy.heat.max() == pytest.approx(1.0)
    assert not np.allclose(blank.heat, busy.heat, atol=1e-3)


def test_gradcam_works_on_a_frozen_encoder(data_root):
    cfg = tiny_cfg(data_root)
    cfg["model"]["student_vision"]["frozen"] = True
    student = build_student(cfg).eval()
    res = gradcam(student, Observation(frames=_frames("busy"), goal=torch.tensor([[1.0, 0.5]])))
    assert res.layer.startswith("features") and res.heat.max() == pytest.approx(1.0)
    assert student.vision.frozen and all(p.grad is None for p in student.parameters())  # nothing accumulated
    np.testing.assert_allclose(res.pred, student.predict(Observation(frames=_frames("busy"), goal=torch.tensor([[1.0, 0.5]]))).detach().numpy(),
                               atol=1e-5)
    assert activation(student, Observation(frames=_frames("busy"), goal=None)).layer == "feature_map"


def test_projection_lands_on_the_right_pixel():
    cam = {"fx": 48.0, "fy": 48.0, "cx": 48.0, "cy": 36.0, "height_m": 0.5, "pitch_rad": 0.0}
    pts = np.array([[2.0, 0.0], [2.0, 1.0], [4.0, -2.0], [-1.0, 0.0], [1.0, 5.0]])
    u, v, vis = project_ground_points(pts, cam, image_size=(72, 96))
    np.testing.assert_allclose(u[:3], [48.0, 24.0, 72.0])       # left of the heading: left in the image
    np.testing.assert_allclose(v[:3], [48.0, 48.0, 42.0])       # 0.5 m below the camera at 2 m: 12 px down
    assert vis.tolist() == [True, True, True, False, False]     # behind; far outside the frame
    u2, v2, _ = project_ground_points(pts[:1], cam, image_size=(72, 96), display_size=(144, 192))
    assert (u2[0], v2[0]) == (96.0, 96.0)
    pitched = {**cam, "pitch_rad": 0.1}                          # tilted down: the point moves up
    u3, v3, _ = project_ground_points(pts[:1], pitched, image_size=(72, 96))
    assert u3[0] == pytest.approx(48.0)
    assert v3[0] == pytest.approx(36.0 + 48.0 * math.tan(math.atan(0.5 / 2.0) - 0.1))


def test_attention_figure_size_and_default_sample(data_root, tmp_path, capsys):
    cfg = tiny_cfg(data_root)
    runs = [save_run(tmp_path / name, cfg, build_student(cfg), name=name) for name in ("n2n", "baseline")]
    out = tmp_path / "fig.png"
    assert main(["attention", *map(str, runs), "--samples", "2", "--out", str(out), "--panel-px", "160",
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    width, height = Image.open(out).size
    assert f"({width}x{height} px)" in text
    lines = (height - 2 * (120 + 24) - 10) / 11  # two rows of 160 x 120 panels with titles, then the caption
    assert width == 2 * 160 and lines == int(lines) and 3 <= lines <= 12
    assert (width, height) == figure_size(2, 2, (H, W), panel_px=160, caption_lines=int(lines))[:2]
    assert "Grad-CAM" in text and "red = highest" in text
    # one given sample, the activation method
    assert main(["attention", str(runs[0]), "--traj", "crowd_0001", "--frame", "6", "--method", "activation",
                 "--out", str(out), "--panel-px", "160"]) == 0
    text = capsys.readouterr().out
    assert Image.open(out).size[0] == 160 and "Mean absolute activation" in text


def test_attention_user_errors(data_root, tmp_path, capsys):
    cfg = tiny_cfg(data_root)
    run = save_run(tmp_path / "run", cfg, build_student(cfg))
    out = str(tmp_path / "fig.png")
    assert main(["attention", str(run), "--traj", "nope_0000", "--frame", "6", "--out", out]) == 2
    assert main(["attention", str(run), "--traj", "crowd_0001", "--frame", "99", "--out", out]) == 2
    assert main(["attention", str(run), "--traj", "crowd_0001", "--out", out]) == 2
    assert main(["attention", str(tmp_path / "missing"), "--out", out]) == 2
    assert main(["attention", str(run), "--out", str(tmp_path / "fig.jpg")]) == 2
    err = capsys.readouterr().err
    assert err.count("n2n: error:") == 5 and "Traceback" not in err
    assert re.search(r"not a sample of crowd_0001 \(frames with a full window: \d+\.\.\d+\)", err), err  # the range the user can pick from


def test_samples_with_a_person_near_the_path_come_first(data_root):
    dataset = dataset_of(tiny_cfg(data_root))
    samples = split_samples(dataset, "test")
    cands = score_candidates(samples, dataset.scenes())
    assert len(cands) == len(samples)
    assert all(math.isinf(c.score) for c in cands if c.traj == "walk_0000")  # no pedestrians.npz
    ahead = [c for c in cands if c.traj == "crowd_0000" and c.frame <= 6]  # pedestrian 0 >= 0.5 m ahead
    assert ahead and all(math.isfinite(c.score) for c in ahead)
    assert all(math.isinf(c.score) for c in cands if c.traj == "crowd_0000" and c.frame >= 8)  # passed: behind
    best = choose_samples(cands, 1)[0]
    assert best.score == min(c.score for c in cands)
    with pytest.raises(UserError):
        check_sample(samples, "crowd_0000", 2)


def test_choose_samples_takes_scenarios_in_turn():
    c = lambda i, traj, scen, score: Candidate(i, traj, i, scen, score)
    cands = [c(0, "a", "crowd", 0.5), c(1, "a", "crowd", 0.4), c(2, "b", "crowd", 2.0),
             c(3, "x", "intersection", 1.0), c(4, "y", "intersection", 3.0), c(5, "u", "unlabeled", math.inf)]
    picked = choose_samples(cands, 4)
    assert [p.index for p in picked] == [1, 3, 5, 2]  # best scenario first; one per trajectory while others remain
    assert len(choose_samples(cands, 50)) == len(cands)


def test_gradcam_leaves_parameter_gradients_alone(data_root):
    student = build_student(tiny_cfg(data_root)).eval()
    gradcam(student, Observation(frames=_frames("busy"), goal=torch.tensor([[1.0, 0.0]])))
    assert all(p.grad is None for p in student.parameters()) and not student.training
