"""The layering the architecture describes, checked on the source: the game knows nothing of
learning, the planner knows the game and not the training transport, and the shared ZeroMQ
plumbing (`transport`) sits below both services."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "env": {"parameter_server", "workers", "planner_service", "transport"},
    "planner_service": {"parameter_server", "workers"},
    "transport": {"parameter_server", "workers", "planner_service", "env"},
}


def imported_packages(path: Path) -> set[str]:
    """Top-level packages a module imports anywhere (lazy imports inside functions too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_above_it(package):
    offenders = {str(p.relative_to(ROOT)): sorted(imported_packages(p) & FORBIDDEN[package])
                 for p in (ROOT / package).rglob("*.py")}
    assert {k: v for k, v in offenders.items() if v} == {}
