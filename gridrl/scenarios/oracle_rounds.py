"""One snapshot's re-dispatch rounds (``RedispatchOracle.solve``): its data, the state of each round,
the linearisation at a state, the round's LP (costs, power balance, bounds and limit rows on the
variables of ``LPLayout``) and the AC power flow of its solution; and the improvement phase's
tightening learnt from its trial steps (``RefineLimits``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.oracle_lp import INF
from gridrl.scenarios.problem import ControlProblem


@dataclass
class State:
    """A candidate re-dispatch and its AC power flow."""

    setpoint: np.ndarray
    shed: np.ndarray
    result: PowerFlowResult
    flow: np.ndarray | None = None  # (n_monitored,) ControlProblem.monitored_flow_mw, once measured
    feasible: bool | None = None  # ControlProblem.solved, once measured


@dataclass
class Linearisation:
    """The linear model of losses, balance and flows at a state (one LP round's data)."""

    imbalance: float  # MW left to primary response at the state
    const_inj: np.ndarray  # (n_bus,) injection change that removes the present primary response
    lf: np.ndarray  # (n_bus,) loss factors
    base: np.ndarray  # (n_monitored,) monitored flows once the primary response is removed (DC estimate)


@dataclass
class RefineLimits:
    """Extra tightening of the improvement LPs, learnt from the trial steps' AC states.

    Flows: a limit a trial broke moves in by the excess (plus 0.1 %). Frequency: the imbalance left
    to primary response lands above the LP's value by the error of the linear loss prediction, which
    is positive (losses are convex) and grows with the square of the movement: the band's upper edge
    is kept ``safety * kappa * step^2`` MW free, kappa learnt from the last step (and raised after a
    step that left the band); both edges at least ``floor`` MW.
    """

    flow_bias: np.ndarray  # (n_monitored,) MW off each limit
    kappa: float  # MW of imbalance error per MW^2 of movement
    floor: float  # MW kept free inside the band at least
    s_max: float  # the band: |imbalance| <= s_max
    safety: float = 3.0

    def s_bounds(self, s0: float, step: float) -> tuple[float, float]:
        lo = -self.s_max + self.floor
        hi = max(self.s_max - max(self.floor, self.safety * self.kappa * step * step), lo)
        s_lo, s_hi = max(lo, s0 - step), min(hi, s0 + step)
        if s_lo > s_hi:
            s_lo = s_hi = float(np.clip(s0, lo, hi))
        return s_lo, s_hi

    def learn(self, problem: ControlProblem, s_lp: float, moved: float, trial: State) -> None:
        s = float(trial.result.primary_response_mw[0])
        observed = max(s - s_lp, 0.0) / max(moved, 1.0) ** 2
        self.kappa = 1.5 * max(self.kappa, observed) if abs(s) > self.s_max else observed
        limit, flow = problem.limit_mw, trial.flow
        over = flow > limit
        self.flow_bias[over] += flow[over] - limit[over] + 1e-3 * limit[over]


class SnapshotRun:
    """One snapshot's data and LP rounds (``RedispatchOracle.solve``; ``oracle``: that oracle)."""

    def __init__(self, oracle, inputs: PowerFlowInputs, result: PowerFlowResult, controllable):
        self.oracle = o = oracle
        self.problem = p = oracle.problem
        self.inputs = inputs
        g = p.grid
        self.n_bus = g.n_bus
        self.setpoint0 = setpoint = inputs.gen_p_mw[0]
        self.post_imbalance = float(result.primary_response_mw[0]) if result.converged[0] else 0.0
        self.load_p = inputs.load_p_mw[0].copy()
        self.controllable = np.asarray(g.controllable_loads if controllable is None else controllable, dtype=np.int64)
        self.max_shed = g.max_shed_fraction * np.clip(self.load_p, 0.0, None)
        self.topo = topo = o.topology(int(inputs.branch_outage[0]))
        self.p_min, self.p_max = o._p_min, o._p_max
        outside = o._gen_in_service & ((setpoint > self.p_max) | (setpoint < self.p_min))
        self.gens = np.union1d(o._gen_on, np.flatnonzero(outside)) if outside.any() else o._gen_on
        self.gen_bus, self.load_bus = o._gen_bus[self.gens], o._load_bus[self.controllable]
        self.p_min_g, self.p_max_g = self.p_min[self.gens], self.p_max[self.gens]
        self.lp = o._lp(self.gens, self.controllable)
        self.layout = layout = self.lp.layout
        self.lp.reset()  # the same start for every snapshot: results do not depend on what was solved before
        topo.loss.start(topo.nominal_lu)
        # the imbalance left to primary response: its injection pattern per MW and its band
        self.w = o._response_pattern
        self.s_max = p.freq_tolerance_hz * o._beta
        size = np.maximum(self.p_max[self.gens], 0.0)
        self.unit_weight = size / max(size.sum(), 1e-9)  # a unit's share of the movable capacity
        s_gen, s_load = topo.rows[:, self.gen_bus], topo.rows[:, self.load_bus]
        self.a_flow = layout.stack(s_gen, -s_gen, s_load, (topo.rows @ self.w)[:, None])  # (n_monitored, n_var)

    def measure(self, state: State) -> np.ndarray:
        """The state's monitored flows (measured once)."""
        if state.flow is None:
            state.flow = self.problem.monitored_flow_mw(state.result)[0]
        return state.flow

    def check(self, state: State) -> bool:
        """``ControlProblem.solved`` of the state (with its flows measured once)."""
        if state.feasible is None:
            res = state.result
            if not res.converged[0]:
                state.feasible = False
            else:
                count = np.array([int((self.measure(state) > self.problem.limit_mw).sum())])
                state.feasible = bool(self.problem.solved(res, state.setpoint[None], overflow_count=count)[0])
        return state.feasible

    def solve_ac(self, setpoint: np.ndarray, shed: np.ndarray) -> PowerFlowResult:
        inp = self.inputs
        return self.problem.solve(
            PowerFlowInputs(
                load_p_mw=(self.load_p - shed)[None],
                load_q_mvar=inp.load_q_mvar,
                gen_p_mw=setpoint[None],
                hvdc_p_mw=inp.hvdc_p_mw,
                branch_outage=inp.branch_outage,
            )
        )

    def linearise(self, state: State) -> Linearisation:
        o, cur = self.oracle, state.result
        imbalance = float(cur.primary_response_mw[0])
        # present primary-response deviations, which vanish once the imbalance is covered
        gen_response = cur.gen_p_mw[0] - np.where(o._gen_in_service, state.setpoint, 0.0)
        damping = imbalance * o._beta_load / o._beta
        const_inj = -np.bincount(o._gen_bus, gen_response, self.n_bus) - np.bincount(o._load_bus, damping, self.n_bus)
        lf = self.topo.loss.evaluate(cur)
        base = o._anchor_flows(cur, self.measure(state)) + self.topo.rows @ const_inj
        return Linearisation(imbalance, const_inj, lf, base)

    def predicted_gain(self, lin: Linearisation, x: np.ndarray) -> float:
        """Loss decrease the linear model predicts for LP solution ``x`` (MW)."""
        up, down, shed, s = self.layout.split(x)
        lf_gen, lf_load = lin.lf[self.gen_bus], lin.lf[self.load_bus]
        change = lf_gen @ (up - down) + lf_load @ shed
        change += (lin.lf @ self.w) * s + lin.lf @ lin.const_inj
        return -float(change)

    def lp_step(
        self,
        state: State,
        lin: Linearisation,
        margin: float,
        penalty: float,
        total_max: float,
        refine: RefineLimits | None,
        unit_cap: np.ndarray | None = None,
        s_band: float = 0.0,
    ):
        """Solve the round's LP (adding violated rows until none is left out); returns (x, '') or
        (None, reason). ``refine``: None in restoration (no imbalance left to primary response, limits
        as they are); in the improvement phase its tightening applies, and a limit is then never
        tighter than the present flow (a feasible state may have it inside the margin). ``s_band``: in
        restoration, the imbalance the LP may leave to primary response (0: all of it covered)."""
        o, lp, limit, two_sided = self.oracle, self.lp, self.problem.limit_mw, self.problem.is_tie
        ctl, v = self.controllable, self.layout
        lf_gen, lf_load = lin.lf[self.gen_bus], lin.lf[self.load_bus]
        lf_w = float(lin.lf @ self.w)
        # per variable: costs, balance coefficients, bounds
        cost, balance, lower, upper = (np.empty(v.n_var) for _ in range(4))
        cost[v.up] = lf_gen + penalty
        cost[v.down] = penalty - lf_gen
        cost[v.shed] = lf_load + o.shed_penalty
        cost[v.s] = lf_w
        balance[v.up] = 1.0 - lf_gen
        balance[v.down] = lf_gen - 1.0
        balance[v.shed] = 1.0 - lf_load
        balance[v.s] = 1.0 - lf_w
        sp = state.setpoint[self.gens]
        up, down = self.p_max_g - sp, sp - self.p_min_g  # headroom (negative: beyond a limit)
        np.clip(-down, 0.0, None, out=lower[v.up])  # forced up (below Pmin)
        np.clip(-up, 0.0, None, out=lower[v.down])  # forced down (above Pmax)
        forced = float(lower[v.units].sum())
        np.clip(up, 0.0, None, out=up)
        np.clip(down, 0.0, None, out=down)
        if unit_cap is not None:
            np.minimum(up, unit_cap, out=up)
            np.minimum(down, unit_cap, out=down)
        upper[v.up], upper[v.down] = up, down
        upper[v.shed] = np.clip(self.max_shed[ctl] - state.shed[ctl], 0.0, None)
        lower[v.shed] = 0.0
        if refine is None:
            lower[v.s], upper[v.s] = -s_band, s_band
        else:  # within the band, and moved by at most the step bound
            lower[v.s], upper[v.s] = refine.s_bounds(lin.imbalance, total_max)
        np.maximum(upper, lower, out=upper)
        base = lin.base
        if refine is None:
            lim = limit * (1.0 - margin)
            hi = lim - base
            lo = np.where(two_sided, -lim - base, -INF)
        else:
            lim = limit * (1.0 - margin) - refine.flow_bias
            hi = np.maximum(lim, base) - base
            lo = np.where(two_sided, np.minimum(-lim, base) - base, -INF)
        rhs = float(lin.imbalance + lin.lf @ lin.const_inj)
        lp.set_round(cost, balance, rhs, lower, upper, float(total_max + forced), lo, hi)
        self.row_bounds = (lo, hi)  # every monitored row's bounds on a_flow @ x this round (tests read them)
        if not lp.rows_in:
            near = np.abs(base) >= (1.0 - o.screen) * lim
            near &= two_sided | (base > 0)
            new = np.flatnonzero(near)
            if len(new):
                lp.add_rows(new, self.a_flow[new], lo, hi)
        while True:  # lazy rows: add the rows the solution violates until it violates none
            x, why = lp.run()
            if x is None:
                return None, why
            flow = self.a_flow @ x
            tol = 1e-7 * (1.0 + np.abs(hi))
            bad = (flow > hi + tol) | (flow < lo - tol)
            bad[lp.rows_in] = False
            new = np.flatnonzero(bad)
            if not len(new):
                return x, ""
            lp.add_rows(new, self.a_flow[new], lo, hi)

    def apply(self, state: State, x: np.ndarray) -> State:
        """The state after LP solution ``x`` (setpoints clipped to the unit limits), with its AC power flow."""
        up, down, shed_more, _ = self.layout.split(x)
        gens = self.gens
        sp = state.setpoint.copy()
        sp[gens] = np.clip(sp[gens] + up - down, self.p_min[gens], self.p_max[gens])
        shed = state.shed.copy()
        shed[self.controllable] += shed_more
        return State(sp, shed, self.solve_ac(sp, shed))
