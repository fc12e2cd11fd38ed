"""The final greedy step (beyond the paper): after the last collection, deterministic actor updates on the learned
critics (and optionally the grid's DC model), in rounds that each must pass a validation split.

``greedy_objective`` is the objective; ``GreedyCourse`` the rule that keeps, retries or ends rounds;
``greedy_improvement`` runs them on a training setup (``greedy.*`` config keys, conf/greedy/).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gridrl.envs.features import ActionConsequences, DCObjective
from gridrl.objectives.sac_lagrangian import SACLagrangianLoss
from gridrl.training.builders import DC_STATE_KEYS, after_projection
from gridrl.training.config import ConfigError
from gridrl.training.evaluation import evaluate_policy
from gridrl.training.policy_file import projection_prefix
from gridrl.training.splits import confirmation_split, validation_split


def greedy_enabled(cfg: DictConfig) -> bool:
    """Whether the run ends with a greedy step (``greedy.objective`` other than none)."""
    return cfg.greedy.objective != "none"


def greedy_objective(
    loss: SACLagrangianLoss,
    actor: TensorDictModule,
    tensordict: TensorDictBase,
    cost_weight: float = 0.0,
    model: Callable[[TensorDictBase, Tensor], Tensor] | None = None,
    reward_critic: bool = True,
) -> Tensor:
    r"""The greedy step's loss on a replay batch:
    :math:`\operatorname{mean}_s [-\min_i Q_i(s, \mu(s)) + w \max_j Q_c^j(s, \mu(s))]` with :math:`\mu` the
    actor's deterministic action (what is evaluated and deployed) and ``cost_weight`` w. No entropy term: the
    stochastic policy's mean keeps a margin to the critics' maximum that only its exploration noise needs. Critics
    detached; ``actor`` reads ``tensordict``'s observation (a module with its own parameters, e.g. the
    Polyak-averaged actor).

    ``model(tensordict, action)``: a differentiable per-sample term (shape ``B``, in reward units, lower is better)
    added to it, e.g. the DC model's loss change and loading penalty; ``reward_critic=False`` leaves the reward
    critics out, so that the model stands in for them."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(tensordict.select(*actor.in_keys, strict=False).copy())[loss.tensor_keys.action]
    value, cost_value = loss.critic_values_at(tensordict, action, reward=reward_critic, cost=bool(cost_weight))
    objective = torch.zeros(action.shape[:-1], dtype=action.dtype)
    if value is not None:
        objective = objective - value
    if cost_value is not None:
        objective = objective + cost_weight * cost_value
    if model is not None:
        objective = objective + model(tensordict, action)
    return objective.mean()


def greedy_model(
    cfg: DictConfig, consequences: ActionConsequences | None
) -> Callable[[TensorDict, torch.Tensor], torch.Tensor] | None:
    """``greedy.objective`` dc / critics_dc: the DC model's term of the greedy objective (``DCObjective`` of the
    replay batch's DC states, which ``consequences`` computed, and the actor's action); None with ``critics`` or
    no greedy step."""
    g = cfg.greedy
    if g.objective in ("none", "critics"):
        return None
    dc = DCObjective(
        consequences,
        e2=float(cfg.env.reward.e2),
        margin=float(g.dc_margin),
        penalty=float(g.dc_penalty),
        freq_tolerance_hz=float(cfg.env.freq_tolerance_hz),
        freq_margin=None if g.dc_freq_margin is None else float(g.dc_freq_margin),
    )
    return lambda batch, action: dc(batch.get(DC_STATE_KEYS[0]), action)


@dataclass
class StandingRound:
    """A round of the greedy step that beats the start on the validation split: its success there, its mean
    losses, the updates in its policy and the policy's state (less a fixed observation projection)."""

    success: float
    loss_mw: float
    updates: int
    state: dict


