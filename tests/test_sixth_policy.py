"""A sixth baseline is three files: the module, card and experiment docs/plugins.md shows, written
into a temporary package of exactly those files and registered through the ``n2n.plugins``
entry point, go through `n2n sweep` (its CPU size from ``size=tiny``, one step) -> `n2n compare`
-> `n2n sim` -> `n2n bench`, and get their docs/baselines.md rows from the registry; nothing in
n2n names the policy."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fixtures import CLI_EACH, install_entry_point, make_gnm

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "plugins.md"
PACKAGE = {"__init__.py": ("sixth-policy-module", "python"), "goalline.yaml": ("sixth-policy-card", "yaml"),
           "experiment.yaml": ("sixth-policy-experiment", "yaml")}

#: the CLI commands, then the docs tables the registry generates with the package installed
DRIVER = CLI_EACH + textwrap.dedent('''
    from n2n.policies.published import baselines, table
    print("EXIT CODES " + json.dumps(codes))
    print("TABLES " + json.dumps({name: table(name, baselines(built_in_only=False))
                                  for name in ("published-counts", "loss-options")}))
''')


def from_docs(marker: str, language: str) -> str:
    """A file exactly as docs/plugins.md writes it under ``<!-- marker -->``."""
    return DOCS.read_text().split(f"<!-- {marker} -->\n```{language}\n", 1)[1].split("```", 1)[0]


@pytest.fixture(scope="module")
def sixth(tmp_path_factory):
    """The package written from the docs, a sweep over it on a tiny GNM folder, and one
    interpreter's output of every command."""
    root = tmp_path_factory.mktemp("sixth")
    package = root / "site" / "n2n_goalline"
    package.mkdir(parents=True)
    for name, (marker, language) in PACKAGE.items():
        (package / name).write_text(from_docs(marker, language))
    install_entry_point(root / "site", "n2n_goalline", entry="goalline")   # what `pip install` of its pyproject.toml writes
    data = make_gnm(root / "gnm")
    sweep = root / "sixth.yaml"
    sweep.write_text(textwrap.dedent(f"""
        name: sixth
        base: {package / 'experiment.yaml'}
        seeds: [0]
        overrides: [size=tiny, data.name=gnm, "data.root={data}", data.image_size=null, train.epochs=1,
                    train.batch_size=16, eval.batch_size=32]
        variants:
          goalline: {{experiment: {package / 'experiment.yaml'}}}
    """))
    out = root / "out"
    commands = [["registry", "list", "--kind", "policy"],
                ["sweep", str(sweep), "--out", str(out)],
                ["compare", str(out), "--out", str(root / "report"), "--no-report", "--no-progress"],
                ["sim", str(out), "--episodes", "1", "--scenario", "crowd", "--threads", "1", "--json", "--no-progress"],
                ["bench", "--policies", "goalline", "--image-size", "32", "32", "--steps", "2", "--threads", "1",
                 "--json", "--no-progress"]]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root / "site"), str(ROOT)]), "OMP_NUM_THREADS": "1",
           "PYTHONDONTWRITEBYTECODE": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(commands)], capture_output=True, text=True,
                          env=env, cwd=root, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"package": package, "out": out, "root": root, "stdout": proc.stdout, "stderr": proc.stderr,
            "codes": json.loads(proc.stdout.split("EXIT CODES ", 1)[1].splitlines()[0]),
            "tables": json.loads(proc.stdout.split("TABLES ", 1)[1].splitlines()[0])}


def _json_after(stdout: str, start: str) -> dict:
    return json.loads(stdout[stdout.index(start):].splitlines()[0])


