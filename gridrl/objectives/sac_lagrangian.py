"""Safety-constrained soft actor-critic (SSAC): SAC with a cost critic and a Lagrange multiplier."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.sac import SACLoss, compute_rsample_log_prob
from torchrl.objectives.utils import _cache_values, _vmap_func, distance_loss

from gridrl.objectives.lagrange import (
    FixedLagrangeMultiplier,
    GradientLagrangeMultiplier,
    LagrangeMultiplier,
    PIDLagrangeMultiplier,
    ProjectedLagrangeMultiplier,
)

__all__ = ["COST_ESTIMATES", "LAGRANGE_UPDATERS", "SACLagrangianLoss", "discounted_cost_limit"]

COST_ESTIMATES = ("critic", "episodes")
LAGRANGE_UPDATERS = ("projected", "gradient", "pid", "fixed")


def discounted_cost_limit(cost_limit: float, horizon: int, gamma: float) -> float:
    r"""Discounted episode cost budget :math:`\bar C = \frac{1 - \gamma^T}{1 - \gamma} \bar c`.

    Args:
        cost_limit (float): per-step cost limit :math:`\bar c`.
        horizon (int): episode horizon :math:`T`.
        gamma (float): discount factor; ``gamma == 1`` gives ``T * cost_limit``.
    """
    if gamma == 1.0:
        return horizon * cost_limit
    return (1.0 - gamma**horizon) / (1.0 - gamma) * cost_limit


class SACLagrangianLoss(SACLoss):
    r"""Safety-constrained SAC loss: SAC plus a cost critic and a Lagrange multiplier.

    Solves :math:`\max_\pi \mathbb{E}[\sum_t \gamma^t (r_t + \alpha \mathcal{H}_t)]`
    subject to :math:`J_c = \mathbb{E}[\sum_t \gamma^t c_t] \le \bar C`, with
    :math:`\bar C = \frac{1 - \gamma^T}{1 - \gamma} \bar c`, through the Lagrangian
    :math:`L = J_r + \lambda (\bar C - J_c)`, :math:`\lambda \ge 0`.

    On top of every :class:`~torchrl.objectives.SACLoss` term (SAC v1 when a
    ``value_network`` is given, v2 otherwise) it computes:

    - ``loss_cost_qvalue``: TD(0) regression of ``num_cost_qvalue_nets`` cost
      critics :math:`Q_c^j(s, a)` onto
      :math:`y_c = c + \gamma (1 - \text{terminated}) \max_j Q^j_{c,\text{target}}(s', a')`,
      :math:`a' \sim \pi(\cdot|s')`, with no entropy term. :math:`\gamma` is the
      discount of the loss's value estimator (``loss.value_estimator.gamma``, set
      with :meth:`make_value_estimator`); the cost target is always one-step TD,
      whatever estimator the reward critic uses. Every cost critic is trained on
      the full batch, in both SAC versions.
    - ``loss_actor``: the SAC actor loss plus :math:`\lambda Q_c(s, \tilde a)`,
      where :math:`\tilde a` is the *same* reparameterised sample the reward critic
      scores and :math:`Q_c = \max_j Q_c^j` (the twin **maximum**: pessimistic for a
      cost, as the twin minimum is for a reward). :math:`\lambda` and the cost
      critic parameters are detached in this term, so it only trains the actor.
      With ``normalize_actor_loss=True`` the whole actor loss is divided by
      :math:`1 + \lambda` (OmniSafe), keeping its scale bounded as
      :math:`\lambda` grows.
    - ``loss_lagrange``: the multiplier's update term for the violation
      :math:`J_c - \bar C` (detached). For the gradient multiplier it is
      :math:`-\lambda (J_c - \bar C)`, whose gradient reaches :math:`\lambda` only;
      for the PID multiplier it is a constant zero. No other ``loss_*`` entry
      depends on :math:`\lambda` through the graph, so summing every ``loss_*``
      entry into one backward pass is correct.

    :math:`J_c` is estimated (``cost_estimate``) either as the batch mean of
    :math:`\max_j Q_c^j(s, \tilde a)` (``"critic"``, held to :math:`\bar C`) or as the mean cost
    of the last ``episode_cost_window`` finished episodes passed to
    :meth:`record_episode_costs` (``"episodes"``, OmniSafe style, held to :math:`T \bar c`). With
    one-step episodes the second is the observed constraint value itself, unbiased; the critic's
    twin maximum reads above zero for a zero-cost policy and biases ``lambda`` upwards. Until an episode
    has been recorded, the ``"episodes"`` estimate is ``nan`` and the multiplier is
    left unchanged (zero violation).

    **What the training loop must do each optimisation step** (the usual TorchRL
    SAC loop, nothing more is required)::

        td_loss = loss(batch)
        sum(v for k, v in td_loss.items() if k.startswith("loss_")).backward()
        optim.step(); optim.zero_grad()       # optim over loss.parameters()
        target_updater.step()                 # SoftUpdate(loss, tau=...)
        # and, with cost_estimate="episodes", whenever episodes finish:
        loss.record_episode_costs(episode_costs)

    - The gradient multiplier is a parameter of the loss: the optimiser step on
      ``loss_lagrange`` *is* its update (eq. 16). Use
      ``torch.optim.<Optim>(loss.optimizer_param_groups(), lr=...)`` to give it its
      own step size ``lagrange_lr``; with plain ``loss.parameters()`` it uses the
      optimiser's learning rate. Its projection onto :math:`\lambda \ge 0` is
      applied at the start of every forward pass; calling
      :meth:`project_lagrange_` right after ``optim.step()`` is optional (it only
      makes the stored parameter non-negative between steps).
    - The PID multiplier is stepped inside :meth:`forward` when the loss is in
      training mode (``loss.train()``, the default), once per forward pass. Call
      ``loss.eval()`` around forward passes that must not update it (logging,
      validation). Its gains act per optimisation step.

    The :math:`\lambda` used by a forward pass (``lagrange`` in the output) is the
    value *before* that pass's update.

    Args:
        actor_network (ProbabilisticTensorDictSequential): stochastic actor.
        qvalue_network (TensorDictModule or list of TensorDictModule): reward
            critic :math:`Q(s, a)`, as in :class:`~torchrl.objectives.SACLoss`.
        value_network (TensorDictModule, optional): :math:`V(s)` for SAC v1.
            Defaults to ``None`` (SAC v2).

    Keyword Args:
        cost_limit (float): per-step cost limit :math:`\bar c`. Stored as the buffer
            ``cost_limit``, which can be rescheduled with ``loss.cost_limit = x``.
        cost_horizon (int): episode horizon :math:`T` used for :math:`\bar C`.
        cost_qvalue_network (TensorDictModule, optional): cost critic
            :math:`Q_c(s, a)`, reading the same ``in_keys`` as ``qvalue_network``
            and writing ``"state_action_cost_value"`` (the ``state_action_cost_value``
            tensor key). If ``None`` (default), ``qvalue_network`` is deep-copied,
            its parameters are reset and its output key is renamed.
        num_cost_qvalue_nets (int, optional): number of cost critics. Defaults to ``2``.
        lagrange_init (float, optional): initial :math:`\lambda \ge 0`. Defaults to ``0.0``.
        lagrange_updater (str or LagrangeMultiplier, optional): ``"gradient"``
            (:class:`~gridrl.objectives.GradientLagrangeMultiplier`), ``"pid"``
            (:class:`~gridrl.objectives.PIDLagrangeMultiplier`) or an instance, in
            which case ``lagrange_init``, ``lagrange_lr``, ``lagrange_max`` and the
            PID gains are ignored. Defaults to ``"gradient"``.
        lagrange_lr (float, optional): step size :math:`\sigma` of the gradient
            multiplier, used by :meth:`optimizer_param_groups`. Defaults to ``None``
            (the optimiser's learning rate).
        lagrange_max (float, optional): upper bound on :math:`\lambda`. Defaults to ``None``.
        pid_kp, pid_ki, pid_kd (float, optional): PID gains. Default to ``0.1``,
            ``0.01`` and ``0.01``.
        cost_estimate (str, optional): ``"critic"`` or ``"episodes"``. Defaults to
            ``"critic"``.
        episode_cost_window (int, optional): number of most recent recorded episode
            costs averaged by the ``"episodes"`` estimate. Defaults to ``10``.
        normalize_actor_loss (bool, optional): divide the actor loss by
            :math:`1 + \lambda`. Defaults to ``False``.
        **sac_kwargs: every other :class:`~torchrl.objectives.SACLoss` keyword
            argument (``num_qvalue_nets``, ``loss_function`` (also used for the cost
            critic), ``alpha_init``, ``fixed_alpha``, ``target_entropy``,
            ``separate_losses``, ``reduction``, ...).

    Input tensordict (batch shape ``B``): the :class:`~torchrl.objectives.SACLoss`
    entries (``action``, actor / critic ``in_keys`` and their ``("next", ...)``
    counterparts, ``("next", "reward")``, ``("next", "done")``,
    ``("next", "terminated")``, all ``[*B, 1]`` for scalars) plus
    ``("next", "cost")`` of shape ``[*B, 1]``: the cost :math:`c_t \ge 0` of the
    transition.

    Output tensordict (``batch_size=[]`` when ``reduction`` is ``"mean"`` or
    ``"sum"``; every entry is a scalar):

    - ``loss_actor``, ``loss_qvalue``, ``loss_value`` (v1 only), ``loss_alpha``,
      ``alpha``, ``entropy``: as in :class:`~torchrl.objectives.SACLoss`
      (``loss_actor`` includes the cost term);
    - ``loss_cost_qvalue``: cost critic TD loss;
    - ``loss_lagrange``: multiplier update term (see above);
    - ``lagrange``: :math:`\lambda` used in this pass (detached);
    - ``cost_estimate``: :math:`J_c` (detached; ``nan`` when unavailable);
    - ``cost_budget``: what the estimate is held to (:attr:`cost_budget`).

    With ``reduction="none"`` the ``loss_*`` entries have shape ``B``
    (``loss_lagrange`` is broadcast) and the scalar entries follow SACLoss's
    ``scalar_output_mode``.

    Examples:
        >>> loss = SACLagrangianLoss(actor, qvalue, cost_limit=0.1, cost_horizon=200)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> optim = torch.optim.Adam(loss.optimizer_param_groups(), lr=3e-4)
        >>> td_loss = loss(batch)   # batch holds ("next", "cost") besides SAC's keys
        >>> sum(v for k, v in td_loss.items() if k.startswith("loss_")).backward()
        >>> optim.step(); optim.zero_grad(); updater.step()
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """Configurable tensordict keys: those of :class:`~torchrl.objectives.SACLoss` plus the cost keys.

        Attributes:
            cost (NestedKey): the per-step cost, read under ``"next"``.
                Defaults to ``"cost"``.
            state_action_cost_value (NestedKey): the key the cost critic writes
                :math:`Q_c(s, a)` to. Defaults to ``"state_action_cost_value"``.
        """

        cost: NestedKey = "cost"
        state_action_cost_value: NestedKey = "state_action_cost_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _schedulable_buffers = frozenset({"cost_limit"})

    cost_qvalue_network: TensorDictModule
    cost_qvalue_network_params: TensorDictParams
    target_cost_qvalue_network_params: TensorDictParams
    lagrange_multiplier: LagrangeMultiplier

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        value_network: TensorDictModule | None = None,
        *,
        cost_limit: float,
        cost_horizon: int,
        cost_qvalue_network: TensorDictModule | None = None,
        num_cost_qvalue_nets: int = 2,
        lagrange_init: float = 0.0,
        lagrange_updater: str | LagrangeMultiplier = "gradient",
        lagrange_lr: float | None = None,
        lagrange_max: float | None = None,
        pid_kp: float = 0.1,
        pid_ki: float = 0.01,
        pid_kd: float = 0.01,
        cost_estimate: str = "critic",
        episode_cost_window: int = 10,
        normalize_actor_loss: bool = False,
        **sac_kwargs,
    ) -> None:
        if cost_limit < 0:
            raise ValueError(f"cost_limit must be non-negative, got {cost_limit}.")
        if int(cost_horizon) != cost_horizon or cost_horizon < 1:
            raise ValueError(f"cost_horizon must be a positive integer, got {cost_horizon}.")
        if num_cost_qvalue_nets < 1:
            raise ValueError(f"num_cost_qvalue_nets must be >= 1, got {num_cost_qvalue_nets}.")
        if cost_estimate not in COST_ESTIMATES:
            raise ValueError(f"cost_estimate must be one of {COST_ESTIMATES}, got {cost_estimate!r}.")
        if episode_cost_window < 1:
            raise ValueError(f"episode_cost_window must be >= 1, got {episode_cost_window}.")
        multiplier = self._make_multiplier(
            lagrange_updater,
            init=lagrange_init,
            lr=lagrange_lr,
            max_value=lagrange_max,
            kp=pid_kp,
            ki=pid_ki,
            kd=pid_kd,
        )

        super().__init__(actor_network, qvalue_network, value_network, **sac_kwargs)

        self.cost_horizon = int(cost_horizon)
        self.num_cost_qvalue_nets = num_cost_qvalue_nets
        self.cost_estimate = cost_estimate
        self.normalize_actor_loss = normalize_actor_loss
        device = self.log_alpha.device
        self.register_buffer("cost_limit", torch.tensor(float(cost_limit), device=device))
        self.register_buffer("_episode_costs", torch.zeros(episode_cost_window, device=device))
        self.register_buffer("_num_recorded_episodes", torch.zeros((), dtype=torch.long, device=device))
        self.lagrange_multiplier = multiplier.to(device)

        self._owns_cost_qvalue_network = cost_qvalue_network is None
        if cost_qvalue_network is None:
            cost_qvalue_network = self._copy_qvalue_network(qvalue_network)
        if sac_kwargs.get("separate_losses", False):
            shared_params = list(actor_network.parameters())
            if value_network is not None:
                shared_params += list(value_network.parameters())
        else:
            shared_params = None
        self.convert_to_functional(
            cost_qvalue_network,
            "cost_qvalue_network",
            num_cost_qvalue_nets,
            create_target_params=True,
            compare_against=shared_params,
        )
        # The vmap randomness was inferred before the cost critic existed.
        self._vmap_randomness = None
        self._make_vmap()
        self._set_in_keys()

    @staticmethod
    def _make_multiplier(updater, *, init, lr, max_value, kp, ki, kd) -> LagrangeMultiplier:
        if isinstance(updater, LagrangeMultiplier):
            return updater
        if updater == "gradient":
            return GradientLagrangeMultiplier(init=init, lr=lr, max_value=max_value)
        if updater == "pid":
            return PIDLagrangeMultiplier(kp=kp, ki=ki, kd=kd, init=init, max_value=max_value)
        if updater == "fixed":
            return FixedLagrangeMultiplier(init)
        if updater == "projected":
            if lr is None:
                raise ValueError("lagrange_updater='projected' needs lagrange_lr (the step size sigma of eq. 16).")
            return ProjectedLagrangeMultiplier(lr=lr, init=init, max_value=max_value)
        raise ValueError(
            f"lagrange_updater must be one of {LAGRANGE_UPDATERS} or a LagrangeMultiplier, got {updater!r}."
        )

    def _copy_qvalue_network(self, qvalue_network) -> TensorDictModule:
        if isinstance(qvalue_network, (list, tuple)):
            qvalue_network = qvalue_network[0]
        out_keys = list(getattr(qvalue_network, "out_keys", []))
        if len(out_keys) != 1 or type(qvalue_network).out_keys.fset is None:
            raise ValueError(
                "Cannot derive a cost critic from a q-value network without a single, "
                "settable out_key: pass cost_qvalue_network explicitly."
            )
        cost_network = copy.deepcopy(qvalue_network)
        cost_network.reset_parameters_recursive()
        cost_network.out_keys = [self.tensor_keys.state_action_cost_value]
        return cost_network

    def _make_vmap(self):
        super()._make_vmap()
        if "cost_qvalue_network" in self.__dict__:
            self._vmap_cost_qnetworkN0 = _vmap_func(
                self.cost_qvalue_network,
                (None, 0),
                randomness=self.vmap_randomness,
                pseudo_vmap=self.deactivate_vmap,
            )

    def _set_in_keys(self):
        super()._set_in_keys()
        keys = set(self._in_keys)
        keys.add(("next", self.tensor_keys.cost))
        cost_network = self.__dict__.get("cost_qvalue_network")
        if cost_network is not None:
            keys.update(cost_network.in_keys)
        self._in_keys = list(keys)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        cost_network = self.__dict__.get("cost_qvalue_network")
        if cost_network is not None and self._owns_cost_qvalue_network:
            cost_network.out_keys = [self.tensor_keys.state_action_cost_value]
        super()._forward_value_estimator_keys(**kwargs)

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = [
                *SACLoss.out_keys.fget(self),
                "loss_cost_qvalue",
                "loss_lagrange",
                "lagrange",
                "cost_estimate",
                "cost_budget",
            ]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    @property
    def discount(self) -> Tensor:
        """Discount of the loss's value estimator, shared by the reward and cost critics."""
        gamma = getattr(self.value_estimator, "gamma", None)
        if gamma is None:
            raise AttributeError(f"The value estimator {type(self.value_estimator).__name__} has no gamma.")
        return torch.as_tensor(gamma)

    @property
    def cost_limit_discounted(self) -> Tensor:
        r""":math:`\bar C = \frac{1 - \gamma^T}{1 - \gamma} \bar c` (scalar tensor)."""
        limit = discounted_cost_limit(float(self.cost_limit), self.cost_horizon, float(self.discount))
        return torch.tensor(limit, dtype=self.cost_limit.dtype, device=self.cost_limit.device)

    @property
    def lagrange(self) -> Tensor:
        r"""The current multiplier :math:`\lambda` (detached scalar)."""
        return self.lagrange_multiplier.value

    def project_lagrange_(self) -> None:
        r"""Project the multiplier onto :math:`[0, \lambda_{max}]` in place (also done by :meth:`forward`)."""
        self.lagrange_multiplier.project_()

    def optimizer_param_groups(self) -> list[dict]:
        """Parameter groups covering ``loss.parameters()``, the multiplier in its own group.

        The multiplier's group carries ``lagrange_lr`` when it was given; the other
        group uses the optimiser's default hyper-parameters.
        """
        multiplier_params = list(self.lagrange_multiplier.parameters())
        multiplier_ids = {id(p) for p in multiplier_params}
        groups = [{"params": [p for p in self.parameters() if id(p) not in multiplier_ids]}]
        if multiplier_params:
            if isinstance(self.lagrange_multiplier, GradientLagrangeMultiplier):
                groups.append(self.lagrange_multiplier.param_group())
            else:
                groups.append({"params": multiplier_params})
        return groups

    @torch.no_grad()
    def record_episode_costs(self, costs: Tensor) -> None:
        """Record the (undiscounted) costs :math:`\\sum_t c_t` of finished episodes, as TorchRL's
        ``RewardSum`` gives them under ``episode_cost``.

        Used by ``cost_estimate="episodes"``, which averages the last ``episode_cost_window``
        recorded values and compares them with the undiscounted budget :math:`T \\bar c`
        (:attr:`cost_budget`). With one-step episodes (the paper's setting) that mean is an unbiased
        estimate of :math:`J_c` under the collecting policy.

        Args:
            costs (Tensor): one cost per finished episode, any shape.
        """
        costs = torch.as_tensor(costs).detach().reshape(-1).to(self._episode_costs)
        if costs.numel() == 0:
            return
        window = self._episode_costs.numel()
        kept = costs[-window:]
        start = self._num_recorded_episodes + (costs.numel() - kept.numel())
        index = (start + torch.arange(kept.numel(), device=kept.device)) % window
        self._episode_costs[index] = kept
        self._num_recorded_episodes += costs.numel()

    @property
    def episode_cost_mean(self) -> Tensor:
        """Mean of the recorded episode costs in the window (``nan`` if none)."""
        count = int(min(int(self._num_recorded_episodes), self._episode_costs.numel()))
        if count == 0:
            return torch.full_like(self.cost_limit, float("nan"))
        return self._episode_costs[:count].mean()

    @property
    @_cache_values
    def _cached_detached_cost_qvalue_params(self):
        return self.cost_qvalue_network_params.detach()

    def _as_column(self, tensor: Tensor, like: Tensor) -> Tensor:
        # Accept [*B] as well as [*B, 1] per-transition scalars.
        if tensor.ndim == like.ndim - 1:
            tensor = tensor.unsqueeze(-1)
        return tensor

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        r"""SAC actor loss plus :math:`\lambda \max_j Q_c^j(s, \tilde a)` on the same sample :math:`\tilde a`.

        Returns:
            the reduced actor loss and a dict with ``"log_prob"`` (shape ``B``) and
            ``"cost_qvalue"`` (:math:`\max_j Q_c^j(s, \tilde a)`, shape ``B``), both detached.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            dist = self.actor_network.get_dist(tensordict)
            a_reparm, log_prob = compute_rsample_log_prob(dist)

        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, a_reparm)
        td_q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        min_qvalue = td_q.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)

        td_qc = tensordict.select(*self.cost_qvalue_network.in_keys, strict=False)
        td_qc.set(self.tensor_keys.action, a_reparm)
        td_qc = self._vmap_cost_qnetworkN0(td_qc, self._cached_detached_cost_qvalue_params)
        max_cost_qvalue = td_qc.get(self.tensor_keys.state_action_cost_value).max(0)[0].squeeze(-1)
        if log_prob.shape != min_qvalue.shape or log_prob.shape != max_cost_qvalue.shape:
            raise RuntimeError(
                f"Losses shape mismatch: {log_prob.shape}, {min_qvalue.shape} and {max_cost_qvalue.shape}"
            )
        lagrange = self.lagrange_multiplier.value
        loss_actor = self._alpha * log_prob - min_qvalue + lagrange * max_cost_qvalue
        if self.normalize_actor_loss:
            loss_actor = loss_actor / (1.0 + lagrange)
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        return loss_actor, {
            "log_prob": log_prob.detach(),
            "cost_qvalue": max_cost_qvalue.detach(),
        }

    def critic_values_at(
        self, tensordict: TensorDictBase, action: Tensor, reward: bool = True, cost: bool = True
    ) -> tuple[Tensor | None, Tensor | None]:
        r"""The critics' verdict on ``action`` in ``tensordict``'s states: per sample
        :math:`\min_i Q_i(s, a)` (``reward``) and :math:`\max_j Q_c^j(s, a)` (``cost``), None for a part not
        asked. The critics' parameters are detached, so gradients flow to ``action`` only (an actor improved on
        the learned critics, e.g. ``gridrl.training.greedy``)."""
        value = cost_value = None
        if reward:
            td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
            td_q.set(self.tensor_keys.action, action)
            td_q = self._vmap_qnetworkN0(td_q, self.qvalue_network_params.detach())
            value = td_q.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        if cost:
            td_qc = tensordict.select(*self.cost_qvalue_network.in_keys, strict=False)
            td_qc.set(self.tensor_keys.action, action)
            td_qc = self._vmap_cost_qnetworkN0(td_qc, self.cost_qvalue_network_params.detach())
            cost_value = td_qc.get(self.tensor_keys.state_action_cost_value).max(0)[0].squeeze(-1)
        return value, cost_value

    def _bootstraps_nothing(self, tensordict: TensorDictBase) -> bool:
        """Whether every transition of ``tensordict`` is terminal (one-step episodes: always), so that its TD(0)
        targets are its rewards and costs, without the next-state actor and target critics the general path
        evaluates only to mask them out."""
        terminated = tensordict.get(("next", self.tensor_keys.terminated), None)
        return terminated is not None and bool(terminated.all())

    def _terminal_target(self, tensordict: TensorDictBase, key: NestedKey) -> Tensor:
        value = tensordict.get(("next", key)).detach().float()
        return value.squeeze(-1) if value.ndim > 1 else value

    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        if self._bootstraps_nothing(tensordict):
            return self._terminal_target(tensordict, self.tensor_keys.reward)
        return super()._compute_target_v2(tensordict)

    def _compute_cost_target(self, tensordict: TensorDictBase) -> Tensor:
        if self._bootstraps_nothing(tensordict):
            return self._terminal_target(tensordict, self.tensor_keys.cost)
        with torch.no_grad():
            next_tensordict = tensordict.get("next").copy()
            with (
                set_exploration_type(ExplorationType.RANDOM),
                self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
            ):
                next_dist = self.actor_network.get_dist(next_tensordict)
                next_action, _ = compute_rsample_log_prob(next_dist)
            next_tensordict.set(self.tensor_keys.action, next_action)
            next_tensordict = self._vmap_cost_qnetworkN0(
                next_tensordict.select(*self.cost_qvalue_network.in_keys, strict=False),
                self.target_cost_qvalue_network_params,
            )
            next_cost_value = next_tensordict.get(self.tensor_keys.state_action_cost_value).max(0)[0]
            cost = self._as_column(tensordict["next", self.tensor_keys.cost], next_cost_value)
            terminated = self._as_column(tensordict["next", self.tensor_keys.terminated], next_cost_value)
            # where, not multiplication: terminal next-states may hold non-finite values.
            bootstrap = torch.where(terminated.bool(), torch.zeros_like(next_cost_value), next_cost_value)
            gamma = self.discount.to(next_cost_value)
            return (cost.to(next_cost_value) + gamma * bootstrap).squeeze(-1)

    def cost_qvalue_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """TD(0) loss of the cost critics.

        Returns:
            the reduced loss (summed over the cost critics) and a dict with
            ``"td_error"``: the largest absolute TD error over the cost critics, shape ``B``.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        target = self._compute_cost_target(tensordict)
        td_qc = self._vmap_cost_qnetworkN0(
            tensordict.select(*self.cost_qvalue_network.in_keys, strict=False),
            self.cost_qvalue_network_params,
        )
        prediction = td_qc.get(self.tensor_keys.state_action_cost_value).squeeze(-1)
        loss = distance_loss(prediction, target.expand_as(prediction), loss_function=self.loss_function).sum(0)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        return loss, {"td_error": (prediction - target).abs().detach().max(0)[0]}

    @property
    def cost_budget(self) -> Tensor:
        r"""What the cost estimate is compared with: :math:`\bar C` (discounted, for the critic's
        :math:`Q_c`) or :math:`T \bar c` (for the undiscounted episode costs of ``"episodes"``)."""
        if self.cost_estimate == "critic":
            return self.cost_limit_discounted
        return self.cost_limit * self.cost_horizon

    def _estimate_cost(self, tensordict: TensorDictBase, cost_qvalue: Tensor) -> Tensor:
        if self.cost_estimate == "critic":
            return self._reduce_loss(cost_qvalue, tensordict=tensordict, reduction="mean")
        return self.episode_cost_mean

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.lagrange_multiplier.project_()
        lagrange = self.lagrange_multiplier.value
        if self._version == 1:
            loss_qvalue, value_metadata = self.qvalue_v1_loss(tensordict)
            loss_value, _ = self.value_loss(tensordict)
        else:
            loss_qvalue, value_metadata = self.qvalue_v2_loss(tensordict)
            loss_value = None
        # Same call order as SACLoss.forward (the cost terms come last), so that
        # for a given RNG seed the shared terms see the same random samples.
        loss_actor, metadata_actor = self.actor_loss(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        loss_alpha = self._reduce_loss(
            self._alpha_loss(log_prob=metadata_actor["log_prob"]),
            tensordict=tensordict,
            weights=weights,
        )
        tensordict.set(self.tensor_keys.priority, value_metadata["td_error"])
        loss_cost_qvalue, _ = self.cost_qvalue_loss(tensordict)
        if loss_actor.shape != loss_qvalue.shape or loss_actor.shape != loss_cost_qvalue.shape:
            raise RuntimeError(
                f"Losses shape mismatch: {loss_actor.shape}, {loss_qvalue.shape} and {loss_cost_qvalue.shape}"
            )

        cost_estimate = self._estimate_cost(tensordict, metadata_actor["cost_qvalue"]).detach()
        cost_limit = self.cost_budget
        has_estimate = not bool(torch.isnan(cost_estimate))
        violation = cost_estimate - cost_limit if has_estimate else torch.zeros_like(cost_limit)
        loss_lagrange = self.lagrange_multiplier.loss(violation)
        if self.training and has_estimate:
            self.lagrange_multiplier.step(violation)

        out = {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "loss_alpha": loss_alpha,
        }
        if self._version == 1:
            out["loss_value"] = loss_value
        out["loss_cost_qvalue"] = loss_cost_qvalue
        scalars = {
            "alpha": self._alpha,
            "entropy": -metadata_actor["log_prob"].mean(),
            "lagrange": lagrange,
            "cost_estimate": cost_estimate,
            "cost_budget": cost_limit,
        }
        if self.reduction == "none":
            out["loss_lagrange"] = loss_lagrange.expand(loss_actor.shape)
            td_out = TensorDict(out, batch_size=tensordict.batch_size)
            if self.scalar_output_mode == "non_tensor":
                for key, value in scalars.items():
                    td_out.set_non_tensor(key, value)
        else:
            out["loss_lagrange"] = loss_lagrange
            td_out = TensorDict({**out, **scalars}, batch_size=[])
        self._clear_weakrefs(
            tensordict,
            td_out,
            "actor_network_params",
            "qvalue_network_params",
            "value_network_params",
            "cost_qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
            "target_value_network_params",
            "target_cost_qvalue_network_params",
        )
        return td_out
