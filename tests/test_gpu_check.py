"""benchmarks/gpu_check.sh parses and its CPU dry mode writes the documented JSON (no GPU needed):
steps/s of every registered policy's every stage in fp32 and bf16, the DDP part, streaming, peak
memory; a part that fails is recorded and the JSON still written."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.sh"


def dry_run(out: Path, python: str = sys.executable) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": python, "OMP_NUM_THREADS": "1"}
    return subprocess.run(["bash", str(SCRIPT), "--dry-run", str(out)], env=env, capture_output=True, text=True,
                          timeout=600)


def test_script_parses():
    assert subprocess.run(["bash", "-n", str(SCRIPT)]).returncode == 0


@pytest.mark.slow
def test_dry_mode_writes_every_key(tmp_path):
    from n2n import registry
    from n2n.policies import get_policy

    out = tmp_path / "check.json"
    proc = dry_run(out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["dry_run"] is True and rep["device"] == "cpu" and rep["errors"] == []
    assert {"train_steps_per_s", "ddp_quickstart", "streaming", "peak_mem_mb"} <= set(rep)
    stages = {(r["policy"], r["stage"]) for r in rep["train_steps_per_s"]}
    assert stages == {(name, s.name) for name in registry.names("policy") for s in get_policy(name).stages
                      if not s.optional}   # bench_train times the default pipeline, not the dagger stage
    for row in rep["train_steps_per_s"]:
        assert row["fp32"]["steps_per_s"] > 0 and row["bf16"]["steps_per_s"] > 0, row
    assert rep["streaming"]["policies"]["narrate2nav"]["step_ms"]["median"] > 0
    assert rep["ddp_quickstart"]["ran"] is False


@pytest.mark.slow  # runs the whole GPU check script's CPU path
def test_a_failed_part_is_recorded_and_the_json_still_written(tmp_path):
    wrapper = tmp_path / "python"  # the training benchmark crashes; everything else runs
    wrapper.write_text(f'#!/bin/sh\ncase "$1" in *bench_train.py) exit 3;; esac\nexec {sys.executable} "$@"\n')
    wrapper.chmod(0o755)
    out = tmp_path / "check.json"
    proc = dry_run(out, str(wrapper))
    assert proc.returncode == 1 and "1 part(s) failed: train: exit code 3" in proc.stdout, proc.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["errors"] == ["train: exit code 3"] and rep["train_steps_per_s"] == []
    assert rep["streaming"]["policies"]["narrate2nav"]["step_ms"]["median"] > 0
