"""The import graph: envs and wrappers never import agents, and no module imports another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sltd_envs", "sltd_wrappers", "agents")
#: Private helpers still shared across modules (none: keep it that way).
PENDING: dict[str, set[str]] = {}


def _modules() -> list[tuple[str, ast.Module]]:
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            found.append((name, ast.parse(path.read_text(), filename=str(path))))
    return found


def _imports(tree: ast.Module) -> list[str]:
    """The dotted path of every import, anywhere in the file (lazy ones included)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out += [f"{node.module}.{alias.name}" for alias in node.names]
    return out


def _private_owner(path: str) -> str | None:
    """The module or package that owns the first private part of ``path``, if any."""
    parts = path.split(".")
    for i, part in enumerate(parts):
        if part.startswith("_") and not (part.startswith("__") and part.endswith("__")):
            return ".".join(parts[:i])
    return None


MODULES = _modules()
ENVS_AND_WRAPPERS = [m for m in MODULES if not m[0].startswith("agents")]


@pytest.mark.parametrize(("name", "tree"), ENVS_AND_WRAPPERS, ids=[m[0] for m in ENVS_AND_WRAPPERS])
def test_envs_and_wrappers_do_not_import_agents(name, tree):
    bad = [path for path in _imports(tree) if path.split(".")[0] == "agents"]
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize(("name", "tree"), MODULES, ids=[m[0] for m in MODULES])
def test_no_private_name_imported_across_modules(name, tree):
    # A package's private submodules (agents.sltd._kernels) serve that package only.
    bad = {
        path
        for path in _imports(tree)
        if path.split(".")[0] in PACKAGES
        and (owner := _private_owner(path)) is not None
        and name != owner
        and not name.startswith(owner + ".")
    }
    assert bad <= PENDING.get(name, set()), f"{name} imports private names {sorted(bad)}"
