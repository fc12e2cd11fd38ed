"""Gymnasium interface: ``gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39", ...)``."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from gridrl.envs.action_modes import check_action_mode
from gridrl.envs.frequency_env import FrequencyControlEnv
from gridrl.envs.gym_fast import INFO_KEYS, SingleSnapshotEnv
from gridrl.envs.transforms import FrequencyControlReward, OverflowCost, make_env

__all__ = ["INFO_KEYS", "GymFrequencyControlEnv"]


class GymFrequencyControlEnv(gymnasium.Env):
    """A single (unbatched) ``FrequencyControlEnv`` with its reward and cost, as a gymnasium env.

    ``info`` after reset and every step carries ``INFO_KEYS`` (arrays in the case's row order;
    scalars as Python numbers; ``cost`` is 0 after reset). ``action_mode`` defaults to training's
    (``benchmark_residual``); ``gridrl.deploy.make_env_for(policy_file)`` makes the env a trained policy needs.

    Steps and resets run on ``gridrl.envs.gym_fast.SingleSnapshotEnv``: the TorchRL env's problem, engine,
    sampler, dataset and random generator, stepped in NumPy without TensorDicts, with bitwise the numbers and the
    snapshot stream of ``make_env(FrequencyControlEnv(...))`` (``tests/test_gym_fast.py``), episodes of any
    ``max_steps`` included: no case falls back to the TorchRL path. A step solves one power flow; a reset two with
    the sampler, none with a dataset that stores its post-disturbance states (one with a dataset that does not).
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
        transforms = list(self._env.transform)
        reward_fn = next(t for t in transforms if isinstance(t, FrequencyControlReward))
        cost_fn = next(t for t in transforms if isinstance(t, OverflowCost))
        self._fast = SingleSnapshotEnv(self._base, reward_fn, cost_fn)
        n_obs = self._base.observation_size()
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self._base.n_actions,), dtype=np.float32)
        self._ready = False

    @property
    def action_mode(self) -> str:
        """How an action becomes setpoints (``gridrl.envs.ACTION_MODES``)."""
        return self._base.action_mode

    def check_policy(self, policy) -> None:
        """Refuse a policy (with a ``meta`` dict, as ``gridrl.deploy.load_policy`` gives) trained in another action
        mode than this env's: ``ActionModeMismatchError`` names both."""
        check_action_mode(policy, self.action_mode, where="this gymnasium env")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
            self._fast.reseed()
        self._ready = True
        return self._fast.reset()

    def step(self, action):
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        return self._fast.step(action)
