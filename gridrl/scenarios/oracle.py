"""Sensitivity-based security-constrained re-dispatch: the industry's present method, as an oracle.

A sequential linear program over generator setpoint changes (and load shedding where allowed)
minimises the change in system losses, linearised with loss sensitivities from the AC solution,
subject to
  * power balance including those sensitivities (so frequency returns within its band), and
  * DC PTDF limits on the monitored tie-lines and flowgates (with a safety margin), anchored at the
    AC flows,
solved with HiGHS (``highspy``), then checked with an AC power flow and re-linearised at the AC
result. Two phases:
  1. restoration (today's re-dispatch): from the post-disturbance state, rounds whose total
     movement is bounded by (1 + trust) |imbalance| + trust_mw, frequency back to nominal (where no
     such round fits, once more with room for 4 x the MW still beyond the limits and within half the
     frequency band), until the AC state is feasible;
  2. improvement (``refine_rounds`` > 0): a trust-region SLP from that feasible state. The
     imbalance left to primary response (within the frequency band) becomes a variable too; a
     unit's move is capped in proportion to its size (the step spreads over units); a step is kept
     only if its AC state is feasible (``ControlProblem.solved``) and its losses lower; the step
     bound doubles after a step that gained as predicted and shrinks after a rejected or poor one;
     limits a trial broke, and the frequency band's edge (by the losses' curvature), are tightened
     for the next LPs; it stops when the gain (or the LP's prediction) falls below ``tol_mw`` or the
     rounds are spent.

Speed: the PTDF rows of the monitored quantities come from a sparse LU factorisation of the reduced
DC susceptance matrix (solves with B^T for the monitored rows only, one factorisation per outage,
kept in a small cache); the loss sensitivities reuse the Jacobian's sparsity pattern and a
fill-reducing order (both per outage), only refill its values, and solve the adjoint system by
iterative refinement on a factorisation of a nearby Jacobian (the nominal state's, then the
snapshot's own when that converges too slowly); the LP of one set of units is passed to HiGHS as
arrays once per round (the power-balance coefficients change with the loss factors) with the last
round's basis; and only the limit rows that can bind enter it (rows near their limit at the start,
then any row an LP solution violates, re-solved warm: lazy constraints).

A snapshot's result depends on that snapshot only, bit for bit (each starts from the same LP model
and the same preconditioner), so datasets stay reproducible whatever order their chunks are solved in.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.oracle_lp import LinearProgram, LPLayout
from gridrl.scenarios.oracle_network import (
    LossSensitivity,
    admittance_matrix,
    dc_ptdf,
    loss_sensitivities,
    monitored_ptdf,
    monitored_weights,
)
from gridrl.scenarios.oracle_rounds import RefineLimits, SnapshotRun, State
from gridrl.scenarios.problem import ControlProblem

__all__ = [
    "FAST",
    "NEAR_OPTIMAL",
    "OracleResult",
    "RedispatchOracle",
    "admittance_matrix",
    "dc_ptdf",
    "loss_sensitivities",
    "monitored_ptdf",
]

#: the class of one snapshot's rounds, by its name here (tests patch its methods)
_Run = SnapshotRun


# ---------------------------------------------------------------------------------------------- results
@dataclass
class OracleResult:
    """Outcome of one re-dispatch.

    feasible: AC state within every monitored limit, |delta f| within tolerance and every in-service
        unit's setpoint within [Pmin, Pmax] (``ControlProblem.solved``).
    gen_setpoint_mw: (n_gen,) final setpoints (within the unit limits whenever ``feasible``).
    shed_mw: (n_load,) load shed.
    loss_mw: AC losses of the final state. iterations: LP + AC rounds (AC power flows solved).
    solve_ms: wall time. result: the final AC power flow (one row). reason: why it is infeasible, ''
    otherwise.
    """

    feasible: bool
    gen_setpoint_mw: np.ndarray
    shed_mw: np.ndarray
    loss_mw: float
    iterations: int
    solve_ms: float
    result: PowerFlowResult
    reason: str = ""


@dataclass
class _Topology:
    """What the oracle keeps per branch outage."""

    rows: np.ndarray  # (n_monitored, n_bus) PTDF rows of the monitored quantities
    loss: LossSensitivity
    nominal_lu: object  # the Jacobian's factorisation at the nominal state: each snapshot's first preconditioner


#: the ``fast`` preset (also ``RedispatchOracle(problem)``, the deployed fallback): today's restoration
#: rounds, then one improvement round with a step as large as the imbalance, spread over the units
FAST = dict(
    refine_rounds=1,
    refine_step_share=1.0,
    refine_step_mw=20.0,
    refine_unit_cap=3.0,
    refine_margin=0.002,
    tol_mw=0.05,
)
#: the ``near_optimal`` preset: up to eight improvement rounds from a step of 0.7 of the imbalance,
#: tighter margins and tolerance
NEAR_OPTIMAL = dict(
    refine_rounds=8,
    refine_step_share=0.7,
    refine_step_mw=20.0,
    refine_unit_cap=5.0,
    refine_margin=0.001,
    tol_mw=0.005,
)


class RedispatchOracle:
    """LP + AC re-dispatch for snapshots of a ``ControlProblem`` (see the module docstring).

    ``RedispatchOracle(problem)`` is the ``fast`` preset (``FAST``); ``near_optimal(problem)`` keeps
    improving the losses for longer (``NEAR_OPTIMAL``); ``refine_rounds=0`` is the oracle as it was
    before the improvement phase existed (it stops at the first AC-feasible round).

    Args:
        margin: fraction of each limit kept free in the restoration LP (AC and DC flows differ).
        max_rounds: restoration LP + AC rounds.
        move_penalty: objective cost per MW moved (MW of losses per MW), so that among equal-loss
            re-dispatches the smallest is chosen (restoration).
        shed_penalty: objective cost per MW shed (load is shed only when needed).
        trust: in restoration, the total MW moved in a round is at most
            (1 + trust) * |imbalance| + ``trust_mw`` (plus what the unit limits force): the loss
            linearisation holds only near the operating point.
        refine_rounds: improvement rounds (AC power flows) after the first feasible state; 0: none.
        refine_step_share, refine_step_mw: the first bound on the total MW moved in an improvement
            step (an L1 trust region) is max(``refine_step_mw``, ``refine_step_share`` * |imbalance of
            the post-disturbance state|); it doubles after a step whose losses fell by at least 3/4 of
            the predicted gain using the whole bound, halves after an AC-infeasible step, and shrinks
            after a step that was not better (to 0.1-0.5 of it) or gained less than 1/4 of the
            prediction (0.25-0.5), by where a quadratic through the predicted and the actual gain
            peaks; no step below ``min_step_mw``.
            The imbalance left to primary response (``s``, within the frequency band) is a variable
            of the improvement LPs too, moved by at most the same bound.
        refine_unit_cap: a unit moves by at most ``refine_unit_cap`` * bound * (its Pmax / the
            movable units' total Pmax) in an improvement step, so that the step spreads over units
            (None: no such cap).
        refine_margin: fraction of each limit kept free in the improvement LPs (every improvement is
            checked on the AC state, so it can be smaller than ``margin``).
        refine_move_penalty: ``move_penalty`` in the improvement LPs.
        refine_freq_floor: fraction of the frequency band kept free at least in the improvement LPs
            (more at the band's upper edge, learnt from the steps: see ``RefineLimits``).
        tol_mw: stop improving when a step gains (or the LP predicts) less than this many MW.
        screen: a monitored row enters the LP at the start when its flow is within this fraction of
            its limit; any other row once an LP solution violates it.
        cache_size: outages whose PTDF rows and Jacobian patterns are kept.
    """

    def __init__(
        self,
        problem: ControlProblem,
        margin: float = 0.01,
        max_rounds: int = 4,
        move_penalty: float = 1e-2,
        shed_penalty: float = 10.0,
        trust: float = 0.3,
        trust_mw: float = 10.0,
        refine_rounds: int = FAST["refine_rounds"],
        refine_step_share: float = FAST["refine_step_share"],
        refine_step_mw: float = FAST["refine_step_mw"],
        refine_unit_cap: float | None = FAST["refine_unit_cap"],
        refine_margin: float = FAST["refine_margin"],
        refine_move_penalty: float = 1e-3,
        refine_freq_floor: float = 0.002,
        tol_mw: float = FAST["tol_mw"],
        min_step_mw: float = 1.0,
        screen: float = 0.1,
        cache_size: int = 8,
    ):
        self.problem = problem
        self.margin = margin
        self.max_rounds = max_rounds
        self.move_penalty = move_penalty
        self.shed_penalty = shed_penalty
        self.trust = trust
        self.trust_mw = trust_mw
        self.refine_rounds = int(refine_rounds)
        self.refine_step_share = refine_step_share
        self.refine_step_mw = refine_step_mw
        self.refine_unit_cap = refine_unit_cap
        self.refine_margin = refine_margin
        self.refine_move_penalty = refine_move_penalty
        self.refine_freq_floor = refine_freq_floor
        self.tol_mw = tol_mw
        self.min_step_mw = min_step_mw
        self.screen = screen
        self.cache_size = cache_size
        g, e = problem.grid, problem.engine
        # grid arrays (the Grid computes them on each access)
        self._gen_bus, self._load_bus = g.gen_bus, g.load_bus
        self._gen_in_service = g.gen_in_service
        self._p_min, self._p_max = g.gen_p_min_mw, g.gen_p_max_mw
        self._gen_on = np.flatnonzero(self._gen_in_service & (self._p_max > 0))
        self._beta_load = e.beta_load_mw_per_hz
        self._beta = e.beta_mw_per_hz
        self._weights = monitored_weights(problem)
        self._tie_branch = np.where(problem.is_tie, problem.tie_branch, 0)
        # injection pattern of 1 MW left to primary response: units by droop, loads by damping
        self._response_pattern = (
            np.bincount(self._gen_bus, e.beta_gen_mw_per_hz, g.n_bus)
            + np.bincount(self._load_bus, e.beta_load_mw_per_hz, g.n_bus)
        ) / e.beta_mw_per_hz
        self._topologies: OrderedDict[int, _Topology] = OrderedDict()
        self._lps: OrderedDict[tuple, LinearProgram] = OrderedDict()

    # ------------------------------------------------------------------ presets
    @classmethod
    def fast(cls, problem: ControlProblem, **overrides) -> RedispatchOracle:
        """The deployed fallback (``FAST``; the same as ``RedispatchOracle(problem)``)."""
        return cls(problem, **{**FAST, **overrides})

    @classmethod
    def near_optimal(cls, problem: ControlProblem, **overrides) -> RedispatchOracle:
        """Closer to the AC optimum for a few times the time (``NEAR_OPTIMAL``)."""
        return cls(problem, **{**NEAR_OPTIMAL, **overrides})

    # ------------------------------------------------------------------ caches
    def topology(self, outage: int) -> _Topology:
        """PTDF rows of the monitored quantities and the loss-sensitivity evaluator of an outage."""
        topo = self._topologies.get(outage)
        if topo is None:
            if len(self._topologies) >= self.cache_size:
                self._topologies.popitem(last=False)
            rows = monitored_ptdf(self.problem, outage, self._weights)
            loss = LossSensitivity(self.problem, admittance_matrix(self.problem, outage))
            try:
                nominal_lu = loss.factorise(self.problem.nominal.result)
            except RuntimeError:  # singular there: each snapshot factorises its own
                nominal_lu = None
            topo = _Topology(rows=rows, loss=loss, nominal_lu=nominal_lu)
            self._topologies[outage] = topo
        else:
            self._topologies.move_to_end(outage)
        return topo

    def ptdf(self, outage: int) -> np.ndarray:
        """(n_monitored, n_bus) PTDF rows of the monitored quantities (a tie its branch's from-end flow,
        a flowgate the signed sum), cached per outage."""
        return self.topology(outage).rows

    def _lp(self, gens: np.ndarray, loads: np.ndarray) -> LinearProgram:
        key = (gens.tobytes(), loads.tobytes())
        lp = self._lps.get(key)
        if lp is None:
            if len(self._lps) >= 4:
                self._lps.popitem(last=False)
            lp = LinearProgram(LPLayout(n_gen=len(gens), n_load=len(loads)))
            self._lps[key] = lp
        else:
            self._lps.move_to_end(key)
        return lp

    def _anchor_flows(self, result: PowerFlowResult, flow: np.ndarray) -> np.ndarray:
        """(n_monitored,) monitored flows (``flow``, as ``monitored_flow_mw`` measures them) with the
        sign of the LP's rows: a tie's larger end flow with the from-end's sign (the LP limits it in
        both directions), a flowgate's signed sum."""
        from_end = result.branch_p_from_mw[0, self._tie_branch]
        return np.where(self.problem.is_tie, np.where(from_end < 0, -flow, flow), flow)

    # ------------------------------------------------------------------ solve
    def solve(
        self, inputs: PowerFlowInputs, result: PowerFlowResult, controllable_loads: np.ndarray | None = None
    ) -> OracleResult:
        """Re-dispatch one post-disturbance snapshot.

        inputs: one row (its ``gen_p_mw`` are the setpoints before correction); result: its solved
        post-disturbance state (one row).

        Every unit is brought into its limits: a unit above Pmax moves down by at least
        setpoint - Pmax, one below Pmin up by at least Pmin - setpoint (lower bounds on its LP
        variable, the forced movement added to the trust-region bound), and an out-of-limit unit takes
        part even when its Pmax is 0. Whatever HiGHS leaves beyond a limit (its feasibility
        tolerance, about 1e-7 MW) is clipped off.
        """
        start = time.perf_counter()
        p = self.problem
        run = SnapshotRun(self, inputs, result, controllable_loads)
        state = State(inputs.gen_p_mw[0].copy(), np.zeros(p.grid.n_load), result)
        reason = "no AC-feasible re-dispatch found"
        n_ac = 0
        # ---- 1. restoration: today's rounds until the AC state is feasible
        feasible = False
        for rounds in range(1, self.max_rounds + 1):
            if not state.result.converged[0]:
                reason = "AC power flow diverged"
                break
            if rounds > 1 and run.check(state):
                feasible = True
                break
            lin = run.linearise(state)
            total = (1.0 + self.trust) * abs(lin.imbalance) + self.trust_mw
            x, why = run.lp_step(state, lin, self.margin, self.move_penalty, total, None)
            if x is None and why == "Infeasible":
                # room to clear what the last round left beyond the limits (a round after an emergency's
                # shedding has little imbalance left to move by), and half the frequency band left to primary
                # response where reserves and sheddable load are short
                excess = float(np.clip(run.measure(state) - p.limit_mw, 0.0, None).sum())
                wider = total + 4.0 * excess
                x, why = run.lp_step(state, lin, self.margin, self.move_penalty, wider, None, s_band=0.5 * run.s_max)
            if x is None:
                reason = f"LP {('infeasible' if why == 'Infeasible' else why)} in round {rounds}"
                break
            state = run.apply(state, x)
            n_ac += 1
        else:
            feasible = run.check(state)
        # ---- 2. improvement: trust-region SLP from the feasible state
        if feasible and self.refine_rounds > 0:
            state, used = self._improve(run, state)
            n_ac += used
        feasible = run.check(state)
        return OracleResult(
            feasible=feasible,
            gen_setpoint_mw=state.setpoint,
            shed_mw=state.shed,
            loss_mw=float(state.result.loss_mw[0]),
            iterations=n_ac,
            solve_ms=1e3 * (time.perf_counter() - start),
            result=state.result,
            reason="" if feasible else reason,
        )

    def _merit(self, state: State) -> float:
        return float(state.result.loss_mw[0]) + self.shed_penalty * float(state.shed.sum())

    def _improve(self, run: SnapshotRun, best: State) -> tuple[State, int]:
        """Trust-region SLP from the feasible state ``best``: only AC-feasible steps with lower losses
        are kept. Returns (the best state, AC power flows solved)."""
        p = self.problem
        step = max(self.refine_step_mw, self.refine_step_share * abs(run.post_imbalance))
        # the restoration step's imbalance error seeds the loss curvature (see RefineLimits)
        moved = float(np.abs(best.setpoint - run.setpoint0).sum() + best.shed.sum())
        limits = RefineLimits(
            flow_bias=np.zeros(p.grid.n_monitored),
            kappa=max(float(best.result.primary_response_mw[0]), 0.0) / max(moved, 1.0) ** 2,
            floor=self.refine_freq_floor * run.s_max,
            s_max=run.s_max,
        )
        best_merit = self._merit(best)
        lin = run.linearise(best)
        used = 0
        while used < self.refine_rounds and step >= self.min_step_mw:
            cap = None if self.refine_unit_cap is None else self.refine_unit_cap * step * run.unit_weight
            x, _ = run.lp_step(best, lin, self.refine_margin, self.refine_move_penalty, step, limits, cap)
            if x is None:
                break
            predicted = run.predicted_gain(lin, x)
            if predicted < self.tol_mw:
                break  # converged: the linear model sees no gain within the step bound
            moved = float(x[run.layout.moves].sum())
            trial = run.apply(best, x)
            used += 1
            if not trial.result.converged[0]:
                step *= 0.5
                continue
            ok = run.check(trial)
            limits.learn(p, float(x[run.layout.s]), moved, trial)
            if not ok:
                step *= 0.5
                continue
            merit = self._merit(trial)
            gain = best_merit - merit
            # along the step, losses fall as predicted * t - (predicted - gain) * t^2: best at t_best
            t_best = predicted / (2.0 * (predicted - gain)) if gain < predicted else 1.0
            if gain <= 0:
                step *= float(np.clip(t_best, 0.1, 0.5))
                continue
            best, best_merit = trial, merit
            if gain < self.tol_mw:
                break
            if gain >= 0.75 * predicted and moved >= 0.9 * step:
                step *= 2.0
            elif gain < 0.25 * predicted:
                step *= float(np.clip(t_best, 0.25, 0.5))
            if used < self.refine_rounds:
                lin = run.linearise(best)
        return best, used
