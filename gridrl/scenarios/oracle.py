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
     movement is bounded by (1 + trust) |imbalance| + trust_mw, frequency back to nominal, until
     the AC state is feasible;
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

import os
import time
from collections import OrderedDict
from dataclasses import dataclass

import highspy
import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.sparse.linalg import splu

from gridrl.grid.matpower import BUS_TYPE, REF_BUS_TYPE, branch_admittances
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import ControlProblem

_INF = highspy.kHighsInf


# ---------------------------------------------------------------------------------------------- network matrices
def _dc_parts(problem: ControlProblem, outage: int):
    """Branch susceptances (n_branch,), the (n_branch, n_bus) incidence and the reference bus row."""
    g = problem.grid
    ref = int(np.flatnonzero(g.case.bus[:, BUS_TYPE] == REF_BUS_TYPE)[0])
    return g.dc_susceptance_pu(outage), g.branch_incidence, ref


def dc_ptdf(problem: ControlProblem, outage: int = -1) -> np.ndarray:
    """(n_branch, n_bus) DC power transfer distribution factors, reference bus as slack (MW/MW).

    ``outage``: a branch row taken out of service (its row is zero). Dense (an inverse of the whole
    reduced susceptance matrix): for checks and small grids; the oracle uses ``monitored_ptdf``.
    """
    b, incidence, ref = _dc_parts(problem, outage)
    n_br, n_bus = incidence.shape
    b_bus = (
        incidence.T @ csr_matrix((b, (np.arange(n_br), np.arange(n_br))), shape=(n_br, n_br)) @ incidence
    ).toarray()
    keep = np.flatnonzero(np.arange(n_bus) != ref)
    theta = np.zeros((n_bus, n_bus))
    theta[np.ix_(keep, keep)] = np.linalg.inv(b_bus[np.ix_(keep, keep)])
    return b[:, None] * (incidence @ theta)


def monitored_ptdf(problem: ControlProblem, outage: int = -1, branch_weights: csr_matrix | None = None) -> np.ndarray:
    """(n_rows, n_bus) DC PTDF rows of weighted branch sums, from a sparse LU of the reduced B matrix.

    ``branch_weights``: (n_rows, n_branch) sparse; row i's flow is ``sum_k w_ik P_k``. Default: the
    monitored elements (``grid.monitored`` order): a tie its branch's from-end flow, a flowgate the
    signed sum of its branches. Equals ``branch_weights @ dc_ptdf(problem, outage)`` without the dense
    inverse: PTDF_rows = W diag(b) A_keep B_keep^-1, i.e. one solve with B_keep^T per row.
    """
    b, incidence, ref = _dc_parts(problem, outage)
    n_br, n_bus = incidence.shape
    if branch_weights is None:
        branch_weights = _monitored_weights(problem)
    keep = np.flatnonzero(np.arange(n_bus) != ref)
    b_diag = csr_matrix((b, (np.arange(n_br), np.arange(n_br))), shape=(n_br, n_br))
    b_keep = (incidence[:, keep].T @ b_diag @ incidence[:, keep]).tocsc()
    weighted = (branch_weights @ b_diag @ incidence[:, keep]).toarray()  # (n_rows, n_keep)
    rows = np.zeros((weighted.shape[0], n_bus))
    if weighted.shape[0]:
        rows[:, keep] = splu(b_keep).solve(np.ascontiguousarray(weighted.T), trans="T").T
    return rows


def _monitored_weights(problem: ControlProblem) -> csr_matrix:
    g = problem.grid
    r, c, v = [], [], []
    for i, m in enumerate(g.monitored):
        r.extend([i] * len(m.branches))
        c.extend(int(k) for k in m.branches)
        v.extend(float(s) for s in m.signs)
    return csr_matrix((v, (r, c)), shape=(g.n_monitored, g.n_branch))