@pytest.mark.slow  # one interpreter trains, compares, simulates and benches: about 40 s on 2 shared cores
def test_three_files_go_through_sweep_compare_sim_and_bench(sixth):
    assert sorted(p.name for p in sixth["package"].iterdir()) == sorted(PACKAGE)   # exactly three files
    assert sixth["codes"] == [0, 0, 0, 0, 0], sixth["stdout"][-3000:] + sixth["stderr"][-3000:]
    assert "goalline" in sixth["stdout"] and "GoalLine: one conv layer on the newest frame" in sixth["stdout"]
    run = sixth["out"] / "runs" / "goalline-s0"
    record = json.loads((run / "run.json").read_text())
    assert record["policy"] == "goalline" and record["status"] == "done" and set(record["stages"]) == {"train", "eval"}
    config = (run / "config.yaml").read_text()
    assert "width: 8" in config and "accelerator: cpu" in config   # its `tiny`, and sizes.yaml's CPU
    train = json.loads((run / record["stages"]["train"] / "metrics.json").resolve().read_text())
    assert train["steps"] == 2   # one epoch: the folder's 20 training samples at batch 16
    rows = list(csv.DictReader((sixth["out"] / "results.csv").open()))
    assert {r["variant"] for r in rows} == {"goalline"} and all(float(r["ade"]) > 0 for r in rows)
    assert "goalline" in (sixth["root"] / "report" / "results.md").read_text()
    sim = _json_after(sixth["stdout"], '{"table"')
    assert sim["table"]["goalline"]["all"]["trials"] == 1 and sim["episodes"][0]["run"] == "goalline-s0"
    bench = _json_after(sixth["stdout"], '{"policies"')["policies"]["goalline"]
    assert bench["note"] == "published defaults" and bench["image_size"] == [32, 32] and bench["frames"] == 1
    assert bench["params"] == 22_046 and bench["step_ms"]["median"] > 0


@pytest.mark.slow
def test_its_docs_rows_come_from_the_registry(sixth):
    counts = sixth["tables"]["published-counts"].splitlines()
    assert "| goalline | 22,046 | 22,046 | 22,046 | 0.02M |" in counts
    assert "| goalline | `weight` 1.0 |" in sixth["tables"]["loss-options"].splitlines()


@pytest.fixture
def registered(tmp_path):
    """The same three files, the module imported in this process (as the entry point would),
    unregistered after the test."""
    import importlib.util

    from n2n import registry

    package = tmp_path / "n2n_goalline"
    package.mkdir()
    for name, (marker, language) in PACKAGE.items():
        (package / name).write_text(from_docs(marker, language))
    registry.discover()
    spec = importlib.util.spec_from_file_location("n2n_goalline", package / "__init__.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)   # @register_policy registers it, with the card beside it
        yield package
    finally:
        registry._ENTRIES["policy"].pop("goalline", None)
        registry._ENTRIES["criterion"].pop("goalline", None)
        sys.modules.pop(spec.name, None)


def test_its_cpu_size_is_its_experiment_at_size_tiny(registered):
    """Fast, in-process: the experiment at ``size=tiny`` is the policy's ``tiny`` over sizes.yaml;
    without it, the published defaults; the card, the bench and the docs rows find it."""
    from n2n import registry
    from n2n.deploy.bench_policies import run_policies
    from n2n.policies.loading import load_experiment
    from n2n.policies.published import baselines, table

    assert registry.entry("policy", "goalline").card.description.startswith("GoalLine: one conv layer")
    tiny = load_experiment(registered / "experiment.yaml", ["size=tiny"]).cfg
    assert tiny["model"]["width"] == 8 and tiny["model"]["image_size"] == [36, 48]
    assert tiny["data"]["image_size"] == [36, 48] and tiny["trainer"]["accelerator"] == "cpu"
    published = load_experiment(registered / "experiment.yaml").cfg
    assert published["model"]["width"] == 256 and published["trainer"]["accelerator"] == "auto"
    rep = run_policies("goalline", image_size=["32", "32"], steps=2, threads=1)["policies"]["goalline"]
    assert rep["params"] == 22_046 and rep["frames"] == 1
    mine = [p for p in baselines(built_in_only=False) if p.name == "goalline"]
    assert "| goalline | 22,046 | 22,046 | 22,046 | 0.02M |" in table("published-counts", mine).splitlines()
    assert "goalline" not in [p.name for p in baselines()]   # n2n's own docs list n2n's own
