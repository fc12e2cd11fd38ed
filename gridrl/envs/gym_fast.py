"""The gymnasium env's batch-1 path: one snapshot stepped in NumPy, one power-flow call per solve.

``SingleSnapshotEnv`` does for one env what ``make_env(FrequencyControlEnv(...))`` does at batch 1 (eq. 18, the
power flow, the reward of ``FrequencyControlReward``, the cost of ``OverflowCost``, the observation of
``observation_vector``, the reset to the next snapshot) with the same numbers, on the TorchRL env's own objects:
its ``ControlProblem`` and ``PowerFlowEngine`` (the engine's one-row sweep, solved in the TorchRL env's order, so
that the solver's history and with it every result is bitwise the same), its sampler's block starts, its dataset
arrays and its random generator (the same seed gives the same snapshots). What it leaves out is the TensorDict
traffic around a power flow and the bookkeeping of a batch.

The one-row pieces (state, power flow, sampling, eq. 18) are in ``gridrl.envs.gym_rows``; ``tests/test_gym_fast.py``
holds the whole env to the TorchRL env, bit for bit.

Power flows: a step solves one. A reset solves, with the sampler, two (the pre-disturbance state, whose solved
outputs are the setpoints, and the post-disturbance state the agent observes; the sampler's third solve, the
benchmark's, labels ``benchmark_loss_mw``, which the gymnasium env does not report, and leaves the other solves'
results unchanged); with a dataset that stores its post-disturbance states none, with one that does not one.
"""

from __future__ import annotations

import numpy as np
import torch

from gridrl.envs.frequency_env import FrequencyControlEnv, production_cost_per_h
from gridrl.envs.gym_rows import Redispatch, RowResult, RowSampler, RowSolver, RowState
from gridrl.envs.transforms import FrequencyControlReward, OverflowCost
from gridrl.grid.model import LIMIT_TOLERANCE_MW
from gridrl.scenarios.dataset import RESULT_FIELDS
from gridrl.scenarios.problem import ControlProblem

#: the stored post-disturbance fields a reset reads (``RESULT_FIELDS`` and ``converged`` less what no output shows)
STORED_FIELDS = tuple(f for f in RESULT_FIELDS if f != "branch_q_to_mvar") + ("converged",)
#: what ``info`` carries after reset and every step (``GymFrequencyControlEnv``)
INFO_KEYS = (
    "cost",
    "solved",
    "converged",
    "freq_dev_hz",
    "imbalance_mw",
    "loss_mw",
    "shed_mw",
    "overflow_count",
    "monitored_loading_frac",
    "bus_vm_pu",
    "bus_va_deg",
    "bus_p_inj_mw",
    "bus_q_inj_mvar",
    "branch_p_from_mw",
    "branch_p_to_mw",
    "gen_p_mw",
    "gen_q_mvar",
)
#: the info entries that are vectors (float64 copies of the TorchRL env's float32 values), in ``INFO_KEYS`` order
INFO_VECTOR_KEYS = INFO_KEYS[INFO_KEYS.index("monitored_loading_frac") :]


class Emitted:
    """What one solved state gives the gymnasium env, rounded to float32 as the TorchRL env emits it: the
    observation, the info entries (vectors as float64 arrays, scalars as Python numbers), and the overflow (MW),
    C_sys (eq. 19: losses or production cost) and flags that reward and cost read."""

    __slots__ = ("observation", "info", "overflow_mw", "c_sys", "solved", "converged")

    def __init__(self, observation, info, overflow_mw, c_sys, solved, converged):
        self.observation, self.info, self.overflow_mw = observation, info, overflow_mw
        self.c_sys, self.solved, self.converged = c_sys, solved, converged


