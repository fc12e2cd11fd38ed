"""Reward (eq. 19-22) and cost (eq. 13) as TensorDict transforms over the env's physical outputs."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, RewardSum, TransformedEnv
from torchrl.envs.transforms import Transform

from gridrl.envs.frequency_env import production_cost_per_h

REWARD_VARIANTS = ("strict", "paper")
C_SYS_KEYS = ("loss_mw", "production_cost_per_h")  # eq. 19: system losses or production cost
#: C_sys a safe decision may reach, as a multiple of the nominal operating point's (loads up to 110 %
#: and a re-dispatch away from the nominal dispatch): eq. 22 keeps safe rewards positive up to it
C_SYS_MARGIN = 1.5
#: MW of C_sys one MW of shed load costs in eq. 22 (``FrequencyControlReward``'s default)
SHED_WEIGHT = 10.0


def nominal_c_sys(problem, c_sys: str = "loss_mw") -> float:
    """Eq. 19's C_sys at the grid's nominal operating point (MW of losses or $/h of production cost)."""
    if c_sys == "loss_mw":
        return float(problem.nominal.result.loss_mw[0])
    return float(production_cost_per_h(problem.grid, problem.nominal.gen_p_mw[None])[0])


def max_shed_mw(problem) -> float:
    """The most demand eq. 18 can shed on ``problem``'s grid: every controllable load's sheddable share of its
    demand at the scenario's highest load scale."""
    g = problem.grid
    return float(g.sheddable_mw(problem.nominal.load_p_mw * g.scenario.load_scale_high).sum())


def safe_reward_floor(
    problem, e1: float = 1.0, e2: float = 100.0, c_sys: str = "loss_mw", shed_weight: float = SHED_WEIGHT
) -> float:
    """E1 - (C_SYS_MARGIN * C_sys(nominal) + shed_weight * max_shed_mw) / E2: the least eq. 22 pays a safe
    decision on this grid, however much it sheds (the shedding term: grids with controllable loads).

    An unsafe decision gets at most 0 (-D_overflow/E3 - D_p/E4), so this must be positive: the paper's
    E1 is "a positive offset coefficient which makes the reward positive when the conditions are met".
    With E1 too small for a grid's losses (E1 = 1, E2 = 100 on ieee118's 145 MW), a small overflow
    earns more than any safe decision and plain SAC learns to overflow.
    """
    worst = C_SYS_MARGIN * nominal_c_sys(problem, c_sys) + float(shed_weight) * max_shed_mw(problem)
    return float(e1) - worst / float(e2)


class _StepSignal(Transform):
    """A per-step signal (``out_keys[0]``) computed by ``compute`` from the env's physical outputs
    after each step; resets pass through (nothing has been done yet)."""

    def compute(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_keys[0], self.compute(next_tensordict))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict


