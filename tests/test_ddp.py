"""DDP on CPU: two gloo processes train a stage together; rank 0 alone writes the records."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fixtures import make_gnm, tiny_overrides

QUICK = Path(__file__).resolve().parent.parent / "experiments" / "quickstart.yaml"


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path):
    data = make_gnm(tmp_path / "gnm")
    cmd = [sys.executable, "-m", "n2n.cli", "run", str(QUICK), *tiny_overrides(data),
           "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp",
           "pretrain.batch_size=4", "teacher.batch_size=4", "finetune.batch_size=4",  # each rank sees half the data
           "--out", str(tmp_path / "out"), "--stages", "teacher,pretrain,finetune,eval"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    run = json.loads((tmp_path / "out" / "runs" / "quickstart-s0" / "run.json").read_text())
    assert run["status"] == "done"
    for stage, folder in run["stages"].items():
        record = json.loads((tmp_path / "out" / "runs" / "quickstart-s0" / folder / "stage.json").read_text())
        assert record["status"] == "done", stage
    ckpt = next((tmp_path / "out" / "stages").glob("teacher-*/model.pt"))
    assert torch.load(ckpt, weights_only=True)["stage"] == "teacher"
