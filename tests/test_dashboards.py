"""Eval metrics reach the dashboards: wandb (offline run files), TensorBoard (event files read
back) and CSV, tagged with the run, its variant and its sweep group."""
from __future__ import annotations

import csv
import json

import pytest

from n2n.runner.loggers import LogContext, eval_scalars, log_eval_metrics

METRICS = {"_info": {"split": "test"}, "all": {"ade": 1.5, "fde": 2.5, "n": 12},
           "crowd": {"ade": 1.25, "fde": 2.0, "n": 6}}


@pytest.fixture
def offline(monkeypatch, tmp_path):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))


def test_eval_scalars_skip_records_and_keep_every_scenario():
    assert eval_scalars(METRICS) == {"eval/all/ade": 1.5, "eval/all/fde": 2.5, "eval/all/n": 12.0,
                                     "eval/crowd/ade": 1.25, "eval/crowd/fde": 2.0, "eval/crowd/n": 6.0}


def test_eval_metrics_reach_csv_tensorboard_and_wandb(tmp_path, offline):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ctx = LogContext(save_dir=tmp_path, run_name="grouped-s0", stage="eval", group="fusion", variant="grouped")
    log_eval_metrics({"tensorboard": {}, "wandb": {"mode": "offline"}}, ctx, METRICS)

    (row,) = csv.DictReader(open(tmp_path / "logs" / "attempt0" / "metrics.csv"))
    assert float(row["eval/crowd/ade"]) == 1.25
    assert "variant: grouped" in (tmp_path / "logs" / "attempt0" / "hparams.yaml").read_text()

    (events,) = (tmp_path / "tensorboard").glob("events.out.tfevents.*")
    acc = EventAccumulator(str(events))
    acc.Reload()
    assert acc.Scalars("eval/crowd/ade")[0].value == pytest.approx(1.25)
    hparams = acc.PluginTagToContent("hparams")
    assert b"grouped" in b"".join(hparams.values()) and b"fusion" in b"".join(hparams.values())

    # wandb's offline run file (what `wandb sync` uploads) is a binary record log; newer wandb
    # has no Python reader for it, so look for the logged keys and tags in its bytes
    (run,) = (tmp_path / "wandb").glob("offline-run-*/run-*.wandb")
    data = run.read_bytes()
    for needle in (b"eval/all/fde", b"eval/crowd/ade", b'"grouped"', b'"fusion"', b"variant"):
        assert needle in data, needle
