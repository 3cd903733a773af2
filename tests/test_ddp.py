"""DDP on CPU: two gloo processes train each stage together; rank 0 alone writes the records.

A ``sitecustomize`` on the children's path watches every process the run starts: its rank and
world size, each optimiser step, and every file it moves into place under ``--out`` (all n2n
records and artifacts are written atomically, through ``os.replace``).
"""
import json
import subprocess
import sys
from pathlib import Path

import torch

from fixtures import make_gnm, tiny_overrides

QUICK = Path(__file__).resolve().parent.parent / "experiments" / "quickstart.yaml"
ROOT = Path(__file__).resolve().parent.parent

PROBE = '''
import atexit, json, os
_log = os.environ["N2N_PROBE_LOG"]
_out = os.environ["N2N_PROBE_OUT"]
_me = {"pid": os.getpid(), "rank": int(os.environ.get("LOCAL_RANK", "0")), "world": os.environ.get("WORLD_SIZE"),
       "steps": 0, "writes": []}
_replace = os.replace
def _watch(src, dst, *a, **k):
    if str(dst).startswith(_out):
        _me["writes"].append(os.path.relpath(str(dst), _out))
    return _replace(src, dst, *a, **k)
os.replace = _watch
try:
    from torch.optim.optimizer import register_optimizer_step_post_hook
    def _step(*_):
        _me["steps"] += 1
    register_optimizer_step_post_hook(_step)
except ImportError:
    pass
@atexit.register
def _dump():
    with open(_log, "a") as fh:
        fh.write(json.dumps(_me) + "\\n")
'''


def test_ddp_two_cpu_processes(tmp_path):
    data = make_gnm(tmp_path / "gnm")
    out = tmp_path / "out"
    probe = tmp_path / "probe"
    probe.mkdir()
    (probe / "sitecustomize.py").write_text(PROBE)
    log = tmp_path / "processes.jsonl"
    env = {**__import__("os").environ, "PYTHONPATH": f"{probe}:{ROOT}", "N2N_PROBE_LOG": str(log),
           "N2N_PROBE_OUT": str(out), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "n2n.cli", "run", str(QUICK), *tiny_overrides(data),
           "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp", "data.goal=horizon",
           "pretrain.batch_size=4", "teacher.batch_size=4", "finetune.batch_size=4",  # each rank sees half the data
           "--out", str(out), "--stages", "finetune"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    run = json.loads((out / "runs" / "quickstart-s0" / "run.json").read_text())
    assert run["status"] == "done"
    steps = {}
    for stage, folder in run["stages"].items():
        record = json.loads((out / "runs" / "quickstart-s0" / folder / "stage.json").read_text())
        assert record["status"] == "done", stage
        steps[stage] = json.loads((out / "runs" / "quickstart-s0" / folder / "metrics.json").read_text())["steps"]
    ckpt = next((out / "stages").glob("teacher-*/model.pt"))
    assert torch.load(ckpt, weights_only=True)["stage"] == "teacher"

    procs = {p["rank"]: p for p in map(json.loads, log.read_text().splitlines()) if p["steps"] or p["writes"]}
    assert sorted(procs) == [0, 1] and procs[0]["pid"] != procs[1]["pid"]  # two processes trained
    assert procs[1]["world"] == "2"
    # each rank took every step of every stage; with half the data each, half a single process's
    train = 4 * (16 - 2 * 5)  # make_gnm: 4 trajectories of 16 frames, context 5
    epochs = 2
    half = -(-train // 2)
    expected = {"teacher": epochs * -(-half // 4), "finetune": epochs * -(-half // 4),
                "pretrain": epochs * (half // 4)}  # pretraining drops the last incomplete batch
    assert steps == expected
    assert procs[0]["steps"] == procs[1]["steps"] == sum(expected.values())
    records = ("stage.json", "run.json", "metrics.json", "model.pt", "config.yaml", "last.ckpt")
    written = {r: [w for w in p["writes"] if w.endswith(records)] for r, p in procs.items()}
    assert written[1] == [], written[1]
    assert {Path(w).name for w in written[0]} == set(records)
