"""Budgets, early stopping, the best checkpoint, validation that is never test, and the marks the
reports put on unconverged rows (docs/runner.md, "Budgets and convergence")."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch import nn

from fixtures import baseline_overrides, make_gnm, tiny_overrides
from n2n.cli import main
from n2n.runner.convergence import improving_at_end
from n2n.runner.pipeline import finish_training
from n2n.runner.trainer import make_trainer
from n2n.training.modules import StageModule

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"
GNM = ROOT / "experiments" / "baselines" / "cpu" / "gnm.yaml"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_gnm(tmp_path_factory.mktemp("gnm"), n_train=6)


class Loader:
    """A fixed list of batches (a DataLoader's contract for Lightning: iterable with a length)."""

    def __init__(self, n: int, size: int = 4):
        self.batches = [{"traj": ["t"] * size, "x": torch.ones(size, 1)} for _ in range(n)]

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class Scripted(StageModule):
    """A stage whose validation metric follows a script, one value per epoch; its one weight
    counts the optimiser steps taken (lr 1 on a constant gradient), so a checkpoint tells its epoch."""

    stage = "train"

    def __init__(self, cfg, script):
        super().__init__(cfg)
        self.w = nn.Parameter(torch.zeros(1))
        self.script = script
        self.lrs: list[float] = []

    def training_step(self, batch, _):
        self.lrs.append(self.trainer.optimizers[0].param_groups[0]["lr"])
        return -self.w.sum()  # SGD-like: each step adds lr to w

    def validation_step(self, batch, _):
        self.log("val/ade", torch.tensor(self.script[min(self.current_epoch, len(self.script) - 1)]))

    def configure_optimizers(self):
        return self.with_schedule(torch.optim.SGD([self.w], lr=self.stage_cfg["lr"]))  # the stage's own schedule


def stage_cfg(**kw):
    base = {"epochs": 20, "batch_size": 4, "lr": 1.0, "weight_decay": 0.0, "scheduler": "none", "warmup_epochs": 0,
            "limit_batches": None, "val_every": 1, "max_steps": None, "max_samples": None, "patience": 2,
            "min_delta": 0.0, "monitor": None, "min_steps": None}
    return {"seed": 0, "trainer": {"accelerator": "cpu", "devices": 1}, "train": {**base, **kw}, "logger": {}}


def fit(module, cfg, folder, batches=3):
    trainer = make_trainer(cfg, "train", "h", folder, [], monitor="val/ade")
    trainer.fit(module, train_dataloaders=Loader(batches), val_dataloaders=Loader(1))
    return trainer


def test_early_stopping_stops_on_a_plateau_and_keeps_the_best_checkpoint(tmp_path):
    cfg = stage_cfg(patience=2)
    module = Scripted(cfg, [1.0, 0.5, 0.7, 0.6, 0.9, 0.1])  # best at epoch 2, then two without improvement
    trainer = fit(module, cfg, tmp_path)
    assert trainer.current_epoch == 4                    # stopped after epoch 4, before the 0.1 of epoch 6
    record = finish_training(trainer, module, cfg["train"], 1.0)
    assert record["stopped"] == "plateau" and record["converged"] is True
    assert record["best_epoch"] == 2 and record["best_value"] == pytest.approx(0.5)
    assert module.w.item() == pytest.approx(6.0)         # 3 steps an epoch: the weights of epoch 2, not of the last
    assert record["steps"] == 12 and record["samples"] == 48 and record["forward_gflop_per_sample"] is not None
    assert [p["value"] for p in record["curve"]] == pytest.approx([1.0, 0.5, 0.7, 0.6])


def test_early_stopping_waits_for_min_steps_then_keeps_the_best(tmp_path):
    # NoMaD's shape: validation first gets worse, then improves past where it started
    script = [3.0, 3.4, 3.5, 3.3, 2.0, 1.0, 1.2, 1.3, 1.4]
    cfg = stage_cfg(patience=2)
    trainer = fit(Scripted(cfg, script), cfg, tmp_path / "plain")
    assert trainer.current_epoch == 3  # without a floor, the rise reads as a plateau after epoch 3
    cfg = stage_cfg(patience=2, min_steps=12)
    module = Scripted(cfg, script)
    trainer = fit(module, cfg, tmp_path / "floor")
    record = finish_training(trainer, module, cfg["train"], 1.0)
    assert record["stopped"] == "plateau" and record["best_epoch"] == 6 and record["best_value"] == pytest.approx(1.0)
    assert trainer.current_epoch == 8  # epochs 7 and 8 without improving after the floor's 12 steps
    assert module.w.item() == pytest.approx(18.0)  # the best epoch's weights


def test_nomad_waits_out_its_first_validations():
    from n2n.policies import get_policy

    assert get_policy("nomad").defaults()["train"]["min_steps"] == 400
    assert get_policy("gnm").defaults()["train"]["min_steps"] is None


def test_a_stage_stopped_at_its_budget_while_improving_is_not_converged(tmp_path):
    cfg = stage_cfg(epochs=4, patience=2)
    module = Scripted(cfg, [1.0, 0.8, 0.6, 0.4])
    trainer = fit(module, cfg, tmp_path)
    record = finish_training(trainer, module, cfg["train"], 1.0)
    assert record["stopped"] == "budget" and record["converged"] is False and record["best_epoch"] == 4
    # the same budget on a flat curve: converged
    cfg = stage_cfg(epochs=5, patience=2)
    module = Scripted(cfg, [1.0, 0.5, 0.5, 0.499, 0.4995])
    record = finish_training(fit(module, cfg, tmp_path / "flat"), module, cfg["train"], 1.0)
    assert record["stopped"] == "budget" and record["converged"] is True


def test_the_rule_compares_the_last_window_with_what_came_before():
    assert improving_at_end([1.0, 0.9, 0.8], window=5)             # too short to tell: still improving
    assert not improving_at_end([1.0, 0.5, 0.5, 0.5], window=2)
    assert improving_at_end([1.0, 0.5, 0.5, 0.45], window=2)       # 10% better in the window
    assert not improving_at_end([1.0, 0.5, 0.5, 0.498], window=2)  # within the 1% tolerance
    assert not improving_at_end([], window=2)


@pytest.mark.parametrize("budget", [{"max_steps": 10}, {"max_samples": 40}])
def test_a_schedule_over_a_step_budget_ends_at_the_budget(tmp_path, budget):
    cfg = stage_cfg(scheduler="cosine", warmup_epochs=1, patience=None, lr=0.1, **budget)
    module = Scripted(cfg, [1.0] * 20)
    trainer = fit(module, cfg, tmp_path, batches=3)  # 3 steps an epoch: the budget ends mid-epoch 4
    assert trainer.global_step == 10
    lrs = module.lrs
    assert len(lrs) == 10 and lrs[0] == pytest.approx(0.1 / 3)       # warm-up: one epoch = 3 steps
    assert lrs[2] == pytest.approx(0.1)                               # the peak at the end of warm-up
    assert 0 < lrs[-1] < 0.01 and all(a >= b for a, b in zip(lrs[2:], lrs[3:]))  # cosine decays to the end
    scheduler = trainer.lr_scheduler_configs[0].scheduler
    assert scheduler.lr_lambdas[0](10) == pytest.approx(0.0)          # zero exactly at the budget, not before
    record = finish_training(trainer, module, cfg["train"], 1.0)
    assert record["curve"][-1]["step"] == 10                          # the budget's last steps were validated


def test_no_stage_ever_validates_on_the_test_split(data, tmp_path, monkeypatch):
    from n2n.data.datamodule import N2NDataModule

    seen: list[tuple[str, bool]] = []
    real = N2NDataModule._loader

    def spy(self, name, train):
        seen.append((name, train))
        return real(self, name, train)

    monkeypatch.setattr(N2NDataModule, "_loader", spy)
    assert main(["run", str(QUICK), *tiny_overrides(data), "teacher.epochs=1", "pretrain.epochs=1",
                 "finetune.epochs=1", "--out", str(tmp_path)]) == 0
    assert main(["run", str(GNM), *baseline_overrides(data, "gnm", epochs=1), "--out", str(tmp_path)]) == 0
    assert ("val", False) in seen and not any(name == "test" for name, _ in seen), seen
    from n2n.data.tables import TableDataModule  # pretraining's tables: train and val only
    stages = sorted((tmp_path / "stages").glob("teacher-*/teacher_ctx_*.npy"))
    assert {p.name for p in stages} == {"teacher_ctx_train.npy", "teacher_ctx_val.npy"}
    assert TableDataModule.__mro__[1] is N2NDataModule
    finetune = next((tmp_path / "stages").glob("finetune-*"))
    record = json.loads((finetune / "metrics.json").read_text())
    assert record["validation"]["source"] == "carved" and record["validation"]["trajectories"]


def test_a_matched_budget_gives_every_variant_the_same_samples(data, tmp_path):
    sweep = tmp_path / "budget.yaml"
    sweep.write_text(json.dumps({
        "name": "budget", "base": str(QUICK), "seeds": [0],
        "budget": {"samples": 48, "patience": 3},
        "variants": {"scratch": {"experiment": str(ROOT / "experiments" / "ablations" / "no_pretrain.yaml"),
                                 "overrides": tiny_overrides(data)},
                     "gnm": {"experiment": str(GNM), "overrides": baseline_overrides(data, "gnm", epochs=9)}}}))
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "out")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv")))
    by_run = {r["run"]: r for r in rows if r["scenario"] == "all"}
    assert set(by_run) == {"scratch-s0", "gnm-s0"}
    # 3 steps of batch 16 (the epoch's last batch may be short): the same samples for both, counted as seen
    assert len({r["samples"] for r in by_run.values()}) == 1 and 32 < int(by_run["gnm-s0"]["samples"]) <= 48
    assert {r["steps"] for r in by_run.values()} == {"3"}
    for r in by_run.values():
        assert float(r["train_seconds"]) > 0 and float(r["train_gflop"]) > 0 and r["converged"] in ("true", "false")
    # the report marks what did not converge (three steps and one validation: still improving)
    assert main(["compare", str(tmp_path / "out"), "--out", str(tmp_path / "report"), "--no-report"]) == 0
    md = (tmp_path / "report" / "results.md").read_text()
    assert "## Training" in md and "‡ scratch: not converged" in md and "| scratch ‡ |" in md
    table = list(csv.DictReader(open(tmp_path / "report" / "results.csv")))
    assert {r["converged"] for r in table} == {"false"} and {r["samples"] for r in table} == {by_run["gnm-s0"]["samples"]}


