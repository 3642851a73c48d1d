"""Imports run only downward: testbed/ is a stack of layers (testbed/__init__.py, README "Layout").

Every module under testbed/, vehicles/ and channel/ is parsed (ast, every import statement,
including those inside functions); each import of a testbed module must go to the same or a lower
layer, the pure core (vehicles/, channel/) imports nothing of testbed/, no two testbed modules
import each other (directly or round a longer circle), no process module imports another one, and
no module imports another module's private (underscore) names.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FIRST_PARTY = ("testbed", "vehicles", "channel")
# lowest first; the index + 1 is the layer number of testbed/__init__.py's docstring
LAYERS = ("config", "common", "bus", "engines", "record", "procs", "studies", "deploy")
BASE = {"testbed", "testbed.progress"}  # import nothing of testbed/; any layer may use them
TOP = {"testbed.api", "testbed.cli", "testbed.__main__", "testbed._entry"}
# the one upward import allowed: ``testbed.run`` and the API's other names are re-exported by
# testbed/__init__.py's ``__getattr__`` on first use, so ``import testbed`` itself imports nothing
LAZY = {("testbed", "testbed.api")}
PROCESSES = {f"testbed.procs.{p}" for p in ("vehicle", "channel", "coordinator", "recorder", "router")}


def read_tree() -> dict[str, str]:
    """Dotted module name -> source, for every .py file of the three packages."""
    out = {}
    for top in FIRST_PARTY:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path.read_text(encoding="utf-8")
    return out


def layer(module: str) -> int:
    if module in BASE:
        return 0
    if module in TOP:
        return len(LAYERS) + 1
    parts = module.split(".")
    if len(parts) < 2 or parts[1] not in LAYERS:
        raise ValueError(f"{module}: in no layer (a new module of testbed/ goes in one of {LAYERS})")
    return LAYERS.index(parts[1]) + 1


def imports(module: str, source: str, known: set[str]):
    """(line, imported first-party module, names taken from it) for every import in ``source``."""
    is_package = any(m.startswith(module + ".") for m in known)
    package = module if is_package else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in FIRST_PARTY:
                    yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] not in FIRST_PARTY:
                continue
            plain = []
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in known:  # ``from testbed.bus import keys``: the module testbed.bus.keys
                    yield node.lineno, sub, []
                else:
                    plain.append(alias.name)
            if plain:
                yield node.lineno, base, plain


def violations(tree: dict[str, str]) -> list[str]:
    known = set(tree)
    problems = []
    graph: dict[str, set[str]] = {m: set() for m in known}
    for module, source in sorted(tree.items()):
        for line, target, names in imports(module, source, known):
            where = f"{module}:{line}"
            private = [n for n in names if n.startswith("_")]
            if private:
                problems.append(f"{where} imports private {', '.join(private)} from {target}")
            if not target.startswith("testbed"):
                continue
            if not module.startswith("testbed"):
                problems.append(f"{where}: the pure core imports {target}")
                continue
            if target != module:
                graph[module].add(target)
            if layer(target) > layer(module) and (module, target) not in LAZY:
                problems.append(f"{where}: imports upward: {target} (layer {layer(target)}) "
                                f"from layer {layer(module)}")
            if module in PROCESSES and target in PROCESSES and target != module:
                problems.append(f"{where}: a process imports another process: {target}")
    problems += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp) + [sorted(comp)[0]])

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_imports_run_only_downward():
    assert violations(read_tree()) == []


def test_every_layer_is_a_package_that_says_what_it_may_import():
    for name in LAYERS:
        init = ROOT / "testbed" / name / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
        assert doc and f"Layer {LAYERS.index(name) + 1}" in doc and "import" in doc, name
    every = read_tree()
    for module in every:  # every module of testbed/ is in a layer
        if module.startswith("testbed"):
            layer(module)


@pytest.mark.parametrize("module, line, expected", [
    # an upward import inside a function: the scenario (layer 1) would need the batch engine (4)
    ("testbed.config.scenario", "def f():\n    from testbed.engines.batch import run_batch\n",
     "testbed.config.scenario:{n}: imports upward: testbed.engines.batch (layer 4) from layer 1"),
    # the recording importing from the processes (what testbed/record/viewer.py once did)
    ("testbed.record.viewer", "from testbed.procs import Inbox\n",
     "testbed.record.viewer:{n}: imports upward: testbed.procs (layer 6) from layer 5"),
    ("testbed.engines.lockstep", "import testbed.procs.coordinator\n",
     "testbed.engines.lockstep:{n}: imports upward: testbed.procs.coordinator (layer 6) from layer 4"),
    ("vehicles.idm", "from testbed.config import scenario\n",
     "vehicles.idm:{n}: the pure core imports testbed.config.scenario"),
    ("testbed.procs.coordinator", "from testbed.procs.channel import STATS_EVERY_S\n",
     "testbed.procs.coordinator:{n}: a process imports another process: testbed.procs.channel"),
    ("testbed.engines.batch", "from channel.link import _summary\n",
     "testbed.engines.batch:{n} imports private _summary from channel.link"),
    ("testbed.common.metrics", "from .result import _x\n",
     "testbed.common.metrics:{n} imports private _x from testbed.common.result"),
])
def test_a_wrong_import_is_found(module, line, expected):
    tree = read_tree()
    assert tree[module].endswith("\n")
    n = tree[module].count("\n") + 1 + [i for i, text in enumerate(line.split("\n")) if "import" in text][0]
    tree[module] += line
    problems = violations(tree)
    assert expected.format(n=n) in problems
    assert all(module in p for p in problems)  # nothing else (an upward import may close a circle too)


def test_a_circle_is_found():
    """The sweep and its report once imported each other (testbed/studies/sweep_spec.py broke it)."""
    tree = read_tree()
    tree["testbed.studies.sweep_report"] += "def f():\n    from testbed.studies.sweep import run_sweep\n"
    assert violations(tree) == ["import cycle: testbed.studies.sweep -> testbed.studies.sweep_report "
                                "-> testbed.studies.sweep"]
