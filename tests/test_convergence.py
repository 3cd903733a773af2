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


@pytest.mark.parametrize("bad, patience, min_steps", [
    (float("nan"), 2, None),     # Lightning's EarlyStopping stops here too, and it used to read as a plateau
    (float("inf"), None, None),  # no early stopping at all: it used to train on to the budget
    (float("nan"), 2, 30),       # before the floor: Lightning would keep training below min_steps
])
def test_a_non_finite_validation_stops_the_stage_as_diverged(tmp_path, bad, patience, min_steps):
    cfg = stage_cfg(epochs=12, patience=patience, min_steps=min_steps)
    module = Scripted(cfg, [1.0, 0.5, bad, 0.4, 0.3])
    trainer = fit(module, cfg, tmp_path)
    assert trainer.global_step == 9                    # stopped at the third epoch's validation
    record = finish_training(trainer, module, cfg["train"], 1.0)
    assert record["stopped"] == "diverged" and record["converged"] is False
    assert record["best_epoch"] == 2 and module.w.item() == pytest.approx(6.0)  # the best finite validation's weights
    assert [p["value"] for p in record["curve"]] == [1.0, 0.5, None]          # JSON-safe: no NaN or Infinity


def test_min_steps_holds_under_a_samples_budget(tmp_path):
    from n2n.runner.trainer import stage_limits

    base = {"epochs": 5, "max_steps": None}
    assert stage_limits({**base, "max_samples": 4000, "min_steps": 400})["min_steps"] == 400  # not min(400, 1)
    assert stage_limits({**base, "max_steps": 100, "min_steps": 400})["min_steps"] == 100
    assert stage_limits({**base, "max_steps": None, "min_steps": 400})["min_steps"] == 400
    flat = [1.0] * 20  # no improvement ever: patience 1 stops at the second validation it watches
    cfg = stage_cfg(patience=1, max_samples=4 * 30, min_steps=9)
    trainer = fit(Scripted(cfg, flat), cfg, tmp_path / "floor")
    assert trainer.global_step == 12  # watched from step 9 (epoch 3), stopped after epoch 4
    cfg = stage_cfg(patience=1, max_samples=4 * 30)
    assert fit(Scripted(cfg, flat), cfg, tmp_path / "none").global_step == 6  # without a floor: epoch 2
    cfg = stage_cfg(patience=1, max_samples=4 * 10, min_steps=50)  # a floor above the budget: the budget ends it
    trainer = fit(Scripted(cfg, flat), cfg, tmp_path / "short")
    assert trainer.global_step == 10 and trainer.fit_loop.epoch_loop.min_steps == 10


def test_the_floor_under_a_samples_budget_is_a_new_stage_and_nothing_else_is(data, monkeypatch):
    """Stages whose training the floor fix changes (a floor above 1 under max_samples) get new
    hashes, so stored ones retrain; every other stage keeps its stored work."""
    from n2n.policies.loading import load_experiment
    from n2n.runner import plan

    NOMAD = ROOT / "experiments" / "baselines" / "cpu" / "nomad.yaml"

    def hashes(*extra):
        cfg = load_experiment(NOMAD, [*baseline_overrides(data, "nomad", epochs=1), *extra]).cfg
        return {p.stage: p.hash for p in plan.plan_stages(cfg, "fp")}

    budgets = [("train.max_samples=4000",), ("train.max_steps=600",), ("train.max_samples=4000", "train.min_steps=1"),
               ()]
    fixed = [hashes(*b) for b in budgets]
    monkeypatch.setattr(plan, "runner_revision", lambda stage_cfg: {})  # the hashes before the fix
    before = [hashes(*b) for b in budgets]
    assert fixed[0]["train"] != before[0]["train"] and fixed[0]["eval"] != before[0]["eval"]
    assert fixed[1:] == before[1:]  # a step or epoch budget, or a floor of 1: the same training, the same hash


def record(curve, early=False, patience=2):
    """A stage's training record for a validation curve (one value per validation)."""
    from types import SimpleNamespace

    from n2n.runner.convergence import training_record
    from n2n.runner.recorder import ValidationPoint

    recorder = SimpleNamespace(curve=[ValidationPoint(i + 1, 10 * (i + 1), 40 * (i + 1), v) for i, v in enumerate(curve)],
                               monitor="val/ade", samples=40 * len(curve), forward_flops_per_sample=None)
    trainer = SimpleNamespace(global_step=10 * len(curve), current_epoch=len(curve))
    return training_record(recorder, trainer, patience, early, None, 1.0)


