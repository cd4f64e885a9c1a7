"""Layers point one way: robot < servo < sessions < app. A lower layer never imports a higher
one (type-only imports under TYPE_CHECKING included), and the driver interface knows no
backend: robot/driver.py does not import the plant at run time."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("robot", "servo", "sessions", "app")


def _imports(path: Path, runtime_only: bool = False) -> set[str]:
    tree = ast.parse(path.read_text())
    skip: set[int] = set()
    if runtime_only:
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                skip |= {id(n) for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("layer", LAYERS[:-1])
def test_a_lower_layer_imports_no_higher_one(layer: str) -> None:
    higher = LAYERS[LAYERS.index(layer) + 1 :]
    bad = [
        f"{path.relative_to(ROOT)}: {module}"
        for path in sorted((ROOT / layer).rglob("*.py"))
        for module in _imports(path)
        if module.split(".")[0] in higher
    ]
    assert not bad, bad


def test_the_driver_interface_knows_no_backend() -> None:
    modules = _imports(ROOT / "robot" / "driver.py", runtime_only=True)
    assert not [m for m in modules if m.startswith(("robot.plant", "robot.bridge"))], modules