def test_bad_budgets_are_one_line_errors(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "--out", str(tmp_path), "--dry-run"]
    assert main([*args, "finetune.max_steps=5", "finetune.max_samples=64"]) == 2
    assert "set either max_steps or max_samples" in capsys.readouterr().err
    assert main([*args, "finetune.patience=0"]) == 2
    assert "finetune.patience" in capsys.readouterr().err
    sweep = tmp_path / "bad.yaml"
    for budget, message in (({"steps": 5, "samples": 9}, "exactly one of steps"), ({"epochs": 3}, "unknown budget key"),
                            ({"steps": 0}, "positive int")):
        sweep.write_text(json.dumps({"base": str(QUICK), "budget": budget}))
        assert main(["sweep", str(sweep), "--out", str(tmp_path), "--dry-run"]) == 2
        assert message in capsys.readouterr().err


def test_a_stage_steps_with_the_fused_adam_kernel_and_matches_the_per_tensor_loop():
    """One kernel over all parameters (the CPU default is a loop of small ops per tensor), with
    the same result as that loop."""
    from n2n.training.modules import fused_supported

    class Net(StageModule):
        stage = "train"

        def __init__(self, cfg):
            super().__init__(cfg)
            self.a, self.b = nn.Linear(4, 3), nn.Linear(3, 2)

    cfg = stage_cfg(lr=0.01, weight_decay=0.1)
    torch.manual_seed(0)
    net = Net(cfg)
    opt = net.configure_optimizers()
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["fused"] is True
    ref_params = [p.detach().clone().requires_grad_() for p in net.parameters()]
    ref = torch.optim.AdamW(ref_params, lr=0.01, weight_decay=0.1, foreach=False)
    for _ in range(3):
        for p, q in zip(net.parameters(), ref_params):
            p.grad = torch.full_like(p, 0.5)
            q.grad = torch.full_like(q, 0.5)
        opt.step()
        ref.step()
    for p, q in zip(net.parameters(), ref_params):
        torch.testing.assert_close(p, q)
    assert not fused_supported([torch.zeros(2, dtype=torch.long)]) and not fused_supported([])


