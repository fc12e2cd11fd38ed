"""The package's layers import only the layers above them (README, "Layers")."""

import ast
import re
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


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_circle_between_modules():
    """Module-level imports between gridrl's modules form no cycle (imports inside functions aside)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.parse(path.read_text()).body:  # top level only: a deferred import cannot close a cycle
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in modules and t != name and not name.startswith(t + ".")}
        graph[name] = deps
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycle = trail[trail.index(dep) :] + [dep] if dep in trail else [node, dep]
                pytest.fail(f"import circle: {' -> '.join(cycle)}")
            if dep not in state:
                visit(dep, trail + [dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_layer_docstrings_match_the_readme_table():
    readme = (PACKAGE.parent / "README.md").read_text()
    table = dict(re.findall(r"^\| `gridrl/(\w+)(?:\.py)?` \| (\d+) ", readme, flags=re.M))
    assert set(table) == set(LAYERS), f"README's layer table lists {sorted(table)}"
    numbers = [int(table[layer]) for layer in LAYERS]
    assert numbers == sorted(numbers), f"README's layer numbers out of the import order: {numbers}"
    for layer, number in table.items():
        if layer in MODULES:
            continue
        doc = ast.get_docstring(ast.parse((PACKAGE / layer / "__init__.py").read_text())) or ""
        assert doc.startswith(f"Layer {number}"), f"gridrl/{layer}/__init__.py: docstring says {doc[:12]!r}"
