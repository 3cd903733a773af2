"""Search spaces for ``n2n tune``: a YAML file mapping dotted experiment keys to Optuna distributions.

    finetune.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}
    train.batch_size: {type: int, low: 16, high: 128, step: 16}
    model.fusion.name: {type: categorical, choices: [early, grouped]}

Every key and value is checked against the experiment's schema before any trial starts: the
ends of each range and every choice are resolved as overrides of the experiment.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from n2n.config.loader import dotlist_value, read_yaml
from n2n.errors import UserError, did_you_mean

TYPES = ("float", "int", "categorical")
SPEC_KEYS = {"float": ("type", "low", "high", "log", "step"), "int": ("type", "low", "high", "log", "step"),
             "categorical": ("type", "choices")}


@dataclass(frozen=True)
class Param:
    key: str                      # dotted config key, e.g. finetune.lr
    type: str                     # float | int | categorical
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple = ()

    def suggest(self, trial: Any) -> Any:
        if self.type == "categorical":
            return trial.suggest_categorical(self.key, list(self.choices))
        if self.type == "int":
            return trial.suggest_int(self.key, int(self.low), int(self.high), step=int(self.step or 1), log=self.log)
        return trial.suggest_float(self.key, float(self.low), float(self.high), step=self.step, log=self.log)

    def probes(self) -> list[Any]:
        """The values checked before any trial: a range's two ends, or every choice."""
        if self.type == "categorical":
            return list(self.choices)
        cast = int if self.type == "int" else float
        return [cast(self.low), cast(self.high)]

    def describe(self) -> str:
        if self.type == "categorical":
            return f"{self.key} in {list(self.choices)}"
        extra = ", log" if self.log else (f", step {self.step}" if self.step else "")
        return f"{self.key} {self.type} [{self.low}, {self.high}{extra}]"


def _number(spec: dict, name: str, where: str, integral: bool) -> float | int:
    value = spec.get(name)
    ok = isinstance(value, int) if integral else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok:
        want = "an int" if integral else "a number"
        raise UserError(f"{where}.{name}: expected {want}, got {value!r}")
    return value


def parse_param(key: str, spec: Any, where: str) -> Param:
    where = f"{where}: {key}"
    if not isinstance(spec, dict):
        raise UserError(f"{where}: expected a mapping such as {{type: float, low: 1.0e-4, high: 1.0e-2, log: true}}")
    kind = spec.get("type")
    if kind not in TYPES:
        raise UserError(f"{where}.type: expected one of {', '.join(TYPES)}, got {kind!r}")
    for name in spec:
        if name not in SPEC_KEYS[kind]:
            raise UserError(f"{where}.{name}: not a {kind} setting; {did_you_mean(str(name), SPEC_KEYS[kind])}")
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise UserError(f"{where}.choices: expected a non-empty list of values")
        for c in choices:  # what Optuna can store in its database
            if c is not None and not isinstance(c, (bool, int, float, str)):
                raise UserError(f"{where}.choices: {c!r} is a {type(c).__name__}; choices must be strings, "
                                f"numbers, booleans or null")
        if len(set(map(repr, choices))) != len(choices):
            raise UserError(f"{where}.choices: a value is listed twice in {choices}")
        return Param(key, kind, choices=tuple(choices))
    integral = kind == "int"
    low, high = _number(spec, "low", where, integral), _number(spec, "high", where, integral)
    if low >= high:
        raise UserError(f"{where}: empty range: low {low} must be below high {high}")
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise UserError(f"{where}.log: expected true or false, got {log!r}")
    if log and low <= 0:
        raise UserError(f"{where}: a log range needs low > 0, got low {low}")
    step = spec.get("step")
    if step is not None:
        step = _number(spec, "step", where, integral)
        if step <= 0 or step > high - low:
            raise UserError(f"{where}.step: expected a step in (0, {high - low}], got {step}")
        if log:
            raise UserError(f"{where}: step and log cannot be combined (Optuna samples one or the other)")
    return Param(key, kind, low, high, log, step)


def parse_space(raw: Any, where: str) -> list[Param]:
    if not isinstance(raw, dict) or not raw:
        raise UserError(f"{where}: expected a mapping of dotted keys to distributions, e.g. "
                        f"finetune.lr: {{type: float, low: 1.0e-4, high: 1.0e-2, log: true}}")
    return [parse_param(str(key), spec, where) for key, spec in raw.items()]


def load_space(path: str | Path) -> list[Param]:
    path = Path(path)
    return parse_space(read_yaml(path, "--space"), str(path))


def overrides_for(params: dict[str, Any]) -> list[str]:
    """A trial's values as ``key=value`` overrides of the experiment."""
    return [f"{key}={dotlist_value(value)}" for key, value in params.items()]


def check_space(space: Sequence[Param], experiment: str | Path, overrides: Sequence[str], where: str) -> None:
    """Each key and value through the experiment's schema (unknown keys, rejected choices), so a
    mistake stops the study before any trial trains."""
    from n2n.policies.loading import load_experiment

    first = {p.key: p.probes()[0] for p in space}
    for param in space:
        for value in param.probes():
            try:
                load_experiment(experiment, [*overrides, *overrides_for({**first, param.key: value})])
            except UserError as exc:
                raise UserError(f"{where}: {param.key}: {value!r} rejected: {exc}") from None
