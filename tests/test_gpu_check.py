"""benchmarks/gpu_check.sh parses and its CPU dry mode writes the documented JSON keys (no GPU needed)."""
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.sh"


def test_script_parses():
    assert subprocess.run(["bash", "-n", str(SCRIPT)]).returncode == 0


def test_dry_mode_writes_every_key(tmp_path):
    out = tmp_path / "check.json"
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(["bash", str(SCRIPT), "--dry-run", str(out)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["dry_run"] is True and rep["device"] == "cpu"
    assert {"train_steps_per_s", "ddp_quickstart", "streaming", "peak_mem_mb"} <= set(rep)
    stages = {(r["policy"], r["stage"]) for r in rep["train_steps_per_s"]}
    assert stages == {("narrate2nav", "finetune"), ("gnm", "train")}
    assert all(r["default"]["steps_per_s"] > 0 for r in rep["train_steps_per_s"])
    assert rep["streaming"]["policies"]["narrate2nav"]["step_ms"]["median"] > 0
    assert rep["ddp_quickstart"]["ran"] is False