@dataclass
class GreedyCourse:
    """Which rounds of the greedy step stand. A round stands while the policy solves at least as many validation
    snapshots as before the first round; those that beat the start (more snapshots solved, or as many at lower mean
    losses) are ranked by snapshots solved, then mean losses, and the best is kept (``keep``). The first round that
    solves fewer ends the course, unless retries are left: then it is undone and taken again with four times the
    cost weight; or, without retries, unless ``patience`` is left: then the course goes on from it (it is never
    kept), and a round that stands again gives the patience back."""

    total_updates: int
    rounds: int
    retries_left: int
    cost_weight: float
    success_before: float
    loss_before_mw: float
    start_state: dict
    patience: int = 0
    failed_in_a_row: int = 0
    standing: list[StandingRound] = field(default_factory=list)
    round: int = 0
    done: int = 0  # updates taken, undone ones included
    applied: int = 0  # updates in the current policy
    stopped: bool = False

    def running(self) -> bool:
        return not self.stopped and self.round < self.rounds

    def round_updates(self) -> int:
        """The updates of the current round (the total spread over the rounds, the first ones one more)."""
        n = self.total_updates
        return n // self.rounds + (1 if self.round < n % self.rounds else 0)

    def judge(self, steps: int, success: float, mean_loss_mw: float, policy: torch.nn.Module) -> bool:
        """Record a finished round of ``steps`` updates and its validation; returns whether to undo it (a retry)."""
        self.done, self.applied = self.done + steps, self.applied + steps
        if success < self.success_before:
            if self.retries_left > 0:
                self.retries_left -= 1
                self.cost_weight *= 4.0
                self.applied -= steps
                return True
            if self.failed_in_a_row < self.patience:
                self.failed_in_a_row += 1
                self.round += 1
                return False
            self.stopped = True
            return False
        self.failed_in_a_row = 0
        if success > self.success_before or mean_loss_mw < self.loss_before_mw:
            state = _without_projection(policy.state_dict())
            self.standing.append(StandingRound(success, mean_loss_mw, self.applied, state))
        self.round += 1
        return False

    def ranked(self) -> list[StandingRound]:
        """The rounds that beat the start, best first: the most validation snapshots solved, then the lowest mean
        losses (an earlier round before a later one at the same figures)."""
        return sorted(self.standing, key=lambda r: (-r.success, r.loss_mw))

    def keep(self, policy: torch.nn.Module, confirm: Callable[[], float] | None = None, max_checks: int = 0) -> dict:
        """Leave ``policy`` at the kept round: the best-ranked one. With ``confirm`` (the policy's success on a
        confirmation split), the ranked rounds are checked in order, at most ``max_checks`` of them (0: all), and
        the first one confirmed is kept: it solves at least as large a share of the confirmation snapshots as of
        the validation ones, and at least as large a share as the start. When none is confirmed, the checked round
        that solves the most confirmation snapshots is kept if it solves more than the start, else the start.
        Returns the kept figures (``updates_kept``, ``success``, ``loss_mw``) and, with ``confirm``, the
        confirmation's (``confirm_success_rate_before``, ``confirm_success_rate``, ``confirm_refused``,
        ``confirm_checked``, ``confirm_passed``)."""
        start = {"updates_kept": 0, "success": self.success_before, "loss_mw": self.loss_before_mw}
        ranked = self.ranked()
        if confirm is None:
            if ranked:
                policy.load_state_dict({**self.start_state, **ranked[0].state})
                return _kept_figures(ranked[0])
            policy.load_state_dict(self.start_state)
            return start
        policy.load_state_dict(self.start_state)
        before = confirm()
        figures = {"confirm_success_rate_before": before, "confirm_refused": 0}
        best: tuple[float, StandingRound] | None = None
        checked = ranked[:max_checks] if max_checks > 0 else ranked
        for candidate in checked:
            policy.load_state_dict({**self.start_state, **candidate.state})
            success = confirm()
            bar = max(before, candidate.success)
            print(
                f"greedy confirmation: the round at {candidate.updates} updates solves {success:.4f} of the "
                f"confirmation snapshots (needs {bar:.4f}: its validation share and the start's)"
            )
            if success >= bar:
                return {
                    **_kept_figures(candidate),
                    **figures,
                    "confirm_success_rate": success,
                    "confirm_checked": figures["confirm_refused"] + 1,
                    "confirm_passed": True,
                }
            figures["confirm_refused"] += 1
            if best is None or success > best[0]:
                best = (success, candidate)
        figures |= {"confirm_checked": len(checked), "confirm_passed": False}
        if best is not None and best[0] > before:
            policy.load_state_dict({**self.start_state, **best[1].state})
            return {**_kept_figures(best[1]), **figures, "confirm_success_rate": best[0]}
        policy.load_state_dict(self.start_state)
        return {**start, **figures, "confirm_success_rate": before}


