"""Policies through the runner: each baseline builds from its card, trains on a dataset batch,
runs end to end (``n2n run`` -> ``model.pt`` -> eval / attention / export), learns; parameter
counts at the published sizes; a policy from another package through the ``n2n.plugins`` entry
point; and the bad inputs of issue 9, each one line and exit 2.

The nets' own behaviour (losses, streaming, NoMaD's masking, scheduler and EMA) is
tests/test_baselines.py's; here the policy path is tested: card -> config -> Policy -> NetModule
-> artifact -> consumers.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fixtures import CLI_EACH, baseline_names, baseline_overrides, install_entry_point, make_gnm
from n2n.cli import main
from n2n.models.navnet import Observation
from n2n.policies import get_policy

ROOT = Path(__file__).resolve().parents[1]
BASELINES = baseline_names()
DOCS = ROOT / "docs" / "baselines.md"


def card(name: str, paper: bool = False) -> Path:
    return ROOT / "experiments" / "baselines" / ("" if paper else "cpu") / f"{name}.yaml"


def config(name: str, root: Path, *extra: str) -> dict[str, Any]:
    from n2n.policies.loading import load_experiment

    return load_experiment(card(name), [*baseline_overrides(root, name), *extra]).cfg


def run_folder(out: Path, name: str) -> Path:
    return out / "runs" / f"{name}-s0"


def stage_folder(out: Path, name: str, stage: str) -> Path:
    run = run_folder(out, name)
    return (run / json.loads((run / "run.json").read_text())["stages"][stage]).resolve()


def artifact(out: Path, name: str) -> dict[str, Any]:
    return torch.load(stage_folder(out, name, "train") / "model.pt", weights_only=True)


def loaded_net(out: Path, name: str) -> torch.nn.Module:
    from n2n.policies import load_policy

    return load_policy(run_folder(out, name)).net


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_gnm(tmp_path_factory.mktemp("gnm"))


# ----------------------------------------------------------------------------- card -> policy -> NetModule

@pytest.mark.parametrize("name", BASELINES)
def test_card_builds_the_net_and_a_few_steps_on_a_dataset_batch_lower_its_loss(name, data):
    from n2n.policies import policy_for
    from n2n.runner.eval_stage import build_dataset

    cfg = config(name, data)
    policy = policy_for(cfg)
    assert policy.default_stages == ["train"] and policy.final_stage == "train"
    module = policy.module("train", cfg, {})
    assert type(module.net) is type(policy.build_net(cfg))
    dataset = build_dataset(cfg)
    policy.prepare("train", cfg, module, dataset)
    dm = policy.datamodule("train", cfg, module, dataset, {})
    batch = next(iter(dm.loader("train", train=True)))
    # the data's metres per strided frame: the fixture's 0.5 m spacing x the dataset's stride
    assert module.net.action_scale.item() == pytest.approx(0.5 * dataset.info.stride)
    module.net.eval()
    with torch.no_grad():
        pred = module.net.predict(Observation.from_batch(batch))
    assert pred.shape == (len(batch["traj"]), cfg["data"]["context"], 2) and torch.isfinite(pred).all()

    def loss() -> float:
        torch.manual_seed(7)  # NoMaD's masks, noise and timesteps; CityWalker's input noise
        with torch.no_grad():
            return float(module.training_step(batch, 0))

    module.net.train()
    before = loss()
    opt = torch.optim.Adam([p for p in module.parameters() if p.requires_grad], lr=1e-3)
    for _ in range(6):
        torch.manual_seed(7)
        opt.zero_grad()
        module.training_step(batch, 0).backward()
        opt.step()
        module.on_train_batch_end(None, batch, 0)
    assert loss() < before


# ----------------------------------------------------------------------------- wiring: n2n run per baseline

@pytest.fixture(scope="module")
def runs(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    for name in BASELINES:
        assert main(["run", str(card(name)), *baseline_overrides(data, name), "--out", str(out)]) == 0, name
    return out


@pytest.mark.parametrize("name", BASELINES)
def test_eval_scores_the_trained_artifact_in_data_units(name, runs, data):
    from n2n.analysis.predictions import load_predictions
    from n2n.data.datamodule import collate_samples
    from n2n.policies import policy_for
    from n2n.runner.eval_stage import build_dataset

    art = artifact(runs, name)
    assert art["stage"] == "train"
    cfg = art["config"]
    net = policy_for(cfg).build_net(cfg)
    net.load_state_dict(art["state_dict"])
    net.eval()
    dataset = build_dataset(config(name, data))
    assert art["state_dict"]["action_scale"].item() == pytest.approx(0.5 * dataset.info.stride)
    pred = load_predictions(stage_folder(runs, name, "eval") / "predictions.npz")
    samples = dataset.split("test")
    assert len(samples) <= 32  # one eval batch: NoMaD's seeded noise is drawn per batch, so compare whole batches
    batch = collate_samples([samples[i] for i in range(len(samples))])
    with torch.no_grad():
        mine = net.predict(Observation.from_batch(batch)).numpy()  # NoMaD's card fixes sample_seed
    rows = [pred.find(t, int(f)) for t, f in zip(batch["traj"], batch["frame"])]
    np.testing.assert_allclose(pred.pred[rows], mine, atol=1e-4)
    assert np.abs(mine).max() > 1e-3  # a net that predicts zeros would match an eval that wrote zeros


def test_nomads_artifact_is_the_ema_of_its_weights(runs):
    ckpt = torch.load(stage_folder(runs, "nomad", "train") / "checkpoints" / "last.ckpt", map_location="cpu",
                      weights_only=True)
    art = artifact(runs, "nomad")["state_dict"]
    net = loaded_net(runs, "nomad")
    names = [n for n, _ in net.named_parameters()]
    shadow = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("ema.shadow/")}
    assert len(shadow) == len(names)
    for n in names:
        torch.testing.assert_close(art[n], shadow["ema.shadow/" + n.replace(".", "/")])
    assert int(ckpt["state_dict"]["ema.updates"]) == ckpt["global_step"]  # one update per optimiser step
    raw = {k.removeprefix("net."): v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    assert any(not torch.equal(raw[n], art[n]) for n in names)  # the raw weights moved elsewhere


def test_a_resumed_nomad_run_continues_its_ema(data, tmp_path, monkeypatch):
    """Stopped after its first epoch (as SIGTERM stops it) and run again, NoMaD resumes the EMA
    its checkpoint holds: at the restart the averages are the checkpoint's, and at the end one
    update per optimiser step of both attempts is counted."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from n2n.runner.trainer import LastCheckpoint
    from n2n.training import NetModule

    save = LastCheckpoint.on_train_epoch_end

    def stop_after_first(self, trainer, pl_module):
        save(self, trainer, pl_module)
        if trainer.current_epoch == 0:
            raise SIGTERMException

    seen: list[tuple[int, torch.Tensor]] = []
    monkeypatch.setattr(NetModule, "on_train_start",
                        lambda self: seen.append((int(self.ema.updates), self.ema.shadow()[-1].clone())), raising=False)
    args = ["run", str(card("nomad")), *baseline_overrides(data, "nomad"), "--out", str(tmp_path), "--stages", "train"]
    monkeypatch.setattr(LastCheckpoint, "on_train_epoch_end", stop_after_first)
    assert main(args) == 130
    last = next((tmp_path / "stages").glob("train-*/checkpoints/last.ckpt"))
    first = torch.load(last, weights_only=True)
    monkeypatch.setattr(LastCheckpoint, "on_train_epoch_end", save)
    assert main(args) == 0
    final = torch.load(last, weights_only=True)
    (_, fresh), (resumed_at, resumed) = seen
    assert resumed_at == int(first["state_dict"]["ema.updates"]) == first["global_step"] > 0
    torch.testing.assert_close(resumed, first["state_dict"][f"ema.{'shadow/' + last_param(data)}"])
    assert not torch.equal(resumed, fresh)
    assert int(final["state_dict"]["ema.updates"]) == final["global_step"] == 2 * first["global_step"]


