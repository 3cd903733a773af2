"""Every registered policy's every training stage is ready for a GPU, checked on the CPU.

Each stage's LightningModule is built as the runner builds it (n2n/runner/pipeline.py ``_train``:
the policy's module from its upstream artifacts, then its datamodule) and moved to the ``meta``
device, which is what Lightning's move to a GPU does with a device that holds no memory. Every
tensor the module holds must follow: parameters, buffers (the EMA's averages among them) and
tensors kept outside them (the DDPM scheduler's tables). Then one training step, a validation
step and an EMA update run on a batch moved to ``meta``: a tensor made inside ``forward`` without
the inputs' device raises "Tensor on device cpu is not on the expected device meta".

The loop is over ``registry.names("policy")``, so a new policy is covered without editing this.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import pytest
import torch
from torch import Tensor, nn

from fixtures import make_gnm, policy_card, policy_overrides
from n2n import registry

META = torch.device("meta")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_gnm(tmp_path_factory.mktemp("gnm"))


def stray_tensors(module: nn.Module) -> Iterator[tuple[str, Tensor]]:
    """Tensors a module tree keeps outside its parameters and buffers (in plain attributes, lists,
    dicts and the objects they hold, e.g. a diffusers scheduler), by path; a module may name the
    ones it keeps on the host on purpose in ``host_side`` (with its reason in a docstring)."""
    seen: set[int] = set()

    def walk(value: Any, path: str, skip: tuple[str, ...], depth: int) -> Iterator[tuple[str, Tensor]]:
        if id(value) in seen or depth > 4 or isinstance(value, nn.Module) or path in skip:
            return
        seen.add(id(value))
        if isinstance(value, Tensor):
            yield path, value
        elif isinstance(value, (list, tuple, set)):
            for i, v in enumerate(value):
                yield from walk(v, f"{path}[{i}]", skip, depth + 1)
        elif isinstance(value, dict):
            for k, v in value.items():
                yield from walk(v, f"{path}[{k!r}]", skip, depth + 1)
        elif isinstance(getattr(value, "__dict__", None), dict) and not isinstance(value, type):
            for k, v in list(vars(value).items()):
                yield from walk(v, f"{path}.{k}", skip, depth + 1)

    for name, sub in module.named_modules():
        skip = tuple(f"{name}.{p}" if name else p for p in getattr(sub, "host_side", ()))
        for k, v in vars(sub).items():
            if k not in ("_parameters", "_buffers", "_modules", "_trainer"):
                yield from walk(v, f"{name}.{k}" if name else k, skip, 0)


def stage_modules(cfg: dict[str, Any], dataset: Any, store: Path) -> Iterator[tuple[str, Any, dict[str, Any]]]:
    """(stage, LightningModule, one training batch) for each stage the experiment trains, each
    built from its upstream stages' artifacts as the runner builds it."""
    import lightning.pytorch as pl

    from n2n.artifacts import ARTIFACT, save_artifact
    from n2n.policies import policy_for
    from n2n.runner.pipeline import data_fingerprint, stage_inputs
    from n2n.runner.plan import plan_stages

    policy = policy_for(cfg)
    folders: dict[str, Path] = {}
    for plan in plan_stages(cfg, data_fingerprint(dataset)):
        if not plan.trains:
            continue
        pl.seed_everything(cfg["seed"], verbose=False)
        module, dm = stage_inputs(policy, plan.stage, cfg, dataset, plan.upstream, folders)
        folder = folders[plan.stage] = store / plan.folder_name
        batch = next(iter(dm.loader("train", train=True)))
        save_artifact(folder / ARTIFACT, stage=plan.stage, stage_hash=plan.hash, config=cfg,
                      state_dict=getattr(module, policy.stage(plan.stage).holds).state_dict())
        yield plan.stage, module, batch


def to_meta(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.to(META)
    if isinstance(value, dict):
        return {k: to_meta(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_meta(v) for v in value]
    return value


def off_meta(module: nn.Module) -> list[str]:
    named = [*module.named_parameters(), *module.named_buffers(), *stray_tensors(module)]
    return [f"{name} on {t.device}" for name, t in named if t.device != META]


def test_every_policy_has_a_cpu_card_and_the_walk_finds_a_stray_tensor():
    """The check itself: a tensor attribute left on the CPU is found; a named host-side one is not."""
    from n2n.models.baselines.nomad import DiffusionSchedule

    assert "narrate2nav" in registry.names("policy") and "nomad" in registry.names("policy")
    holder = nn.Module()
    holder.lin = nn.Linear(2, 2)
    holder.lin.table = torch.zeros(3)
    holder.schedule = DiffusionSchedule(10)
    holder.to(META)
    assert off_meta(holder) == ["lin.table on cpu"]
    assert holder.schedule.ddpm.alphas_cumprod.device == META and holder.schedule.ddpm.timesteps.device.type == "cpu"


def component_variants() -> list[list[str]]:
    """Narrate2Nav with each registered fusion and positional table (Teacher and Student), and the
    ablations that change what a forward builds (no text, waypoint dropout's mask token)."""
    variants = [[f"model.fusion={{name: {f}}}", f"model.student_fusion={{name: {f}}}"] for f in registry.names("fusion")]
    variants += [[f"model.positional={{name: {p}}}"] for p in registry.names("positional")]
    return variants + [["model.text=null"], ["teacher.waypoint_dropout=0.5"]]


@pytest.mark.parametrize("name", registry.names("policy"))
def test_every_stage_follows_the_module_to_another_device(name, data, tmp_path):
    check_stages(name, policy_overrides(name, data), tmp_path)


@pytest.mark.parametrize("extra", component_variants(), ids=lambda o: ",".join(o))
def test_every_component_follows_the_module_to_another_device(extra, data, tmp_path):
    check_stages("narrate2nav", [*policy_overrides("narrate2nav", data), *extra], tmp_path)


def check_stages(name: str, overrides: list[str], tmp_path: Path) -> None:
    from n2n.policies.loading import load_experiment
    from n2n.runner.eval_stage import build_dataset

    cfg = load_experiment(policy_card(name), overrides).cfg
    dataset = build_dataset(cfg)
    trained = []
    for stage, module, batch in stage_modules(cfg, dataset, tmp_path):
        trained.append(stage)
        module.to(META)
        assert off_meta(module) == [], f"{name}/{stage}"
        # one training step, its optimiser-step hook (the EMA update) and a validation step on
        # meta inputs; a meta loss has no value, so the NaN guard and logging stand aside
        module.log = lambda *a, **k: None
        module.check_finite = lambda loss: loss
        batch = to_meta(batch)
        module.train()
        loss = module.training_step(batch, 0)
        assert loss.device == META and loss.dim() == 0, f"{name}/{stage}"
        module.on_train_batch_end(None, batch, 0)
        module.eval()
        with torch.no_grad():
            module.validation_step(batch, 0)
        assert off_meta(module) == [], f"{name}/{stage}: after the steps"
    assert trained, name
