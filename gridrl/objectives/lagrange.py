"""Lagrange multiplier updaters for constrained (Lagrangian) RL losses.

The constrained problem ``max J_r  s.t.  J_c <= C_bar`` is relaxed into the
Lagrangian ``L(pi, lambda) = J_r + lambda * (C_bar - J_c)`` with ``lambda >= 0``.
The policy maximises ``L``; the multiplier minimises it, i.e. it rises while the
constraint violation ``J_c - C_bar`` is positive and decays towards zero
otherwise.

Every multiplier exposes the same interface, used by
:class:`~gridrl.objectives.SACLagrangianLoss`:

- :attr:`~LagrangeMultiplier.value`: the current ``lambda`` (detached, ``>= 0``);
- :meth:`~LagrangeMultiplier.loss`: a scalar whose gradient *descent* performs the
  multiplier's gradient update (zero, with no gradient, for non-gradient updaters);
- :meth:`~LagrangeMultiplier.step`: the non-gradient part of the update, applied
  once per training forward pass of the loss (a no-op for gradient updaters);
- :meth:`~LagrangeMultiplier.project_`: in-place projection of the state onto the
  feasible set ``lambda >= 0`` (a no-op where the state cannot leave it).

All state lives in parameters or buffers, so ``state_dict``/``load_state_dict``
checkpoint it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = [
    "LagrangeMultiplier",
    "GradientLagrangeMultiplier",
    "PIDLagrangeMultiplier",
    "FixedLagrangeMultiplier",
    "ProjectedLagrangeMultiplier",
]


def _check_non_negative(name: str, value: float | None) -> None:
    if value is not None and value < 0:
        raise ValueError(f"{name} must be non-negative, got {value}.")


class LagrangeMultiplier(nn.Module):
    """Base class of the Lagrange multiplier updaters.

    Args:
        max_value (float, optional): upper bound on ``lambda``. Defaults to ``None``
            (unbounded).
    """

    def __init__(self, max_value: float | None = None) -> None:
        super().__init__()
        _check_non_negative("max_value", max_value)
        self.max_value = max_value

    @property
    def value(self) -> Tensor:
        """The current multiplier ``lambda``: a detached scalar tensor, ``>= 0``."""
        raise NotImplementedError

    def loss(self, violation: Tensor) -> Tensor:
        """The multiplier's loss term for a constraint violation ``J_c - C_bar``.

        Args:
            violation (Tensor): scalar constraint violation. It is detached: the
                loss never sends gradients to whatever produced it.

        Returns:
            A scalar tensor whose gradient, if any, flows only to the multiplier.
        """
        raise NotImplementedError

    def step(self, violation: Tensor) -> None:
        """Non-gradient update from a scalar constraint violation (no-op by default)."""

    def project_(self) -> None:
        """Clamp the multiplier state in place onto ``[0, max_value]`` (no-op by default)."""

    def extra_repr(self) -> str:
        return f"value={self.value.item():.4g}, max_value={self.max_value}"


class GradientLagrangeMultiplier(LagrangeMultiplier):
    r"""Lagrange multiplier learnt by projected gradient descent on the dual.

    Implements :math:`\lambda^{k+1} = \max(0, \lambda^k - \sigma \, \partial L / \partial \lambda)`
    with :math:`\partial L / \partial \lambda = \bar C - J_c`: ``lambda`` rises
    while the constraint is violated.

    The multiplier is an unconstrained parameter ``raw_value`` (so that
    ``init=0.0`` is exactly representable, unlike a softplus or log
    parametrisation) that is projected onto ``[0, max_value]``:

    - :meth:`loss` returns ``-raw_value * violation.detach()``; a gradient
      descent step on it raises ``raw_value`` when ``violation > 0``;
    - after the optimiser step ``raw_value`` may be negative: :attr:`value`
      always reads ``clamp(raw_value, 0, max_value)``, and :meth:`project_`
      writes that clamp back into the parameter.
      :class:`~gridrl.objectives.SACLagrangianLoss` calls :meth:`project_` at the
      start of every forward pass, so the projection is never skipped even if the
      training loop does not call it.

    Args:
        init (float, optional): initial ``lambda``. Defaults to ``0.0``.
        lr (float, optional): step size :math:`\sigma` for the multiplier's
            optimiser parameter group (see :meth:`param_group`). ``None`` (default)
            uses the optimiser's learning rate.
        max_value (float, optional): upper bound on ``lambda``. Defaults to ``None``.

    Examples:
        >>> multiplier = GradientLagrangeMultiplier(init=0.0, lr=0.1)
        >>> optim = torch.optim.SGD([multiplier.param_group()], lr=1e-3)
        >>> multiplier.loss(torch.tensor(2.0)).backward()
        >>> optim.step(); multiplier.project_()
        >>> multiplier.value
        tensor(0.2000)
    """

    def __init__(
        self,
        init: float = 0.0,
        lr: float | None = None,
        max_value: float | None = None,
    ) -> None:
        super().__init__(max_value=max_value)
        _check_non_negative("init", init)
        _check_non_negative("lr", lr)
        if max_value is not None and init > max_value:
            raise ValueError(f"init={init} exceeds max_value={max_value}.")
        self.lr = lr
        self.raw_value = nn.Parameter(torch.tensor(float(init)))

    @property
    def value(self) -> Tensor:
        return self.raw_value.detach().clamp(min=0.0, max=self.max_value)

    def loss(self, violation: Tensor) -> Tensor:
        return -self.raw_value * violation.detach().to(self.raw_value)

    @torch.no_grad()
    def project_(self) -> None:
        self.raw_value.clamp_(min=0.0, max=self.max_value)

    def param_group(self) -> dict:
        """An optimiser parameter group holding ``raw_value`` with ``lr`` (if set)."""
        group = {"params": [self.raw_value]}
        if self.lr is not None:
            group["lr"] = self.lr
        return group


class _SteppedMultiplier(LagrangeMultiplier):
    """A multiplier held in a ``multiplier`` buffer, moved (if at all) by :meth:`step`, not by gradient
    (:meth:`loss` is a constant zero, so summing it with other losses is harmless)."""

    def __init__(self, init: float, max_value: float | None) -> None:
        super().__init__(max_value=max_value)
        _check_non_negative("init", init)
        if max_value is not None and init > max_value:
            raise ValueError(f"init={init} exceeds max_value={max_value}.")
        self.register_buffer("multiplier", torch.tensor(float(init)))

    @property
    def value(self) -> Tensor:
        return self.multiplier.clone()

    def loss(self, violation: Tensor) -> Tensor:
        return torch.zeros((), dtype=self.multiplier.dtype, device=self.multiplier.device)


class PIDLagrangeMultiplier(_SteppedMultiplier):
    r"""PID Lagrangian multiplier (Stooke, Achiam & Abbeel, 2020).

    Each :meth:`step` with violation :math:`e_k = J_c - \bar C` sets

    .. math::

        I_k &= \mathrm{clamp}(I_{k-1} + K_I e_k,\ 0,\ \lambda_{max}) \\
        D_k &= \max(0, e_k - e_{k-1}) \quad (D_1 = 0) \\
        \lambda_k &= \mathrm{clamp}(K_P e_k + I_k + K_D D_k,\ 0,\ \lambda_{max})

    The integral state :math:`I` already includes the gain :math:`K_I` (as in
    OmniSafe), so ``init`` is represented by :math:`I_0 = \lambda_0` even when
    ``ki == 0``. The derivative term only reacts to a *rising* violation
    (the cost limit being constant, :math:`e_k - e_{k-1} = J_{c,k} - J_{c,k-1}`).

    The multiplier is not learnt by gradient: :meth:`loss` returns a constant zero
    (no gradient), so summing it with other losses is harmless.

    Args:
        kp (float): proportional gain.
        ki (float): integral gain.
        kd (float): derivative gain.
        init (float, optional): initial ``lambda`` (and integral state). Defaults to ``0.0``.
        max_value (float, optional): upper bound on ``lambda`` and on the integral
            state (anti wind-up). Defaults to ``None``.

    State buffers (checkpointed): ``multiplier``, ``integral``,
    ``previous_violation`` and ``has_previous``.
    """

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        init: float = 0.0,
        max_value: float | None = None,
    ) -> None:
        for name, gain in (("kp", kp), ("ki", ki), ("kd", kd)):
            _check_non_negative(name, gain)
        super().__init__(init, max_value)
        self.kp = float(kp)
        self.ki = float(ki)
        self.kd = float(kd)
        self.register_buffer("integral", torch.tensor(float(init)))
        self.register_buffer("previous_violation", torch.tensor(0.0))
        self.register_buffer("has_previous", torch.tensor(False))

    @torch.no_grad()
    def step(self, violation: Tensor) -> None:
        error = violation.detach().to(self.multiplier).reshape(())
        self.integral.copy_((self.integral + self.ki * error).clamp(min=0.0, max=self.max_value))
        derivative = torch.where(
            self.has_previous,
            (error - self.previous_violation).clamp(min=0.0),
            torch.zeros_like(error),
        )
        self.previous_violation.copy_(error)
        self.has_previous.fill_(True)
        self.multiplier.copy_(
            (self.kp * error + self.integral + self.kd * derivative).clamp(min=0.0, max=self.max_value)
        )

    def extra_repr(self) -> str:
        return f"kp={self.kp}, ki={self.ki}, kd={self.kd}, " + super().extra_repr()


class FixedLagrangeMultiplier(_SteppedMultiplier):
    """A multiplier that never moves (plain SAC: ``lambda = 0`` whatever the costs).

    :meth:`loss` is a constant zero and :meth:`step` does nothing; the value is a buffer, so
    checkpoints carry it like the other updaters' state.

    Args:
        value (float, optional): the constant ``lambda``. Defaults to ``0.0``.
    """

    def __init__(self, value: float = 0.0) -> None:
        super().__init__(value, max_value=None)


class ProjectedLagrangeMultiplier(_SteppedMultiplier):
    r"""Eq. 16 as a plain projected step with its own rate :math:`\sigma`:
    :math:`\lambda \leftarrow \mathrm{clamp}(\lambda + \sigma (J_c - \bar C), 0, \lambda_{max})`.

    The step is proportional to the violation (unlike an Adam-stepped parameter, whose step is about
    its learning rate whatever the violation's size), so ``lambda`` rises fast under a large
    violation and, once the policy is safe (:math:`J_c = 0`), falls by :math:`\sigma \bar C` per
    update: back to 0 within :math:`\lceil \lambda / (\sigma \bar C) \rceil` updates, at most
    :math:`\lceil \lambda_{max} / (\sigma \bar C) \rceil`. Not learnt by gradient: :meth:`loss` is a
    constant zero and :meth:`step` applies the update once per training forward pass.

    Args:
        lr (float): the step size :math:`\sigma` (per unit of violation).
        init (float, optional): initial ``lambda``. Defaults to ``0.0``.
        max_value (float, optional): upper bound on ``lambda``. Defaults to ``None``.
    """

    def __init__(self, lr: float, init: float = 0.0, max_value: float | None = None) -> None:
        _check_non_negative("lr", lr)
        super().__init__(init, max_value)
        self.lr = float(lr)

    @torch.no_grad()
    def step(self, violation: Tensor) -> None:
        error = violation.detach().to(self.multiplier).reshape(())
        self.multiplier.copy_((self.multiplier + self.lr * error).clamp(min=0.0, max=self.max_value))

    def extra_repr(self) -> str:
        return f"lr={self.lr}, " + super().extra_repr()
