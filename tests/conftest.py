"""Shared test helpers and fixtures."""

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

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


CONF = str(Path(__file__).resolve().parents[1] / "conf")


def train_cfg(tmp_path, *overrides):
    """The train recipe's config, shrunk to a run of seconds on ieee39 (cache under ``tmp_path``)."""
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose(
            "train",
            overrides=[
                "algo.hidden=[64,64]",
                "collector.total_frames=2048",
                "collector.init_random_frames=256",
                "collector.frames_per_batch=64",
                "optim.utd_ratio=0.5",
                "optim.batch_size=128",
                "eval.every_frames=1024",
                "eval.n_snapshots=100",
                "dataset.n_test=100",
                "dataset.oracle=false",
                f"dataset.cache_dir={tmp_path}",
                "progress=false",
                # no final greedy step (ieee39's preset has one) unless a test asks for it
                *([] if any(o.startswith("greedy=") for o in overrides) else ["greedy=none"]),
                *overrides,
            ],
            return_hydra_config=False,
        )


@pytest.fixture(scope="module")
def grid():
    return load_grid("ieee39")


@pytest.fixture(scope="module")
def problem(grid):
    return ControlProblem(grid)
