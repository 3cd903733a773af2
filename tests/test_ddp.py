"""DDP on CPU: two gloo processes train each stage of every policy together (NoMaD's EMA among
them); each rank takes half the data, so half a single process's steps; rank 0 alone writes the
records, and alone computes the frozen Teacher's ctx table (the other rank waits and reads it).

A ``sitecustomize`` on the children's path watches every process the run starts: its rank and
world size, each optimiser step, and every file it moves into place under ``--out`` (all n2n
records and artifacts are written atomically, through ``os.replace``).
"""
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fixtures import baseline_names, make_gnm, policy_card, policy_overrides
from n2n.distributed import computed_by_rank_zero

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


RECORDS = ("stage.json", "run.json", "metrics.json", "model.pt", "config.yaml", "last.ckpt", ".npy")
BASELINES = baseline_names()


def run_ddp(tmp_path: Path, name: str, batch_size: int = 4) -> tuple[dict, dict, dict[int, dict]]:
    """``n2n run`` of a tiny ``name`` on 2 gloo processes: (run.json, steps per stage, processes by rank)."""
    data = make_gnm(tmp_path / "gnm")
    out = tmp_path / "out"
    probe = tmp_path / "probe"
    probe.mkdir()
    (probe / "sitecustomize.py").write_text(PROBE)
    log = tmp_path / "processes.jsonl"
    env = {**os.environ, "PYTHONPATH": f"{probe}:{ROOT}", "N2N_PROBE_LOG": str(log),
           "N2N_PROBE_OUT": str(out), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "n2n.cli", "run", str(policy_card(name)),
           *policy_overrides(name, data, epochs=2, batch_size=batch_size),  # each rank sees half the data
           "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp", "--out", str(out)]
    if name == "narrate2nav":
        cmd += ["data.goal=horizon", "--stages", "finetune"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    (run_dir,) = [p for p in (out / "runs").iterdir() if p.is_dir()]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["status"] == "done"
    steps = {}
    for stage, folder in run["stages"].items():
        record = json.loads((run_dir / folder / "stage.json").read_text())
        assert record["status"] == "done", stage
        if stage != "eval":
            steps[stage] = json.loads((run_dir / folder / "metrics.json").read_text())["steps"]
    procs = {p["rank"]: p for p in map(json.loads, log.read_text().splitlines()) if p["steps"] or p["writes"]}
    assert sorted(procs) == [0, 1] and procs[0]["pid"] != procs[1]["pid"]  # two processes trained
    assert procs[1]["world"] == "2"
    written = {r: [w for w in p["writes"] if w.endswith(RECORDS)] for r, p in procs.items()}
    assert written[1] == [], written[1]  # rank 1 wrote no record, no artifact, no table
    return run, steps, {r: {**p, "records": {Path(w).name for w in written[r]}} for r, p in procs.items()}


def half_steps(train_samples: int, batch_size: int, epochs: int = 2, drop_last: bool = False) -> int:
    """Optimiser steps of one rank of two: half the samples each (DistributedSampler pads)."""
    half = -(-train_samples // 2)
    return epochs * (half // batch_size if drop_last else -(-half // batch_size))


@pytest.mark.slow  # two processes train through gloo: ~30 s on 2 cores
def test_ddp_two_cpu_processes(tmp_path):
    run, steps, procs = run_ddp(tmp_path, "narrate2nav")
    out = tmp_path / "out"
    ckpt = next((out / "stages").glob("teacher-*/model.pt"))
    assert torch.load(ckpt, weights_only=True)["stage"] == "teacher"
    # each rank took every step of every stage; with half the data each, half a single process's
    train = 4 * (16 - 2 * 5)  # make_gnm: 4 trajectories of 16 frames, context 5
    expected = {"teacher": half_steps(train, 4), "finetune": half_steps(train, 4),
                "pretrain": half_steps(train, 4, drop_last=True)}  # pretraining drops the last incomplete batch
    assert steps == expected
    assert procs[0]["steps"] == procs[1]["steps"] == sum(expected.values())
    # rank 0 wrote every record and the Teacher's ctx tables (train and val), which rank 1 read
    assert procs[0]["records"] == set(RECORDS[:-1]) | {"teacher_ctx_train.npy", "teacher_ctx_val.npy"}


@pytest.mark.slow
@pytest.mark.parametrize("name", BASELINES)
def test_ddp_trains_each_baseline_on_two_processes(name, tmp_path):
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    run, steps, procs = run_ddp(tmp_path, name)
    cfg = load_experiment(policy_card(name), policy_overrides(name, tmp_path / "gnm", epochs=2, batch_size=4)).cfg
    train = len(build_dataset(cfg).split("train"))
    assert steps == {"train": half_steps(train, 4)}
    assert procs[0]["steps"] == procs[1]["steps"] == steps["train"]
    assert procs[0]["records"] == set(RECORDS[:-1])
    if name == "nomad":  # the EMA stepped on each rank's synchronised weights, once per optimiser step
        last = next((tmp_path / "out" / "stages").glob("train-*/checkpoints/last.ckpt"))
        ckpt = torch.load(last, weights_only=True)
        assert int(ckpt["state_dict"]["ema.updates"]) == ckpt["global_step"] == steps["train"]


def test_rank_zero_computes_and_the_others_wait_then_read(tmp_path, monkeypatch):
    path = tmp_path / "table.npy"
    calls = []

    def compute():
        calls.append(1)
        np.save(path, np.arange(3))
        return np.arange(3)

    monkeypatch.setenv("RANK", "1")
    writer = threading.Timer(0.3, lambda: np.save(path, np.arange(4)))  # rank 0, elsewhere, a little later
    writer.start()
    started = time.monotonic()
    got = computed_by_rank_zero(path, compute, np.load, poll_s=0.05, timeout_s=30)
    writer.join()
    assert calls == [] and list(got) == [0, 1, 2, 3] and time.monotonic() - started >= 0.25
    monkeypatch.setenv("RANK", "0")
    path.unlink()
    assert list(computed_by_rank_zero(path, compute, np.load)) == [0, 1, 2] and calls == [1]
    assert list(computed_by_rank_zero(path, lambda: 1 / 0, np.load)) == [0, 1, 2]  # there: read, not computed


def test_a_rank_waiting_for_a_file_rank_0_never_writes_stops_saying_so(tmp_path, monkeypatch):
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(TimeoutError, match=r"rank 2: waited 0 s for rank 0 to write .*N2N_RANK0_WAIT_S"):
        computed_by_rank_zero(tmp_path / "never.npy", lambda: 1, np.load, poll_s=0.01, timeout_s=0.1)
