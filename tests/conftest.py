"""Shared test helpers and fixtures."""
from pathlib import Path

import numpy as np
import pytest

from gridrl.grid import load_grid
from gridrl.scenarios.problem import ControlProblem


def write_case(path: Path, base_mva: float, bus: np.ndarray, gen: np.ndarray, branch: np.ndarray) -> Path:
    """Write a minimal MATPOWER version-2 case file (full float precision)."""
    out = ["function mpc = case_test", "mpc.version = '2';", f"mpc.baseMVA = {base_mva!r};"]
    for name, m in (("bus", bus), ("gen", gen), ("branch", branch)):
        out.append(f"mpc.{name} = [")
        out.extend("\t" + "\t".join(repr(float(x)) for x in row) + ";" for row in m)
        out.append("];")
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.fixture(scope="module")
def grid():
    return load_grid("ieee39")


@pytest.fixture(scope="module")
def problem(grid):
    return ControlProblem(grid)
