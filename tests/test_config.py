import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from n2n.cli import main
from n2n.config.loader import load_yaml_tree
from n2n.policies.loading import load_experiment
from n2n.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"


def write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


def run_cli(args, capsys):
    code = main(args)
    return code, capsys.readouterr()


def test_quickstart_resolves_with_card_defaults():
    exp = load_experiment(QUICK)
    assert exp.cfg["model"]["fusion"] == {"name": "early", "hidden_mult": 2}
    assert exp.cfg["model"]["vision"]["name"] == "tiny_cnn"
    assert exp.cfg["loss"] == {"name": "mse"}


def test_extends_overrides_and_null_slot(tmp_path):
    child = write(tmp_path / "child.yaml", {"extends": str(QUICK), "model": {"text": None}})
    exp = load_experiment(child, ["model.fusion.name=grouped", "teacher.epochs=3"])
    assert exp.cfg["model"]["text"] is None
    assert exp.cfg["model"]["fusion"] == {"name": "grouped"}  # early's hidden_mult does not leak in
    assert exp.cfg["teacher"]["epochs"] == 3


def test_relative_extends(tmp_path):
    (tmp_path / "sub").mkdir()
    write(tmp_path / "base.yaml", {"extends": str(QUICK), "seed": 7})
    child = write(tmp_path / "sub" / "child.yaml", {"extends": "../base.yaml"})
    assert load_experiment(child).cfg["seed"] == 7


def test_hash_is_stable_under_key_order_and_location(tmp_path):
    data = load_yaml_tree(QUICK)  # its extends chain merged in, so the copies stand alone
    reordered = dict(reversed(list(data.items())))
    reordered["teacher"] = dict(reversed(list(data["teacher"].items())))
    (tmp_path / "elsewhere").mkdir()
    a = load_experiment(write(tmp_path / "a.yaml", data))
    b = load_experiment(write(tmp_path / "elsewhere" / "b.yaml", reordered))
    assert a.hash == b.hash
    assert load_experiment(write(tmp_path / "c.yaml", data), ["seed=1"]).hash != a.hash


@pytest.mark.parametrize("overrides,message", [
    (["model.fusion.name=eraly"], "model.fusion.name: unknown fusion 'eraly'; did you mean 'early'? valid: early, grouped, interleaved"),
    (["model.fuson.name=early"], "model.fuson: unknown key; did you mean 'model.fusion'?"),
    (["teacher.epochs=abc"], "teacher.epochs: expected int, got str 'abc'"),
    (["model.vision.name=clip"], "model.vision.name: unknown vision encoder 'clip'"),
    (["model.fusion.hidden_multt=3"], "model.fusion.hidden_multt: unknown parameter of fusion 'early'; did you mean 'model.fusion.hidden_mult'?"),
    (["model.student_vision.channels=[a, b]"], "model.student_vision.channels: expected list of int"),
    (["loss=null"], "loss: missing required value"),
    (["data.name=null"], "data.name: missing required value"),
    (["trainer.devicess=2"], "trainer.devicess: unknown Trainer argument; did you mean 'trainer.devices'?"),
    (["stages=[teacher, pretrian]"], "unknown stage 'pretrian' of policy 'narrate2nav'; did you mean 'pretrain'?"),
    (["logger.wandbb={}"], "logger.wandbb: unknown logger; did you mean 'wandb'?"),
    (["nonsense"], "expected key.path=value"),
    (["eval.metrics=[ade, fdee]"], "eval.metrics[1]: unknown metric 'fdee'; did you mean 'fde'?"),
    (["policy.name=null"], "policy.name: missing required value; valid: citywalker, gnm, narrate2nav"),
    (["policy.name=gmn"], "policy.name: unknown policy 'gmn'; did you mean 'gnm'?"),
    (["teacher.patience=0"], "teacher.patience: must be at least 1, got 0"),
    (["finetune.freeze_encoder=1"], "finetune.freeze_encoder: expected bool, got int 1"),
])
def test_config_errors_exit_2_with_one_line(overrides, message, capsys):
    code, out = run_cli(["config", "show", str(QUICK), *overrides], capsys)
    assert code == 2
    err = out.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert message in err


