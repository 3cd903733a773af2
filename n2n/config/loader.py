"""Load an experiment: defaults <- ``extends`` chain <- the file <- command-line dotlist overrides."""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from n2n.compat import refuse_moved
from n2n.config.config_hash import config_hash
from n2n.errors import UserError

DEFAULTS = Path(__file__).with_name("defaults.yaml")
SIZES = Path(__file__).with_name("sizes.yaml")  # what `size: tiny` selects for every policy
SIZE_KEY = "size"  # read like `extends`: it selects layers, and the resolved config holds their values


class YamlLoader(yaml.SafeLoader):
    """safe_load, plus YAML 1.2 floats: PyYAML reads `1e-3` (no dot) as a string otherwise."""


YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"""),
    list("-+0123456789"))


MAX_YAML_BYTES = 1 << 20  # an experiment or sweep file is a few KB; refuse what is surely not one
MAX_YAML_NODES = 20_000   # nodes after alias expansion (configs hold hundreds; a bomb, billions):
                          # also what PyYAML's pure-Python loader builds in well under a second
MAX_YAML_DEPTH = 64       # configs nest about 5 deep; PyYAML's composer recurses per level


class YamlTooLarge(Exception):
    """The document would expand past the node budget, nests too deeply, or holds an alias cycle."""


def check_yaml_size(text: str, budget: int = MAX_YAML_NODES, depth: int = MAX_YAML_DEPTH) -> int:
    """How many nodes the document becomes once every alias is copied out (as the merge and
    OmegaConf copy it). Measured on the parser's event stream, so a bomb is never expanded and
    deep nesting never recurses: each alias adds its anchor's recorded size."""
    _check_flow_depth(text, depth)
    sizes: dict[str, int] = {}    # anchor -> expanded size of its node
    stack: list[list] = []        # open collections: [size so far, anchor]
    total = 0
    aliased = False

    def close(size: int, anchor: str | None) -> None:
        nonlocal total
        if anchor is not None:
            sizes[anchor] = size
        if stack:
            stack[-1][0] += size
        else:
            total += size
        if (stack[0][0] if stack else total) > budget:
            raise YamlTooLarge(f"it expands to more than {budget} nodes through its aliases (&anchor/*alias)"
                               if aliased else f"it holds more than {budget} nodes")

    for event in yaml.parse(text, Loader=_EVENT_LOADER):
        if isinstance(event, yaml.AliasEvent):
            if event.anchor not in sizes:  # still open: the alias is inside its own anchor
                raise YamlTooLarge(f"alias *{event.anchor} is inside its own anchor (a recursive structure)")
            aliased = True
            close(sizes[event.anchor], None)
        elif isinstance(event, yaml.ScalarEvent):
            close(1, event.anchor)
        elif isinstance(event, yaml.CollectionStartEvent):
            if len(stack) >= depth:
                raise YamlTooLarge(f"it nests more than {depth} levels deep")
            stack.append([1, event.anchor])
        elif isinstance(event, yaml.CollectionEndEvent):
            size, anchor = stack.pop()
            close(size, anchor)
    return total


# libyaml's parser where PyYAML has it: the events (no resolvers involved) at C speed
_EVENT_LOADER = getattr(yaml, "CSafeLoader", YamlLoader)
_QUOTED_OR_COMMENT = re.compile(r'"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|(?:^|\s)#[^\n]*')


def _check_flow_depth(text: str, depth: int) -> None:
    """Deep ``[[[...`` / ``{{{...`` refused before PyYAML's scanner, which is quadratic in flow
    nesting (1500 levels: a second). Brackets inside quotes and comments do not count."""
    level = 0
    for match in re.finditer(r"[\[\]{}]", _QUOTED_OR_COMMENT.sub(" ", text)):
        level = level + 1 if match.group() in "[{" else max(0, level - 1)
        if level > depth:
            raise YamlTooLarge(f"it nests more than {depth} levels deep")


def load_yaml_text(text: str) -> Any:
    """Parse YAML as data, refusing (YamlTooLarge) what ``check_yaml_size`` refuses, before building it."""
    check_yaml_size(text)
    return yaml.load(text, Loader=YamlLoader)  # noqa: S506 - a SafeLoader subclass