def admittance_matrix(problem: ControlProblem, outage: int = -1):
    """(n_bus, n_bus) sparse complex bus admittance matrix (p.u.), MATPOWER's branch model."""
    g = problem.grid
    br = g.case.branch
    in_service = g.branch_in_service.copy()
    if outage >= 0:
        in_service[outage] = False
    yff, yft, ytf, ytt = branch_admittances(br, in_service)
    f, t = g.branch_from_bus, g.branch_to_bus
    shunt = (g.case.bus[:, 4] + 1j * g.case.bus[:, 5]) / g.base_mva
    n = g.n_bus
    rows = np.r_[f, f, t, t, np.arange(n)]
    cols = np.r_[f, t, f, t, np.arange(n)]
    return csr_matrix((np.r_[yff, yft, ytf, ytt, shunt], (rows, cols)), shape=(n, n))


class _LossSensitivity:
    """Loss sensitivities at any AC state of one topology, with the Jacobian's pattern built once.

    The reduced Jacobian (P at non-reference buses, Q at PQ buses; angles at non-reference buses,
    magnitudes at PQ buses) has the admittance matrix's pattern in each block: the index maps from
    the admittance entries to the transposed Jacobian's CSC storage are computed once, in a
    fill-reducing order (minimum degree on J + J^T, the Jacobian being structurally symmetric), so
    that an evaluation only fills in the entries' values (vectorised). The adjoint system
    J^T lambda = dP_ref/dx is then solved by iterative refinement with a factorisation of a nearby
    Jacobian (``reference``) as the preconditioner, and only factorised anew when that does not
    converge within ``max_refine`` steps.
    """

    #: SuperLU options: the pattern is symmetric and the ordering fixed, so pivot on the diagonal when
    #: it is not much smaller than the column's largest entry
    _LU_OPTIONS = dict(SymmetricMode=True, DiagPivotThresh=0.1)

    def __init__(self, problem: ControlProblem, ybus, max_refine: int = 12, rtol: float = 1e-7):
        g = problem.grid
        ybus = csr_matrix(ybus)
        ybus.sum_duplicates()
        n = g.n_bus
        self.n = n
        self.ybus = ybus
        self.y_conj = np.conj(ybus.data)
        self.max_refine = max_refine
        self.rtol = rtol
        self.row = np.repeat(np.arange(n), np.diff(ybus.indptr))
        self.col = ybus.indices.astype(np.int64)
        diag = np.flatnonzero(self.row == self.col)
        if len(diag) != n:
            raise ValueError("admittance matrix without a stored diagonal entry at every bus")
        self.diag = diag[np.argsort(self.row[diag])]
        self.ref = int(np.flatnonzero(g.case.bus[:, BUS_TYPE] == REF_BUS_TYPE)[0])
        pv = np.zeros(n, dtype=bool)
        pv[g.gen_bus[g.gen_in_service]] = True
        self.non_ref = np.flatnonzero(np.arange(n) != self.ref)
        pq = np.flatnonzero(~pv & (np.arange(n) != self.ref))
        n_nr = len(self.non_ref)
        pos_a = np.full(n, -1)
        pos_a[self.non_ref] = np.arange(n_nr)
        pos_m = np.full(n, -1)
        pos_m[pq] = n_nr + np.arange(len(pq))
        self.size = size = n_nr + len(pq)
        r, c = self.row, self.col
        # blocks: entries of P-angle, P-magnitude, Q-angle, Q-magnitude
        blocks = [
            (pos_a[r] >= 0) & (pos_a[c] >= 0),
            (pos_a[r] >= 0) & (pos_m[c] >= 0),
            (pos_m[r] >= 0) & (pos_a[c] >= 0),
            (pos_m[r] >= 0) & (pos_m[c] >= 0),
        ]
        self.sel = [np.flatnonzero(s) for s in blocks]
        j_row = np.concatenate([pos_a[r[s]] for s in self.sel[:2]] + [pos_m[r[s]] for s in self.sel[2:]])
        j_col = np.concatenate(
            [pos_a[c[self.sel[0]]], pos_m[c[self.sel[1]]], pos_a[c[self.sel[2]]], pos_m[c[self.sel[3]]]]
        )
        ref_entries = np.flatnonzero(r == self.ref)
        self.ref_a = ref_entries[pos_a[c[ref_entries]] >= 0]
        self.ref_m = ref_entries[pos_m[c[ref_entries]] >= 0]
        grad_pos = np.r_[pos_a[c[self.ref_a]], pos_m[c[self.ref_m]]]
        # fill-reducing order from the pattern (values: ones on a dominant diagonal)
        pattern = csc_matrix((np.ones(len(j_row)), (j_col, j_row)), shape=(size, size))
        pattern = pattern + csc_matrix((np.full(size, float(size)), (np.arange(size), np.arange(size))), (size, size))
        perm_c = splu(pattern.tocsc(), permc_spec="MMD_AT_PLUS_A", options=self._LU_OPTIONS).perm_c
        # J^T in CSC, permuted: J's row r, column c go to J^T's column perm_c[r], row perm_c[c]
        col_t, row_t = perm_c[j_row], perm_c[j_col]
        order = np.lexsort((row_t, col_t))
        self.indices = row_t[order].astype(np.int32)
        self.indptr = np.r_[0, np.cumsum(np.bincount(col_t, minlength=size))].astype(np.int32)
        # J^T's values, in storage order, gathered from [Re dS/dVa, Re dS/dVm, Im dS/dVa, Im dS/dVm]
        nnz = len(r)
        self.gather = np.concatenate([k * nnz + s for k, s in enumerate(self.sel)])[order]
        self.grad_gather = np.r_[self.ref_a, nnz + self.ref_m]
        self._jac_t = csc_matrix((np.zeros(len(order)), self.indices, self.indptr), shape=(size, size))
        self.grad_pos = perm_c[grad_pos]
        self.lambda_pos = perm_c[:n_nr]  # where the angle adjoints of the non-reference buses sit
        self.reference = None  # factorisation used as preconditioner (see ``evaluate``)
        self.last: np.ndarray | None = None  # the last evaluation's adjoint

    def jacobian_t(self, result: PowerFlowResult) -> tuple[csc_matrix, np.ndarray]:
        """The permuted J^T (CSC) and dP_ref/dx at ``result``."""
        v = result.bus_vm_pu[0] * np.exp(1j * np.deg2rad(result.bus_va_deg[0]))
        current_c = np.conj(self.ybus @ v)
        vn = v / np.abs(v)
        r, c = self.row, self.col
        # dS/dVa_ij = j V_i (delta_ij conj(I_i) - conj(Y_ij V_j))
        # dS/dVm_ij = V_i conj(Y_ij Vn_j) + delta_ij conj(I_i) Vn_i
        t = v[r] * self.y_conj
        dva = -1j * t * np.conj(v)[c]
        dva[self.diag] += 1j * v * current_c
        dvm = t * np.conj(vn)[c]
        dvm[self.diag] += current_c * vn
        stacked = np.concatenate([dva.real, dvm.real, dva.imag, dvm.imag])
        jac_t = self._jac_t  # one matrix, its values replaced (factorisations copy them)
        np.take(stacked, self.gather, out=jac_t.data)
        grad = np.zeros(self.size)
        grad[self.grad_pos] = stacked[self.grad_gather]
        return jac_t, grad

    def evaluate(self, result: PowerFlowResult) -> np.ndarray:
        """(n_bus,) loss sensitivities at ``result``; refines with ``reference`` when there is one and
        factorises (becoming the new ``reference``) when there is none or it does not converge."""
        jac_t, grad = self.jacobian_t(result)
        adjoint = None
        if self.reference is not None:
            if self.last is None:
                adjoint = self.reference.solve(grad)
            else:  # start from the last state's adjoint (one residual away from the new one)
                adjoint = self.last + self.reference.solve(grad - jac_t @ self.last)
            scale = self.rtol * (np.abs(grad).max() + 1e-300)
            last = np.inf
            for k in range(self.max_refine + 1):
                residual = grad - jac_t @ adjoint
                err = np.abs(residual).max()
                if err <= scale:
                    break
                # not converging within the budget at this rate: a fresh factorisation is cheaper
                rate = err / last
                if k == self.max_refine or rate > 0.5 or (k and scale < err * rate ** (self.max_refine - k)):
                    adjoint = None
                    break
                last = err
                adjoint += self.reference.solve(residual)
        if adjoint is None:
            self.reference = splu(jac_t, permc_spec="NATURAL", options=self._LU_OPTIONS)
            adjoint = self.reference.solve(grad)
        self.last = adjoint
        lf = np.zeros(self.n)
        lf[self.non_ref] = 1.0 + adjoint[self.lambda_pos]
        return lf

    def start(self, reference) -> None:
        """Forget the last state (a new snapshot): precondition with ``reference`` (or factorise)."""
        self.reference = reference
        self.last = None

    def factorise(self, result: PowerFlowResult):
        """SuperLU factorisation of the permuted J^T at ``result``."""
        return splu(self.jacobian_t(result)[0], permc_spec="NATURAL", options=self._LU_OPTIONS)

    def __call__(self, result: PowerFlowResult) -> np.ndarray:
        """(n_bus,) loss sensitivities at ``result`` from a fresh factorisation."""
        self.start(None)
        return self.evaluate(result)


