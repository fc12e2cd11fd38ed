"""One snapshot's state, power flow, sampling and re-dispatch for the gymnasium env's batch-1 path
(``gridrl.envs.gym_fast``): ``RowState``, ``RowResult``, ``RowSolver``, ``RowSampler`` and ``Redispatch``.

Three pieces mirror a batched function for one row, because the batched one costs more than a power flow at
batch 1: ``RowSolver.solve`` is ``PowerFlowEngine._solve_rows``'s reading of the solver's results,
``RowSampler.draw`` is ``SnapshotSampler.draw_inputs`` (the same random draws in the same order) and
``Redispatch`` is ``apply_redispatch`` (eq. 18). ``tests/test_gym_fast.py`` holds them to the batched functions,
bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gridrl.powerflow import PowerFlowEngine, PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler, flat_start, outage_candidates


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
        self.hvdc_moved_mw = 0.0  # what the infeeds' schedule moved from nominal, covered by the plants
        if g.scenario.hvdc_scale != 1.0:
            self.hvdc_p_mw = self.hvdc_p_mw * g.scenario.hvdc_scale
            self.pre_hvdc_p_mw = nominal.hvdc_p_mw[None] * g.scenario.hvdc_scale
            self.hvdc_moved_mw = float(nominal.hvdc_p_mw.sum() - self.pre_hvdc_p_mw.sum())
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
        if self.hvdc_moved_mw:
            delta_mw = delta_mw + self.hvdc_moved_mw
        headroom, total = (self.up_mw, self.up_total_mw) if delta_mw >= 0 else (self.down_mw, self.down_total_mw)
        step = math.copysign(min(abs(delta_mw), total), delta_mw)
        np.multiply(step / total if total > 0 else 0.0, headroom, out=self.gen_p_mw)
        np.add(self.gen_mw, self.gen_p_mw, out=self.gen_p_mw)
        outage = -1
        if sc.line_outage_probability > 0:
            if self.candidates is None:
                self.candidates = outage_candidates(sampler.problem)
            # scalar draws: the same numbers as draws of size 1, from the same stream
            has = rng.random() < sc.line_outage_probability
            pick = int(rng.integers(0, len(self.candidates)))
            outage = int(self.candidates[pick]) if has else -1
        row.branch_outage[0] = outage
        blocked = int(rng.integers(0, len(g.hvdc)))
        monopole = rng.random() < sc.monopole_probability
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
