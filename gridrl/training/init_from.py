"""A run's actor started from a trained agent (``init_from``, beyond the paper): fine-tuning a shipped agent on a
changed grid (a line permanently out, a new plant) instead of training from scratch.

``init_from`` names a policy file, a run folder (its ``policy.pt``) or a report folder (its
``policies/<algo>_seed<seed>.pt``, the run's own algo and seed). The agent's actor (weights and observation
statistics, a projection included) replaces the run's before the first env step; its layout (observation size,
actions) must be the run's, its grid may differ. The critics start afresh and train alone for
``init_critic_warmup_updates`` updates before the actor moves, and the run collects with the agent's policy from the
first step (no uniform warm-up). A resumed run continues from its checkpoint as any other.
"""

from __future__ import annotations

from omegaconf import DictConfig

from gridrl.training.config import ConfigError, init_policy_path
from gridrl.training.policy_file import read_policy_file


def start_from_policy(cfg: DictConfig, setup) -> dict:
    """Put the agent ``init_from`` names into the run's actor (and its average), hold the actor for
    ``init_critic_warmup_updates`` updates; returns what the run records of it."""
    path = init_policy_path(cfg)
    _, state = read_policy_file(path)
    meta, mine = state["meta"], setup.meta
    if (meta.get("obs_size"), meta.get("n_actions")) != (mine["obs_size"], mine["n_actions"]):
        raise ConfigError(
            f"config init_from={str(cfg.init_from)!r}: its agent ({meta.get('grid')!r}, observation size "
            f"{meta.get('obs_size')}, {meta.get('n_actions')} actions) does not fit this run ({mine['grid']!r}, "
            f"{mine['obs_size']}, {mine['n_actions']})"
        )
    learner = setup.learner
    try:
        learner.actor.load_state_dict(state["actor"])
    except RuntimeError as err:
        first = str(err).strip().splitlines()[1].strip() if "\n" in str(err) else str(err)
        raise ConfigError(f"config init_from={str(cfg.init_from)!r}: its actor's networks differ ({first})") from None
    if learner.average is not None:
        learner.average.actor.load_state_dict(state["actor"])
    learner.actor_delay = int(cfg.init_critic_warmup_updates)
    print(f"actor started from {path} ({meta.get('algo')} seed {meta.get('seed')} on {meta.get('grid')})")
    return {"from": str(path), "grid": meta.get("grid"), "fingerprint": meta.get("fingerprint")}
