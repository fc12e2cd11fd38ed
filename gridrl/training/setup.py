"""What a training run is built from: grid, problem, held-out split, env factory, learner and replay buffer."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from gridrl.scenarios.dataset import grid_fingerprint, load_dataset
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.builders import make_replay_buffer, make_train_env, observation_statistics
from gridrl.training.checkpoint import CheckpointMismatchError
from gridrl.training.config import check_reward_offset, grid_from_cfg
from gridrl.training.imitation import labelled_rows
from gridrl.training.learner import Learner, make_learner
from gridrl.training.projection import fit_projection
from gridrl.training.splits import eval_dataset


@dataclass
class Setup:
    """What a run is built from: grid, problem, held-out split, env factory, learner and buffer."""

    grid: object
    problem: ControlProblem
    test: TensorDict
    env_fn: partial  # the training env (``make_train_env``), made by the collector
    learner: Learner
    buffer: object
    meta: dict  # what the run's checkpoint and policy file record about its layout (checked on resume and load)
    config: dict  # the resolved run config, as saved
    train_data: TensorDict | None = None  # the train split the env draws from (``dataset.path``), else sampled
    bc_data: TensorDict | None = None  # the train split of ``bc.dataset`` (oracle labels)


def initial_observations(env, n: int, seed: int) -> torch.Tensor:
    """(>= n, obs_size) observations right after reset (the states every episode starts from),
    drawn by ``env`` with its own ``seed``."""
    env.set_seed(seed)
    rows = []
    while sum(r.shape[0] for r in rows) < n:
        rows.append(env.reset()["observation"].reshape(-1, env.base_env.observation_size()))
    return torch.cat(rows)


def make_setup(cfg: DictConfig) -> Setup:
    grid = grid_from_cfg(cfg.grid)
    problem = ControlProblem(grid, freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    check_reward_offset(cfg, problem)
    bc_data = bc_split(cfg, problem)
    test, _ = eval_dataset(cfg, grid, problem)
    train_data = load_dataset(cfg.dataset.path)[0] if cfg.dataset.path and cfg.dataset.train_from_dataset else None
    env_fn = partial(make_train_env, grid, problem, cfg.env, dataset=train_data, seed=int(cfg.seed))
    probe_env = env_fn()
    obs_size, n_actions = probe_env.base_env.observation_size(), probe_env.base_env.n_actions
    n_stats, n_components = int(cfg.algo.normalize_observation), int(cfg.algo.get("observation_projection") or 0)
    sample = max(n_stats, 2 * n_components)
    # with a projection, every seed fits it on the same reset states: an ensemble of the seeds' policies then
    # shares one projection, computed once per decision (gridrl.deploy.EnsembleDecider)
    sample_seed = 1_000_003 + (0 if n_components else int(cfg.seed))
    reset_obs = initial_observations(probe_env, sample, seed=sample_seed) if sample else None
    projection = None
    if n_components:
        projection, explained = fit_projection(reset_obs, n_components)
        print(f"observation projection: {obs_size} -> {n_components} features, {100 * explained:.3f} % of the variance")
        with torch.no_grad():
            reset_obs = projection(reset_obs)
    obs_stats = observation_statistics(reset_obs) if n_stats else None
    config = OmegaConf.to_container(cfg, resolve=True)
    config["grid"]["case"] = str(grid.case_path)  # absolute: the run can be re-read from any folder
    meta = {
        "grid": grid.name,
        "fingerprint": grid_fingerprint(problem),
        "obs_size": obs_size,
        "n_actions": n_actions,
        "algo": cfg.algo.name + ("_bc" if bc_data is not None else ""),
        "seed": int(cfg.seed),
        "action_mode": cfg.env.action_mode,
    }
    return Setup(
        grid=grid,
        problem=problem,
        test=test,
        env_fn=env_fn,
        learner=make_learner(cfg, obs_size, n_actions, obs_stats, projection, problem),
        buffer=make_replay_buffer(cfg.buffer, cfg.optim.batch_size),
        meta=meta,
        config=config,
        train_data=train_data,
        bc_data=bc_data,
    )


def bc_split(cfg: DictConfig, problem: ControlProblem) -> TensorDict | None:
    """The train split of ``bc.dataset`` (None without one), checked for this grid and for oracle labels."""
    path = OmegaConf.select(cfg, "bc.dataset")
    if not path:
        return None
    train_split, _, meta = load_dataset(path)
    if meta.get("fingerprint") != grid_fingerprint(problem):
        raise CheckpointMismatchError(
            f"config bc.dataset={path!r}: made for fingerprint {meta.get('fingerprint')}, "
            f"grid {problem.grid.name} has {grid_fingerprint(problem)}"
        )
    labelled_rows(train_split, f"config bc.dataset={path!r}")
    return train_split
