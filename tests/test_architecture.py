"""The shape of the code: layers, no import cycles, small modules, light imports.

The import graph is built from the source (every `import` and `from ... import`, at any
depth, type-checking blocks included) and from the modules the code loads by name, as
edges from the loader: `asmq.services.cli` loads its command table's modules, and
`asmq.training` the learner registry's factories.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The installed package `asmq` and the two repository folders that install below it.
PACKAGE_DIRS = {"asmq": ROOT / "asmq", "asmq.services": ROOT / "services",
                "asmq.schemas": ROOT / "schemas"}
MAX_LINES = 600


def project_modules() -> dict[str, Path]:
    """Every hand-written module of the package, by dotted name."""
    modules = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in folder.rglob("*.py"):
            if path.name.endswith("_pb2.py"):
                continue
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            name = ".".join([package, *parts])
            if name.startswith("asmq.") and name.split(".")[1] in ("services", "schemas") \
                    and package == "asmq":
                continue  # not a folder of asmq/
            modules[name] = path
    return modules


def _resolve(module: str, name: str, level: int, is_package: bool) -> str:
    if level == 0:
        return name
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The project modules that `module` imports, or loads by name."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    is_package = path.name == "__init__.py"
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node.module or "", node.level, is_package)
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        for target in targets:
            # `import a.b.c` depends on a.b.c; the packages above run first but only
            # their __init__, which the graph holds as its own node.
            if target in known:
                found.add(target)
    found.discard(module)
    return found


def loaded_by_name() -> dict[str, set[str]]:
    """The importlib edges: each loader and the modules its table names."""
    from asmq.learners import learners
    from asmq.services.cli import COMMANDS

    return {
        "asmq.services.cli": {c.target.partition(":")[0] for c in COMMANDS.values()},
        "asmq.training": {s.factory.partition(":")[0] for s in learners().values()},
    }


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    known = set(modules)
    graph = {name: imports_of(name, path, known) for name, path in modules.items()}
    for loader, targets in loaded_by_name().items():
        graph[loader] |= targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_the_graph_sees_imports_and_importlib_targets():
    graph = import_graph()
    assert "asmq.services.processes.trainer" in graph["asmq.services.cli"]  # by name
    assert "asmq.learners.tabular" in graph["asmq.training"]  # a registry factory
    assert "asmq.services.transport" in graph["asmq.services.processes.trainer"]


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    graph = import_graph()
    # The registry names its factories and the CLI table its command modules: loading by
    # name is the one way down, so they are edges in the graph but only downwards.
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


# The one door from the science to the services: `asmq.open(path)`, a recorded run as
# tables for a notebook, is the package's own function, and the reading is the services'
# (asmq.services.tools.notebook). So the package `asmq` may import that one module, only
# inside `open`, when it is called: `import asmq` loads nothing of the services (below).
DOOR = ("asmq", "open", "asmq.services.tools.notebook")


def is_science(name: str) -> bool:
    """The package itself and its modules, less the CLI's `python -m asmq`."""
    if name == "asmq":
        return True
    return name.startswith("asmq.") and name.split(".")[1] not in ("services", "schemas") \
        and name != "asmq.__main__"  # `python -m asmq` is the CLI


def test_the_science_imports_nothing_from_the_services():
    graph = import_graph()
    assert DOOR[2] in graph["asmq"]  # the graph sees the door (and the package: "asmq")
    for name, deps in graph.items():
        if is_science(name):
            bad = {d for d in deps if d.startswith(("asmq.services", "asmq.schemas"))}
            if name == DOOR[0]:
                bad.discard(DOOR[2])
            assert not bad, f"{name} imports {bad}"


def test_the_door_to_the_services_opens_only_when_called():
    """asmq/__init__.py imports from the services in one place, inside `open`, and
    `import asmq` loads none of them."""
    tree = ast.parse((ROOT / "asmq" / "__init__.py").read_text())
    found = []
    for top in tree.body:
        where = top.name if isinstance(top, ast.FunctionDef) else None
        for node in ast.walk(top):
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                found.append((where, node.module))
            elif isinstance(node, ast.Import):
                found += [(where, alias.name) for alias in node.names]
    services = [(where, m) for where, m in found
                if m.startswith(("asmq.services", "asmq.schemas"))]
    assert services == [DOOR[1:]]
    probe = ("import sys, asmq\nprint(*sorted(m for m in sys.modules if "
             "m.startswith(('asmq.services', 'asmq.schemas'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr


def test_no_learner_imports_another_learner_or_the_services():
    graph = import_graph()
    learners = {n for n in graph if n.startswith("asmq.learners.") and n != "asmq.learners.base"}
    for name in learners:
        bad = {d for d in graph[name] if d in learners or d.startswith("asmq.services")}
        assert not bad, f"{name} imports {bad}"


# The services' layers, lowest first: what every command shares (errors, flags, wording,
# transport, trust, the run file, locks), then recording, then the processes, then the tools;
# the CLI's command table loads them all by name. A layer imports only the ones below it.
LAYERS = {
    "asmq.services.recording": ("asmq.services.processes", "asmq.services.tools",
                                "asmq.services.cli"),
    "asmq.services.processes": ("asmq.services.tools", "asmq.services.cli"),
    "asmq.services.tools": ("asmq.services.cli",),
}


def _in(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def upward_imports(graph: dict[str, set[str]], layer: str) -> dict[str, set[str]]:
    """The modules of `layer` that import a layer above it, and what they import there."""
    out = {}
    for name, deps in graph.items():
        if _in(name, layer):
            bad = {d for d in deps if any(_in(d, above) for above in LAYERS[layer])}
            if bad:
                out[name] = bad
    return out


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_layer_imports_only_the_layers_below_it(layer):
    assert upward_imports(import_graph(), layer) == {}


def test_only_the_command_table_imports_the_cli():
    graph = import_graph()
    for name, deps in graph.items():
        if _in(name, "asmq.services.cli") or name == "asmq.__main__":
            continue
        bad = {d for d in deps if _in(d, "asmq.services.cli")}
        assert not bad, f"{name} imports {sorted(bad)}: only the command table may"


def test_the_layer_test_sees_a_wrong_import():
    graph = import_graph()
    graph["asmq.services.recording.verify"] |= {"asmq.services.processes.trainer"}
    assert upward_imports(graph, "asmq.services.recording") == {
        "asmq.services.recording.verify": {"asmq.services.processes.trainer"}}


@pytest.mark.parametrize("name", sorted(project_modules()))
def test_no_hand_written_module_over_the_limit(name):
    lines = len(project_modules()[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{name}: {lines} lines (limit {MAX_LINES})"


def test_pyproject_lists_every_package():
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    packages = {n for n, p in project_modules().items() if p.name == "__init__.py"}
    assert listed == packages


HEAVY = ("numba", "torch", "rerun", "matplotlib", "zenoh", "mcap")


@pytest.mark.parametrize("code", [
    "import asmq.config",
    "import asmq",
    "from asmq.services.cli import main; main(['--help'])",
])
def test_light_imports_load_no_heavy_library(code):
    probe = (f"import sys\ntry:\n    {code}\nexcept SystemExit:\n    pass\n"
             f"print('loaded:', *(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "loaded:", out.stdout