def _kept_figures(kept: StandingRound) -> dict:
    return {"updates_kept": kept.updates, "success": kept.success, "loss_mw": kept.loss_mw}


def keep_start(cfg: DictConfig, policy: torch.nn.Module, progress) -> None:
    """``greedy.starts_every`` k > 0: at every k-th periodic evaluation, a copy of the evaluated ``policy`` (less
    its fixed observation projection) into ``progress.starts``, for the greedy step to start from."""
    every = int(cfg.greedy.get("starts_every") or 0)
    if greedy_enabled(cfg) and every > 0 and len(progress.history) % every == 0:
        progress.starts.append({"frames": progress.frames, "actor": _without_projection(policy.state_dict())})


def _without_projection(state: dict) -> dict:
    """An actor's state dict less its ``ObservationProjection``'s entries (the same for the whole run)."""
    prefix = projection_prefix(state)
    return {k: v.detach().clone() for k, v in state.items() if prefix is None or not k.startswith(prefix)}


def choose_start(policy: torch.nn.Module, starts: list[dict], frames: int, check) -> dict:
    """Load into ``policy`` the kept actor (``starts``, from ``keep_start``) or the final one (at ``frames`` env
    steps) that solves the most validation snapshots (``check``), then at the lowest mean losses; returns the
    chosen one's figures and every candidate's."""
    final = copy.deepcopy(policy.state_dict())
    # an actor kept at the last evaluation is the final one: judged once
    earlier = [kept for kept in starts if int(kept["frames"]) != int(frames)]
    candidates = [(int(kept["frames"]), {**final, **kept["actor"]}) for kept in earlier] + [(int(frames), final)]
    judged = []
    for at, state in candidates:
        policy.load_state_dict(state)
        success, loss_mw = check()
        judged.append({"frames": at, "validation_success_rate": success, "validation_loss_mw": loss_mw})
    best = max(
        range(len(judged)), key=lambda i: (judged[i]["validation_success_rate"], -judged[i]["validation_loss_mw"])
    )
    policy.load_state_dict(candidates[best][1])
    print(
        f"greedy start: the actor at {judged[best]['frames']} env steps of {len(judged)} judged, validation "
        f"{judged[best]['validation_success_rate']:.4f} solved, {judged[best]['validation_loss_mw']:.2f} MW"
    )
    return {**judged[best], "candidates": judged}


