"""The stages hand each other what they should: Teacher -> pretrain -> finetune -> eval, and the
Student they produce has learnt something. Faults these tests exist for (each was once green):
pretraining ignores the Teacher's artifact, the ctx table hands every sample row 0, fine-tuning
ignores the pretrained Student, training that does not learn, ``--force`` that reuses.

Most checks read only what a run writes (``model.pt``, ``predictions.npz``, ``stage.json``). The
few internals they need sit in the helpers right below, so a redesign of the runner's seams
repoints them in one place.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fixtures import make_gnm, tiny_overrides
from n2n.cli import main
from n2n.models.navnet import Observation

QUICK = Path(__file__).resolve().parent.parent / "experiments" / "quickstart.yaml"


# ----------------------------------------------------------------------------- internals, in one place

def build_net(art: dict[str, Any]) -> torch.nn.Module:
    """The network a ``model.pt`` payload holds (Teacher or Student), weights loaded, eval mode."""
    from n2n.models.build import build_teacher
    from n2n.policies import policy_for

    cfg = art["config"]
    net = build_teacher(cfg) if art["stage"] == "teacher" else policy_for(cfg).build_net(cfg)
    net.load_state_dict(art["state_dict"])
    return net.eval()


def teacher_encoding(teacher: torch.nn.Module, sample: dict[str, Any]) -> np.ndarray:
    """The Teacher's ctx token for one dataset sample (what pretraining distils)."""
    from n2n.data.datamodule import collate_samples

    with torch.no_grad():
        return teacher.encode(collate_samples([sample])).ctx[0].float().numpy()


def pretrain_inputs(cfg: dict[str, Any], dataset: Any, teacher_folder: Path) -> tuple[torch.nn.Module, Any]:
    """(the module the pretrain stage trains, the training split its loader reads)."""
    from n2n.policies import policy_for
    from n2n.runner.pipeline import stage_inputs

    module, dm = stage_inputs(policy_for(cfg), "pretrain", cfg, dataset, ["teacher"], {"teacher": teacher_folder})
    return module, dm.split_dataset("train")


ENCODER_PREFIX = "vision."  # the Student's image encoder in its state_dict


# ----------------------------------------------------------------------------- runs

def stage_folder(out: Path, stage: str, run: str = "quickstart-s0") -> Path:
    record = json.loads((out / "runs" / run / "run.json").read_text())
    return (out / "runs" / run / record["stages"][stage]).resolve()