def test_the_rule_decides_at_its_window_and_tolerance():
    """A stage stopped at its budget converged when its last ``patience`` validations (5 without
    early stopping) improve on the best before them by less than 1%. Each pair of curves sits on
    either side of one rule: a window one longer or shorter, or a tolerance 10% off, flips one."""
    # the window: patience 2, and 5 (the rule's own) when the stage has no patience
    assert record([1.0, 0.6, 0.5, 0.5, 0.5])["converged"] is True    # a window of 3 would see 0.6 -> 0.5
    assert record([1.0, 0.6, 0.5, 0.5])["converged"] is False        # a window of 1 would see 0.5 -> 0.5
    assert record([1.0, 0.6, 0.5, *[0.5] * 5], patience=None)["converged"] is True
    assert record([1.0, 0.6, *[0.5] * 5], patience=None)["converged"] is False
    # the tolerance: 1% of the best before the window
    assert record([1.0, 1.0, 0.9905, 0.9905])["converged"] is True   # 0.95% better: within (a 0.9% tolerance: not)
    assert record([1.0, 1.0, 0.9895, 0.9895])["converged"] is False  # 1.05% better: still improving (1.1%: within)
    # early stopping's own plateau is converged whatever the curve; no scored validation never is
    assert record([1.0, 0.5, 0.4], early=True)["converged"] is True
    assert record([None, None, None], early=True)["converged"] is False


def stage_dir(run_dir, name, training):
    folder = run_dir / name
    folder.mkdir(parents=True)
    if training is not None:
        (folder / "metrics.json").write_text(json.dumps({"training": training}))
    return name


OK = {"steps": 10, "samples": 40, "seconds": 1.0, "train_gflop": 0.5, "stopped": "plateau", "converged": True,
      "curve": [{"value": 1.0}, {"value": 0.9}]}
STILL_IMPROVING = {**OK, "stopped": "budget", "converged": False}
DIVERGED = {**OK, "stopped": "diverged", "converged": False, "curve": [{"value": 1.0}, {"value": None}]}
OLD_NAN_STOP = {**OK, "curve": [{"value": 1.0}, {"value": 0.9}, {"value": None}]}  # before `diverged`: read as a plateau


@pytest.mark.parametrize("stages, converged, diverged, flag", [
    ([OK, OK, OK], True, False, "true"),
    ([OK, STILL_IMPROVING, OK], False, False, "false"),
    ([OK, DIVERGED, OK], False, True, "diverged"),
    ([OK, OLD_NAN_STOP], False, True, "diverged"),
    ([OK, None, OK], None, False, "unknown"),           # a stage without a training record
    ([STILL_IMPROVING, None], False, False, "false"),   # what is known not to converge is not unknown
    ([DIVERGED, STILL_IMPROVING, None], False, True, "diverged"),
])
def test_a_run_converges_only_when_every_stage_did(tmp_path, stages, converged, diverged, flag):
    from n2n.analysis.compare import _training_columns
    from n2n.analysis.training_totals import converged_flag, run_training

    run = tmp_path / "run"
    record_ = {"stages": {f"s{i}": stage_dir(run, f"s{i}", t) for i, t in enumerate(stages)}
               | {"eval": stage_dir(run, "eval", None)}}  # the eval stage trains nothing: it never counts
    totals = run_training(run, record_)
    assert (totals["converged"], totals["diverged"]) == (converged, diverged)
    assert totals["steps"] == 10 * sum(t is not None for t in stages)
    assert converged_flag(totals) == flag
    parsed = _training_columns({**{k: totals[k] for k in ("steps", "samples", "train_seconds", "train_gflop")},
                                "converged": flag}, "results.csv:2")
    assert (parsed["converged"], parsed["diverged"]) == (converged, diverged)  # results.csv reads back the same


