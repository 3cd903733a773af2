"""The ``n2n`` command line. Every user error exits 2 with one line; no traceback."""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from typing import Sequence

from n2n.errors import UserError

# Each area adds its subcommands; the list mirrors the pipeline.
COMMAND_MODULES = ("n2n.runner.commands", "n2n.analysis.commands", "n2n.deploy.commands")
DATA_COMMAND_MODULES = ("n2n.sim.commands", "n2n.narration.commands", "n2n.ingest.commands")


class Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line (and still exit code 2)."""

    def error(self, message: str):  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        sys.exit(2)


def _registry_list(args: argparse.Namespace) -> int:
    from n2n import registry

    table = registry.catalogue(args.kind)
    if args.json:
        print(json.dumps({kind: list(plugins) for kind, plugins in table.items()}))
        return 0
    for kind, plugins in table.items():
        print(f"{kind}:")
        for name, description in plugins.items():
            print(f"  {name:<14} {description}")
    return 0


def _config_show(args: argparse.Namespace) -> int:
    from n2n.policies.loading import load_experiment

    exp = load_experiment(args.experiment, args.overrides)
    print(f"# {exp.name}  hash {exp.hash}")
    print(exp.to_yaml(), end="")
    return 0


def _summary(args: argparse.Namespace) -> int:
    from n2n.policies.loading import load_experiment
    from n2n.models.networks import count_parameters, on_meta_device
    from n2n.models.weights import without_pretrained
    from n2n.runner.plan import stages_to_run

    exp = load_experiment(args.experiment, args.overrides)
    cfg, unloaded = without_pretrained(exp.cfg)   # counts do not depend on weight values
    policy = exp.policy
    stages = tuple(stages_to_run(cfg, policy))
    try:
        with on_meta_device():
            nets, where = policy.networks(cfg, stages), "on the meta device (no memory)"
    except (NotImplementedError, RuntimeError):  # a builder that computes with its tensors: build them
        nets, where = policy.networks(cfg, stages), "on the CPU"
    counts = {name: count_parameters(net) for name, net in nets.items()}
    note = (f"counted {where} with random init; counts do not depend on weight values "
            f"(published weights not loaded: {', '.join(unloaded) or 'none asked for'})")
    if args.json:
        print(note, file=sys.stderr)
        print(json.dumps(counts))
        return 0
    print(note)
    for model, c in counts.items():
        print(f"{model:<10} total {c['total'] / 1e6:8.2f}M   trainable {c['trainable'] / 1e6:8.2f}M")
    return 0


def experiment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", help="experiment YAML file")
    p.add_argument("overrides", nargs="*", help="dotlist overrides, e.g. model.fusion.name=grouped model.text=null")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="n2n", description="Narrate2Nav experiments: compose, train, sweep, evaluate, deploy.")
    from n2n import __version__

    parser.add_argument("--version", action="version", version=f"n2n {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)

    reg = sub.add_parser("registry", help="list registered plugins")
    reg_sub = reg.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser, required=True)
    p = reg_sub.add_parser("list", help="list plugins by kind")
    p.add_argument("--kind", help="only this kind (encoder, fusion, ...)")
    p.add_argument("--json", action="store_true", help="print {kind: [names]} as JSON")
    p.set_defaults(func=_registry_list)

    cfg = sub.add_parser("config", help="inspect experiment configs")
    cfg_sub = cfg.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser, required=True)
    p = cfg_sub.add_parser("show", help="print the fully resolved experiment YAML")
    experiment_args(p)
    p.set_defaults(func=_config_show)

    p = sub.add_parser("summary", help="parameter counts of the models an experiment builds")
    experiment_args(p)
    p.add_argument("--json", action="store_true", help='print {"<model>": {"total": N, "trainable": M}, ...}')
    p.set_defaults(func=_summary)

    data = sub.add_parser("data", help="generate, inspect and check datasets")
    data_sub = data.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser, required=True)
    for module in DATA_COMMAND_MODULES:
        _add(module, data_sub)
    for module in COMMAND_MODULES:
        _add(module, sub)
    return parser


def _add(module: str, subparsers) -> None:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:  # that area is not part of this build
            return
        raise
    mod.add_commands(subparsers)


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # Overrides may follow options (`n2n run exp.yaml --out d a.b=1`): argparse stops collecting
    # positionals at the first option, so key=value leftovers join the overrides.
    if extra:
        stray = [t for t in extra if t.startswith("-") or "=" not in t or not hasattr(args, "overrides")]
        if stray:
            parser.error(f"unrecognized arguments: {' '.join(stray)}")
        args.overrides = [*args.overrides, *extra]
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        sys.stderr.write(f"n2n: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("n2n: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
