"""Dependencies are honest: every declared one is imported by the package, every third-party import declared."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
# distribution name -> the modules it installs, where they differ from its name
MODULE_OF = {"pyyaml": {"yaml"}, "pillow": {"PIL"}, "pybullet": {"pybullet", "pybullet_data", "pybullet_utils"}}


def _modules(deps: list[str]) -> set[str]:
    names = {re.match(r"[A-Za-z0-9_.-]+", d).group(0).lower() for d in deps}
    return set().union(*(MODULE_OF.get(n, {n.replace("-", "_")}) for n in names))


def _declared() -> set[str]:
    return _modules(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"])


def _extras() -> set[str]:
    """Modules of the optional extras the package itself uses (not `dev`, the test tools)."""
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    return _modules([d for name, deps in extras.items() if name != "dev" for d in deps])


def _top_level_imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.parse(path.read_text(), filename=str(path)).body:
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


def _imported() -> set[str]:
    found: set[str] = set()
    for path in (ROOT / "foresight_pl").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m != "foresight_pl"}


def test_every_declared_dependency_is_imported_and_every_import_declared():
    declared, imported = _declared() | _extras(), _imported()
    assert declared - imported == set(), f"declared but never imported: {sorted(declared - imported)}"
    assert imported - declared == set(), f"imported but not declared: {sorted(imported - declared)}"


def test_optional_extras_are_imported_lazily():
    # A core install must import every module: packages of the extras (lerobot, hdf5, remote) may only be
    # imported inside functions, where a missing one raises an error naming the extra.
    extras = _extras() - _declared()
    assert extras, "pyproject.toml declares no optional extras"
    for path in (ROOT / "foresight_pl").rglob("*.py"):
        eager = _top_level_imports(path) & extras
        assert not eager, f"{path.relative_to(ROOT)} imports {sorted(eager)} at module level"
