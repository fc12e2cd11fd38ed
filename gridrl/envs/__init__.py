"""Layer 4: the batched TorchRL environment, its reward/cost transforms and the gymnasium env."""

from gridrl.envs.action_modes import (
    ACTION_MODES,
    DEFAULT_ACTION_MODE,
    LEGACY_ACTION_MODE,
    ActionModeMismatchError,
    action_mode_of,
    check_action_mode,
)
from gridrl.envs.frequency_env import FrequencyControlEnv, apply_redispatch, observation_size, observation_vector
from gridrl.envs.transforms import FrequencyControlReward, OverflowCost, make_env

__all__ = [
    "ACTION_MODES",
    "DEFAULT_ACTION_MODE",
    "LEGACY_ACTION_MODE",
    "ActionModeMismatchError",
    "action_mode_of",
    "check_action_mode",
    "FrequencyControlEnv",
    "apply_redispatch",
    "observation_size",
    "observation_vector",
    "FrequencyControlReward",
    "OverflowCost",
    "make_env",
]
