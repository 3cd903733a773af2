"""Eval metrics reach the dashboards: wandb (offline run files), TensorBoard (event files read
back) and CSV, tagged with the run, its variant and its sweep; each stage of an experiment run is
a wandb run in the group of that experiment run, of the stage's job type."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from n2n.runner.loggers import LogContext, eval_scalars, finish_loggers, log_eval_metrics

METRICS = {"_info": {"split": "test"}, "all": {"ade": 1.5, "fde": 2.5, "n": 12},
           "crowd": {"ade": 1.25, "fde": 2.0, "n": 6}}


@pytest.fixture
def offline(monkeypatch, tmp_path):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))


def flushed() -> None:
    """Wait for wandb's service to write out the finished runs (it does so after finish returns;
    a process exiting waits the same way)."""
    import wandb

    wandb.teardown()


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
    flushed()
    (run,) = (tmp_path / "wandb").glob("offline-run-*/run-*.wandb")
    data = run.read_bytes()
    for needle in (b"eval/all/fde", b"eval/crowd/ade", b'"grouped"', b'"fusion"', b"variant"):
        assert needle in data, needle


# ----------------------------------------------------------------------------- one experiment, read back

def wandb_records(path):
    """The records of a wandb run file (``run-<id>.wandb``), decoded with wandb's own protobuf
    classes: the file is a LevelDB-style log (a 7-byte ``:W&B`` header, 32 KiB blocks, each chunk
    a crc32, a little-endian length, a type: 1 full, 2 first, 3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, pending = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 0:
            break
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):
            yield wandb_internal_pb2.Record.FromString(pending)


def logged_values(records) -> dict:
    """The history of a run's records: key -> value, a media entry as the dict wandb logs for it."""
    out: dict = {}
    for r in records:
        for item in (r.history.item if r.HasField("history") else ()):
            *parents, leaf = [item.key] if item.key else list(item.nested_key)
            node = out
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = json.loads(item.value_json)
    return out


def tiny_predictions(path):
    from n2n.analysis.predictions import Predictions, save_predictions_npz

    rng = np.random.default_rng(0)
    n, k = 4, 5
    gt = np.cumsum(np.tile([[0.4, 0.0]], (n, k, 1)), axis=1).astype(np.float32)
    return save_predictions_npz(Predictions(
        pred=(gt + rng.normal(0, 0.1, gt.shape)).astype(np.float32), gt=gt,
        scenario=np.array(["crowd", "crowd", "intersection", "intersection"]), traj=np.array(["a", "b", "c", "d"]),
        frame=np.arange(n), past=-gt[:, ::-1], goal=gt[:, -1], ped_now=np.tile([[[1.0, 0.3]]], (n, 1, 1)).astype(np.float32),
        ped_future=np.tile([[[[1.0, 0.3]]]], (n, k, 1, 1)).astype(np.float32),
        ped_radius=np.full((n, 1), 0.3, np.float32), has_peds=np.ones(n, bool)), path)


def test_an_eval_stage_logs_a_table_per_scenario_and_a_figure_in_its_runs_group(tmp_path, offline):
    """wandb: the stage is a run of job type `eval` in the group of its experiment run (wandb's
    reference for wandb.init: a group per experiment, a job type per job), with the metrics as a
    table (a row per scenario) and the top-down figure as an image; TensorBoard gets the same."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tiny_predictions(tmp_path / "predictions.npz")
    ctx = LogContext(save_dir=tmp_path, run_name="grouped-s0", stage="eval", group="fusion", variant="grouped")
    log_eval_metrics({"tensorboard": {}, "wandb": {"mode": "offline"}}, ctx, METRICS)
    assert (tmp_path / "topdown.png").is_file()

    flushed()
    (run_dir,) = (tmp_path / "wandb").glob("offline-run-*")
    records = list(wandb_records(next(run_dir.glob("run-*.wandb"))))
    (run,) = [r.run for r in records if r.HasField("run")]
    assert (run.run_group, run.job_type, run.display_name) == ("grouped-s0", "eval", "grouped-s0/eval")
    assert list(run.tags) == ["sweep:fusion", "eval"]
    history = logged_values(records)
    assert history["eval/metrics"]["_type"] == "table-file" and history["eval/topdown"]["_type"] == "image-file"
    assert history["eval/crowd/ade"] == 1.25
    table = json.loads((run_dir / "files" / history["eval/metrics"]["path"]).read_text())
    assert table["columns"] == ["scenario", "ade", "fde", "n"]
    assert table["data"] == [["crowd", 1.25, 2.0, 6], ["all", 1.5, 2.5, 12]]
    image = run_dir / "files" / history["eval/topdown"]["path"]
    assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and history["eval/topdown"]["width"] > 300

    (events,) = (tmp_path / "tensorboard").glob("events.out.tfevents.*")
    acc = EventAccumulator(str(events), size_guidance={"images": 0, "tensors": 0})
    acc.Reload()
    assert acc.Scalars("eval/crowd/ade")[0].value == pytest.approx(1.25)
    (img,) = acc.Images("eval/topdown")
    assert img.width > 300 and img.height > 100
    text = acc.Tensors("eval/metrics/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "| crowd | 1.25 | 2 | 6 |" in text


def test_a_training_stage_is_a_run_of_its_stages_job_type_in_the_runs_group(tmp_path, offline):
    from n2n.runner.loggers import WandbLoggerPlugin

    ctx = LogContext(save_dir=tmp_path, run_name="nomad-s1", stage="train", group="quickstart", variant="nomad",
                     config={"seed": 1})
    logger = WandbLoggerPlugin(mode="offline").create(ctx)
    logger.log_metrics({"train/loss": 0.5}, step=3)
    run_id = logger.experiment.id
    finish_loggers()
    flushed()
    records = list(wandb_records(next(tmp_path.glob(f"wandb/offline-run-*-{run_id}/run-{run_id}.wandb"))))
    (run,) = [r.run for r in records if r.HasField("run")]
    assert (run.run_group, run.job_type) == ("nomad-s1", "train")
    config = {item.key: json.loads(item.value_json) for item in run.config.update}
    assert config["n2n"]["sweep"] == "quickstart" and config["seed"] == 1