class ConvStage(StageModule):
    """A small conv net on fixed images: what a baseline's or the Student's encoder trains like."""

    stage = "train"

    def __init__(self, cfg):
        super().__init__(cfg)
        torch.manual_seed(0)
        self.conv = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 4, 3, stride=2))
        self.images = torch.rand(4, 3, 12, 12, generator=torch.Generator().manual_seed(1))
        self.layouts: list[bool] = []

    def training_step(self, batch, _):
        self.layouts.append(self.conv[0].weight.is_contiguous(memory_format=torch.channels_last))
        return self.conv(self.images).square().mean()

    def validation_step(self, batch, _):
        self.log("val/ade", self.conv(self.images).square().mean())


def test_conv_stages_train_channels_last_and_resume_exactly(tmp_path):
    """Channels-last on the CPU; a resumed run's optimiser state (saved NCHW or NHWC) is laid out
    like its parameters again, so fused Adam continues exactly as an uninterrupted run."""
    cfg = stage_cfg(lr=0.05, weight_decay=0.01, patience=None, epochs=4)
    straight = ConvStage(cfg)
    fit(straight, cfg, tmp_path / "straight", batches=3)
    assert straight.layouts and all(straight.layouts)

    half = stage_cfg(lr=0.05, weight_decay=0.01, patience=None, epochs=2)
    first = ConvStage(half)
    fit(first, half, tmp_path / "resumed", batches=3)
    ckpt = tmp_path / "resumed" / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt, weights_only=True)
    for opt_state in state["optimizer_states"][0]["state"].values():   # as an older (NCHW) save held it
        for key, value in opt_state.items():
            if value.dim() == 4:
                opt_state[key] = value.contiguous()
    torch.save(state, ckpt)
    resumed = ConvStage(cfg)
    trainer = make_trainer(cfg, "train", "h", tmp_path / "resumed", [], monitor="val/ade")
    trainer.fit(resumed, train_dataloaders=Loader(3), val_dataloaders=Loader(1), ckpt_path=str(ckpt))
    assert trainer.global_step == 12
    for a, b in zip(straight.parameters(), resumed.parameters()):
        torch.testing.assert_close(a, b)