def greedy_improvement(cfg: DictConfig, setup, model=None, starts: list | None = None, frames: int = 0) -> dict:
    """Deterministic improvement of the evaluated policy on the final critics: Adam steps on ``greedy_objective``
    over replay batches, ``greedy.updates`` in all, in ``greedy.checks`` rounds, each checked on a validation split
    (``validation_split``) and kept or undone by ``GreedyCourse``. SSAC weighs its cost critic in by
    ``greedy.cost_weight`` and retries up to ``greedy.retries`` times; plain SAC keeps its own objective (weight
    0). ``model`` (``greedy_model``) adds the DC model's term; with ``greedy.objective=dc`` it stands in for the
    reward critics. ``updates`` counts every step taken, undone ones included; ``updates_kept`` those in the
    returned policy. ``starts`` (``keep_start``'s, with the final actor at ``frames`` env steps): the step starts
    from the best of them on the validation split (``choose_start``). ``greedy.confirm`` n > 0: the kept round
    must also solve as large a share of n more snapshots (``confirmation_split``) as of the validation split and as
    the start does, checking at most ``greedy.confirm_checks`` ranked rounds (``GreedyCourse.keep``), so that a
    round is not kept for a clean validation split it passed by chance."""
    began = time.perf_counter()
    g, learner = cfg.greedy, setup.learner
    n = int(g.updates)
    if len(setup.buffer) < int(cfg.optim.batch_size):
        raise ConfigError(
            f"config greedy.updates={n}: the replay buffer holds {len(setup.buffer)} transitions, fewer than "
            f"a batch (a run resumed from a checkpoint saved with checkpoint.save_buffer=false)"
        )
    weight = float(g.cost_weight) if cfg.algo.safe else 0.0
    reward_critic = g.objective != "dc"
    policy, validation = learner.policy, validation_split(cfg, setup.problem)
    # the replay buffer holds projected observations where there is a projection: train the layers after it
    actor = after_projection(policy) if learner.projection is not None else policy

    def check() -> tuple[float, float]:
        result = evaluate_policy(policy, setup.grid, setup.problem, validation, cfg.env)
        return result["success_rate"], result["mean_loss_mw"]

    def objective(batch: TensorDictBase, cost_weight: float) -> Tensor:
        return greedy_objective(learner.loss, actor, batch, cost_weight, model, reward_critic)

    params = list(policy.parameters())
    grad_before = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    optim = torch.optim.Adam(params, lr=float(g.lr))
    chosen = choose_start(policy, starts, frames, check) if starts else None
    probe = setup.buffer.sample()
    with torch.no_grad():
        objective_before = -float(objective(probe, weight))
    if chosen is None:
        success_before, loss_before = check()
    else:
        success_before, loss_before = chosen["validation_success_rate"], chosen["validation_loss_mw"]
    course = GreedyCourse(
        total_updates=n,
        rounds=int(g.checks),
        retries_left=int(g.retries) if weight > 0 else 0,
        cost_weight=weight,
        success_before=success_before,
        loss_before_mw=loss_before,
        start_state=copy.deepcopy(policy.state_dict()),
        patience=int(g.get("patience", 0)),
    )
    while course.running():
        start = copy.deepcopy(policy.state_dict()), copy.deepcopy(optim.state_dict())
        steps, cost_weight = course.round_updates(), course.cost_weight
        for _ in range(steps):
            loss = objective(setup.buffer.sample(), cost_weight)
            optim.zero_grad()
            loss.backward()
            optim.step()
        success, mean_loss = check()
        print(
            f"greedy round {course.round + 1}: cost weight {cost_weight:g}, validation {success:.4f} solved, "
            f"{mean_loss:.2f} MW"
        )
        if course.judge(steps, success, mean_loss, policy):
            policy.load_state_dict(start[0])
            optim.load_state_dict(start[1])
    confirm = None
    if int(g.get("confirm") or 0) > 0:
        confirmation = confirmation_split(cfg, setup.problem)

        def confirm() -> float:
            return evaluate_policy(policy, setup.grid, setup.problem, confirmation, cfg.env)["success_rate"]

    kept = course.keep(policy, confirm, int(g.get("confirm_checks") or 0))
    for p, flag in zip(params, grad_before):
        p.requires_grad_(flag)
    with torch.no_grad():
        objective_after = -float(objective(probe, weight))
    print(
        f"greedy improvement: {kept['updates_kept']} of {course.done} updates kept, objective "
        f"{objective_before:.4f} -> {objective_after:.4f}, validation losses {loss_before:.2f} -> "
        f"{kept['loss_mw']:.2f} MW"
    )
    return {
        "updates": course.done,
        "updates_kept": kept["updates_kept"],
        "objective": str(g.objective),
        "cost_weight": weight,
        "cost_weight_final": course.cost_weight,
        "objective_before": objective_before,
        "objective_after": objective_after,
        "validation_snapshots": int(validation.batch_size[0]),
        "validation_success_rate": success_before,
        "validation_loss_mw_before": loss_before,
        "validation_success_rate_after": kept["success"],
        "validation_loss_mw_after": kept["loss_mw"],
        **(
            {"confirm_snapshots": int(g.confirm), **{k: v for k, v in kept.items() if k.startswith("confirm")}}
            if confirm is not None
            else {}
        ),
        **({"start": chosen} if chosen is not None else {}),
        "seconds": time.perf_counter() - began,
    }
