"""The code's structure: no private names across modules, the planner a subpackage, one observation layout."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for d in ("mk3s_gym", "agents", "benchmarks", "tests") for p in (ROOT / d).rglob("*.py"))


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_uses(path: Path) -> list[str]:
    """``from m import _x``, ``import _m`` and ``module._x`` on an imported module, in one file."""
    tree = ast.parse(path.read_text(), str(path))
    found, modules = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            parts = (node.module or "").split(".")
            if any(_private(p) for p in parts):
                found.append(f"{path.name}:{node.lineno}: from {node.module} import ...")
            for a in node.names:
                if _private(a.name):
                    found.append(f"{path.name}:{node.lineno}: from {node.module} import {a.name}")
                modules.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if any(_private(p) for p in a.name.split(".")):
                    found.append(f"{path.name}:{node.lineno}: import {a.name}")
                modules.add((a.asname or a.name).split(".")[0])
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                and _private(node.attr)):  # fmt: skip
            found.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
    return found


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_uses_another_modules_private_names(path):
    assert private_uses(path) == []


def test_the_scan_finds_private_uses(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from a.b import _c\nimport d._e\nimport f\nf._g()\nfrom ._h import i\n")
    assert len(private_uses(f)) == 4


def test_planner_is_a_subpackage_of_one_concept_per_module():
    pkg = ROOT / "mk3s_gym" / "planner"
    assert (pkg / "__init__.py").is_file()
    assert not (ROOT / "mk3s_gym" / "planner.py").exists()
    for name in ("geometry", "lines", "trajectory", "kernels", "planning", "input"):
        assert (pkg / f"{name}.py").is_file(), name


def test_the_observation_layout_is_defined_once():
    defs = [p for p in SOURCES if re.search(r"^CORNER_FEATURES\s*=", p.read_text(), re.M)]
    assert [p.relative_to(ROOT).as_posix() for p in defs] == ["mk3s_gym/core/layout.py"]
    # No bare offsets of the layout (14 features per corner, 13 per task) in the code.
    bare = re.compile(r"\b1[45] \* \w+ \+ 13\b|\[:, 7:10\]|\[:, 10:13\]")
    for p in SOURCES:
        if p.parts[-2] in ("mk3s_gym", "agents", "core") and p.name != "test_structure.py":
            assert not bare.search(p.read_text()), p
