"""`n2n bench --policies`: the documented JSON shape at a tiny input size; bad inputs are one line, exit 2."""
import json

import pytest

from n2n.cli import main
from n2n.deploy.bench_policies import parse_policies


def test_policies_json_has_the_documented_shape(capsys):
    assert main(["bench", "--policies", "narrate2nav,gnm", "--image-size", "32", "32", "--steps", "2",
                 "--threads", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["policies"]) == {"narrate2nav", "gnm"}
    assert out["roof_gflops_per_s"] > 0
    for name, rep in out["policies"].items():
        assert set(rep["step_ms"]) == {"median", "p95"} and 0 < rep["step_ms"]["median"] <= rep["step_ms"]["p95"]
        assert rep["params"] > 10**6 and rep["gflops"] > 0
        assert rep["gflops_per_s"] == pytest.approx(rep["gflops"] / rep["step_ms"]["median"] * 1e3)
        assert rep["image_size"] == [32, 32]
    assert out["policies"]["narrate2nav"]["streaming"] is True and out["policies"]["gnm"]["streaming"] is False
    # the stacked GNM re-encodes its window each step, the Student one frame: more work per step
    assert out["policies"]["gnm"]["frames"] == 6


def test_nomad_is_timed_as_published_and_with_one_sample():
    assert parse_policies("nomad,gnm") == ["nomad", "nomad-1sample", "gnm"]
    assert parse_policies("nomad-1sample") == ["nomad-1sample"]


@pytest.mark.parametrize("argv, says", [
    (["--policies", "narrate2nav,rt2"], "--policies rt2: valid:"),
    (["--policies", "narrate2nav", "--backend", "eager,tensorrt"], "backend 'tensorrt': valid:"),
    (["--policies", "gnm", "--image-size", "0", "64"], "--image-size: expected two ints"),
    (["--policies", "gnm", "--image-size", "big", "64"], "--image-size: expected two ints"),
])
def test_bad_inputs_are_one_line_and_exit_2(capsys, argv, says):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1, err


def test_the_paper_student_is_built_for_timing_without_its_published_weights(capsys):
    """Offline (the tests set HF_HUB_OFFLINE=1) the paper Student's ResNet50 weights cannot come:
    the bench builds it with random init and says so in one line."""
    from n2n.deploy.bench_sizes import UNLOADED, builders, format_report, run_bench
    from n2n.models.networks import count_parameters

    student, cfg = builders(None, ["paper"])["paper"]()
    assert cfg["model"]["student_vision"]["pretrained"] is None and "model.student_vision.pretrained" in UNLOADED
    assert 28e6 < count_parameters(student)["total"] < 30e6
    out = run_bench(None, sizes="quickstart", steps=2, threads=1)
    assert out["random_init"] == {"sizes": ["quickstart"], "published_weights_not_loaded": []}
    line = [ln for ln in format_report(out).splitlines() if ln.startswith("random init")]
    assert line == ["random init for quickstart: timing does not depend on weight values "
                    "(published weights not loaded: none asked for)"]


def test_onnx_sessions_do_not_spin(tmp_path):
    """ORT's spinning threads slowed every PyTorch case timed after an ONNX one 3-5x."""
    import torch

    from n2n.deploy.export import NO_SPINNING, _ort_session

    path = tmp_path / "lin.onnx"
    torch.onnx.export(torch.nn.Linear(4, 2), (torch.zeros(1, 4),), str(path), dynamo=False, opset_version=17)
    opts = _ort_session(path).get_session_options()
    assert NO_SPINNING == {"session.intra_op.allow_spinning": "0", "session.inter_op.allow_spinning": "0"}
    for key, value in NO_SPINNING.items():
        assert opts.get_session_config_entry(key) == value


def test_rounds_are_shuffled_not_rotated():
    from n2n.deploy.bench_policies import round_orders

    orders = round_orders(5, 20)
    assert all(sorted(o) == list(range(5)) for o in orders)   # every case once a round
    assert orders == round_orders(5, 20)                      # seeded: a run repeats
    # no case always follows the same one (a rotation would keep each case's predecessor)
    before = {j: {o[o.index(j) - 1] for o in orders if o.index(j) > 0} for j in range(5)}
    assert all(len(prev) > 1 for prev in before.values())


def test_bench_times_in_the_shuffled_order(monkeypatch):
    import n2n.deploy.bench_policies as bp

    seen = []
    real = bp.round_orders

    def spy(cases, rounds, seed=0):
        seen.append((cases, rounds))
        return real(cases, rounds, seed)

    monkeypatch.setattr(bp, "round_orders", spy)
    bp.run_policies("gnm,vint", image_size=[32, 32], steps=2, warmup=0, threads=1)
    assert seen == [(2, 2)]


def _bench_patience():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_patience.py"
    spec = importlib.util.spec_from_file_location("bench_patience", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_patience_replay_follows_the_runners_floored_rule():
    replay = _bench_patience().replay
    values = [5.0, 1.0, 3.0, 2.5, 2.0, 2.2, 2.1, 2.3]
    steps = [10, 20, 30, 40, 50, 60, 70, 80]
    # no floor: two validations after the best (index 1) end it, keeping 1.0
    assert replay(values, steps, 2) == (3, 1.0)
    # a floor at step 30: watching starts there (best since 3.0, then 2.5, 2.0), the kept best is still 1.0
    assert replay(values, steps, 2, min_steps=30) == (6, 1.0)
    # patience longer than the curve: the last validation, the best of all
    assert replay(values, steps, 10) == (7, 1.0)
