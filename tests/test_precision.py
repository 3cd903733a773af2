"""Mixed precision on the CPU: ``trainer.precision=bf16-mixed`` trains and validates every stage of
every registered policy in bf16 autocast with finite losses, and eval and export work from the
artifacts it leaves (the weights stay fp32: mixed precision casts per op, not the parameters)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from fixtures import make_gnm, policy_card, policy_overrides
from n2n import registry
from n2n.cli import main


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_gnm(tmp_path_factory.mktemp("gnm"))


@pytest.mark.parametrize("name", registry.names("policy"))
def test_bf16_mixed_trains_every_stage_and_its_artifacts_evaluate_and_export(name, data, tmp_path, monkeypatch,
                                                                            capsys):
    from n2n.policies import load_policy
    from n2n.training.modules import StageModule

    autocast: dict[str, set] = {}
    check = StageModule.check_finite

    def spy(self, loss):  # every training step passes its loss here
        on = torch.is_autocast_enabled("cpu")
        autocast.setdefault(self.stage, set()).add(torch.get_autocast_dtype("cpu") if on else None)
        return check(self, loss)

    monkeypatch.setattr(StageModule, "check_finite", spy)
    out = tmp_path / "out"
    # the fewest epochs that train and validate every stage (NoMaD's card validates every second
    # epoch): the precision's wiring is what is checked here, not learning
    epochs = 2 if name == "nomad" else 1
    assert main(["run", str(policy_card(name)), *policy_overrides(name, data, epochs=epochs),
                 "trainer.precision=bf16-mixed", "--out", str(out)]) == 0
    (run,) = [p for p in (out / "runs").iterdir() if p.is_dir()]
    stages = json.loads((run / "run.json").read_text())["stages"]
    trained = [s for s in stages if s != "eval"]
    assert trained and autocast == {s: {torch.bfloat16} for s in trained}
    for stage in trained:
        metrics = json.loads((run / stages[stage] / "metrics.json").read_text())
        assert metrics["steps"] > 0 and math.isfinite(metrics["train/loss"]), (stage, metrics)
        assert math.isfinite(metrics["val/loss"]), (stage, metrics)
    evaluated = json.loads((run / stages["eval"] / "metrics.json").read_text())["all"]
    assert evaluated["n"] > 0 and math.isfinite(evaluated["ade"])

    net = load_policy(run).net
    assert all(p.dtype == torch.float32 for p in net.parameters())
    capsys.readouterr()
    assert main(["eval", str(run), "--out", str(tmp_path / "eval")]) == 0 and "ade" in capsys.readouterr().out
    assert (tmp_path / "eval" / "metrics.json").is_file()
    export = ["export", str(run), "--out", str(tmp_path / "export"), "--image-size", "24", "32", "--json"]
    blocker = getattr(net, "export_blocker", None)
    if blocker:  # NoMaD: no graph of a sampling loop; refused in one line, saying why
        assert main(export) == 2 and blocker.split(",")[0] in capsys.readouterr().err
    else:
        assert main(export) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert res["files"] and all(d < 1e-4 for d in res["max_abs_diff"].values())
