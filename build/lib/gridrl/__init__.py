"""gridrl: safe reinforcement learning for coordinated frequency and tie-line flow control."""

__version__ = "0.1.0"


def _register() -> None:
    import gymnasium

    if "gridrl/FrequencyControl-v0" not in gymnasium.registry:
        gymnasium.register(id="gridrl/FrequencyControl-v0", entry_point="gridrl.envs.gym:GymFrequencyControlEnv")


_register()
