"""The package layout is a stack: imports point down it, never up, and no module imports itself
back through another (docs/architecture.md). Read from the source, so a lazy import counts too."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "n2n"
# lowest first; a module may import from its own layer or any below it
LAYERS = [
    ("n2n.errors", "n2n.io", "n2n.progress", "n2n.parallel", "n2n.hashing", "n2n.device", "n2n.distributed",
     "n2n.registry", "n2n.contracts", "n2n.artifacts", "n2n.wandb_mode", "n2n.cards", "n2n.compat"),
    ("n2n.config",),
    ("n2n.ingest", "n2n.models"),        # the GNM format; `n2n data check` counts tokens with models.text
    ("n2n.sim",),                        # writes its episodes in the GNM format
    ("n2n.data", "n2n.narration"),       # the dataset core (generates the embedded data); narrators
    ("n2n.training",),
    ("n2n.policies",),
    ("n2n.analysis",),                   # evaluation, metrics, reports: what the runner's eval stage calls
    ("n2n.runner", "n2n.deploy"),
    ("n2n.cli", "n2n.__main__"),
]


def modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        name = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        out[name] = path
    return out


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("n2n"):
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("n2n")]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def layer_of(module: str) -> int:
    for i, group in enumerate(LAYERS):
        if any(module == g or module.startswith(g + ".") for g in group):
            return i
    return -1  # the package root: n2n/__init__.py


def test_imports_point_down_the_stack():
    known = modules()
    upward = []
    for module, path in known.items():
        for target in imports(path, known):
            if layer_of(target) > layer_of(module) and not target.startswith(module + "."):
                upward.append(f"{module} -> {target}")
    assert not upward, "imports pointing up the stack:\n" + "\n".join(sorted(upward))


# Plugin kinds whose plugins live in a layer: a module below it that looks one up through the
# registry calls up the stack with no import the test above sees (the config layer once built the
# policy this way to get its schema).
KIND_LAYERS = {"policy": "n2n.policies"}
LOOKUPS = ("get", "build", "create", "entry", "defaults", "signature_params")


def hidden_lookups(path: Path) -> set[str]:
    """The kinds ``path`` looks a plugin up of, as ``registry.<lookup>("<kind>", ...)``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in LOOKUPS
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "registry"
                and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value in KIND_LAYERS):
            found.add(node.args[0].value)
    return found


def upward_lookups(known: dict[str, Path]) -> list[str]:
    return sorted(f"{module} -> registry '{kind}' ({KIND_LAYERS[kind]})" for module, path in known.items()
                  for kind in hidden_lookups(path) if layer_of(module) < layer_of(KIND_LAYERS[kind]))


def test_no_registry_lookups_up_the_stack():
    found = upward_lookups(modules())
    assert not found, "registry lookups of plugins from a layer above:\n" + "\n".join(found)


def test_the_lookup_check_sees_a_config_module_building_a_policy(tmp_path):
    files = {"n2n/config/x.py": "from n2n import registry\nregistry.get('policy', name)()\n",
             "n2n/config/y.py": "from n2n import registry\nregistry.names('policy')\n",  # names only: no plugin
             "n2n/runner/z.py": "from n2n import registry\nregistry.get('policy', name)\n"}
    known = {}
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
        known[".".join(Path(rel).with_suffix("").parts)] = tmp_path / rel
    assert upward_lookups(known) == ["n2n.config.x -> registry 'policy' (n2n.policies)"]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` (node -> the nodes it imports) as a path that ends where it starts."""
    seen: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> list[str] | None:
        seen[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if seen.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt] if nxt in path else [node, nxt]
            if nxt not in seen and (cycle := visit(nxt, path + [nxt])):
                return cycle
        seen[node] = 2
        return None

    for node in sorted(graph):
        if node not in seen and (cycle := visit(node, [node])):
            return cycle
    return None


def package_of(module: str) -> str:
    """The top-level package (or base module) a module belongs to: ``n2n.runner.stages`` -> ``n2n.runner``."""
    return ".".join(module.split(".")[:2])


def package_graph(known: dict[str, Path]) -> dict[str, set[str]]:
    """Which top-level package imports which, from every module's imports; the package root
    (n2n/__init__.py) is left out, being no room of its own."""
    graph: dict[str, set[str]] = {}
    for module, path in known.items():
        source = package_of(module)
        if source == "n2n":
            continue
        targets = {package_of(t) for t in imports(path, known)} - {source, "n2n"}
        graph.setdefault(source, set()).update(targets)
    return graph


def test_no_import_cycles():
    known = modules()
    graph = {m: {t for t in imports(p, known) if t != m and not m.startswith(t + ".")} for m, p in known.items()}
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_import_cycles_between_packages():
    """Module by module there may be no cycle while two packages still import each other (one
    module of each, different ones): then neither is below the other, and this fails."""
    cycle = find_cycle(package_graph(modules()))
    assert cycle is None, "packages importing each other: " + " -> ".join(cycle or [])


def test_package_cycle_check_sees_two_modules_of_each_package(tmp_path):
    # runner.a -> analysis.b and analysis.c -> runner.d: no module cycle, a package cycle
    files = {"n2n/runner/a.py": "from n2n.analysis import b\n", "n2n/analysis/b.py": "",
             "n2n/analysis/c.py": "import n2n.runner.d\n", "n2n/runner/d.py": "", "n2n/io.py": ""}
    known = {}
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        known[".".join(Path(rel).with_suffix("").parts)] = path
    module_graph = {m: imports(p, known) for m, p in known.items()}
    assert find_cycle(module_graph) is None
    assert find_cycle(package_graph(known)) == ["n2n.analysis", "n2n.runner", "n2n.analysis"]
