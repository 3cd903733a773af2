"""The plugin registry: one decorator, `names`, and `build` (after timm's register/list/create).

A plugin's constructor signature is the one home of its defaults (and its type hints, ``Literal``
for choices, of what values are valid). Its card, ``registry/<kind>/<name>.yaml`` in the
repository and the package ``n2n.cards`` once installed, describes it: a one-line description
and a one-line doc per parameter, never a value. ``build(kind, name, **params)`` calls the
constructor with the given params. Third-party packages join through the ``n2n.plugins`` entry-point group: each entry point
names a module that is imported at discovery, and its decorators register its plugins.
"""
from __future__ import annotations

import copy
import importlib
import importlib.resources
import importlib.util
import inspect
import pkgutil
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, TypeVar

import yaml

from n2n import contracts
from n2n.errors import UserError, did_you_mean

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

# ``loss``: an objective between two tensors, ``loss(a, b) -> scalar`` (a slot of a config);
# ``criterion``: a policy's training objective over a batch, ``criterion(net, batch) -> (loss,
# terms)``, built from its stage's options (docs/plugins.md, "Losses and criteria").
KINDS = ("policy", "encoder", "fusion", "positional", "loss", "criterion", "decoder", "dataset", "metric", "logger",
         "launcher", "narrator")
ENTRY_POINT_GROUP = "n2n.plugins"
CARDS_PACKAGE = "n2n.cards"  # pyproject maps the repository's registry/ folder to this package
# Built-in modules whose import registers n2n's own plugins.
BUILTIN_MODULES = (
    "n2n.models.encoders",
    "n2n.models.fusion",
    "n2n.models.positional",
    "n2n.models.losses",
    "n2n.models.baselines.gnm",       # the baselines' criteria, each beside its network
    "n2n.models.baselines.nomad",
    "n2n.models.baselines.citywalker",
    "n2n.models.decoders",
    "n2n.data.dataset",
    "n2n.analysis.metrics",
    "n2n.runner.loggers",
    "n2n.runner.launchers",
    "n2n.narration.plugins",
    "n2n.narration.vlm",
)
# Built-in packages whose every module is imported: a policy module dropped into n2n/policies/
# registers itself (with its card in registry/policy/), no list to edit.
BUILTIN_PACKAGES = ("n2n.policies",)

T = TypeVar("T")


@dataclass
class Card:
    """A plugin's description and a one-line doc per constructor parameter."""

    description: str = ""
    params: dict[str, str] = field(default_factory=dict)
    source: str = "(no card)"


@dataclass
class Entry:
    kind: str
    name: str
    obj: Callable[..., Any]
    card: Card

    @property
    def qualname(self) -> str:
        return f"{self.obj.__module__}.{self.obj.__qualname__}"


_ENTRIES: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
_discovered = False


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def cards_dir() -> Traversable:
    """The folder of built-in cards: the checkout's ``registry/`` when n2n runs from a source
    tree, else the installed package ``n2n.cards``.

    The checkout comes first so that a developer's edits are what runs even when another
    checkout of n2n is installed in the same environment.
    """
    source_root = importlib.resources.files("n2n").parent
    if source_root.joinpath("pyproject.toml").is_file() and source_root.joinpath("registry").is_dir():
        return source_root.joinpath("registry")
    return importlib.resources.files(CARDS_PACKAGE)


def load_card(kind: str, name: str, card: dict | str | Path | None = None) -> Card:
    """The card for a plugin: given inline (dict or path) or found in the built-in cards."""
    if isinstance(card, dict):
        return _card(card, "(inline)")
    resource: Traversable = Path(card) if card is not None else cards_dir().joinpath(kind).joinpath(f"{name}.yaml")
    if not resource.is_file():
        return Card()
    return _card(yaml.safe_load(resource.read_text(encoding="utf-8")) or {}, str(resource))


def _card(data: dict, source: str) -> Card:
    params = data.get("params") or {}
    if not isinstance(params, dict) or not all(isinstance(v, str) and v.strip() for v in params.values()):
        # a plugin author's mistake, caught at import: values belong in the signature
        raise ValueError(f"card {source}: 'params' maps each parameter to a one-line doc string; "
                         f"defaults live in the constructor's signature")
    return Card(description=str(data.get("description", "")), params=dict(params), source=source)


def register(kind: str, name: str | None = None, *, card: dict | str | Path | None = None
             ) -> Callable[[T], T]:
    """Register a class or factory under ``kind``/``name``.

    Registering the same object again (a re-import, a notebook cell run twice) replaces the old
    entry silently; a different object under a taken name is an error naming both. The object must
    satisfy its kind's contract (``n2n.contracts``): a one-line UserError names what it lacks.
    """
    if kind not in _ENTRIES:
        raise ValueError(f"unknown plugin kind '{kind}'; {did_you_mean(kind, KINDS)}")

    def decorator(obj: T) -> T:
        key = name or getattr(obj, "__name__", None)
        if not key:
            raise ValueError(f"cannot register {obj!r} without a name")
        old = _ENTRIES[kind].get(key)
        if old is not None and old.qualname != _qualname(obj):
            raise ValueError(
                f"{kind} '{key}' is already registered by {old.qualname}; "
                f"refusing to register {_qualname(obj)} under the same name")
        contracts.check(kind, key, obj)
        _ENTRIES[kind][key] = Entry(kind, key, obj, load_card(kind, key, card))
        return obj

    return decorator