def loss_sensitivities(problem: ControlProblem, result: PowerFlowResult, ybus) -> np.ndarray:
    """(n_bus,) d(system losses)/d(active injection) at each bus, from the AC Jacobian at ``result``.

    Injections are balanced by the reference bus; voltage magnitudes at generator buses and reactive
    injections elsewhere are held. LF = 1 + dP_ref/dP_i, with dP_ref/dP = J^-T (dP_ref/dx).
    """
    return _LossSensitivity(problem, ybus)(result)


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
    loss: _LossSensitivity
    nominal_lu: object  # the Jacobian's factorisation at the nominal state: each snapshot's first preconditioner


@dataclass
class _State:
    setpoint: np.ndarray
    shed: np.ndarray
    result: PowerFlowResult
    flow: np.ndarray | None = None  # (n_monitored,) ControlProblem.monitored_flow_mw, once measured
    feasible: bool | None = None  # ControlProblem.solved, once measured


def _new_highs() -> highspy.Highs:
    """A silent HiGHS instance (the library prints its banner on the first construction in a process:
    that one is constructed with stdout redirected)."""
    global _BANNER_DONE
    if _BANNER_DONE:
        h = highspy.Highs()
    else:
        try:
            fd = os.dup(1)
        except OSError:
            fd = -1
        try:
            if fd >= 0:
                with open(os.devnull, "w") as null:
                    os.dup2(null.fileno(), 1)
            h = highspy.Highs()
        finally:
            if fd >= 0:
                os.dup2(fd, 1)
                os.close(fd)
        _BANNER_DONE = True
    h.setOptionValue("output_flag", False)
    h.setOptionValue("log_to_console", False)
    h.setOptionValue("presolve", "off")  # small LPs, warm-started: presolve costs more than it saves
    h.setOptionValue("solver", "simplex")
    h.setOptionValue("threads", 1)
    return h


