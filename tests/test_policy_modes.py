"""A policy acts in the mode it was trained in: default envs take training's action mode, every shipped policy
solves its report's share of fresh snapshots in a default ``gym.make``, a mode mismatch is refused, and the
gymnasium env passes Stable-Baselines3's ``check_env``."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.stats import binom

import gridrl  # noqa: F401  (registers the gymnasium id)
from gridrl.deploy import load_policy
from gridrl.deploy.environment import GYM_ID, make_env_for
from gridrl.envs import DEFAULT_ACTION_MODE, ActionModeMismatchError, FrequencyControlEnv
from gridrl.training.evaluation import evaluate_policy

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
SHIPPED = sorted(RESULTS.glob("**/policies/*.pt"))
N_SNAPSHOTS = 50
#: one-sided tail probability of a normal variable three standard deviations below its mean
THREE_SIGMA_TAIL = 0.00135


def test_envs_default_to_trainings_action_mode():
    train_default = OmegaConf.load(Path(__file__).resolve().parents[1] / "conf" / "env" / "default.yaml").action_mode
    assert DEFAULT_ACTION_MODE == train_default == "benchmark_residual"
    assert FrequencyControlEnv("ieee39").action_mode == train_default
    env = gymnasium.make(GYM_ID, grid="ieee39")
    assert env.unwrapped.action_mode == train_default


def _report_success(policy_file: Path) -> float:
    report = json.loads((policy_file.parents[1] / "report.json").read_text())
    stem = policy_file.stem  # <algo>_seed<seed>
    rows = [a for a in report["agents"] if f"{a['algo']}_seed{a['seed']}" == stem]
    assert len(rows) == 1, f"{policy_file}: no single row of its report"
    return float(rows[0]["success_rate"])


@pytest.mark.parametrize("policy_file", SHIPPED, ids=lambda p: str(p.parent.parent.relative_to(RESULTS) / p.stem))
def test_shipped_policy_in_a_default_gym_env(policy_file):
    assert SHIPPED, "no shipped policies under docs/results"
    policy, meta = load_policy(policy_file)
    env = gymnasium.make(GYM_ID, grid=meta["grid"])  # every default, as a new user would make it
    env.unwrapped.check_policy(policy)
    solved = 0
    obs, _ = env.reset(seed=20261222)
    for _ in range(N_SNAPSHOTS):
        with torch.no_grad():
            action = np.asarray(policy(torch.as_tensor(obs).unsqueeze(0))).reshape(-1)
        obs, _, _, _, info = env.step(action)
        solved += bool(info["solved"])
        obs, _ = env.reset()
    expected = _report_success(policy_file)
    # fresh snapshots of the training distribution: no fewer solved than the report's rate makes plausible, at the
    # one-sided three-sigma level, from the exact binomial tail (the normal approximation is far too narrow for
    # rates near 1: at 99.6 % it refuses 48 of 50, which such an agent scores 1.8 % of the time)
    tail = binom.cdf(solved, N_SNAPSHOTS, expected)
    assert tail >= THREE_SIGMA_TAIL, f"{solved} of {N_SNAPSHOTS} solved, report {expected} (tail {tail:.2g})"


@pytest.fixture(scope="module")
def ieee39_policy():
    files = [p for p in SHIPPED if p.parts[-3] == "ieee39"]
    if not files:
        pytest.skip("no shipped ieee39 policy")
    return files[0]


def test_mode_mismatch_is_refused_naming_both_modes(ieee39_policy):
    policy, meta = load_policy(ieee39_policy)
    assert meta["action_mode"] == "benchmark_residual"
    env = gymnasium.make(GYM_ID, grid="ieee39", action_mode="reserve_share")
    with pytest.raises(ActionModeMismatchError, match="'benchmark_residual'.*'reserve_share'"):
        env.unwrapped.check_policy(policy)
    with pytest.raises(ActionModeMismatchError, match="'benchmark_residual'.*'reserve_share'"):
        make_env_for(ieee39_policy, action_mode="reserve_share")
    base = env.unwrapped._base
    cfg = OmegaConf.create({"max_steps": 1, "freq_tolerance_hz": 0.02, "action_mode": "reserve_share", "reward": {}})
    with pytest.raises(ActionModeMismatchError, match="env.action_mode"):
        evaluate_policy(policy, base.grid, base.problem, None, cfg)


def test_make_env_for_takes_the_policys_grid_and_mode(ieee39_policy):
    policy, meta = load_policy(ieee39_policy)
    env = make_env_for(ieee39_policy)
    assert env.unwrapped.action_mode == meta["action_mode"]
    assert env.unwrapped._base.fingerprint == meta["fingerprint"]
    assert env.observation_space.shape == (meta["obs_size"],)
    env.unwrapped.check_policy(policy)


def test_gym_env_passes_stable_baselines3_check_env():
    env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gymnasium.make(GYM_ID, grid="ieee39").unwrapped
    env_checker.check_env(env, warn=True)
