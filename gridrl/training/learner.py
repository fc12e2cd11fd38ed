"""The learner: the networks, their optimiser and averages, and its ``update()`` step on a replay batch."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gridrl.envs.features import ActionConsequences
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.builders import PolicyAverage, make_loss
from gridrl.training.projection import ObservationProjection


@dataclass
class Learner:
    """The networks, their optimiser and the two averages (target critics, Polyak-averaged actor)."""

    actor: torch.nn.Module
    loss: torch.nn.Module
    target_updater: object
    optim: torch.optim.Optimizer
    average: PolicyAverage | None
    projection: ObservationProjection | None = None  # applied to transitions entering the replay buffer
    consequences: ActionConsequences | None = None  # the DC model whose state enters the replay buffer beside
    #   each observation (``DC_STATE_KEYS``), for the critics' features or the greedy step's DC model
    actor_delay: int = 0  # the first this many updates train the critics only (after a warm start)
    updates: int = 0
    demonstrations: tuple[torch.Tensor, torch.Tensor] | None = None  # (observations, actions) to stay close to
    bc_weight: float = 0.0  # weight of the actor's squared distance to them in every update (TD3+BC's term)
    bc_batch_size: int = 256

    @property
    def policy(self) -> torch.nn.Module:
        """What is evaluated and saved: the averaged actor when there is one."""
        return self.average.actor if self.average is not None else self.actor

    def update(self, sample: TensorDict) -> TensorDict:
        """One gradient step on every loss term, then the multiplier projection and both averages."""
        out = self.loss(sample)
        frozen = ("loss_actor",) if self.updates < self.actor_delay else ()
        total = sum(value for key, value in out.items() if key.startswith("loss_") and key not in frozen)
        if self.demonstrations is not None and self.bc_weight > 0 and not frozen:
            out.set("loss_bc", self.bc_weight * self._imitation_loss())
            total = total + out["loss_bc"]
        self.optim.zero_grad()
        total.backward()
        self.optim.step()
        self.loss.project_lagrange_()
        self.target_updater.step()
        if self.average is not None:
            self.average.update()
        self.updates += 1
        return out.detach()

    def _imitation_loss(self) -> torch.Tensor:
        obs, actions = self.demonstrations
        rows = torch.randint(obs.shape[0], (min(self.bc_batch_size, obs.shape[0]),))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            taken = self.actor(TensorDict({"observation": obs[rows]}, [len(rows)]))["action"]
        return torch.nn.functional.mse_loss(taken, actions[rows])

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "policy_average": self.average.actor.state_dict() if self.average is not None else None,
            "projection": self.projection.state_dict() if self.projection is not None else None,
            "updates": self.updates,
            "actor_delay": self.actor_delay,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.target_updater.init_ = True
        if self.average is not None and state.get("policy_average") is not None:
            self.average.actor.load_state_dict(state["policy_average"])
        if self.projection is not None and state.get("projection") is not None:
            self.projection.load_state_dict(state["projection"])
        self.updates, self.actor_delay = int(state.get("updates", 0)), int(state.get("actor_delay", 0))


def make_learner(
    cfg: DictConfig,
    obs_size: int,
    n_actions: int,
    obs_stats,
    projection: ObservationProjection | None = None,
    problem: ControlProblem | None = None,
) -> Learner:
    features = critic_features = None
    if dc_state_needed(cfg):
        features = ActionConsequences(problem, cfg.env.action_mode)
        critic_features = features if cfg.algo.get("critic_features", "none") == "dc" else None
    actor, loss, target_updater = make_loss(
        cfg.algo,
        obs_size,
        n_actions,
        horizon=int(cfg.env.max_steps),
        obs_stats=obs_stats,
        projection=projection,
        critic_features=critic_features,
    )
    decay = float(cfg.algo.get("policy_average_decay") or 0.0)
    return Learner(
        actor,
        loss,
        target_updater,
        torch.optim.Adam(loss.optimizer_param_groups(), lr=float(cfg.optim.lr)),
        PolicyAverage(actor, decay) if decay > 0 else None,
        projection,
        features,
    )


def dc_state_needed(cfg: DictConfig) -> bool:
    """Whether the replay buffer keeps the DC state: the critics see DC features, or the greedy step reads the DC
    model."""
    greedy = OmegaConf.select(cfg, "greedy.objective") or "none"
    return cfg.algo.get("critic_features", "none") == "dc" or greedy in ("dc", "critics_dc")
