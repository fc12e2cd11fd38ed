"""The package's layers import only the layers above them (README, "Layers")."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gridrl"
LAYERS = ["errors", "grid", "powerflow", "scenarios", "envs", "objectives", "training", "deploy", "report", "verify"]
MODULES = {"errors"}  # layer 0 is one module (gridrl/errors.py), the rest are folders


def _imported_layers(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else ([node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        )
        for name in names:
            parts = name.split(".")
            if parts[0] == "gridrl" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("layer", LAYERS)
def test_layer_imports_only_layers_above(layer):
    allowed = set(LAYERS[: LAYERS.index(layer) + 1])
    paths = [PACKAGE / f"{layer}.py"] if layer in MODULES else sorted((PACKAGE / layer).rglob("*.py"))
    for path in paths:
        bad = _imported_layers(path) - allowed
        assert not bad, f"{path.relative_to(PACKAGE.parent)} imports layer(s) {sorted(bad)} from below {layer!r}"