def last_param(data: Path) -> str:
    from n2n.policies import policy_for

    cfg = config("nomad", data)
    return [n for n, _ in policy_for(cfg).build_net(cfg).named_parameters()][-1].replace(".", "/")


def test_a_checkpoint_with_diffusers_ema_state_loads_into_the_module(data):
    """NoMaD checkpoints written before the EMA owned buffers kept diffusers' EMAModel state under
    "ema": loading one fills the module's EMA from it, so such an interrupted run resumes."""
    from n2n.policies import policy_for

    cfg = config("nomad", data)
    module = policy_for(cfg).module("train", cfg, {})
    # DDP leaves the averages alone (every rank computes the same ones): named as DDP names them
    assert set(module._ddp_params_and_buffers_to_ignore) == {n for n, _ in module.named_buffers() if n.startswith("ema.")}
    state = {k: v for k, v in module.state_dict().items() if not k.startswith("ema.")}
    shadow = [p.detach() + 1 for p in module.net.parameters()]
    ckpt = {"state_dict": state, "ema": {"shadow_params": shadow, "optimization_step": 7, "power": 0.75}}
    module.on_load_checkpoint(ckpt)
    module.load_state_dict(ckpt["state_dict"])  # strict: every EMA buffer is there
    assert int(module.ema.updates) == 7 and "ema" not in ckpt
    for mine, old in zip(module.ema.shadow(), shadow):
        torch.testing.assert_close(mine, old)


