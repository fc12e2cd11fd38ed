"""Gymnasium interface: ``gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39", ...)``."""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from gridrl.envs.action_modes import check_action_mode
from gridrl.envs.frequency_env import PHYSICAL_VECTOR_KEYS, FrequencyControlEnv
from gridrl.envs.transforms import make_env

INFO_KEYS = (
    "cost",
    "solved",
    "converged",
    "freq_dev_hz",
    "imbalance_mw",
    "loss_mw",
    "overflow_count",
    "monitored_loading_frac",
    "bus_vm_pu",
    "bus_va_deg",
    "bus_p_inj_mw",
    "bus_q_inj_mvar",
    "branch_p_from_mw",
    "branch_p_to_mw",
    "gen_p_mw",
    "gen_q_mvar",
)


class GymFrequencyControlEnv(gymnasium.Env):
    """A single (unbatched) ``FrequencyControlEnv`` with its reward and cost, as a gymnasium env.

    ``info`` after reset and every step carries ``INFO_KEYS`` (arrays in the case's row order;
    scalars as Python numbers; ``cost`` is 0 after reset). ``action_mode`` defaults to training's
    (``benchmark_residual``); ``gridrl.deploy.make_env_for(policy_file)`` makes the env a trained policy needs.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        grid="ieee39",
        dataset=None,
        max_steps: int = 1,
        freq_tolerance_hz: float = 0.02,
        reward: dict | None = None,
        **kwargs,
    ):
        self._base = FrequencyControlEnv(
            grid, dataset=dataset, max_steps=max_steps, freq_tolerance_hz=freq_tolerance_hz, **kwargs
        )
        self._env = make_env(self._base, reward=reward)
        n_obs = self._base.observation_size()
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self._base.n_actions,), dtype=np.float32)
        self._td = None

    @property
    def action_mode(self) -> str:
        """How an action becomes setpoints (``gridrl.envs.ACTION_MODES``)."""
        return self._base.action_mode

    def check_policy(self, policy) -> None:
        """Refuse a policy (with a ``meta`` dict, as ``gridrl.deploy.load_policy`` gives) trained in another action
        mode than this env's: ``ActionModeMismatchError`` names both."""
        check_action_mode(policy, self.action_mode, where="this gymnasium env")

    @staticmethod
    def _info(td, cost: float) -> dict:
        info = {"cost": cost}
        for key in INFO_KEYS[1:]:
            value = td.get(key).numpy()
            if key in PHYSICAL_VECTOR_KEYS:
                info[key] = value.astype(np.float64)
            elif value.dtype == np.bool_:
                info[key] = bool(value.reshape(-1)[0])
            elif np.issubdtype(value.dtype, np.integer):
                info[key] = int(value.reshape(-1)[0])
            else:
                info[key] = float(value.reshape(-1)[0])
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        return self._td["observation"].numpy().copy(), self._info(self._td, 0.0)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        td = self._td.clone(False)
        td.set("action", torch.as_tensor(action))
        td = self._env.step(td)
        nxt = td.get("next")
        self._td = nxt.exclude("reward", "cost", "done", "terminated", "truncated")
        cost = float(nxt["cost"].item())
        return (
            nxt["observation"].numpy().copy(),
            float(nxt["reward"].item()),
            bool(nxt["terminated"].item()),
            bool(nxt["truncated"].item()),
            self._info(nxt, cost),
        )
