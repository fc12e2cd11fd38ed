"""The gymnasium env's batch-1 path: one snapshot stepped in NumPy, one power-flow call per solve.

``SingleSnapshotEnv`` does for one env what ``make_env(FrequencyControlEnv(...))`` does at batch 1 (eq. 18, the
power flow, the reward of ``FrequencyControlReward``, the cost of ``OverflowCost``, the observation of
``observation_vector``, the reset to the next snapshot) with the same numbers, on the TorchRL env's own objects:
its ``ControlProblem`` and ``PowerFlowEngine`` (the engine's one-row sweep, solved in the TorchRL env's order, so
that the solver's history and with it every result is bitwise the same), its sampler's block starts, its dataset
arrays and its random generator (the same seed gives the same snapshots). What it leaves out is the TensorDict
traffic around a power flow and the bookkeeping of a batch.

Three pieces mirror a batched function for one row, because the batched one costs more than a power flow at
batch 1: ``RowSolver.solve`` is ``PowerFlowEngine._solve_rows``'s reading of the solver's results,
``RowSampler.draw`` is ``SnapshotSampler.draw_inputs`` (the same random draws in the same order) and
``Redispatch`` is ``apply_redispatch`` (eq. 18). ``tests/test_gym_fast.py`` holds the whole env to the TorchRL
env, bit for bit, and ``Redispatch`` to ``apply_redispatch``.

Power flows: a step solves one. A reset solves, with the sampler, two (the pre-disturbance state, whose solved
outputs are the setpoints, and the post-disturbance state the agent observes; the sampler's third solve, the
benchmark's, labels ``benchmark_loss_mw``, which the gymnasium env does not report, and leaves the other solves'
results unchanged); with a dataset that stores its post-disturbance states none, with one that does not one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from gridrl.envs.frequency_env import FrequencyControlEnv, production_cost_per_h
from gridrl.envs.transforms import FrequencyControlReward, OverflowCost
from gridrl.grid.model import LIMIT_TOLERANCE_MW
from gridrl.powerflow import PowerFlowEngine, PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.dataset import RESULT_FIELDS
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler, flat_start, outage_candidates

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


@dataclass
class RowState:
    """The snapshot being stepped and what the actions did to it: (1, n) float64 arrays in case order.

    setpoint_mw (1, n_gen): dispatched setpoints; load_p_mw, load_q_mvar, shed_mw (1, n_load); hvdc_p_mw
    (1, n_hvdc); branch_outage (1,) (-1: none); net_load_p_mw: demand less what is shed, the power flow's;
    imbalance_mw: the primary response of the last solved state (what eq. 18's benchmark residual covers);
    steps: actions since the reset.
    """

    setpoint_mw: np.ndarray
    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    shed_mw: np.ndarray
    hvdc_p_mw: np.ndarray
    branch_outage: np.ndarray
    net_load_p_mw: np.ndarray
    imbalance_mw: float = 0.0
    steps: int = 0

    @classmethod
    def empty(cls, grid) -> RowState:
        return cls(
            setpoint_mw=np.zeros((1, grid.n_gen)),
            load_p_mw=np.zeros((1, grid.n_load)),
            load_q_mvar=np.zeros((1, grid.n_load)),
            shed_mw=np.zeros((1, grid.n_load)),
            hvdc_p_mw=np.zeros((1, len(grid.hvdc))),
            branch_outage=np.full(1, -1, dtype=np.int64),
            net_load_p_mw=np.zeros((1, grid.n_load)),
        )

    def inputs(self) -> PowerFlowInputs:
        """The row's power-flow inputs, as ``FrequencyControlEnv._inputs``."""
        np.subtract(self.load_p_mw, self.shed_mw, out=self.net_load_p_mw)
        return PowerFlowInputs(
            self.net_load_p_mw, self.load_q_mvar, self.setpoint_mw, self.hvdc_p_mw, self.branch_outage
        )


class RowResult:
    """A solved row as the outputs read it: (1, n) arrays (``PowerFlowResult``'s names and units, float64, or a
    dataset's stored float32 for the fields only copied into the observation) and the scalars as Python numbers."""

    __slots__ = (
        "bus_vm_pu",
        "bus_va_deg",
        "bus_p_inj_mw",
        "bus_q_inj_mvar",
        "branch_p_from_mw",
        "branch_q_from_mvar",
        "branch_p_to_mw",
        "gen_p_mw",
        "gen_q_mvar",
        "loss_mw",
        "primary_response_mw",
        "freq_dev_hz",
        "converged",
    )

    def __init__(self, vm, va, p_inj, q_inj, p_from, q_from, p_to, gen_p, gen_q, loss, primary, freq, converged):
        self.bus_vm_pu, self.bus_va_deg, self.bus_p_inj_mw, self.bus_q_inj_mvar = vm, va, p_inj, q_inj
        self.branch_p_from_mw, self.branch_q_from_mvar, self.branch_p_to_mw = p_from, q_from, p_to
        self.gen_p_mw, self.gen_q_mvar = gen_p, gen_q
        self.loss_mw, self.primary_response_mw, self.freq_dev_hz, self.converged = loss, primary, freq, converged

    @classmethod
    def of(cls, res: PowerFlowResult) -> RowResult:
        """The first row of a ``PowerFlowResult``."""
        return cls(
            res.bus_vm_pu[:1],
            res.bus_va_deg[:1],
            res.bus_p_inj_mw[:1],
            res.bus_q_inj_mvar[:1],
            res.branch_p_from_mw[:1],
            res.branch_q_from_mvar[:1],
            res.branch_p_to_mw[:1],
            res.gen_p_mw[:1],
            res.gen_q_mvar[:1],
            float(res.loss_mw[0]),
            float(res.primary_response_mw[0]),
            float(res.freq_dev_hz[0]),
            bool(res.converged[0]),
        )


class RowSolver:
    """One-row power flows on a ``PowerFlowEngine``'s own one-row sweep, bitwise ``engine.solve``'s numbers.

    The same sweep object (the engine's cached solver for one row, so that its history is the engine's), the
    same calls in the same order and the same arithmetic on the sweep's results as
    ``PowerFlowEngine._solve_rows``, chord rows that do not converge solved again with full Newton as
    ``_solve_chunk`` does; without the input validation, the chunking and the contingency masks of every call
    (built only when the row's outage changes).
    """

    def __init__(self, engine: PowerFlowEngine):
        g = engine.grid
        self.engine = engine
        self.key = (1, engine.chord)
        self.has_hvdc = len(g.hvdc) > 0
        self.n_bus, self.n_gen = g.n_bus, g.n_gen
        self._gen_off = np.flatnonzero(~engine._gen_on)
        self._neg_shunt_b_mvar = -engine._shunt_b_mvar
        # the engine's bus injections (a 0/1 sparse product of the branch results) as one weighted bincount over
        # its entries in its row order: the same sums in the same order
        flows = engine._injection_of_flows.tocsr()
        self._inj_bus = np.repeat(np.arange(flows.shape[0]), np.diff(flows.indptr))
        self._inj_flow = flows.indices.astype(np.int64)
        self._inj_size = flows.shape[0]
        self._masks: tuple | None = None  # the engine's record of the masks last set, when this solver set them
        self._masks_outage = -2

    def _set_outage(self, sweep, outage: int) -> None:
        e = self.engine
        last = e._sweep_masks.get(self.key)
        if last is not None and last is self._masks and outage == self._masks_outage:
            return
        line_mask = np.zeros((1, len(e._line_rows)), dtype=bool)
        trafo_mask = np.zeros((1, len(e._trafo_rows)), dtype=bool)
        if outage >= 0:
            (trafo_mask if e._is_trafo[outage] else line_mask)[0, e._branch_kind_pos[outage]] = True
        if last is None or not (np.array_equal(last[0], line_mask) and np.array_equal(last[1], trafo_mask)):
            if len(e._line_rows):
                sweep.set_contingency_lines(line_mask)
            if len(e._trafo_rows):
                sweep.set_contingency_trafos(trafo_mask)
            last = (line_mask, trafo_mask)
            e._sweep_masks[self.key] = last
        self._masks, self._masks_outage = last, outage

    def _compute(self, inputs: PowerFlowInputs, v_start: np.ndarray):
        """(sweep, (1, n_bus) complex voltages, their magnitudes) after solving ``inputs`` from ``v_start``; the
        voltages None where the row did not converge to finite ones."""
        e = self.engine
        sweep = e._sweep(self.key)
        sweep.nb_thread = e.n_threads
        sweep.modify_load_p(inputs.load_p_mw)
        sweep.modify_load_q(inputs.load_q_mvar)
        sweep.modify_gen_p(inputs.gen_p_mw)
        if self.has_hvdc:
            sweep.modify_sgen_p(inputs.hvdc_p_mw)
        self._set_outage(sweep, int(inputs.branch_outage[0]))
        sweep.compute(v_start, e.max_iter, e.tol)
        if not sweep.converged_mask()[0]:
            return sweep, None, None
        voltages = sweep.get_voltages()
        vm = np.abs(voltages)
        return (sweep, voltages, vm) if np.isfinite(vm).all() else (sweep, None, None)

    def _unconverged(self, inputs: PowerFlowInputs, v_start: np.ndarray) -> PowerFlowResult:
        """A row that did not converge: with the chord method solved again with full Newton, else zeros."""
        e = self.engine
        if e.chord:
            return e._solve_rows(inputs, v_start, e.n_threads, False)
        bus, branch, gen = (np.zeros((1, n)) for n in (self.n_bus, e.grid.n_branch, self.n_gen))
        zero = np.zeros(1)
        return PowerFlowResult(
            *(bus, bus, bus, bus, branch, branch, branch, branch, gen, gen, zero, zero, zero),
            converged=np.zeros(1, dtype=bool),
            n_iter=np.zeros(1, dtype=np.int64),
        )

    def gen_output(self, inputs: PowerFlowInputs, v_start: np.ndarray) -> tuple[bool, np.ndarray]:
        """(converged, (1, n_gen) generator outputs) of one row: what a pre-disturbance state gives its snapshot
        (outputs are zeros where it did not converge)."""
        sweep, voltages, _ = self._compute(inputs, v_start)
        if voltages is None:
            res = self._unconverged(inputs, v_start)
            return bool(res.converged[0]), res.gen_p_mw
        return True, sweep.get_gen_results()[:, :, 0]

    def solve(self, inputs: PowerFlowInputs, v_start: np.ndarray) -> RowResult:
        """The solved row, as ``engine.solve(inputs, v_start=v_start)`` solves it."""
        e = self.engine
        sweep, voltages, vm = self._compute(inputs, v_start)
        if voltages is None:
            return RowResult.of(self._unconverged(inputs, v_start))
        branch = sweep.compute_branch_results()
        gen = sweep.get_gen_results()
        inj = np.bincount(self._inj_bus, weights=branch.reshape(-1)[self._inj_flow], minlength=self._inj_size)
        branch = np.take(branch, e._case_of_sweep_branch, axis=1)
        p_from, p_to = branch[:, :, 0], branch[:, :, 2]
        va = np.rad2deg(np.arctan2(voltages.imag, voltages.real))  # np.angle, in degrees
        va += e._ref_va_deg - va[0, e._ref_row]
        vm2 = vm * vm
        gen_p = gen[:, :, 0]
        setpoint = inputs.gen_p_mw
        if len(self._gen_off):
            setpoint = np.where(e._gen_on, setpoint, 0.0)
        primary = float((gen_p - setpoint).sum()) / e._slack_gen_weight_share
        return RowResult(
            vm,
            va,
            e._shunt_g_mw * vm2 + inj[: self.n_bus],
            self._neg_shunt_b_mvar * vm2 + inj[self.n_bus :],
            p_from,
            branch[:, :, 1],
            p_to,
            gen_p,
            gen[:, :, 1],
            float((p_from + p_to).sum()),
            primary,
            -primary / e.beta_mw_per_hz if e.primary_response else 0.0,
            True,
        )


class RowSampler:
    """``SnapshotSampler.sample`` for one row, into a ``RowState``: the sampler's random draws
    (``draw_inputs``) in the same order from the same generator, its pre- and post-disturbance solves from its
    starts; not its benchmark solve (the gymnasium env reports no benchmark)."""

    def __init__(self, sampler: SnapshotSampler, solver: RowSolver):
        p: ControlProblem = sampler.problem
        g, nominal = p.grid, p.nominal
        self.sampler, self.solver, self.grid = sampler, solver, g
        self.nominal_load_p_mw, self.nominal_load_q_mvar = nominal.load_p_mw, nominal.load_q_mvar
        self.nominal_load_sum_mw = float(nominal.load_p_mw.sum())
        self.nominal_loss_mw = float(nominal.result.loss_mw[0])
        gen = nominal.gen_p_mw[None]
        # share_change's headroom of the nominal dispatch, up (demand above nominal) and down
        self.gen_mw = gen
        self.up_mw = np.maximum(g.gen_p_max_mw - gen, 0.0)
        self.down_mw = np.maximum(gen - g.gen_p_min_mw, 0.0)
        self.up_total_mw, self.down_total_mw = float(self.up_mw.sum()), float(self.down_mw.sum())
        self.hvdc_p_mw = np.array([h.p_mw for h in g.hvdc])
        self.hvdc_poles = np.array([h.poles for h in g.hvdc])
        self.pre_hvdc_p_mw = nominal.hvdc_p_mw[None].copy()
        self.gen_p_mw = np.zeros((1, g.n_gen))
        self.flat = flat_start(p) if sampler.warm_start == "flat" else None
        self.candidates: np.ndarray | None = None  # branch rows a snapshot may take out (drawn on first need)

    def draw(self, rng: np.random.Generator, row: RowState) -> RowResult:
        """The next snapshot into ``row`` (setpoints, demand, HVDC, outage); its post-disturbance state."""
        g, sc, sampler = self.grid, self.grid.scenario, self.sampler
        factors = rng.uniform(sc.load_scale_low, sc.load_scale_high, size=(1, g.n_load))
        np.multiply(self.nominal_load_p_mw, factors, out=row.load_p_mw)
        np.multiply(self.nominal_load_q_mvar, factors, out=row.load_q_mvar)
        load_sum_mw = float(row.load_p_mw.sum())
        demand_ratio = load_sum_mw / self.nominal_load_sum_mw
        delta_mw = load_sum_mw - self.nominal_load_sum_mw + self.nominal_loss_mw * (demand_ratio * demand_ratio - 1.0)
        headroom, total = (self.up_mw, self.up_total_mw) if delta_mw >= 0 else (self.down_mw, self.down_total_mw)
        step = math.copysign(min(abs(delta_mw), total), delta_mw)
        np.multiply(step / total if total > 0 else 0.0, headroom, out=self.gen_p_mw)
        np.add(self.gen_mw, self.gen_p_mw, out=self.gen_p_mw)
        outage = -1
        if sc.line_outage_probability > 0:
            if self.candidates is None:
                self.candidates = outage_candidates(sampler.problem)
            has = rng.random(1) < sc.line_outage_probability
            pick = rng.integers(0, len(self.candidates), size=1)
            outage = int(self.candidates[pick[0]]) if has[0] else -1
        row.branch_outage[0] = outage
        blocked = int(rng.integers(0, len(g.hvdc), size=1)[0])
        monopole = bool(rng.random(1)[0] < sc.monopole_probability)
        poles = int(self.hvdc_poles[blocked])
        blocked_poles = 1 if monopole and poles > 1 else poles
        pre = PowerFlowInputs(row.load_p_mw, row.load_q_mvar, self.gen_p_mw, self.pre_hvdc_p_mw, row.branch_outage)
        v_plain = self.solver.engine.v_init if self.flat is None else self.flat
        converged, gen_p = self.solver.gen_output(pre, v_plain)
        np.maximum(gen_p if converged else self.gen_p_mw, g.gen_p_min_mw, out=row.setpoint_mw)  # np.clip's
        np.minimum(row.setpoint_mw, g.gen_p_max_mw, out=row.setpoint_mw)
        np.copyto(row.hvdc_p_mw, self.pre_hvdc_p_mw)
        row.hvdc_p_mw[0, blocked] -= self.hvdc_p_mw[blocked] * blocked_poles / poles
        if sampler.warm_start == "block":
            v_post = sampler.block_starts()[(blocked, blocked_poles)][0]
        else:
            v_post = self.solver.engine.v_init if self.flat is None else self.flat
        row.shed_mw[:] = 0.0
        return self.solver.solve(row.inputs(), v_post)


class Redispatch:
    """Eq. 18 for one row (``apply_redispatch`` at batch 1, the same numbers), in place on a ``RowState``."""

    def __init__(self, problem: ControlProblem, action_mode: str):
        g = problem.grid
        self.grid = g
        self.residual = action_mode == "benchmark_residual"
        self.n_plant = g.n_plant
        self.loads = g.controllable_loads
        self.plant_action = np.zeros(g.n_plant + 1)  # a unit in no plant (plant -1) reads the last, zero entry
        self.plant_of_gen = np.where(g.plant_of_gen >= 0, g.plant_of_gen, g.n_plant)
        self.p_min_mw, self.p_max_mw = g.gen_p_min_mw, g.gen_p_max_mw
        n = (1, g.n_gen)
        self.per_gen, self.up, self.down = np.zeros(n), np.zeros(n), np.zeros(n)

    def apply(self, action: np.ndarray, row: RowState) -> None:
        """Move ``row``'s setpoints (and shed load) by a (1, n_actions) action in [-1, 1]."""
        sp, up, down, per_gen = row.setpoint_mw, self.up, self.down, self.per_gen
        p_min, p_max = self.p_min_mw, self.p_max_mw
        self.plant_action[: self.n_plant] = action[0, : self.n_plant]
        np.take(self.plant_action, self.plant_of_gen, out=per_gen[0])
        np.maximum(np.subtract(p_max, sp, out=up), 0.0, out=up)  # up- and down-reserve
        np.maximum(np.subtract(sp, p_min, out=down), 0.0, out=down)
        moved = np.where(per_gen >= 0, up, down)
        np.multiply(per_gen, moved, out=moved)
        new = np.minimum(np.maximum(np.add(sp, moved, out=moved), p_min, out=moved), p_max, out=moved)
        shed_moved_mw = 0.0  # what the shedding moved: nothing without controllable loads
        if len(self.loads):
            loads, shed = self.loads, row.shed_mw
            shed_share = np.clip(action[:, self.n_plant :], 0.0, 1.0)
            target = shed_share * self.grid.max_shed_fraction * np.clip(row.load_p_mw[:, loads], 0.0, None)
            before = shed.copy()
            shed[:, loads] = np.maximum(shed[:, loads], target)
            shed_moved_mw = float((shed - before).sum())
        if not self.residual:
            np.copyto(sp, new)
            return
        # the proportional benchmark covers what the moves left of the imbalance (share_change)
        delta_mw = row.imbalance_mw - (float(np.subtract(new, sp, out=down).sum()) + shed_moved_mw)
        headroom = up
        if delta_mw >= 0:
            np.maximum(np.subtract(p_max, new, out=headroom), 0.0, out=headroom)
        else:
            np.maximum(np.subtract(new, p_min, out=headroom), 0.0, out=headroom)
        total = float(headroom.sum())
        step = math.copysign(min(abs(delta_mw), total), delta_mw)
        np.multiply(step / total if total > 0 else 0.0, headroom, out=headroom)
        np.add(new, headroom, out=sp)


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
        # the observation's primary response and frequency, and the info scalars (frequency, imbalance, losses,
        # production cost), written into the block as (1, k) pieces
        self.obs_scalars = np.zeros((1, 2))
        self.info_scalars = np.zeros((1, 4 if self.production_cost else 3))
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

    def emit(self, res: RowResult, setpoint_mw: np.ndarray) -> Emitted:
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
        if self.production_cost:
            info_scalars[0, 3] = production_cost_per_h(self.grid, res.gen_p_mw)[0]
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
        freq32, imbalance32, loss32, *c_sys32 = block32[self.overflow.stop :].tolist()
        info = {
            "cost": 0.0,
            "solved": solved,
            "converged": converged,
            "freq_dev_hz": freq32,
            "imbalance_mw": imbalance32,
            "loss_mw": loss32,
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
        value = r.e1 - out.c_sys / r.e2 if ok else -d_overflow / r.e3 - abs(info["imbalance_mw"]) / r.e4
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
            i = int(base._rng.integers(0, n_data, size=1)[0])
        row.setpoint_mw[0] = snap["gen_setpoint_mw"][i]
        row.load_p_mw[0] = snap["load_p_mw"][i]
        row.load_q_mvar[0] = snap["load_q_mvar"][i]
        row.hvdc_p_mw[0] = snap["hvdc_p_mw"][i]
        row.branch_outage[0] = snap["branch_outage"][i]
        row.shed_mw[:] = 0.0
        if not self.has_post:
            return None
        post = {f: snap["post", f][i : i + 1] for f in STORED_FIELDS}
        # the stored state as result_from_arrays reads it (float64): the flows for the monitored flows' sums,
        # the rest is cast exactly where the outputs copy it
        return RowResult(
            post["bus_vm_pu"],
            post["bus_va_deg"],
            post["bus_p_inj_mw"],
            post["bus_q_inj_mvar"],
            post["branch_p_from_mw"].astype(np.float64),
            post["branch_q_from_mvar"],
            post["branch_p_to_mw"].astype(np.float64),
            post["gen_p_mw"].astype(np.float64),
            post["gen_q_mvar"],
            float(post["loss_mw"][0]),
            float(post["primary_response_mw"][0]),
            float(post["freq_dev_hz"][0]),
            bool(post["converged"][0]),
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
        out = self.outputs.emit(res, row.setpoint_mw)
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
        out = outputs.emit(res, row.setpoint_mw)
        out.info["cost"] = outputs.cost(out)
        # the decision horizon is terminal, as in FrequencyControlEnv._step
        terminated = out.solved or not out.converged or row.steps >= self.max_steps
        return out.observation, outputs.reward(out), terminated, False, out.info