class RowOutputs:
    """Observation, info, reward and cost of a solved row, with the TorchRL env's numbers.

    One float64 block holds the observation (``observation_vector``'s layout; one division by a vector of
    divisors, the case's base for P, Q and the primary response, the limits for the monitored flows, 1
    elsewhere, is its arithmetic), the info vectors (the observation's loading tail is the first), the overflow
    and the info scalars. One cast to float32 is ``FrequencyControlEnv._emit``'s; reward and cost are
    ``FrequencyControlReward.compute`` and ``OverflowCost.compute`` on those float32 values, in double.
    """

    def __init__(self, problem: ControlProblem, reward: FrequencyControlReward, cost: OverflowCost):
        g = problem.grid
        self.problem, self.grid, self.reward_fn = problem, g, reward
        self.limit_mw = problem.limit_mw
        self.tolerance_hz = problem.freq_tolerance_hz
        n_mon, n_bus, n_br, n_gen = g.n_monitored, g.n_bus, g.n_branch, g.n_gen
        self.n_obs = n_bus + 2 * n_br + 2 * n_gen + 2 + n_mon
        loading = self.n_obs - n_mon
        widths = (n_mon, n_bus, n_bus, n_bus, n_bus, n_br, n_br, n_gen, n_gen)
        self.vectors, start = [], 0
        for key, width in zip(INFO_VECTOR_KEYS, widths):
            self.vectors.append((key, slice(start, start + width)))
            start += width
        self.vector_block = slice(loading, loading + start)
        self.overflow = slice(self.vector_block.stop, self.vector_block.stop + n_mon)
        self.production_cost = reward.c_sys == "production_cost_per_h"
        self.sheds = len(g.controllable_loads) > 0
        # the observation's primary response and frequency, and the info scalars (frequency, imbalance, losses,
        # shed, production cost), written into the block as (1, k) pieces
        self.obs_scalars = np.zeros((1, 2))
        self.info_scalars = np.zeros((1, 5 if self.production_cost else 4))
        self.block = np.zeros(self.overflow.stop + self.info_scalars.shape[1])
        self.divisor = np.ones_like(self.block)
        self.divisor[n_bus : n_bus + 2 * n_br + 2 * n_gen + 1] = g.base_mva
        self.divisor[loading : self.n_obs] = problem.limit_mw
        # unit limits as Grid.units_outside_limits checks them, out-of-service units never outside
        self.p_low_mw = np.where(g.gen_in_service, g.gen_p_min_mw - LIMIT_TOLERANCE_MW, -np.inf)
        self.p_high_mw = np.where(g.gen_in_service, g.gen_p_max_mw + LIMIT_TOLERANCE_MW, np.inf)
        self.diverged_cost = float(np.float32(cost.diverged_cost if cost.diverged_cost is not None else n_mon))
        self.diverged_reward = float(np.float32(reward.diverged_reward))
        self.squared = np.zeros((1, n_mon))
        self.squared_t = torch.from_numpy(self.squared)  # shares memory: torch's reduction of the squared overflow

    def emit(self, res: RowResult, setpoint_mw: np.ndarray, shed_mw: np.ndarray) -> Emitted:
        flow = self.problem.monitored_flow_mw(res)
        excess = flow - self.limit_mw
        count = int(np.count_nonzero(excess > 0.0))  # flow > limit
        converged, primary, freq = res.converged, res.primary_response_mw, res.freq_dev_hz
        solved = (
            converged
            and count == 0
            and abs(freq) <= self.tolerance_hz
            and not ((setpoint_mw < self.p_low_mw).any() or (setpoint_mw > self.p_high_mw).any())
        )
        obs_scalars, info_scalars = self.obs_scalars, self.info_scalars
        obs_scalars[0, 0], obs_scalars[0, 1] = primary, freq
        info_scalars[0, 0], info_scalars[0, 1], info_scalars[0, 2] = freq, primary, res.loss_mw
        # as the TorchRL env sums its rows (zeros where no load can be shed)
        info_scalars[0, 3] = shed_mw.sum(axis=1)[0] if self.sheds else 0.0
        if self.production_cost:
            info_scalars[0, 4] = production_cost_per_h(self.grid, res.gen_p_mw)[0]
        block = self.block
        vm, p_from, gen_p, gen_q = res.bus_vm_pu, res.branch_p_from_mw, res.gen_p_mw, res.gen_q_mvar
        np.concatenate(
            [
                vm,
                p_from,
                res.branch_q_from_mvar,
                gen_p,
                gen_q,
                obs_scalars,
                flow,
                vm,
                res.bus_va_deg,
                res.bus_p_inj_mw,
                res.bus_q_inj_mvar,
                p_from,
                res.branch_p_to_mw,
                gen_p,
                gen_q,
                np.maximum(excess, 0.0),
                info_scalars,
            ],
            axis=1,
            out=block[None],
        )
        np.divide(block, self.divisor, out=block)
        block32 = block.astype(np.float32)
        vectors = block32[self.vector_block].astype(np.float64)
        freq32, imbalance32, loss32, shed32, *c_sys32 = block32[self.overflow.stop :].tolist()
        info = {
            "cost": 0.0,
            "solved": solved,
            "converged": converged,
            "freq_dev_hz": freq32,
            "imbalance_mw": imbalance32,
            "loss_mw": loss32,
            "shed_mw": shed32,
            "overflow_count": count,
        }
        for key, cols in self.vectors:
            info[key] = vectors[cols]
        c_sys = c_sys32[0] if c_sys32 else loss32
        return Emitted(block32[: self.n_obs].copy(), info, block32[self.overflow], c_sys, solved, converged)

    def reward(self, out: Emitted) -> float:
        """``FrequencyControlReward.compute`` of one emitted row (float32 values, double arithmetic, a float32
        result); a sum of two or more squared overflows is torch's, whose reduction order it is."""
        r = self.reward_fn
        if not out.converged:
            return self.diverged_reward
        info, overflow = out.info, out.overflow_mw
        over = np.flatnonzero(overflow)
        if len(over) == 0:
            d_overflow = 0.0
        elif len(over) == 1:
            d_overflow = float(overflow[over[0]])
            d_overflow *= d_overflow
        else:
            squared = self.squared
            np.copyto(squared[0], overflow)
            np.multiply(squared, squared, out=squared)
            d_overflow = float(self.squared_t.sum(-1, keepdim=True))
        ok = d_overflow == 0 and (r.variant != "strict" or abs(info["freq_dev_hz"]) <= r.freq_tolerance_hz)
        shed = info["shed_mw"]
        if ok:
            value = r.e1 - (out.c_sys + r.shed_weight * shed) / r.e2
        else:
            value = -d_overflow / r.e3 - abs(info["imbalance_mw"]) / r.e4
        return float(np.float32(value))

    def cost(self, out: Emitted) -> float:
        """``OverflowCost.compute`` of one emitted row."""
        return float(out.info["overflow_count"]) if out.converged else self.diverged_cost