def untrained_ade(cfg: dict[str, Any], split: str) -> float:
    """ADE of the net the training stage starts from (the same seed, the same action scale)."""
    import lightning.pytorch as pl

    from n2n.analysis.metrics import ade
    from n2n.data.datamodule import collate_samples
    from n2n.policies import policy_for
    from n2n.policies.baselines import set_action_scale
    from n2n.runner.eval_stage import build_dataset

    pl.seed_everything(cfg["seed"], verbose=False)
    net = policy_for(cfg).build_net(cfg)
    dataset = build_dataset(cfg)
    set_action_scale(net, dataset, cfg)
    samples = dataset.split(split)
    batch = collate_samples([samples[i] for i in range(len(samples))])
    with torch.no_grad():
        pred = net.eval().predict(Observation.from_batch(batch))
    return float(ade(pred.numpy(), batch["future_waypoints"].numpy()).mean())


@pytest.mark.parametrize("name", ["gnm", "vint", "citywalker"])
def test_training_beats_the_untrained_net(name, tmp_path):
    from n2n.analysis.predictions import load_predictions
    from n2n.analysis.metrics import ade

    data = make_gnm(tmp_path / "gnm", n_train=6, n_test=2, seed=1)
    extra = ["train.epochs=12", "train.lr=3e-3", "train.batch_size=8", "eval.split=train"]
    assert main(["run", str(card(name)), *baseline_overrides(data, name), *extra, "--out", str(tmp_path)]) == 0
    pred = load_predictions(stage_folder(tmp_path, name, "eval") / "predictions.npz")
    learnt = float(ade(pred.pred, pred.gt).mean())
    before = untrained_ade(config(name, data, *extra), "train")
    print(f"{name}: ADE {learnt:.3f} trained, {before:.3f} untrained")
    # measured (2 shared cores): gnm 0.22 vs 1.58, vint 0.47 vs 1.47, citywalker 0.17 vs 1.43
    assert learnt < 0.7 * before, (learnt, before)


@pytest.mark.slow
def test_nomad_training_learns_its_denoising_objective(tmp_path):
    """NoMaD within a fixed step budget on a small folder: its validation noise-prediction error
    falls several-fold, and its sampled paths beat standing still by 2x on the test split."""
    import csv

    from n2n.analysis.predictions import load_predictions

    data = make_gnm(tmp_path / "gnm", n_train=11, n_test=3, seed=1)
    extra = ["train.max_steps=700", "train.lr=3e-3", "train.batch_size=16", "train.patience=null",
             "train.val_every=5"]
    assert main(["run", str(card("nomad")), *baseline_overrides(data, "nomad"), *extra, "--out", str(tmp_path)]) == 0
    (metrics,) = (stage_folder(tmp_path, "nomad", "train") / "logs").glob("attempt*/metrics.csv")
    val = [float(r["val/loss"]) for r in csv.DictReader(metrics.open()) if r.get("val/loss")]
    assert val[-1] < 0.5 * val[0], val
    pred = load_predictions(stage_folder(tmp_path, "nomad", "eval") / "predictions.npz")
    still = np.linalg.norm(pred.gt, axis=-1).mean()           # standing still: every waypoint at the origin
    learnt = np.linalg.norm(pred.pred - pred.gt, axis=-1).mean()
    assert learnt < 0.5 * still, (learnt, still)


# ----------------------------------------------------------------------------- consumers: attention, export