_BANNER_DONE = False


class _LinearProgram:
    """The LP of one set of decision variables: [up (n_g), down (n_g), shed (n_l), s].

    ``s`` is the imbalance left to primary response (MW; 0 in restoration). Rows (row-wise): 0 the
    total movement (coefficients 1 but on ``s``), 1 the power balance (coefficients 1 - loss factor),
    then the monitored-limit rows added lazily (``rows_in``: the monitored index of each). A round's
    costs, bounds and balance row are passed as one model (numpy arrays straight to HiGHS: one call,
    not one per changed coefficient) with the last round's basis (``setBasis``: a warm start); rows
    found violated within a round are added to the solved model (HiGHS keeps its basis). ``reset``
    forgets the rows and the basis, so that each snapshot starts from the same state.
    """

    def __init__(self, n_var: int):
        self.n_var = n_var
        self.cols = np.arange(n_var, dtype=np.int32)
        self.trust_index = self.cols[:-1]
        self.no_integrality = np.zeros(n_var, dtype=np.int32)  # all continuous
        self.h = _new_highs()
        self.reset()

    def reset(self) -> None:
        self.h.clearSolver()
        self.rows_in: list[int] = []
        self.row_index: list[np.ndarray] = []  # the flow rows' nonzero columns and values
        self.row_value: list[np.ndarray] = []
        self.row_lower = np.zeros(0)
        self.row_upper = np.zeros(0)
        self.basis = None

    def set_round(self, cost, balance, rhs, lower, upper, total_max, flow_lower, flow_upper) -> None:
        """A new round's costs, bounds, power-balance row, bound on the total movement and bounds of
        the flow rows (``flow_lower``, ``flow_upper``: per monitored element)."""
        n, n_flow = self.n_var, len(self.rows_in)
        if n_flow:
            idx = np.asarray(self.rows_in)
            self.row_lower, self.row_upper = flow_lower[idx], flow_upper[idx]
        lengths = np.array([n - 1, n] + [len(i) for i in self.row_index], dtype=np.int32)
        start = np.zeros(len(lengths), dtype=np.int32)
        np.cumsum(lengths[:-1], out=start[1:])
        index = np.concatenate([self.trust_index, self.cols] + self.row_index)
        value = np.concatenate([np.ones(n - 1), balance] + self.row_value)
        row_lower = np.concatenate([[-_INF, rhs], self.row_lower])
        row_upper = np.concatenate([[total_max, rhs], self.row_upper])
        self.h.passModel(
            n, 2 + n_flow, len(index), 2, 1, 0.0,  # row-wise matrix, minimise, no offset
            cost, lower, upper, row_lower, row_upper, start, index, value, self.no_integrality,
        )  # fmt: skip
        if self.basis is not None:
            self.h.setBasis(self.basis)

    def add_rows(self, new: np.ndarray, coefficients: np.ndarray, lower, upper) -> None:
        """Add monitored rows ``new`` with dense (n_new, n_var) ``coefficients``."""
        nz = coefficients != 0.0
        counts = nz.sum(axis=1)
        starts = np.zeros(len(new), dtype=np.int32)
        np.cumsum(counts[:-1], out=starts[1:])
        index = np.nonzero(nz)[1].astype(np.int32)
        values = coefficients[nz]
        self.h.addRows(len(new), lower[new], upper[new], len(index), starts, index, values)
        self.rows_in.extend(int(i) for i in new)
        ends = starts + counts
        self.row_index.extend(index[s:e] for s, e in zip(starts, ends))
        self.row_value.extend(values[s:e] for s, e in zip(starts, ends))
        self.row_lower = np.concatenate([self.row_lower, lower[new]])
        self.row_upper = np.concatenate([self.row_upper, upper[new]])

    def run(self):
        h = self.h
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            self.basis = None
            return None, h.modelStatusToString(status)
        self.basis = h.getBasis()
        return np.asarray(h.getSolution().col_value), ""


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
            (more at the band's upper edge, learnt from the steps: see ``_RefineLimits``).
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
        self._weights = _monitored_weights(problem)
        self._tie_branch = np.where(problem.is_tie, problem.tie_branch, 0)
        # injection pattern of 1 MW left to primary response: units by droop, loads by damping
        self._response_pattern = (
            np.bincount(self._gen_bus, e.beta_gen_mw_per_hz, g.n_bus)
            + np.bincount(self._load_bus, e.beta_load_mw_per_hz, g.n_bus)
        ) / e.beta_mw_per_hz
        self._topologies: OrderedDict[int, _Topology] = OrderedDict()
        self._lps: OrderedDict[tuple, _LinearProgram] = OrderedDict()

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
            loss = _LossSensitivity(self.problem, admittance_matrix(self.problem, outage))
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

    def _lp(self, gens: np.ndarray, loads: np.ndarray) -> _LinearProgram:
        key = (gens.tobytes(), loads.tobytes())
        lp = self._lps.get(key)
        if lp is None:
            if len(self._lps) >= 4:
                self._lps.popitem(last=False)
            lp = _LinearProgram(2 * len(gens) + len(loads) + 1)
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
        run = _Run(self, inputs, result, controllable_loads)
        state = _State(inputs.gen_p_mw[0].copy(), np.zeros(p.grid.n_load), result)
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

    def _merit(self, state: _State) -> float:
        return float(state.result.loss_mw[0]) + self.shed_penalty * float(state.shed.sum())

    def _improve(self, run: _Run, best: _State) -> tuple[_State, int]:
        """Trust-region SLP from the feasible state ``best``: only AC-feasible steps with lower losses
        are kept. Returns (the best state, AC power flows solved)."""
        p = self.problem
        step = max(self.refine_step_mw, self.refine_step_share * abs(run.post_imbalance))
        # the restoration step's imbalance error seeds the loss curvature (see _RefineLimits)
        moved = float(np.abs(best.setpoint - run.setpoint0).sum() + best.shed.sum())
        limits = _RefineLimits(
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
            moved = float(x[:-1].sum())
            trial = run.apply(best, x)
            used += 1
            if not trial.result.converged[0]:
                step *= 0.5
                continue
            ok = run.check(trial)
            limits.learn(p, float(x[-1]), moved, trial)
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


@dataclass
class _Linearisation:
    imbalance: float  # MW left to primary response at the state
    const_inj: np.ndarray  # (n_bus,) injection change that removes the present primary response
    lf: np.ndarray  # (n_bus,) loss factors
    base: np.ndarray  # (n_monitored,) monitored flows once the primary response is removed (DC estimate)


@dataclass
class _RefineLimits:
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

    def learn(self, problem: ControlProblem, s_lp: float, moved: float, trial: _State) -> None:
        s = float(trial.result.primary_response_mw[0])
        observed = max(s - s_lp, 0.0) / max(moved, 1.0) ** 2
        self.kappa = 1.5 * max(self.kappa, observed) if abs(s) > self.s_max else observed
        limit, flow = problem.limit_mw, trial.flow
        over = flow > limit
        self.flow_bias[over] += flow[over] - limit[over] + 1e-3 * limit[over]


class _Run:
    """One snapshot's data and LP rounds (``RedispatchOracle.solve``)."""

    def __init__(self, oracle: RedispatchOracle, inputs: PowerFlowInputs, result: PowerFlowResult, controllable):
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
        self.n_g, self.n_l = len(self.gens), len(self.controllable)
        self.p_min_g, self.p_max_g = self.p_min[self.gens], self.p_max[self.gens]
        self.lp = o._lp(self.gens, self.controllable)
        self.lp.reset()  # the same start for every snapshot: results do not depend on what was solved before
        topo.loss.start(topo.nominal_lu)
        # the imbalance left to primary response: its injection pattern per MW and its band
        self.w = o._response_pattern
        self.s_max = p.freq_tolerance_hz * o._beta
        size = np.maximum(self.p_max[self.gens], 0.0)
        self.unit_weight = size / max(size.sum(), 1e-9)  # a unit's share of the movable capacity
        s_gen, s_load = topo.rows[:, self.gen_bus], topo.rows[:, self.load_bus]
        self.a_flow = np.hstack([s_gen, -s_gen, s_load, (topo.rows @ self.w)[:, None]])  # (n_monitored, n_var)

    def measure(self, state: _State) -> np.ndarray:
        """The state's monitored flows (measured once)."""
        if state.flow is None:
            state.flow = self.problem.monitored_flow_mw(state.result)[0]
        return state.flow

    def check(self, state: _State) -> bool:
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

    def linearise(self, state: _State) -> _Linearisation:
        o, cur = self.oracle, state.result
        imbalance = float(cur.primary_response_mw[0])
        # present primary-response deviations, which vanish once the imbalance is covered
        gen_response = cur.gen_p_mw[0] - np.where(o._gen_in_service, state.setpoint, 0.0)
        damping = imbalance * o._beta_load / o._beta
        const_inj = -np.bincount(o._gen_bus, gen_response, self.n_bus) - np.bincount(o._load_bus, damping, self.n_bus)
        lf = self.topo.loss.evaluate(cur)
        base = o._anchor_flows(cur, self.measure(state)) + self.topo.rows @ const_inj
        return _Linearisation(imbalance, const_inj, lf, base)

    def predicted_gain(self, lin: _Linearisation, x: np.ndarray) -> float:
        """Loss decrease the linear model predicts for LP solution ``x`` (MW)."""
        n_g, n_l = self.n_g, self.n_l
        lf_gen, lf_load = lin.lf[self.gen_bus], lin.lf[self.load_bus]
        change = lf_gen @ (x[:n_g] - x[n_g : 2 * n_g]) + lf_load @ x[2 * n_g : 2 * n_g + n_l]
        change += (lin.lf @ self.w) * x[-1] + lin.lf @ lin.const_inj
        return -float(change)

    def lp_step(
        self,
        state: _State,
        lin: _Linearisation,
        margin: float,
        penalty: float,
        total_max: float,
        refine: _RefineLimits | None,
        unit_cap: np.ndarray | None = None,
    ):
        """Solve the round's LP (adding violated rows until none is left out); returns (x, '') or
        (None, reason). ``refine``: None in restoration (no imbalance left to primary response, limits
        as they are); in the improvement phase its tightening applies, and a limit is then never
        tighter than the present flow (a feasible state may have it inside the margin)."""
        o, lp, limit, two_sided = self.oracle, self.lp, self.problem.limit_mw, self.problem.is_tie
        ctl, n_g = self.controllable, self.n_g
        lf_gen, lf_load = lin.lf[self.gen_bus], lin.lf[self.load_bus]
        lf_w = float(lin.lf @ self.w)
        # variables [up, down, shed, s]: costs, balance coefficients, bounds
        cost, balance, lower, upper = (np.empty(self.lp.n_var) for _ in range(4))
        cost[:n_g] = lf_gen + penalty
        cost[n_g : 2 * n_g] = penalty - lf_gen
        cost[2 * n_g : -1] = lf_load + o.shed_penalty
        cost[-1] = lf_w
        balance[:n_g] = 1.0 - lf_gen
        balance[n_g : 2 * n_g] = lf_gen - 1.0
        balance[2 * n_g : -1] = 1.0 - lf_load
        balance[-1] = 1.0 - lf_w
        sp = state.setpoint[self.gens]
        up, down = self.p_max_g - sp, sp - self.p_min_g  # headroom (negative: beyond a limit)
        np.clip(-down, 0.0, None, out=lower[:n_g])  # forced up (below Pmin)
        np.clip(-up, 0.0, None, out=lower[n_g : 2 * n_g])  # forced down (above Pmax)
        forced = float(lower[: 2 * n_g].sum())
        np.clip(up, 0.0, None, out=up)
        np.clip(down, 0.0, None, out=down)
        if unit_cap is not None:
            np.minimum(up, unit_cap, out=up)
            np.minimum(down, unit_cap, out=down)
        upper[:n_g], upper[n_g : 2 * n_g] = up, down
        upper[2 * n_g : -1] = np.clip(self.max_shed[ctl] - state.shed[ctl], 0.0, None)
        lower[2 * n_g : -1] = 0.0
        if refine is None:
            lower[-1] = upper[-1] = 0.0
        else:  # within the band, and moved by at most the step bound
            lower[-1], upper[-1] = refine.s_bounds(lin.imbalance, total_max)
        np.maximum(upper, lower, out=upper)
        base = lin.base
        if refine is None:
            lim = limit * (1.0 - margin)
            hi = lim - base
            lo = np.where(two_sided, -lim - base, -_INF)
        else:
            lim = limit * (1.0 - margin) - refine.flow_bias
            hi = np.maximum(lim, base) - base
            lo = np.where(two_sided, np.minimum(-lim, base) - base, -_INF)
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

    def apply(self, state: _State, x: np.ndarray) -> _State:
        n_g, gens = self.n_g, self.gens
        sp = state.setpoint.copy()
        sp[gens] = np.clip(sp[gens] + x[:n_g] - x[n_g : 2 * n_g], self.p_min[gens], self.p_max[gens])
        shed = state.shed.copy()
        shed[self.controllable] += x[2 * n_g : 2 * n_g + self.n_l]
        return _State(sp, shed, self.solve_ac(sp, shed))
