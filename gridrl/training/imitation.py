"""Behaviour cloning from the oracle's labels: an optional warm start of the actor (beyond the paper).

``bc.dataset`` names a dataset whose train split carries oracle labels (``recipes/make_dataset.py ...
oracle_train=true``). Before the first env step the actor is fitted by maximum likelihood to the actions that
reproduce the oracle's feasible re-dispatches (``redispatch_action``), on the observations the env gives
for those snapshots; SSAC (or SAC) then trains from there, the critics alone for ``bc.critic_warmup_updates``
and the actor with ``bc.weight`` x its squared distance to the labels (``gridrl.training.learner.Learner``). Runs
with a warm start are named ``<algo>_bc`` so that reports keep them beside the pure ones, never in their place.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gridrl.envs.frequency_env import FrequencyControlEnv, redispatch_action
from gridrl.errors import InputError
from gridrl.scenarios.problem import ControlProblem

LABEL_KEYS = (("oracle", "feasible"), ("oracle", "gen_setpoint_mw"), ("oracle", "shed_mw"))


def labelled_rows(split: TensorDictBase, name: str = "dataset") -> np.ndarray:
    """Indices of ``split``'s rows with a feasible oracle label; ``InputError`` naming ``name`` if there is none."""
    missing = [k for k in LABEL_KEYS if k not in set(split.keys(True, True))]
    if missing:
        raise InputError(
            f"{name}: its train split has no oracle labels ({'/'.join(missing[0])} missing); make it with "
            "recipes/make_dataset.py ... oracle_train=true"
        )
    feasible = np.flatnonzero(split.get(("oracle", "feasible")).numpy())
    if len(feasible) == 0:
        raise InputError(f"{name}: none of its {split.batch_size[0]} oracle labels is feasible")
    return feasible


def oracle_demonstrations(
    problem: ControlProblem, split: TensorDictBase, action_mode: str, batch_size: int = 256, name: str = "dataset"
) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, obs_size) observations and (N, n_actions) actions of the oracle's feasible labels in ``split``.

    The observations are the env's own after a reset to each snapshot (solved here when the split stores
    no states). Raises ``InputError`` naming ``name`` when the split has no oracle labels or no feasible one.
    """
    feasible = labelled_rows(split, name)
    labelled = split[torch.as_tensor(feasible)]
    n = len(feasible)
    env = FrequencyControlEnv(
        problem.grid,
        dataset=labelled,
        batch_size=(min(batch_size, n),),
        sequential=True,
        problem=problem,
        action_mode=action_mode,
    )
    observations, index = [], []
    while sum(len(i) for i in index) < n:
        td = env.reset()
        observations.append(td["observation"])
        index.append(td["snapshot_index"].reshape(-1))
    obs, idx = torch.cat(observations)[:n], torch.cat(index)[:n].numpy()
    rows = labelled[torch.as_tensor(idx)]
    action = redispatch_action(
        problem,
        rows.get("gen_setpoint_mw").numpy(),
        rows.get(("oracle", "gen_setpoint_mw")).numpy(),
        rows.get("load_p_mw").numpy(),
        rows.get(("oracle", "shed_mw")).numpy(),
    )
    return obs, torch.as_tensor(action, dtype=torch.float32)


def pretrain_actor(
    actor: torch.nn.Module,
    observations: torch.Tensor,
    actions: torch.Tensor,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int = 0,
) -> dict:
    """Fit ``actor`` to ``actions`` by maximum likelihood: ``epochs`` passes of Adam over shuffled minibatches
    of the tanh-Gaussian's negative log-likelihood of each target (clipped to +-0.999), which fits the mean
    and shrinks the exploration noise to the fit's error (the first collected actions then stay close to the
    oracle's instead of scattering by the initial scale). Returns the mean squared error of the deterministic
    action (tanh of the mean) before and after, on all rows, the row count and the seconds taken."""
    params = [p for p in actor.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    n = observations.shape[0]
    targets = actions.clamp(-0.999, 0.999)
    start = time.perf_counter()

    def mse() -> float:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = actor(TensorDict({"observation": observations}, [n]))["action"]
        return float(torch.nn.functional.mse_loss(out, actions))

    before = mse()
    for _ in range(epochs):
        order = torch.randperm(n, generator=gen)
        for s in range(0, n, batch_size):
            rows = order[s : s + batch_size]
            dist = actor.get_dist(TensorDict({"observation": observations[rows]}, [len(rows)]))
            loss = -dist.log_prob(targets[rows]).mean() / targets.shape[1]
            optim.zero_grad()
            loss.backward()
            optim.step()
    return {"rows": n, "mse_before": before, "mse_after": mse(), "seconds": time.perf_counter() - start}


def attach_demonstrations(cfg, setup) -> tuple[torch.Tensor, torch.Tensor]:
    """The oracle's labels of ``bc.dataset`` as (observations, actions), handed to the learner's ``bc.weight``
    term (again on resume)."""
    demos = oracle_demonstrations(
        setup.problem, setup.bc_data, cfg.env.action_mode, name=f"config bc.dataset={cfg.bc.dataset!r}"
    )
    learner = setup.learner
    learner.demonstrations, learner.bc_weight = demos, float(cfg.bc.weight)
    learner.bc_batch_size = int(cfg.bc.batch_size)
    return demos


def warm_start(cfg, setup, demos: tuple[torch.Tensor, torch.Tensor]) -> dict:
    """Fit the actor to the demonstrations and restart the actor's average from it; returns the figures."""
    obs, actions = demos
    stats = pretrain_actor(
        setup.learner.actor,
        obs,
        actions,
        epochs=int(cfg.bc.epochs),
        batch_size=int(cfg.bc.batch_size),
        lr=float(cfg.bc.lr),
        seed=int(cfg.seed),
    )
    if setup.learner.average is not None:
        setup.learner.average.reset()
    setup.learner.actor_delay = int(cfg.bc.critic_warmup_updates)
    print(
        f"behaviour cloning on {stats['rows']} oracle labels: action MSE {stats['mse_before']:.4f} -> "
        f"{stats['mse_after']:.4f} in {stats['seconds']:.0f} s"
    )
    return {"dataset": str(cfg.bc.dataset), **stats}