def test_missing_required_plugin_param(tmp_path, capsys):
    exp = write(tmp_path / "e.yaml", {"extends": str(QUICK), "data": {"name": "gnm"}})
    code, out = run_cli(["config", "show", str(exp)], capsys)
    assert code == 2 and "data.root: missing required value" in out.err


def test_extends_cycle_and_missing_file(tmp_path, capsys):
    write(tmp_path / "a.yaml", {"extends": "b.yaml"})
    write(tmp_path / "b.yaml", {"extends": "a.yaml"})
    code, out = run_cli(["config", "show", str(tmp_path / "a.yaml")], capsys)
    assert code == 2 and "extends: cycle a.yaml -> b.yaml -> a.yaml" in out.err
    write(tmp_path / "c.yaml", {"extends": "nowhere.yaml"})
    code, out = run_cli(["config", "show", str(tmp_path / "c.yaml")], capsys)
    assert code == 2 and "nowhere.yaml' not found" in out.err
    code, out = run_cli(["config", "show", str(tmp_path / "absent.yaml")], capsys)
    assert code == 2 and "not found" in out.err


def test_yaml_is_data_not_code(tmp_path, capsys):
    evil = write(tmp_path / "evil.yaml", "name: !!python/object/apply:os.system ['touch pwned']\n")
    code, out = run_cli(["config", "show", str(evil)], capsys)
    assert code == 2 and "invalid YAML" in out.err
    assert not (Path.cwd() / "pwned").exists()