def test_attention_draws_vint_and_refuses_citywalker_in_one_line(runs, tmp_path, capsys):
    png = tmp_path / "vint.png"
    assert main(["attention", str(run_folder(runs, "vint")), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    assert main(["attention", str(run_folder(runs, "citywalker")), "--out", str(tmp_path / "cw.png")]) == 2
    assert "frozen ViT" in error_line(capsys) and not (tmp_path / "cw.png").exists()


@pytest.mark.parametrize("name, graphs", [("gnm", {"policy"}), ("vint", {"encoder", "head"}),
                                          ("citywalker", {"encoder", "head"})])
def test_export_writes_torchscript_graphs(name, graphs, runs, tmp_path, capsys):
    """GNM stacks frames: one graph; ViNT and CityWalker stream: a per-frame encoder and a head
    (CityWalker's head also takes the past positions)."""
    assert main(["export", str(run_folder(runs, name)), "--out", str(tmp_path / name), "--image-size", "24", "32",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(res["files"]) == {*graphs, "meta"} and res["spec"]["image_size"] == [24, 32]
    assert all(d < 1e-4 for d in res["max_abs_diff"].values())
    for graph in graphs:
        assert isinstance(torch.jit.load(res["files"][graph]), torch.jit.ScriptModule)


@pytest.mark.parametrize("name, why", [("nomad", "DDPM sampling loop")])
def test_export_refuses_nomad_saying_why(name, why, runs, tmp_path, capsys):
    assert main(["export", str(run_folder(runs, name)), "--out", str(tmp_path / name),
                 "--image-size", "24", "32"]) == 2
    assert why in error_line(capsys) and not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- published sizes

@pytest.mark.parametrize("name", BASELINES)
def test_summary_counts_the_paper_card_as_docs_baselines_md_records(name, capsys):
    # the weights' values don't change a count: build on the meta device (no memory, no init time)
    offline = ["model.pretrained=null"] if name == "citywalker" else []
    with torch.device("meta"):
        assert main(["summary", str(card(name, paper=True)), *offline, "--json"]) == 0
    counts = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(counts) == [name]
    total, trainable = counts[name]["total"], counts[name]["trainable"]
    assert total == get_policy(name).published.ours
    assert f"| {name} | {total:,} | {trainable:,} |" in DOCS.read_text()


def test_citywalkers_paper_card_asks_for_the_published_encoder_and_stops_fast_offline(capsys):
    from n2n.policies.loading import load_experiment
    from n2n.errors import UserError
    from n2n.policies import policy_for

    cfg = load_experiment(card("citywalker", paper=True)).cfg
    with pytest.raises(UserError, match="^model.pretrained:"):   # building it to train: the weights are needed
        policy_for(cfg).networks(cfg, ("train",))
    # counting is not training: `n2n summary` builds it with random init and says so
    assert main(["summary", str(card("citywalker", paper=True)), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["citywalker"]["total"] == get_policy("citywalker").published.ours
    assert "published weights not loaded: model.pretrained" in captured.err


# ----------------------------------------------------------------------------- bad input: exit 2, one line

@pytest.mark.parametrize("name, override, says", [
    ("gnm", "policy.name=gnn", "did you mean 'gnm'"),
    ("gnm", "pretrain.epochs=3", "pretrain: unknown key"),
    ("gnm", "model.fusion.name=early", "model.fusion: unknown parameter of gnm network"),
])
def test_bad_policy_options_exit_2_naming_the_key(name, override, says, data, tmp_path, capsys):
    assert main(["run", str(card(name)), *baseline_overrides(data, name), override, "--out", str(tmp_path)]) == 2
    assert says in error_line(capsys)
    assert not (tmp_path / "stages").exists()


def test_nomad_without_eight_actions_exits_2(data, tmp_path, capsys):
    overrides = [o for o in baseline_overrides(data, "nomad") if not o.startswith("data.action_horizon")]
    assert main(["run", str(card("nomad")), *overrides, "--out", str(tmp_path)]) == 2
    assert "data.action_horizon" in error_line(capsys)


def test_a_dataset_without_goal_images_exits_2_naming_it_and_the_policy(data, tmp_path, capsys, monkeypatch):
    from n2n.data.windows import WindowDataset

    full = WindowDataset.__getitem__
    monkeypatch.setattr(WindowDataset, "__getitem__", lambda self, i: {k: v for k, v in full(self, i).items()
                                                                     if k != "goal_image"})
    assert main(["run", str(card("gnm")), *baseline_overrides(data, "gnm"), "--out", str(tmp_path)]) == 2
    line = error_line(capsys)
    assert "data.name=gnm" in line and "goal_image" in line and "'gnm'" in line
    record = json.loads((run_folder(tmp_path, "gnm") / "run.json").read_text())
    assert record["status"] == "failed" and "goal_image" in record["error"]


def test_the_navigator_asks_a_gnm_for_its_goal_image(runs):
    from n2n.deploy.navigator import Navigator
    from n2n.errors import UserError

    nav = Navigator.from_checkpoint(run_folder(runs, "gnm"))
    frame = np.zeros((24, 32, 3), np.uint8)
    with pytest.raises(UserError, match="goal_image="):
        nav.step(frame, np.array([2.0, 0.0]))
    assert nav.step(frame, np.array([2.0, 0.0]), goal_image=frame).shape == (5, 2)


# ----------------------------------------------------------------------------- a policy from another package

CONSTVEL = '''
"""A constant-velocity policy: the last step's displacement, times one learnt scale."""
import torch
import torch.nn.functional as F
from torch import nn

from n2n.config.schema import Field
from n2n.config.stages import StageConfig
from n2n.models.navnet import NavigationNet, Observation
from n2n.policies import Policy, StageSpec
from n2n.registry import register


class ConstantVelocityNet(NavigationNet):
    needs = ("past_waypoints",)

    def __init__(self, horizon: int, init_scale: float):
        super().__init__()
        self.horizon = horizon
        self.scale = nn.Parameter(torch.tensor(float(init_scale)))

    def predict(self, obs: Observation) -> torch.Tensor:
        step = -obs.past_waypoints[:, -1]  # the robot is at the origin of the newest frame
        ahead = torch.arange(1, self.horizon + 1, dtype=step.dtype, device=step.device)
        return self.scale * step[:, None, :] * ahead[None, :, None]



def scale_loss(net, batch):                  # the criterion: (net, batch) -> (loss, terms to log)
    return F.mse_loss(net.predict(Observation.from_batch(batch)), batch["future_waypoints"]), {}


@register("policy", "constvel", card={"description": "Constant velocity with one learnt scale.", "params": {}})
class ConstantVelocity(Policy):
    stages = (StageSpec("train", holds="net"),)

    train = StageConfig(epochs=3, batch_size=16, lr=0.05)   # what it changes of every stage's defaults

    def schema(self):
        return {"model": {"init_scale": Field((float, int))}, "train": self.train.schema()}

    def defaults(self):
        return {"model": {"init_scale": 0.5}, "train": self.train.defaults()}

    def build_net(self, cfg):
        return ConstantVelocityNet(int(cfg["data"]["context"]), cfg["model"]["init_scale"])

    def module(self, stage, cfg, upstream):
        from n2n.training import NetModule
        return NetModule(cfg, stage, self.build_net(cfg), scale_loss)

    def datamodule(self, stage, cfg, module, dataset, upstream):
        from n2n.data.datamodule import N2NDataModule
        return N2NDataModule(dataset, batch_size=cfg[stage]["batch_size"], seed=cfg["seed"],
                             eval_batch_size=cfg["eval"]["batch_size"], load_frames="past")
'''

#: runs each command in one interpreter (imports once) and prints their exit codes
DRIVER = CLI_EACH + 'print("EXIT CODES " + json.dumps(codes))\n'


def test_a_policy_from_another_package_runs_evals_and_sims(data, tmp_path):
    install_entry_point(tmp_path, "n2n_constvel", CONSTVEL, "constvel")
    exp = tmp_path / "cv.yaml"
    exp.write_text(textwrap.dedent(f"""
        name: cv
        policy: {{name: constvel}}
        data: {{name: gnm, root: {data}}}
        trainer: {{accelerator: cpu}}
    """))
    out, run = tmp_path / "out", tmp_path / "out" / "runs" / "cv-s0"
    commands = [["registry", "list", "--kind", "policy"], ["run", str(exp), "--out", str(out)],
                ["eval", str(run), "--out", str(tmp_path / "eval")],
                ["sim", str(run), "--episodes", "1", "--scenario", "crowd", "--json"]]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)]), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(commands)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    codes = json.loads(proc.stdout.rsplit("EXIT CODES ", 1)[1])
    assert codes == [0, 0, 0, 0], proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "constvel" in proc.stdout and "Constant velocity with one learnt scale" in proc.stdout
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "done" and record["policy"] == "constvel" and set(record["stages"]) == {"train", "eval"}
    state = torch.load((run / record["stages"]["train"] / "model.pt").resolve(), weights_only=True)["state_dict"]
    assert set(state) == {"scale"} and state["scale"].item() != 0.5  # its one parameter learnt
    assert "ade" in json.loads((tmp_path / "eval" / "metrics.json").read_text())["all"]
    sim = json.loads(proc.stdout[proc.stdout.index('{"table"'):].splitlines()[0])
    # a row is a variant (its seed runs together): the run cv-s0 is variant cv, training seed 0
    assert sim["table"]["cv"]["all"]["trials"] == 1 and len(sim["episodes"]) == 1
    assert sim["episodes"][0]["train_seed"] == "0" and sim["episodes"][0]["run"] == "cv-s0"