class SingleSnapshotEnv:
    """One ``FrequencyControlEnv`` row with its reward and cost, stepped without TensorDicts.

    Args:
        base: the TorchRL env (batch size ``()``): its problem, engine, sampler, dataset arrays and random
            generator (read at every reset: ``base.set_seed`` reseeds this env too, then ``reseed()`` restarts
            the dataset cursor); not its per-row state, cursor or ``snapshot_state`` (the row lives in ``row``).
        reward, cost: the ``FrequencyControlReward`` and ``OverflowCost`` of the env's transform stack.

    ``reset()`` and ``step(action)`` answer as ``gymnasium.Env``'s; episodes end as the TorchRL env's do
    (solved, diverged, or ``max_steps`` actions), for any ``max_steps``.
    """

    def __init__(self, base: FrequencyControlEnv, reward: FrequencyControlReward, cost: OverflowCost):
        if base.n_envs != 1 or len(base.batch_size):
            raise ValueError(f"SingleSnapshotEnv steps one env, not a batch of {tuple(base.batch_size)}")
        self.base = base
        self.solver = RowSolver(base.problem.engine)
        self.sampler = RowSampler(base._sampler, self.solver)
        self.redispatch = Redispatch(base.problem, base.action_mode)
        self.outputs = RowOutputs(base.problem, reward, cost)
        self.row = RowState.empty(base.grid)
        self.n_actions, self.max_steps = base.n_actions, base.max_steps
        self.cursor = base._cursor
        self.stored = base._snapshots
        self.has_post = self.stored is not None and ("post", "bus_vm_pu") in self.stored
        # the stored post-disturbance fields in STORED_FIELDS order (``_draw_stored`` slices one row of each)
        self.post = [self.stored["post", f] for f in STORED_FIELDS] if self.has_post else None

    def reseed(self) -> None:
        """Restart the dataset cursor, as ``FrequencyControlEnv.set_seed`` restarts its own."""
        self.cursor = self.base._cursor

    def _draw_stored(self) -> RowResult | None:
        """The next dataset snapshot into ``row``, drawn as ``FrequencyControlEnv._draw`` draws it; its stored
        post-disturbance state, None where the dataset holds none."""
        base, row, snap = self.base, self.row, self.stored
        n_data = base.dataset.batch_size[0]
        if base.sequential:
            i = self.cursor % n_data
            self.cursor = (self.cursor + 1) % n_data
        else:
            i = int(base._rng.integers(0, n_data))  # the same draw as one of size 1, from the same stream
        row.setpoint_mw[0] = snap["gen_setpoint_mw"][i]
        row.load_p_mw[0] = snap["load_p_mw"][i]
        row.load_q_mvar[0] = snap["load_q_mvar"][i]
        row.hvdc_p_mw[0] = snap["hvdc_p_mw"][i]
        row.branch_outage[0] = snap["branch_outage"][i]
        row.shed_mw[:] = 0.0
        if not self.has_post:
            return None
        vm, va, p_inj, q_inj, p_from, q_from, p_to, gen_p, gen_q, loss, primary, freq, converged = (
            field[i : i + 1] for field in self.post
        )
        # the stored state as result_from_arrays reads it (float64): the flows for the monitored flows' sums,
        # the rest is cast exactly where the outputs copy it
        return RowResult(
            vm,
            va,
            p_inj,
            q_inj,
            p_from.astype(np.float64),
            q_from,
            p_to.astype(np.float64),
            gen_p.astype(np.float64),
            gen_q,
            float(loss[0]),
            float(primary[0]),
            float(freq[0]),
            bool(converged[0]),
        )

    def reset(self) -> tuple[np.ndarray, dict]:
        """The next snapshot: (observation, info with ``cost`` 0)."""
        row = self.row
        row.steps = 0
        if self.stored is None:
            res = self.sampler.draw(self.base._rng, row)
        else:
            res = self._draw_stored()
            if res is None:
                res = self.solver.solve(row.inputs(), self.solver.engine.v_init)
        row.imbalance_mw = res.primary_response_mw
        out = self.outputs.emit(res, row.setpoint_mw, row.shed_mw)
        return out.observation, out.info

    def action(self, action) -> np.ndarray:
        """(1, n_actions) float64 action in [-1, 1] from the agent's, refused as ``validate_action`` refuses."""
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (self.n_actions,) or not np.isfinite(a).all():
            self.base.validate_action(torch.as_tensor(a))  # raises, naming what is wrong
        a = a.astype(np.float64).reshape(1, -1)
        np.maximum(a, -1.0, out=a)  # np.clip's
        return np.minimum(a, 1.0, out=a)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        row = self.row
        self.redispatch.apply(self.action(action), row)
        row.steps += 1
        res = self.solver.solve(row.inputs(), self.solver.engine.v_init)
        row.imbalance_mw = res.primary_response_mw
        outputs = self.outputs
        out = outputs.emit(res, row.setpoint_mw, row.shed_mw)
        out.info["cost"] = outputs.cost(out)
        # the decision horizon is terminal, as in FrequencyControlEnv._step
        terminated = out.solved or not out.converged or row.steps >= self.max_steps
        return out.observation, outputs.reward(out), terminated, False, out.info