def test_the_report_names_each_reason_a_variant_did_not_converge():
    from n2n.analysis.compare import not_converged_text, training_markdown
    from n2n.analysis.table import ResultRow, build_table

    def row(variant, seed, converged, diverged=False):
        training = {"steps": 10, "samples": 40, "train_seconds": 1.0, "train_gflop": 0.5, "converged": converged,
                    "diverged": diverged}
        return ResultRow(variant, seed, "all", {"ade": 1.0}, 4, "", training)

    table = build_table([row("good", "0", True), row("good", "1", True),
                         row("nan", "0", True), row("nan", "1", False, diverged=True),
                         row("short", "0", False), row("short", "1", True),
                         row("blind", "0", True), row("blind", "1", None)], metrics=("ade",))
    t = table.training
    assert (t["good"].converged, t["nan"].converged, t["short"].converged, t["blind"].converged) == (True, False,
                                                                                                   False, None)
    assert (t["good"].flag(), t["nan"].flag(), t["short"].flag(), t["blind"].flag()) == ("true", "diverged", "false",
                                                                                         "unknown")
    assert [table.label(v) for v in ("good", "nan", "short", "blind")] == ["good", "nan ‡", "short ‡", "blind ‡"]
    md = training_markdown(table)
    assert "| nan ‡ | 2 |" in md and "‡ no (seed 1 diverged)" in md and "‡ no (seed 0)" in md
    assert "‡ unknown (seed 1)" in md and "| good | 2 |" in md and "| yes |" in md
    lines = not_converged_text(table)
    assert lines == [
        "‡ nan: diverged, not converged: seed 1 stopped on a validation value that was not finite (NaN or inf); "
        "its artifact is its best finite validation's",
        "‡ short: not converged: seed 0 stopped at the budget while the validation metric was still improving "
        "(its figures are partly the budget's)",
        "‡ blind: convergence unknown: seed 1 has a training stage without a training record"]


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
        # three steps and one validation: too short to tell, so still improving, not converged
        assert float(r["train_seconds"]) > 0 and float(r["train_gflop"]) > 0 and r["converged"] == "false"
    # the report marks what did not converge (three steps and one validation: still improving)
    assert main(["compare", str(tmp_path / "out"), "--out", str(tmp_path / "report"), "--no-report"]) == 0
    md = (tmp_path / "report" / "results.md").read_text()
    assert "## Training" in md and "‡ scratch: not converged" in md and "| scratch ‡ |" in md
    table = list(csv.DictReader(open(tmp_path / "report" / "results.csv")))
    assert {r["converged"] for r in table} == {"false"} and {r["samples"] for r in table} == {by_run["gnm-s0"]["samples"]}


def test_a_sweeps_matched_budget_wins_over_every_variants_own(data, tmp_path):
    """The budget comes last: a variant's own cap, patience or other budget kind cannot outlive
    it; what the budget does not set stays the variant's."""
    from n2n.runner.sweep import load_sweep

    def stages(budget, own):
        sweep = tmp_path / "precedence.yaml"
        sweep.write_text(json.dumps({
            "name": "p", "base": str(QUICK), "seeds": [0, 1], "budget": budget,
            "variants": {"n2n": [*tiny_overrides(data), *own], "gnm": {"experiment": str(GNM),
                                             "overrides": [*baseline_overrides(data, "gnm", epochs=9),
                                                           *(o.replace("finetune.", "train.") for o in own)]}}}))
        jobs = load_sweep(sweep, out=tmp_path / "out").jobs
        assert len(jobs) == 4
        return {(j.run_name, stage): {k: j.load().cfg[stage][k] for k in ("max_steps", "max_samples", "patience",
                                                                             "min_delta")}
                for j in jobs for stage in (("teacher", "pretrain", "finetune") if j.variant == "n2n" else ("train",))}

    own = ["finetune.max_steps=999", "finetune.patience=9", "finetune.min_delta=0.25"]
    got = stages({"samples": 48, "patience": 3}, own)
    for (run, stage), values in got.items():
        mine = 0.25 if stage in ("finetune", "train") else None
        assert values["max_samples"] == 48 and values["max_steps"] is None and values["patience"] == 3, (run, stage)
        assert mine is None or values["min_delta"] == mine, (run, stage)  # not the budget's: the variant's own
    own = ["finetune.max_samples=999", "finetune.patience=9"]
    for (run, stage), values in stages({"steps": 5}, own).items():
        assert values["max_steps"] == 5 and values["max_samples"] is None, (run, stage)
        if stage in ("finetune", "train"):
            assert values["patience"] == 9, (run, stage)  # a budget without patience leaves the variant's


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