def discover() -> None:
    """Import the built-in plugin modules and every ``n2n.plugins`` entry point (once)."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    for module in BUILTIN_MODULES:
        if _module_exists(module):  # an area may be absent from a slim build
            importlib.import_module(module)
    for package in BUILTIN_PACKAGES:
        if _module_exists(package):
            for info in pkgutil.iter_modules(importlib.import_module(package).__path__, package + "."):
                importlib.import_module(info.name)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as exc:  # a broken third-party plugin must not break n2n
            raise UserError(f"plugin entry point '{ep.name}' ({ep.value}) failed to import: {exc}") from exc


def _module_exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def rediscover() -> None:
    """Look at entry points again (after installing a plugin package in a running session)."""
    global _discovered
    _discovered = False
    discover()


def names(kind: str) -> list[str]:
    """Sorted names registered under ``kind``."""
    discover()
    _check_kind(kind)
    return sorted(_ENTRIES[kind])


def kinds() -> tuple[str, ...]:
    return KINDS


def entry(kind: str, name: str) -> Entry:
    discover()
    _check_kind(kind)
    try:
        return _ENTRIES[kind][name]
    except KeyError:
        raise UserError(f"unknown {kind} '{name}'; {did_you_mean(name, _ENTRIES[kind])}") from None


def catalogue(kind: str | None = None) -> dict[str, dict[str, str]]:
    """``{kind: {name: description}}`` of every plugin (of one kind, if given), sorted by name.

    Read from the cards alone when that is the whole answer: every built-in module present and no
    third-party plugin installed. The built-in modules import torch, so this keeps
    ``n2n registry list`` instant; otherwise (or once discovered anyway) it asks the registry.
    """
    if kind is not None:
        _check_kind(kind)
    wanted = [kind] if kind else list(KINDS)
    if not _discovered and _builtins_complete() and not metadata.entry_points(group=ENTRY_POINT_GROUP):
        root = cards_dir()
        table = {}
        for k in wanted:
            folder = root.joinpath(k)
            files = sorted(f.name for f in folder.iterdir() if f.name.endswith(".yaml")) if folder.is_dir() else []
            table[k] = {f.removesuffix(".yaml"): load_card(k, f.removesuffix(".yaml")).description for f in files}
        return table
    return {k: {name: entry(k, name).card.description for name in names(k)} for k in wanted}


def _builtins_complete() -> bool:
    """Every built-in plugin module is in this build, checked by file (finding a module's spec
    would import its package, and some packages import torch)."""
    package = importlib.resources.files("n2n")
    return all(package.joinpath(*m.split(".")[1:-1], m.rpartition(".")[2] + ".py").is_file()
               for m in BUILTIN_MODULES) and \
        all(package.joinpath(*p.split(".")[1:], "__init__.py").is_file() for p in BUILTIN_PACKAGES)


def get(kind: str, name: str) -> Callable[..., Any]:
    """The registered class or factory."""
    return entry(kind, name).obj


def defaults(kind: str, name: str) -> dict[str, Any]:
    """The constructor's default parameters (tuples as lists, as YAML writes them), a fresh copy."""
    return {k: list(p.default) if isinstance(p.default, tuple) else copy.deepcopy(p.default)
            for k, p in signature_params(kind, name).items() if p.default is not inspect.Parameter.empty}


def signature_params(kind: str, name: str) -> dict[str, inspect.Parameter]:
    """The keyword parameters a plugin's constructor accepts (``**kwargs`` excluded)."""
    obj = get(kind, name)
    target = obj.__init__ if inspect.isclass(obj) else obj
    params = inspect.signature(target).parameters
    return {k: p for k, p in params.items()
            if k != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def build(kind: str, name: str, **params: Any) -> Any:
    """Build a plugin: its signature's defaults, overridden by ``params``."""
    return get(kind, name)(**params)


def build_slot(kind: str, slot: Mapping[str, Any], **injected: Any) -> Any:
    """Build the plugin a config slot ``{name: ..., param: value, ...}`` names, with its params
    and the ``injected`` ones (a slot never holds those)."""
    return build(kind, slot["name"], **{k: v for k, v in slot.items() if k != "name"}, **injected)


def _check_kind(kind: str) -> None:
    if kind not in _ENTRIES:
        raise UserError(f"unknown plugin kind '{kind}'; {did_you_mean(kind, KINDS)}")