def artifact(folder: Path) -> dict[str, Any]:
    return torch.load(folder / "model.pt", weights_only=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_gnm(tmp_path_factory.mktemp("gnm"))


@pytest.fixture(scope="module")
def pipeline(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    assert main(["run", str(QUICK), *tiny_overrides(data), "--out", str(out)]) == 0
    return out


def same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_pretraining_starts_from_the_teachers_artifact_and_sample_i_gets_ctx_row_i(pipeline, data):
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    teacher_folder = stage_folder(pipeline, "teacher")
    teacher_art = artifact(teacher_folder)
    cfg = load_experiment(QUICK, tiny_overrides(data)).cfg
    dataset = build_dataset(cfg)
    module, samples = pretrain_inputs(cfg, dataset, teacher_folder)
    assert same_state(module.teacher.state_dict(), teacher_art["state_dict"])
    teacher = build_net(teacher_art)
    raw = dataset.split("train")
    assert len(samples) == len(raw) > 2
    mine = np.stack([samples[i]["teacher_ctx"].numpy() for i in range(len(raw))])
    truth = np.stack([teacher_encoding(teacher, raw[i]) for i in range(len(raw))])
    spread = np.abs(truth - truth.mean(0)).mean()
    err = np.abs(mine - truth).max()
    assert spread > 0.01 and err < 0.05 * spread, (err, spread)  # vision features are cached as fp16


def _same_shape_garbage(blob: bytes) -> bytes:
    """The table's header with random float32 rows: same size, same shape, loads fine."""
    return blob[:128] + np.random.default_rng(1).standard_normal((len(blob) - 128) // 4).astype(np.float32).tobytes()


@pytest.mark.parametrize("damage", [
    pytest.param(_same_shape_garbage, id="same-shape-garbage"),
    pytest.param(lambda blob: blob[: len(blob) // 2], id="truncated"),
    pytest.param(lambda blob: np.random.default_rng(2).integers(0, 256, 3000, dtype=np.uint8).tobytes(),
                 id="random-bytes"),
    pytest.param(lambda blob: blob[:-1] + bytes([blob[-1] ^ 1]), id="one-flipped-bit"),
])
def test_a_damaged_teacher_table_is_found_by_verify_and_rebuilt_from_the_teacher(pipeline, data, capsys, damage):
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    teacher_folder = stage_folder(pipeline, "teacher")
    table = teacher_folder / "teacher_ctx_train.npy"
    record = json.loads((teacher_folder / "stage.json").read_text())
    assert table.is_file() and record["tables"]["teacher_ctx_train.npy"]["size"] == table.stat().st_size
    good = np.load(table).copy()
    capsys.readouterr()
    assert main(["runs", "verify", str(pipeline)]) == 0
    table.write_bytes(damage(table.read_bytes()))
    assert main(["runs", "verify", str(pipeline)]) == 1
    assert f"damaged  {teacher_folder.name}: teacher_ctx_train.npy: " in capsys.readouterr().out
    cfg = load_experiment(QUICK, tiny_overrides(data)).cfg
    _, samples = pretrain_inputs(cfg, build_dataset(cfg), teacher_folder)
    said = [line for line in capsys.readouterr().out.splitlines() if "teacher_ctx" in line]
    assert len(said) == 1 and said[0].startswith(f"rebuilding {table}: "), said
    mine = np.stack([samples[i]["teacher_ctx"].numpy() for i in range(len(samples))])
    np.testing.assert_allclose(mine, good, atol=1e-5)   # the Teacher's rows again, not the garbage
    assert main(["runs", "verify", str(pipeline)]) == 0
    capsys.readouterr()
    pretrain_inputs(cfg, build_dataset(cfg), teacher_folder)   # intact now: read, not rebuilt
    assert "rebuilding" not in capsys.readouterr().out


@pytest.mark.parametrize("tamper", ["delete-table", "forge-record"])
def test_a_missing_table_or_a_forged_record_is_found_by_verify_and_rebuilt(pipeline, data, capsys, tamper):
    """The table's checksum lives in the Teacher's stage.json: removing the table, or changing
    its record, is caught by `n2n runs verify` (exit 1) and by the next use, which rebuilds it."""
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    teacher_folder = stage_folder(pipeline, "teacher")
    table, record_file = teacher_folder / "teacher_ctx_val.npy", teacher_folder / "stage.json"
    good = np.load(table).copy()
    if tamper == "delete-table":
        table.unlink()
        says = "teacher_ctx_val.npy: missing"
    else:
        record = json.loads(record_file.read_text())
        record["tables"]["teacher_ctx_val.npy"]["sha256"] = "0" * 64
        record_file.write_text(json.dumps(record))
        says = "teacher_ctx_val.npy: checksum differs from its record"
    capsys.readouterr()
    assert main(["runs", "verify", str(pipeline)]) == 1
    assert f"damaged  {teacher_folder.name}: {says}" in capsys.readouterr().out
    cfg = load_experiment(QUICK, tiny_overrides(data)).cfg
    pretrain_inputs(cfg, build_dataset(cfg), teacher_folder)
    np.testing.assert_allclose(np.load(table), good, atol=1e-5)
    assert main(["runs", "verify", str(pipeline)]) == 0


def test_finetuning_starts_from_the_pretrained_student(pipeline, data):
    # a frozen encoder keeps its pretrained weights exactly: the fine-tuned artifact must hold them
    assert main(["run", str(QUICK), *tiny_overrides(data), "finetune.freeze_encoder=true", "--name", "frozen",
                 "--stages", "finetune", "--out", str(pipeline)]) == 0
    pre = artifact(stage_folder(pipeline, "pretrain", "frozen"))["state_dict"]
    fine = artifact(stage_folder(pipeline, "finetune", "frozen"))["state_dict"]
    # its weights, that is: a frozen encoder's BatchNorm statistics still move in training mode
    enc = lambda state: {k: v for k, v in state.items() if k.startswith(ENCODER_PREFIX) and "running_" not in k
                         and "num_batches" not in k}
    assert enc(pre) and same_state(enc(fine), enc(pre))
    assert not same_state(fine, pre)  # the rest did train


def test_eval_scores_the_finetuned_student(pipeline, data):
    """The eval stage's predictions are the fine-tuned Student's, in metres."""
    from n2n.analysis.predictions import load_predictions

    student = build_net(artifact(stage_folder(pipeline, "finetune")))
    pred = load_predictions(stage_folder(pipeline, "eval") / "predictions.npz")
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    test = build_dataset(load_experiment(QUICK, tiny_overrides(data)).cfg).split("test")
    sample = test[0]
    i = pred.find(sample["traj"], int(sample["frame"]))
    with torch.no_grad():
        mine = student.predict(Observation(frames=sample["past_frames"][None], goal=sample["goal"][None]))[0].numpy()
    np.testing.assert_allclose(pred.pred[i], mine, atol=1e-4)  # this data is in metres (no normalize)


def constant_velocity(past: np.ndarray, horizon: int) -> np.ndarray:
    """Keep the last step's displacement: the robot is at the origin of the frame at t."""
    step = -past[:, -1]
    return step[:, None, :] * np.arange(1, horizon + 1)[None, :, None]


def test_the_finetuned_student_beats_constant_velocity(tmp_path):
    from n2n.analysis.predictions import load_predictions
    from n2n.analysis.metrics import ade

    # 13 training trajectories: one of each scenario is carved into validation, eight remain
    data = make_gnm(tmp_path / "gnm", n_train=13, n_test=3, seed=1)
    out = tmp_path / "out"
    assert main(["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "finetune.epochs=20",
                 "finetune.lr=3e-3", "finetune.batch_size=8", "finetune.scheduler=none", "finetune.patience=null",
                 "eval.split=train", "--out", str(out)]) == 0
    pred = load_predictions(stage_folder(out, "eval") / "predictions.npz")
    cv = ade(constant_velocity(pred.past, pred.gt.shape[1]), pred.gt).mean()
    learnt = ade(pred.pred, pred.gt).mean()
    assert learnt < 0.75 * cv, (learnt, cv)  # measured: 0.12-0.2 against 0.40 (untrained: 1.5)


def test_force_retrains_and_without_it_reuses(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "stages=[finetune]", "finetune.epochs=1", "--out", str(tmp_path)]
    assert main(args) == 0
    folder = stage_folder(tmp_path, "finetune")
    first = json.loads((folder / "stage.json").read_text())["finished"]
    capsys.readouterr()
    assert main([*args, "--force"]) == 0
    out = capsys.readouterr().out
    assert f"training {folder.name}" in out and "reusing" not in out
    record = json.loads((folder / "stage.json").read_text())
    assert record["status"] == "done" and record["finished"] > first
    assert main(args) == 0
    assert f"reusing {folder.name}" in capsys.readouterr().out
    assert json.loads((folder / "stage.json").read_text())["finished"] == record["finished"]


def test_a_table_datamodule_keeps_the_loader_options_and_frame_choice():
    """Row i of the table goes to split sample i; batch size and which frames load pass through."""
    from torch.utils.data import Dataset

    from n2n.data.tables import TableDataModule, WithSampleRows

    class Samples(Dataset):
        def __init__(self, load_frames):
            self.load_frames, self.scenario = load_frames, "crowd"

        def __len__(self):
            return 5

        def __getitem__(self, i):
            return {"index": torch.tensor(4 - i), "x": torch.zeros(2)}   # stored in reverse order

    class Data:
        def split(self, name, load_frames="both"):
            return Samples(load_frames)

    table = np.arange(10, dtype=np.float64).reshape(5, 2)
    dm = TableDataModule(Data(), "ctx", {"train": table}, batch_size=2, load_frames="none", num_workers=0)
    split = dm.split_dataset("train")
    assert split.load_frames == "none" and split.scenario == "crowd"   # the base's attributes show through
    assert split[0]["ctx"].dtype == torch.float32 and split[0]["ctx"].tolist() == [8.0, 9.0]
    assert dm.batch_size == 2
    with pytest.raises(ValueError, match="ctx table has 4 rows for 5 samples"):
        WithSampleRows(Samples("none"), "ctx", table[:4])
    with pytest.raises(AttributeError):
        WithSampleRows.__new__(WithSampleRows).table   # no recursion before __init__ ran