class FrequencyControlReward(_StepSignal):
    """Eq. 22 on the state after the action.

    C_sys (eq. 19) is ``loss_mw`` (system losses, sum of p_from + p_to) or ``production_cost_per_h``;
    D_overflow (eq. 20) = sum over monitored elements of max(flow - limit, 0)^2 (MW^2);
    D_p (eq. 21) = |imbalance still taken up by primary response| (MW): what the re-dispatch and
    load shedding left uncovered of the lost power, losses included.

    Load shed (``shed_mw``, the demand eq. 18 shed) costs ``shed_weight`` units of C_sys per MW in the safe
    branch: beyond the paper, which asks to avoid shedding "unless necessary" without a cost; 10 MW of losses per
    MW shed ranks any shed MW above the losses it could save (a marginal loss factor is well below 1). The unsafe
    branch is eq. 22's as printed, so there shedding pays as it clears overflows and covers the imbalance (charged
    there too, a partial shed on the way to a feasible one only costs), and an unsafe decision still earns at most
    0, below every safe one however much it sheds (``safe_reward_floor`` counts the most that can be shed). 0 on
    grids without controllable loads, where the reward is eq. 22's.

    variant "paper": R = E1 - C_sys / E2 if D_overflow == 0 else -D_overflow / E3 - D_p / E4.
    variant "strict" (default): the positive branch also needs |delta f| <= the tolerance; otherwise
    R = -D_overflow / E3 - D_p / E4. As printed, eq. 22 pays the full positive reward to an action
    that clears the overflows but leaves the frequency unrecovered, so "paper" agents learn to ignore
    D_p whenever nothing overflows; "strict" makes the reward agree with the success criterion.
    A diverged power flow gets ``diverged_reward``.
    """

    def __init__(
        self,
        e1: float = 1.0,
        e2: float = 100.0,
        e3: float = 1.0e4,
        e4: float = 100.0,
        c_sys: str = "loss_mw",
        variant: str = "strict",
        freq_tolerance_hz: float = 0.02,
        diverged_reward: float = -10.0,
        shed_weight: float = SHED_WEIGHT,
    ):
        if variant not in REWARD_VARIANTS:
            raise ValueError(f"reward variant must be one of {REWARD_VARIANTS}, got {variant!r}")
        if c_sys not in C_SYS_KEYS:
            raise ValueError(f"c_sys must be 'loss_mw' or 'production_cost_per_h', got {c_sys!r}")
        super().__init__(
            in_keys=[c_sys, "overflow_mw", "imbalance_mw", "freq_dev_hz", "converged", "shed_mw"], out_keys=["reward"]
        )
        self.shed_weight = float(shed_weight)
        self.e1, self.e2, self.e3, self.e4 = e1, e2, e3, e4
        self.c_sys, self.variant = c_sys, variant
        self.freq_tolerance_hz = freq_tolerance_hz
        self.diverged_reward = diverged_reward

    def compute(self, td: TensorDictBase) -> torch.Tensor:
        c_sys = td.get(self.c_sys).double()
        d_overflow = td.get("overflow_mw").double().pow(2).sum(-1, keepdim=True)
        d_p = td.get("imbalance_mw").double().abs()
        ok = d_overflow == 0
        if self.variant == "strict":
            ok = ok & (td.get("freq_dev_hz").double().abs() <= self.freq_tolerance_hz)
        shed = td.get("shed_mw").double()
        reward = torch.where(
            ok,
            self.e1 - (c_sys + self.shed_weight * shed) / self.e2,
            -d_overflow / self.e3 - d_p / self.e4,
        )
        reward = torch.where(td.get("converged"), reward, torch.full_like(reward, self.diverged_reward))
        return reward.float()

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        return reward_spec


class OverflowCost(_StepSignal):
    """Eq. 13's per-step cost: the number of monitored elements above their limit after the action.

    Written under ``"cost"`` (TorchRL's Safety-Gymnasium convention) in the reward spec beside
    ``reward``, so that ``RewardSum`` sums it into ``episode_cost``. A diverged power flow costs
    ``diverged_cost`` (default: every monitored element).
    """

    def __init__(self, diverged_cost: float | None = None):
        super().__init__(in_keys=["overflow_count", "converged"], out_keys=["cost"])
        self.diverged_cost = diverged_cost

    def compute(self, td: TensorDictBase) -> torch.Tensor:
        count = td.get("overflow_count").float()
        penalty = self.diverged_cost if self.diverged_cost is not None else float(td.get("overflow_mw").shape[-1])
        return torch.where(td.get("converged"), count, torch.full_like(count, penalty))

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec["cost"] = Unbounded(
            shape=reward_spec["reward"].shape, dtype=torch.float32, device=reward_spec.device
        )
        return reward_spec


def make_env(base_env, reward: dict | None = None, diverged_cost: float | None = None) -> TransformedEnv:
    """The standard stack: reward (eq. 22), cost (eq. 13), episode sums ``episode_reward``/``episode_cost``."""
    reward = dict(reward or {})
    reward.setdefault("freq_tolerance_hz", base_env.problem.freq_tolerance_hz)
    return TransformedEnv(
        base_env,
        Compose(
            FrequencyControlReward(**reward),
            OverflowCost(diverged_cost=diverged_cost),
            RewardSum(in_keys=["reward", "cost"], out_keys=["episode_reward", "episode_cost"]),
        ),
    )