def read_yaml(path: Path, referrer: str = "") -> dict[str, Any]:
    """YAML is data: safe_load only, and the top level must be a mapping."""
    where = f"{referrer}: " if referrer else ""
    if not path.is_file():
        raise UserError(f"{where}file '{path}' not found")
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise UserError(f"{path}: {size} bytes; n2n reads YAML files of at most {MAX_YAML_BYTES} bytes "
                        f"(1 MB; an experiment or sweep file is a few KB)")
    try:
        with open(path, encoding="utf-8") as fh:
            data = load_yaml_text(fh.read(MAX_YAML_BYTES + 1))
    except YamlTooLarge as exc:
        raise UserError(f"{path}: refused: {exc}") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a YAML text file (it is not UTF-8 text)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise UserError(f"{path}: invalid YAML{at}: {getattr(exc, 'problem', exc)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"{path}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def deep_merge(base: Any, top: Any, _depth: int = 0) -> Any:
    """Mappings merge key by key; anything else (lists, scalars, null) replaces.

    A plugin slot whose ``name`` changes is replaced whole, so the old plugin's parameters do
    not leak into the new one.
    """
    if not (isinstance(base, dict) and isinstance(top, dict)):
        return copy.deepcopy(top)
    if _depth > 0 and "name" in top and base.get("name") != top["name"]:  # (the top level's name is the experiment's)
        return copy.deepcopy(top)
    out = dict(base)
    for key, value in top.items():
        out[key] = deep_merge(base[key], value, _depth + 1) if key in base else copy.deepcopy(value)
    return out


def load_yaml_tree(path: Path, _stack: tuple[Path, ...] = (), referrer: str = "") -> dict[str, Any]:
    """A file with its ``extends`` chain merged in (paths relative to the file that names them)."""
    path = Path(path).resolve()
    if path in _stack:
        chain = " -> ".join(p.name for p in (*_stack, path))
        raise UserError(f"{_stack[-1]}: extends: cycle {chain}")
    data = read_yaml(path, referrer)
    extends = data.pop("extends", None)
    if extends is None:
        return data
    parents = [extends] if isinstance(extends, str) else extends
    if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
        raise UserError(f"{path}: extends: expected a file path or a list of paths")
    merged: dict[str, Any] = {}
    for parent in parents:
        merged = deep_merge(merged, load_yaml_tree(path.parent / parent, (*_stack, path), f"{path}: extends"))
    return deep_merge(merged, data)


def parse_overrides(overrides: Sequence[str]) -> list[tuple[list[str], Any]]:
    """``a.b=value`` pairs; values are YAML scalars/lists (``null``, ``3``, ``[1, 2]``)."""
    parsed = []
    for item in overrides:
        if "=" not in item:
            raise UserError(f"override '{item}': expected key.path=value (e.g. model.fusion.name=grouped)")
        key, raw = item.split("=", 1)
        if not key or any(not part for part in key.split(".")):
            raise UserError(f"override '{item}': bad key path '{key}'")
        try:
            value = load_yaml_text(raw) if raw != "" else ""
        except yaml.YAMLError:
            raise UserError(f"override '{item}': cannot parse value '{raw}'") from None
        except YamlTooLarge as exc:
            raise UserError(f"override '{key}=...': refused: {exc}") from None
        parsed.append((key.split("."), value))
    return parsed


def dotlist_value(v: Any) -> str:
    """A value written as an override's right-hand side, read back equal by ``parse_overrides``."""
    return "null" if v is None else yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()


def apply_overrides(cfg: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    # A slot's `name` goes first: changing it resets the slot, which must not drop params set beside it.
    parsed = sorted(parse_overrides(overrides), key=lambda kv: kv[0][-1] != "name")
    for keys, value in parsed:
        patch: Any = value
        for key in reversed(keys):
            patch = {key: patch}
        cfg = deep_merge(cfg, patch)
    return cfg


def resolve_interpolations(cfg: dict[str, Any], source: str) -> dict[str, Any]:
    """``${a.b}`` references between keys (OmegaConf); no resolvers that run code are registered."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        return OmegaConf.to_container(OmegaConf.create(cfg), resolve=True)  # type: ignore[return-value]
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", "") or "?"
        raise UserError(f"{source}: {key}: {str(exc).splitlines()[0]}") from None


@dataclass
class Experiment:
    """A fully resolved, validated experiment, with the policy it was resolved for (the one
    lookup of ``policy.name``, n2n.policies.loading): the runner hands both down."""

    cfg: dict[str, Any]
    source: Path | None = None
    overrides: list[str] = field(default_factory=list)
    policy: Any = field(default=None, repr=False, compare=False)  # an n2n.policies.Policy

    @property
    def hash(self) -> str:
        return config_hash(self.cfg)

    @property
    def name(self) -> str:
        return self.cfg["name"]

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.cfg, sort_keys=False, default_flow_style=None)


@dataclass
class Draft:
    """An experiment as its user wrote it (the file, its ``extends`` chain, the overrides), before
    its policy's defaults and validation: what a caller reads ``policy.name`` from to look the
    policy up (n2n/policies/loading.py) and hand it to ``resolve_experiment``."""

    user: dict[str, Any]
    source: str
    path: Path | None = None
    overrides: list[str] = field(default_factory=list)

    def policy_name(self) -> Any:
        """``policy.name`` as the draft or n2n's defaults give it (None when neither does)."""
        cfg = deep_merge(read_yaml(DEFAULTS), {k: self.user[k] for k in ("policy",) if k in self.user})
        return (cfg.get("policy") or {}).get("name")


def read_experiment(path: str | Path | None, overrides: Sequence[str] = (),
                    base: dict[str, Any] | None = None) -> Draft:
    """An experiment file (or only ``base`` + overrides when ``path`` is None) read and merged:
    ``base``, the file with its ``extends`` chain, the overrides, lowest first."""
    user: dict[str, Any] = copy.deepcopy(base) if base is not None else {}
    source = "(defaults)"
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise UserError(f"experiment file '{path}' not found")
        own = read_yaml(path)
        if not own:  # an empty file would silently run every default
            raise UserError(f"{path}: empty experiment (the file holds no keys); start from "
                            f"experiments/quickstart.yaml or give an `extends:` line")
        user = deep_merge(user, load_yaml_tree(path))
        source = str(path)
        if "name" not in own:  # not inherited: a child file is its own experiment
            user["name"] = path.stem
    user = apply_overrides(user, overrides)
    return Draft(user, source, Path(path).resolve() if path is not None else None, list(overrides))


def resolve_experiment(draft: Draft, policy: Any) -> Experiment:
    """``draft`` over n2n's defaults and ``policy``'s, validated against ``policy``'s schema.
    The policy is handed in (n2n.policies.Policy is one): this layer never looks one up."""
    from n2n.config.schema import validate

    refuse_moved(draft.user, draft.source, getattr(policy, "moved", {}))
    user = dict(draft.user)
    cfg = policy_defaults(read_yaml(DEFAULTS), policy)
    cfg = deep_merge(cfg, size_layer(user.pop(SIZE_KEY, None), policy, draft.source))
    cfg = resolve_interpolations(deep_merge(cfg, user), draft.source)
    from n2n.config.stages import check_dagger_stages

    out = validate(cfg, draft.source, policy)
    check_dagger_stages(out, draft.source, policy.stages)
    return Experiment(out, draft.path, list(draft.overrides), policy)


def size_layer(size: Any, policy: Any, source: str) -> dict[str, Any]:
    """What ``size: NAME`` overlays on the defaults: sizes.yaml's layer for every policy, then the
    policy's own sections for that size (``policy.sizes[NAME]``, e.g. ``Policy.tiny``); None:
    nothing (the policy's defaults, its published size)."""
    if size is None:
        return {}
    common = read_yaml(SIZES)
    own = getattr(policy, "sizes", {})
    valid = sorted(set(common) | set(own))
    if not isinstance(size, str) or size not in valid:
        raise UserError(f"{source}: size: unknown size {size!r}; valid: {', '.join(valid)} "
                        f"(or null: the policy's defaults)")
    return deep_merge(common.get(size) or {}, dict(own.get(size) or {}))


def policy_defaults(common: dict[str, Any], policy: Any) -> dict[str, Any]:
    """n2n's defaults with ``policy``'s: its stages (and the runner's eval) and its sections."""
    from n2n.config.schema import EVAL_STAGE

    return deep_merge(common, {"stages": [*(s.name for s in policy.stages if not getattr(s, "optional", False)), EVAL_STAGE], **policy.defaults()})