def alias_bomb(levels: int = 9) -> str:
    """``a: &a [lol x 9]``, ``b: &b [*a x 9]``, ...: 9**levels strings once expanded."""
    lines = ["a: &a [" + ", ".join(["lol"] * 9) + "]"]
    for prev, cur in zip("abcdefghij", "bcdefghijk"[:levels - 1]):
        lines.append(f"{cur}: &{cur} [" + ", ".join([f"*{prev}"] * 9) + "]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("command", [["config", "show"], ["run", "--dry-run"], ["sweep", "--dry-run"]])
@pytest.mark.parametrize("case, text, message", [
    ("bomb", alias_bomb(), "expands to more than 20000 nodes through its aliases"),
    ("dense", "name: x\nk: [" + ", ".join(["[1, 2]"] * 10000) + "]\n", "holds more than 20000 nodes"),
    ("recursive", "a: &a [1, *a]\n", "inside its own anchor"),
    ("deep", "a: " + "[" * 1500 + "]" * 1500 + "\n", "nests more than 64 levels deep"),
    ("huge", "name: x\n" + "#" * (1 << 20) + "\n", "at most 1048576 bytes"),
])
def test_hostile_yaml_is_refused_in_a_second_before_omegaconf(tmp_path, capsys, monkeypatch, command, case, text,
                                                               message):
    import time

    import omegaconf

    monkeypatch.setattr(omegaconf.OmegaConf, "create", lambda *a, **k: pytest.fail("OmegaConf saw the file"))
    path = write(tmp_path / f"{case}.yaml", text)
    started = time.monotonic()
    code, out = run_cli([*command, str(path)], capsys)
    assert time.monotonic() - started < 1.0
    assert code == 2 and message in out.err and str(path) in out.err and len(out.err.strip().splitlines()) == 1


def test_a_bomb_in_an_override_is_refused(capsys):
    flow = "{" + alias_bomb().strip().replace("\n", ", ") + "}"
    code, out = run_cli(["config", "show", str(QUICK), f"description={flow}"], capsys)
    assert code == 2 and "override 'description=...': refused" in out.err and "20000 nodes" in out.err


@pytest.mark.parametrize("text", ["", "# only a comment\n", "---\n"])
def test_an_empty_experiment_is_refused_not_run_with_every_default(tmp_path, capsys, text):
    code, out = run_cli(["run", "--dry-run", str(write(tmp_path / "e.yaml", text))], capsys)
    assert code == 2 and "empty experiment" in out.err


def test_config_show_prints_resolved_yaml(capsys):
    code, out = run_cli(["config", "show", str(QUICK), "model.text=null"], capsys)
    assert code == 0
    body = yaml.safe_load(out.out)
    assert body["model"]["text"] is None and body["model"]["fusion"]["name"] == "early"


def test_registry_list_json(capsys):
    import json

    code, out = run_cli(["registry", "list", "--json"], capsys)
    table = json.loads(out.out)
    assert code == 0 and "early" in table["fusion"] and "barlow_twins" in table["loss"]
    code, out = run_cli(["registry", "list", "--kind", "fusin"], capsys)
    assert code == 2 and "did you mean 'fusion'" in out.err


def test_summary_json(capsys):
    import json

    code, out = run_cli(["summary", str(QUICK), "--json"], capsys)
    counts = json.loads(out.out)
    assert code == 0 and set(counts) == {"teacher", "student"}
    assert counts["teacher"]["trainable"] < counts["teacher"]["total"]  # the frozen encoder


def test_summary_counts_the_paper_models_offline_on_the_meta_device(capsys):
    """No weights, no hub, no memory: the paper experiment's counts, said in one line how."""
    from n2n.models.networks import count_parameters, on_meta_device
    from n2n.policies import policy_for

    code, out = run_cli(["summary", str(ROOT / "experiments" / "paper" / "narrate2nav.yaml")], capsys)
    assert code == 0, out.err
    lines = out.out.splitlines()
    assert lines[0].startswith("counted on the meta device (no memory) with random init") and \
        "model.student_vision.pretrained" in lines[0] and "model.vision.pretrained" in lines[0]
    assert lines[1].split()[:3] == ["teacher", "total", "372.30M"] and lines[2].split()[:3] == ["student", "total", "29.15M"]
    cfg = load_experiment(QUICK).cfg                      # the meta build counts what a real one holds
    with on_meta_device():
        meta = policy_for(cfg).networks(cfg, ("teacher", "pretrain", "finetune"))
    real = policy_for(cfg).networks(cfg, ("teacher", "pretrain", "finetune"))
    assert {k: count_parameters(v) for k, v in meta.items()} == {k: count_parameters(v) for k, v in real.items()}
    assert all(p.is_meta for p in meta["teacher"].parameters())


def test_every_subcommand_has_help():
    from n2n.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    described = {a.dest: a.help for a in sub._choices_actions}  # what `n2n --help` lists beside each
    assert set(described) == set(sub.choices) and all(h and h.strip() for h in described.values()), described
    top = parser.format_help()
    assert all(name in top for name in sub.choices)
    out = subprocess.run([sys.executable, "-m", "n2n.cli", "run", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--force" in out.stdout


def test_no_help_text_shows_a_doubled_percent_sign():
    """argparse %-formats help strings but prints descriptions as written: '95%%' there shows."""
    import argparse

    from n2n.cli import build_parser

    def parsers(parser):
        yield parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for child in action.choices.values():
                    yield from parsers(child)

    seen = list(parsers(build_parser()))
    assert len(seen) > 20 and any(p.prog.endswith(" compare") for p in seen)
    for parser in seen:
        assert "%%" not in parser.format_help(), parser.prog


def test_cli_usage_error_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run"])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_overrides_may_follow_options(capsys):
    import json

    code, out = run_cli(["summary", str(QUICK), "--json", "model.d_model=32", "model.transformer.heads=4"], capsys)
    small = json.loads(out.out)["student"]["total"]
    code2, out2 = run_cli(["summary", str(QUICK), "--json"], capsys)
    assert code == code2 == 0 and small < json.loads(out2.out)["student"]["total"]
    with pytest.raises(SystemExit) as exc:
        main(["summary", str(QUICK), "--json", "--bogus"])
    assert exc.value.code == 2 and "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_float_forms_and_override_order(tmp_path):
    exp = load_experiment(QUICK, ["teacher.lr=1e-3", "data.root=/x", "data.name=gnm"])
    assert exp.cfg["teacher"]["lr"] == 1e-3 and exp.cfg["data"]["root"] == "/x"
    child = write(tmp_path / "no_text_child.yaml", {"extends": str(QUICK), "model": {"text": None}})
    assert load_experiment(child).name == "no_text_child"  # not the parent's name


def test_ranges_and_runner_owned_trainer_keys(capsys):
    for override, message in [("model.goal_mask_prob=2", "must be at most 1"), ("teacher.epochs=0", "must be at least 1"),
                              ("model.projector=[]", "non-empty list"), ("trainer.log_every_n_steps=5", "set by the runner")]:
        code, out = run_cli(["config", "show", str(QUICK), override], capsys)
        assert code == 2 and message in out.err, override


@pytest.mark.parametrize("sweep", sorted((ROOT / "experiments" / "sweeps").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_sweep_and_its_variants_validate(sweep):
    """Every variant of every shipped sweep (Narrate2Nav's and the baselines') is a valid experiment."""
    from n2n.runner.sweep import load_sweep

    loaded = load_sweep(sweep)
    policies = {job.load().cfg["policy"]["name"] for job in loaded.jobs}
    assert "narrate2nav" in policies
    if sweep.stem in ("paper", "science", "science_gpu"):
        assert {"gnm", "vint", "nomad"} <= policies
    if sweep.stem == "quickstart":  # the demo is the paper's whole comparison: all five policies, 2 seeds
        assert {"gnm", "vint", "nomad", "citywalker"} <= policies and len(loaded.jobs) >= 12
        assert {job.load().cfg["policy"].get("name") for job in loaded.jobs if job.variant == "no_text"} == {"narrate2nav"}


def test_a_sweep_extends_another_and_replaces_the_keys_it_names(tmp_path):
    """study.yaml is the demo with a third seed: its runs are the demo's runs (the same stage
    hashes) plus seed 2's; a sweep extending one in another folder keeps the parent's paths."""
    from n2n.runner.sweep import load_sweep

    demo = load_sweep(ROOT / "experiments" / "sweeps" / "quickstart.yaml", out=tmp_path)
    study = load_sweep(ROOT / "experiments" / "sweeps" / "study.yaml", out=tmp_path)
    assert study.name == "study" and {j.seed for j in study.jobs} == {0, 1, 2}
    same = {j.run_name: j.overrides for j in demo.jobs}
    assert all(same[j.run_name] == j.overrides for j in study.jobs if j.seed in (0, 1))
    assert len(study.jobs) == 3 * len(demo.jobs) // 2
    child = tmp_path / "elsewhere" / "child.yaml"
    child.parent.mkdir()
    child.write_text(f"extends: {ROOT / 'experiments' / 'sweeps' / 'quickstart.yaml'}\nseeds: [5]\n")
    assert {j.run_name for j in load_sweep(child, out=tmp_path).jobs} == {f"{j.variant}-s5" for j in demo.jobs}


@pytest.mark.parametrize("text,message", [
    ("extends: nope.yaml\n", "extends: file 'nope.yaml' not found"),
    ("extends: [a]\n", "extends: expected the path of a sweep file"),
    ("extends: self.yaml\n", "extends: 'self.yaml' extends this file again (a cycle)"),
])
def test_a_bad_extends_is_one_line(tmp_path, text, message):
    from n2n.runner.sweep import load_sweep

    path = tmp_path / "self.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=re.escape(message)):
        load_sweep(path)
