"""The package's import rule (docs/architecture.md): imports run one way, so there is no cycle to dodge.

An AST pass reads every `import` in every foresight_pl module (at module level and inside functions alike;
`if TYPE_CHECKING:` blocks excluded, as they never run) and builds the graph of foresight_pl modules. That
graph must be acyclic: then no function-level import can be there to dodge a cycle, as hoisting any of them
would create none. Between packages, imports must run down the layer table below. A subprocess then imports
every module in sorted and in reversed order, so a module that only works when something else was imported
first fails too.
"""

from __future__ import annotations

import ast
import functools
import itertools
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import foresight_pl

PACKAGE = Path(foresight_pl.__file__).resolve().parent

#: Layer of each top-level part of foresight_pl: a module may import its own layer's or a lower one's.
#: Side by side (same rank, never importing each other): evaluation and testing; the bottom row.
LAYERS = {
    "errors": 0,
    "io": 1,
    "registry": 1,
    "data": 2,
    "backbones": 3,
    "conformal": 3,
    "trainer": 3,
    "predictor": 4,
    "features": 5,
    "detectors": 6,
    "baselines": 7,
    "testing": 8,
    "evaluation": 8,
    "monitor": 9,
    "serve": 10,
    "demo": 11,
    "cli": 11,
    "__main__": 12,
}
#: Upward imports the rule allows, each with its reason.
ALLOWED_UPWARD = {
    # The one ROC computation: SAFE-style baselines select their epoch by the validation ROC-AUC exactly as
    # the report computes it (evaluation/metrics.py is numpy maths that imports nothing above conformal/).
    ("foresight_pl.baselines.base", "foresight_pl.evaluation.metrics"),
    # Surprise's `auto` direction is chosen on train + val by that same ROC-AUC.
    ("foresight_pl.baselines.surprise", "foresight_pl.evaluation.metrics"),
}


def module_files() -> dict[str, Path]:
    """Every foresight_pl module: dotted name -> file."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imported_names(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> list[str]:
    """The dotted names one import statement loads (the base module, and `from X import name` as X.name)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        anchor = module.split(".") if is_package else module.split(".")[:-1]
        anchor = anchor[: len(anchor) - node.level + 1]
        base = ".".join(anchor + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


@functools.cache
def import_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], int]]:
    """Edges module -> foresight_pl modules it imports anywhere, and the line of each edge's first import (cached:
    read-only for the tests)."""
    modules = module_files()
    edges: dict[str, set[str]] = defaultdict(set)
    lines: dict[tuple[str, str], int] = {}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        todo = [ast.parse(path.read_text(), str(path))]
        while todo:
            node = todo.pop()
            for child in ast.iter_child_nodes(node):
                if _is_type_checking(child):
                    continue
                todo.append(child)
                if not isinstance(child, (ast.Import, ast.ImportFrom)):
                    continue
                for name in _imported_names(child, module, is_package):
                    parts = name.split(".")
                    for i in range(1, len(parts) + 1):
                        target = ".".join(parts[:i])
                        # Importing a.b.c runs a/__init__ and a/b/__init__ first, except the packages the
                        # importing module itself sits in: they are already being imported.
                        inside = module.startswith(target + ".") and i < len(parts)
                        if target in modules and target != module and not inside:
                            edges[module].add(target)
                            lines.setdefault((module, target), child.lineno)
    return {m: edges.get(m, set()) for m in modules}, lines


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as [a, b, ..., a], or None when it is acyclic (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(graph):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def test_cycle_finder_finds_a_cycle_and_accepts_a_dag() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_the_graph_sees_function_level_and_relative_imports(tmp_path) -> None:
    graph, _ = import_graph()
    # evaluation/cli.py imports the protocol inside its entry function (keeps `--help` fast): still an edge
    assert "foresight_pl.evaluation.protocol" in graph["foresight_pl.evaluation.cli"]
    assert "foresight_pl.errors" in graph["foresight_pl.evaluation.config"]
    tree = ast.parse("from .functional import Band\nfrom . import alphas\n")
    names = [n for node in tree.body for n in _imported_names(node, "foresight_pl.conformal", True)]
    assert names == [
        "foresight_pl.conformal.functional",
        "foresight_pl.conformal.functional.Band",
        "foresight_pl.conformal",
        "foresight_pl.conformal.alphas",
    ]


def test_no_import_cycle_anywhere_in_the_package() -> None:
    graph, lines = import_graph()
    assert len(graph) > 100  # every module was read
    cycle = find_cycle(graph)
    if cycle:
        steps = [f"{a} (line {lines[(a, b)]}) -> {b}" for a, b in itertools.pairwise(cycle)]
        raise AssertionError("import cycle: " + "; ".join(steps))


def _allowed_upward(module: str, target: str) -> bool:
    """Whether ALLOWED_UPWARD lists module -> target, or a module inside the package `target` (its __init__ runs)."""
    return any(m == module and (t == target or t.startswith(target + ".")) for m, t in ALLOWED_UPWARD)


def test_packages_import_only_their_own_layer_or_lower() -> None:
    graph, lines = import_graph()
    top = {m: m.split(".")[1] if "." in m else "" for m in graph}
    unknown = sorted({t for t in top.values() if t and t not in LAYERS})
    assert not unknown, f"add {unknown} to LAYERS here and to the import rule of docs/architecture.md"
    upward = [
        f"{a} (line {lines[(a, b)]}) -> {b}"
        for a, targets in sorted(graph.items())
        for b in sorted(targets)
        if top[a] and top[b] and LAYERS[top[b]] > LAYERS[top[a]] and not _allowed_upward(a, b)
    ]
    sideways = [
        f"{a} -> {b}"
        for a, targets in sorted(graph.items())
        for b in sorted(targets)
        if top[a] != top[b] and top[a] and top[b] and LAYERS[top[a]] == LAYERS[top[b]]
    ]
    assert not upward, "imports up the layers: " + "; ".join(upward)
    assert not sideways, "imports between side-by-side packages: " + "; ".join(sideways)
    for a, b in ALLOWED_UPWARD:  # an exception that no longer happens must go
        assert b in graph[a], f"ALLOWED_UPWARD lists {a} -> {b}, which the code no longer imports"


IMPORT_ALL = """
import importlib, json, sys
failed = {}
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
    except ImportError as err:  # a module of an optional extra that is not installed here: not a cycle
        if "foresight_pl" in str(err) or "partially initialized" in str(err):
            failed[name] = repr(err)
print(json.dumps(failed))
"""


def test_every_module_imports_in_sorted_and_reversed_order() -> None:
    names = sorted(set(module_files()) - {"foresight_pl.__main__"})  # importing __main__ runs the CLI
    orders = {"sorted": names, "reversed": names[::-1]}
    # Both orders at once (two interpreters, ~8 s of CPU each, most of it torch and Lightning).
    procs = {
        k: subprocess.Popen(
            [sys.executable, "-c", IMPORT_ALL, json.dumps(v)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for k, v in orders.items()
    }
    for order, proc in procs.items():
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"importing every module in {order} order failed: {err[-2000:]}"
        failed = json.loads(out.strip().splitlines()[-1])
        assert not failed, f"imports in {order} order: {failed}"
