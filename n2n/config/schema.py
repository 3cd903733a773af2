"""The experiment schema and its validation: every key path, type and plugin name is checked
before any model is built or any data is read. Errors are one line naming the key path."""
from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from n2n import registry
from n2n.errors import UserError, did_you_mean, nearest


@dataclass(frozen=True)
class Field:
    """A plain value: its accepted types, and whether null or a missing value is allowed."""

    types: tuple[type, ...]
    nullable: bool = False
    choices: tuple[Any, ...] | None = None
    minimum: float | None = None   # inclusive bounds for numbers
    maximum: float | None = None
    default: Any = ...             # a missing key takes it (Ellipsis: the key is required)


@dataclass(frozen=True)
class Slot:
    """A plugin slot ``{name: <plugin>, <param>: ...}``; ``injected`` params come from the builder."""

    kind: str
    nullable: bool = False
    modality: str | None = None
    injected: tuple[str, ...] = ()


@dataclass(frozen=True)
class Signature:
    """The keyword arguments of a class or function, checked against its signature and type hints
    (a policy's ``model`` section is its network's constructor); ``injected`` come from the builder."""

    target: Any
    label: str
    injected: tuple[str, ...] = ()


@dataclass(frozen=True)
class Passthrough:
    """Keyword arguments forwarded to a callable (e.g. Lightning's Trainer), checked by name."""

    target: str  # "module:attr"
    forbidden: tuple[str, ...] = ()


@dataclass(frozen=True)
class LoggerTable:
    """``{<logger plugin>: {params} | null}``."""


INT, FLOAT, BOOL, STR = Field((int,)), Field((float, int)), Field((bool,)), Field((str,))
LIST = Field((list,))
POSITIVE_INT = Field((int,), minimum=1)
NON_NEGATIVE_INT = Field((int,), minimum=0)
NON_NEGATIVE = Field((float, int), minimum=0)
PROBABILITY = Field((float, int), minimum=0, maximum=1)


# The sections every experiment has; the chosen policy adds its own (``model`` and one per stage).
COMMON_SCHEMA: dict[str, Any] = {
    "name": STR,
    "description": STR,
    "seed": INT,
    "stages": LIST,
    "policy": {"name": STR},
    "data": Slot("dataset"),
    "eval": {"split": STR, "batch_size": POSITIVE_INT, "metrics": LIST},
    "trainer": Passthrough("lightning.pytorch.trainer.trainer:Trainer",
                           forbidden=("max_epochs", "max_steps", "min_steps", "logger", "callbacks", "default_root_dir", "plugins",
                                      "enable_checkpointing", "enable_progress_bar", "enable_model_summary",
                                      "num_sanity_val_steps", "check_val_every_n_epoch", "log_every_n_steps",
                                      "limit_train_batches", "limit_val_batches")),
    "logger": LoggerTable(),
}
EVAL_STAGE = "eval"  # the runner's own last stage: it evaluates the policy's deployable network


# ----------------------------------------------------------------------------- passthrough targets

def init_parameters(target: str) -> list[str]:
    """The parameter names of ``"module:Class"``'s ``__init__``, in order.

    Read from the module's source when it can be found without importing it: importing Lightning
    for its Trainer's argument names costs seconds at start and a second more at exit, in every
    ``config show`` and ``--dry-run``. Imported when the source does not say (no file, no
    ``__init__`` written in the class).
    """
    module, attr = target.split(":")
    found = _init_parameters_from_source(module, attr)
    if found is not None:
        return found
    import importlib

    return list(inspect.signature(getattr(importlib.import_module(module), attr).__init__).parameters)


def _init_parameters_from_source(module: str, attr: str) -> list[str] | None:
    """``attr.__init__``'s parameter names as the module's file writes them, or None when the file
    or the method is not there (a re-export, a compiled module, an inherited ``__init__``)."""
    import ast
    import importlib.util

    top, _, rest = module.partition(".")
    try:
        spec = importlib.util.find_spec(top)  # a top-level name: found on sys.path, nothing imported
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    candidates = [Path(loc).joinpath(*rest.split(".")) if rest else Path(loc) for loc in spec.submodule_search_locations]
    path = next((p for c in candidates for p in (c.with_suffix(".py"), c / "__init__.py") if p.is_file()), None)
    if path is None:
        return None
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"))
    except (OSError, SyntaxError, UnicodeDecodeError):
        return None
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == attr:
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    a = item.args
                    return [x.arg for x in (*a.posonlyargs, *a.args, *([a.vararg] if a.vararg else []),
                                            *a.kwonlyargs, *([a.kwarg] if a.kwarg else []))]
    return None


# ----------------------------------------------------------------------------- types

def describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in typing.get_args(tp))
    if origin in (list, tuple, Sequence, typing.Sequence):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return f"list of {describe(args[0])}" if args else "list"
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return {int: "int", float: "float", bool: "bool", str: "str", dict: "mapping", Path: "path"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def type_ok(value: Any, tp: Any) -> bool:
    if tp in (Any, inspect.Parameter.empty):
        return True
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp in (str, Path):
        return isinstance(value, str)
    if origin in (list, tuple, Sequence, typing.Sequence) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return not args or all(type_ok(v, args[0]) for v in value)
    if origin in (dict, Mapping) or tp is dict:
        return isinstance(value, dict)
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    return True


def _field_ok(value: Any, f: Field) -> bool:
    return any(type_ok(value, t) for t in f.types)


# ----------------------------------------------------------------------------- validation

class Validator:
    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, message: str) -> UserError:
        return UserError(f"{self.source}: {path}: {message}")

    def mapping(self, schema: dict[str, Any], node: Any, path: str) -> dict[str, Any]:
        if not isinstance(node, dict):
            raise self.fail(path or "(top level)", f"expected a mapping, got {type(node).__name__}")
        for key in node:
            if key not in schema:
                hint = nearest(key, schema)
                raise self.fail(_join(path, key), "unknown key" + (f"; did you mean '{_join(path, hint)}'?" if hint
                                                                 else f"; valid keys: {', '.join(schema)}"))
        out: dict[str, Any] = {}
        for key, spec in schema.items():
            sub = _join(path, key)
            if key not in node:
                if isinstance(spec, Field) and spec.default is not ...:
                    out[key] = spec.default
                    continue
                raise self.fail(sub, "missing required value")
            out[key] = self.value(spec, node[key], sub)
        return out

    def value(self, spec: Any, value: Any, path: str) -> Any:
        if isinstance(spec, dict):
            return self.mapping(spec, value, path)
        if isinstance(spec, Field):
            if value is None:
                if spec.nullable:
                    return None
                raise self.fail(path, "missing required value")
            if not _field_ok(value, spec):
                expected = " or ".join(describe(t) for t in spec.types if not (t is int and float in spec.types))
                raise self.fail(path, f"expected {expected}, got {type(value).__name__} {value!r}")
            if spec.minimum is not None and value < spec.minimum:
                raise self.fail(path, f"must be at least {spec.minimum:g}, got {value!r}")
            if spec.maximum is not None and value > spec.maximum:
                raise self.fail(path, f"must be at most {spec.maximum:g}, got {value!r}")
            if spec.choices and value not in spec.choices:
                raise self.fail(path, f"invalid value {value!r}; {did_you_mean(value, spec.choices)}")
            return value
        if isinstance(spec, Slot):
            return self.slot(spec, value, path)
        if isinstance(spec, Passthrough):
            return self.passthrough(spec, value, path)
        if isinstance(spec, Signature):
            return self.call_params(spec.target, spec.label, value if value is not None else {}, path, spec.injected)
        if isinstance(spec, LoggerTable):
            return self.loggers(value, path)
        raise TypeError(f"bad schema at {path}")

    def slot(self, spec: Slot, value: Any, path: str) -> dict[str, Any] | None:
        if value is None:
            if spec.nullable:
                return None
            raise self.fail(path, f"missing required value (a {spec.kind}; valid: {', '.join(registry.names(spec.kind))})")
        if isinstance(value, str):  # shorthand: `loss: mse`
            value = {"name": value}
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping with a 'name' key, got {type(value).__name__}")
        name = value.get("name")
        if name is None:
            raise self.fail(f"{path}.name", f"missing required value; valid: {', '.join(registry.names(spec.kind))}")
        valid = registry.names(spec.kind)
        if spec.modality:
            valid = [n for n in valid if getattr(registry.get(spec.kind, n), "modality", None) == spec.modality]
        if name not in valid:
            raise self.fail(f"{path}.name", f"unknown {spec.modality + ' ' if spec.modality else ''}{spec.kind} "
                                            f"'{name}'; {did_you_mean(name, valid)}")
        params = {k: v for k, v in value.items() if k != "name"}
        return {"name": name, **self.plugin_params(spec.kind, name, params, path, spec.injected)}

    def plugin_params(self, kind: str, name: str, params: dict[str, Any], path: str,
                      injected: tuple[str, ...] = ()) -> dict[str, Any]:
        merged = dict(params)  # the signature's defaults fill the rest
        return self.call_params(registry.get(kind, name), f"{kind} '{name}'", merged, path, injected)

    def call_params(self, obj: Any, label: str, merged: dict[str, Any], path: str,
                    injected: tuple[str, ...] = ()) -> dict[str, Any]:
        """``merged`` checked against ``obj``'s keyword parameters; missing ones get their defaults."""
        target = obj.__init__ if inspect.isclass(obj) else obj
        signature = {k: p for k, p in inspect.signature(target).parameters.items()
                     if k != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        accepted = [k for k in signature if k not in injected]
        try:
            hints = typing.get_type_hints(obj.__init__ if inspect.isclass(obj) else obj)
        except Exception:
            hints = {}
        if not isinstance(merged, dict):
            raise self.fail(path, f"expected a mapping of {label}'s parameters, got {type(merged).__name__}")
        for key in merged:
            if key not in accepted:
                hint = nearest(key, accepted)
                raise self.fail(_join(path, key), f"unknown parameter of {label}"
                                + (f"; did you mean '{_join(path, hint)}'?" if hint else
                                   f"; valid: {', '.join(accepted) or '(none)'}"))
        for key in accepted:
            param = signature[key]
            if key not in merged:
                if param.default is inspect.Parameter.empty:
                    raise self.fail(_join(path, key), f"missing required value for {label}")
                merged[key] = _plain(param.default)
            tp = hints.get(key, inspect.Parameter.empty)
            if merged[key] == "???":
                raise self.fail(_join(path, key), f"missing required value ({describe(tp)})")
            if not type_ok(merged[key], tp):
                raise self.fail(_join(path, key), f"expected {describe(tp)}, got {type(merged[key]).__name__} {merged[key]!r}")
        return {k: merged[k] for k in accepted}

    def passthrough(self, spec: Passthrough, value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping, got {type(value).__name__}")
        accepted = [k for k in init_parameters(spec.target) if k not in ("self", *spec.forbidden)]
        for key in value:
            if key in spec.forbidden:
                raise self.fail(_join(path, key), "is set by the runner; use the stage's epochs, max_steps, "
                                                  "max_samples, patience, limit_batches and val_every keys and the "
                                                  "logger section")
            if key not in accepted:
                hint = nearest(key, accepted)
                raise self.fail(_join(path, key), "unknown Trainer argument" + (f"; did you mean '{_join(path, hint)}'?" if hint else ""))
        return dict(value)

    def loggers(self, value: Any, path: str) -> dict[str, Any]:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping of logger name to its parameters, got {type(value).__name__}")
        valid = registry.names("logger")
        out: dict[str, Any] = {}
        for name, params in value.items():
            if name not in valid:
                raise self.fail(_join(path, name), f"unknown logger; {did_you_mean(name, valid)}")
            if params is None:
                out[name] = None
                continue
            if params is True:
                params = {}
            if not isinstance(params, dict):
                raise self.fail(_join(path, name), f"expected a mapping of parameters or null, got {type(params).__name__}")
            out[name] = self.plugin_params("logger", name, params, _join(path, name))
        return out


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else str(key)


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


class ConfigOwner(Protocol):
    """What validation needs of the policy an experiment uses (n2n.policies.Policy is one):
    handed in by the caller, so this layer never builds a policy."""

    stages: Sequence[Any]  # each has a ``name``

    def schema(self) -> dict[str, Any]: ...

    def check(self, cfg: dict[str, Any], source: str) -> None: ...


def schema_for(policy: ConfigOwner) -> dict[str, Any]:
    """The full schema of an experiment using ``policy``: its sections after the common ones."""
    return {**COMMON_SCHEMA, **policy.schema()}


def validate(cfg: dict[str, Any], source: str, policy: ConfigOwner) -> dict[str, Any]:
    """``cfg`` checked against the common schema and ``policy``'s, defaults filled in."""
    out = Validator(source).mapping(schema_for(policy), cfg, "")
    metrics = registry.names("metric")
    for i, metric in enumerate(out["eval"]["metrics"]):
        if metric not in metrics:
            raise UserError(f"{source}: eval.metrics[{i}]: unknown metric '{metric}'; {did_you_mean(metric, metrics)}")
    valid = [s.name for s in policy.stages] + [EVAL_STAGE]
    for i, stage in enumerate(out["stages"]):
        if stage not in valid:
            raise UserError(f"{source}: stages[{i}]: unknown stage '{stage}' of policy '{out['policy']['name']}'; "
                            f"{did_you_mean(stage, valid)}")
    for spec in policy.stages:
        section = out.get(spec.name) or {}
        if section.get("max_steps") and section.get("max_samples"):
            raise UserError(f"{source}: {spec.name}.max_samples: set either max_steps or max_samples, not both "
                            f"(max_steps={section['max_steps']}, max_samples={section['max_samples']})")
    policy.check(out, source)
    return out


