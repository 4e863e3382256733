"""Imports flow one way: services -> sim_plant -> (lbcs_control, interfaces); the last two use
none of our other packages. Checked on the source, so a stray import fails here first."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"lbcs_control", "sim_plant", "interfaces", "services"}
ALLOWED = {
    "lbcs_control": set(),
    "interfaces": set(),
    "sim_plant": {"lbcs_control", "interfaces"},
    "services": {"lbcs_control", "interfaces", "sim_plant"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & OURS


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_flow_one_way(package):
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        extra = imported_packages(path) - ALLOWED[package] - {package}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"{package} may not import {bad}"
