"""A user's own grid (a MATPOWER case plus an overlay in any folder) through load_grid, the env,
gymnasium and the three recipes; the bundled grids from an installed wheel, outside the checkout."""

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import yaml

from gridrl.envs import FrequencyControlEnv
from gridrl.grid import GridConfigError, available_grids, load_grid

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "gridrl" / "grid" / "data"
OVERLAY = """\
name: my_grid
case: cases/my_case.m        # relative: resolved against this overlay's folder
areas: case
hvdc:
  - {name: link, bus: 8, p_mw: 600.0, poles: 2}
monitored:
  ties: all
  flowgates:
    - {name: into_area_1, into_area: 1}
limits: {rule: nominal_plus_margin, margin_mw: 100.0}
"""


@pytest.fixture
def user_dir(tmp_path):
    """mydir/grid/my_grid.yaml (a Hydra config dir) with its case in mydir/grid/cases/."""
    grid_dir = tmp_path / "mydir" / "grid"
    (grid_dir / "cases").mkdir(parents=True)
    shutil.copy(DATA / "case39.m", grid_dir / "cases" / "my_case.m")
    (grid_dir / "my_grid.yaml").write_text(OVERLAY)
    return tmp_path / "mydir"


def test_user_grid_loads_into_env_and_gymnasium(user_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # neither the checkout nor the overlay's folder
    grid = load_grid(str(user_dir / "grid" / "my_grid.yaml"))
    assert grid.name == "my_grid" and grid.case_path == (user_dir / "grid" / "cases" / "my_case.m").resolve()
    assert [h.p_mw for h in grid.hvdc] == [600.0]
    env = FrequencyControlEnv(grid, batch_size=(4,), seed=0)
    td = env.rand_step(env.reset())
    assert td["next", "converged"].all() and np.isfinite(td["next", "observation"].numpy()).all()
    gym_env = gymnasium.make("gridrl/FrequencyControl-v0", grid=str(user_dir / "grid" / "my_grid.yaml"))
    obs, _ = gym_env.reset(seed=1)
    assert obs.shape == gym_env.observation_space.shape


def test_bare_case_without_hvdc_says_what_the_overlay_must_add(tmp_path):
    shutil.copy(DATA / "case39.m", tmp_path / "plain.m")
    with pytest.raises(GridConfigError, match=r"plain\.m: no HVDC infeed.*must list at least one under 'hvdc:'"):
        load_grid(str(tmp_path / "plain.m"))
    (tmp_path / "plain.yaml").write_text("hvdc:\n  - {name: link, bus: 8, p_mw: 600.0}\n")  # next to the case
    assert load_grid(str(tmp_path / "plain.m")).hvdc[0].p_mw == 600.0


def _recipe(script: str, cwd: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / script), *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_recipes_run_on_a_user_grid_from_a_config_dir(user_dir, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    made = _recipe(
        "make_dataset.py",
        work,
        "--config-dir",
        str(user_dir),
        "grid=my_grid",
        "n_snapshots=30",
        "test_size=10",
        f"out_dir={work}/ds",
    )
    assert made.returncode == 0, made.stderr[-3000:]
    assert "my_grid: 39 buses" in made.stdout and (work / "ds" / "meta.json").is_file()
    trained = _recipe(
        "train.py",
        work,
        "--config-dir",
        str(user_dir),
        "grid=my_grid",
        f"dataset.path={work}/ds",
        "algo.hidden=[16]",
        "algo.normalize_observation=64",
        "collector.total_frames=128",
        "collector.init_random_frames=64",
        "eval.every_frames=128",
        "optim.batch_size=32",
        "progress=false",
        f"hydra.run.dir={work}/run",
    )
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert "| ssac seed 8 | 10 |" in trained.stdout and (work / "run" / "policy.pt").is_file()
    report = _recipe("evaluate.py", work, f"runs=[{work}/run]", f"out={work}/report", "ensemble=false")
    assert report.returncode == 0, report.stderr[-3000:]
    assert "Evaluation report: my_grid" in (work / "report" / "report.md").read_text()


def test_installed_wheel_ships_every_bundled_grid(tmp_path):
    """Build the wheel, install it into a fresh venv (dependencies borrowed from this one) and load
    every bundled grid from a folder outside the checkout."""
    source = tmp_path / "source"  # a copy, so that setuptools' build/ folder stays out of the checkout
    shutil.copytree(ROOT / "gridrl", source / "gridrl", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    wheel_dir = tmp_path / "dist"
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheel_dir), str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert built.returncode == 0, built.stderr[-3000:]
    wheel = next(wheel_dir.glob("gridrl-*.whl"))
    venv = tmp_path / "fresh"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    installed = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert installed.returncode == 0, installed.stderr[-3000:]
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # a plain path line: this venv's packages (torch, lightsim2grid, ...) without its editable gridrl finder
    (Path(site) / "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    script = (
        "import gridrl, yaml\n"
        "from gridrl.grid import available_grids, load_grid\n"
        "print(gridrl.__file__)\n"
        "for name in available_grids():\n"
        "    g = load_grid(name)\n"
        "    print(name, g.n_bus, len(g.hvdc))\n"
    )
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    run = subprocess.run([str(python), "-c", script], cwd=outside, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.split("\n")
    assert lines[0].startswith(str(venv)), f"gridrl imported from {lines[0]}, not from the installed wheel"
    loaded = {line.split()[0]: int(line.split()[1]) for line in lines[1:] if line.strip()}
    assert set(loaded) == set(available_grids()) >= {"ieee39", "ieee118", "activsg2000"}
    assert loaded["ieee39"] == 39 and loaded["activsg2000"] == 2000
    assert yaml.safe_load((ROOT / "gridrl" / "conf" / "grid" / "ieee39.yaml").read_text())["name"] == "ieee39"
