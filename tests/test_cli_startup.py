"""The CLI answers at once: help, argument errors, `registry list` and dry runs import no heavy
library (docs/benchmarks.md, "CLI start-up"). Each check runs the CLI in a fresh interpreter and
reads its ``sys.modules``; no timings are asserted."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fixtures import CLI_EACH, make_gnm, tiny_overrides

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"
HEAVY = ("torch", "lightning", "pytorch_lightning", "timm", "wandb", "open_clip", "torchvision", "matplotlib",
         "optuna", "diffusers", "rosbags", "numpy", "PIL")

# Runs each argv (a JSON list of argv lists) through n2n.cli.main in this one interpreter, then
# prints the exit codes and the heavy top-level modules loaded by then.
RUNNER = CLI_EACH + f"""
heavy = sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r}))
loaded = sorted(m for m in sys.modules if m.startswith("n2n."))
print(json.dumps({{"codes": codes, "heavy": heavy, "n2n": loaded}}), file=sys.__stderr__)
"""


def run_cli(*argvs: list[str], cwd: Path = ROOT) -> tuple[dict, str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline"}
    proc = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(list(argvs))], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    *err, last = proc.stderr.rstrip("\n").split("\n")
    return json.loads(last), proc.stdout, "\n".join(err)


def command_paths() -> list[list[str]]:
    """Every command and subcommand, e.g. ["data", "synth"], walked from the parser itself."""
    import argparse

    from n2n.cli import build_parser

    def walk(parser: argparse.ArgumentParser, prefix: list[str]) -> list[list[str]]:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return [prefix]
        return [path for name, child in subs[0].choices.items() for path in walk(child, prefix + [name])]

    return walk(build_parser(), [])


def test_help_and_every_command_help_import_no_heavy_library():
    paths = command_paths()
    assert ["attention"] in paths and ["data", "synth"] in paths and ["registry", "list"] in paths
    seen, out, _ = run_cli(["--help"], *([*p, "--help"] for p in paths))
    assert seen["codes"] == [0] * (len(paths) + 1)
    assert seen["heavy"] == [], f"n2n --help / CMD --help imported {seen['heavy']}"
    assert "usage: n2n sim" in out and "--no-progress" in out


@pytest.mark.parametrize("argv, says", [
    (["attention", "run", "--method", "nope", "--out", "f.png"], "argument --method: invalid choice: 'nope'"),
    (["sim", "--episodes", "ten"], "argument --episodes: invalid int value: 'ten'"),
    (["attentoin"], "invalid choice: 'attentoin'"),
    (["eval", "run", "--radius", "-1"], "argument --radius: must be > 0, got -1.0"),
    (["attention", "run", "--out", "fig.jpg"], "--out fig.jpg: the figure is written as PNG"),
    (["sim", "--expert", "--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["sim"], "sim: give at least one RUN, or --expert"),
    (["deploy", "ros", "RUN", "--camera-type", "sensor_msgs/LaserScan"], "the camera topic must be of type"),
    (["deploy", "ros", "RUN", "--camera-timeout", "0"], "--camera-timeout must be a number > 0"),
])
def test_a_bad_argument_exits_2_with_one_line_before_any_heavy_import(argv, says):
    seen, out, err = run_cli(argv)
    assert seen["codes"] == [2] and out == ""
    assert len(err.splitlines()) == 1 and says in err, err
    assert seen["heavy"] == [], f"{argv} imported {seen['heavy']} before its error"


def built_in() -> dict[str, dict[str, str]]:
    """What n2n's own modules register, description by name (other tests register plugins of
    their own in this process)."""
    from n2n import registry

    registry.discover()
    return {k: {n: registry.entry(k, n).card.description for n in registry.names(k)
                if registry.entry(k, n).obj.__module__.startswith("n2n.")} for k in registry.KINDS}


def test_registry_list_reads_the_cards_without_torch():
    seen, out, _ = run_cli(["registry", "list", "--json"])
    assert seen["codes"] == [0] and seen["heavy"] == []
    assert json.loads(out) == {k: list(names) for k, names in built_in().items()}


def test_the_cards_list_what_the_registry_holds(monkeypatch):
    from n2n import registry

    held = built_in()
    monkeypatch.setattr(registry, "_discovered", False)
    assert registry._builtins_complete()
    assert registry.catalogue() == held                     # read from the cards
    assert registry.catalogue("fusion") == {"fusion": held["fusion"]}
    monkeypatch.setattr(registry, "_builtins_complete", lambda: False)   # a slim build: ask the registry
    asked = []
    monkeypatch.setattr(registry, "discover", lambda: asked.append(1))
    assert set(registry.catalogue("loss")["loss"]) >= set(held["loss"]) and asked


def test_a_dry_run_loads_no_trainer_and_builds_no_dataset(tmp_path):
    data = make_gnm(tmp_path / "gnm")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"name": "s", "base": str(QUICK), "seeds": [0],
                                     "overrides": tiny_overrides(data), "variants": {"a": [], "b": ["finetune.lr=0.01"]}}))
    store = tmp_path / "out"
    seen, out, err = run_cli(["run", str(QUICK), *tiny_overrides(data), "--out", str(store), "--dry-run"],
                             ["sweep", str(sweep), "--out", str(store), "--dry-run"])
    assert seen["codes"] == [0, 0], err
    assert "evaluate <- finetune" in out and "2 runs" in out
    # config validation needs the plugins (torch); nothing that trains or loads data is imported
    assert not {"lightning", "pytorch_lightning"} & set(seen["heavy"]), seen["heavy"]
    assert not {"n2n.runner.trainer", "n2n.data.datamodule", "n2n.training"} & set(seen["n2n"])
    assert not store.exists()


def test_trainer_arguments_are_read_from_source_as_the_signature_gives_them():
    import inspect

    import lightning.pytorch as pl

    from n2n.config.schema import _init_parameters_from_source, init_parameters

    names = list(inspect.signature(pl.Trainer.__init__).parameters)
    assert _init_parameters_from_source("lightning.pytorch.trainer.trainer", "Trainer") == names
    assert init_parameters("lightning.pytorch.trainer.trainer:Trainer") == names
    # no source to read: imported instead
    assert _init_parameters_from_source("lightning.pytorch", "Trainer") is None
    assert init_parameters("lightning.pytorch:Trainer") == names
