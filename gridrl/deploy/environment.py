"""The env a trained policy acts in: its grid, its action mode and its training env's settings, read from its file.

``make_env_for(policy_file)`` is the gymnasium env that a policy file's agent was trained for; stepping the
agent in any other env risks a silent misfit (the same action is another re-dispatch in the other action mode),
so this is the way to step a shipped policy outside ``EnsembleDecider`` and ``recipes/evaluate.py``.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium

from gridrl.deploy.policy import read_policy_file
from gridrl.envs import action_mode_of, check_action_mode
from gridrl.grid import Grid, load_grid
from gridrl.grid.overlay import bundled_overlay
from gridrl.scenarios.dataset import grid_fingerprint
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.checkpoint import CheckpointMismatchError
from gridrl.training.config import grid_from_cfg

GYM_ID = "gridrl/FrequencyControl-v0"


def policy_grid(state: dict, path: Path) -> Grid:
    """The grid a policy file's agent was trained on: its run's grid config where its case file is still at the
    recorded path, else the bundled grid of the same name; checked against the file's grid fingerprint."""
    meta, grid_cfg = state["meta"], dict(state["config"]["grid"])
    if Path(str(grid_cfg.get("case", ""))).is_file():
        grid = grid_from_cfg(grid_cfg)
    elif bundled_overlay(str(meta["grid"])) is not None:
        grid = load_grid(str(meta["grid"]))
    else:
        raise FileNotFoundError(
            f"{path}: its grid {meta['grid']!r} is not bundled and its case {grid_cfg.get('case')} is missing"
        )
    fingerprint = grid_fingerprint(ControlProblem(grid))
    if fingerprint != meta["fingerprint"]:
        raise CheckpointMismatchError(
            f"{path}: made for grid fingerprint {meta['fingerprint']}, grid {grid.name!r} has {fingerprint}"
        )
    return grid


def make_env_for(policy_file: str | Path, **env_kwargs) -> gymnasium.Env:
    """``gymnasium.make("gridrl/FrequencyControl-v0", ...)`` on the grid, action mode, frequency tolerance, episode
    length and reward a policy file (or run folder) records. ``env_kwargs`` add or replace env arguments
    (``dataset=``, ``seed=``, ...); an ``action_mode`` other than the policy's is refused
    (``ActionModeMismatchError``)."""
    path, state = read_policy_file(policy_file)
    env_cfg = state["config"]["env"]
    mode = action_mode_of(state["meta"])
    if "action_mode" in env_kwargs:
        check_action_mode(state["meta"] | {"path": str(path)}, env_kwargs["action_mode"], where="make_env_for's env")
    kwargs = {
        "grid": policy_grid(state, path),
        "action_mode": mode,
        "max_steps": int(env_cfg["max_steps"]),
        "freq_tolerance_hz": float(env_cfg["freq_tolerance_hz"]),
        "reward": dict(env_cfg["reward"]),
        **env_kwargs,
    }
    return gymnasium.make(GYM_ID, **kwargs)
