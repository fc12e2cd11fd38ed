"""The oracle's network model: DC power transfer distribution factors of the monitored quantities
(from a sparse LU of the reduced susceptance matrix), the bus admittance matrix, and AC loss
sensitivities (d losses / d injection) from the Jacobian at a solved state.

Speed: the PTDF rows come from solves with B^T for the monitored rows only (one factorisation per
outage); the loss sensitivities reuse the Jacobian's sparsity pattern and a fill-reducing order (both
per outage), only refill its values, and solve the adjoint system by iterative refinement on a
factorisation of a nearby Jacobian.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.sparse.linalg import splu

from gridrl.grid.matpower import BUS_TYPE, REF_BUS_TYPE, branch_admittances
from gridrl.powerflow import PowerFlowResult
from gridrl.scenarios.problem import ControlProblem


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
        branch_weights = monitored_weights(problem)
    keep = np.flatnonzero(np.arange(n_bus) != ref)
    b_diag = csr_matrix((b, (np.arange(n_br), np.arange(n_br))), shape=(n_br, n_br))
    b_keep = (incidence[:, keep].T @ b_diag @ incidence[:, keep]).tocsc()
    weighted = (branch_weights @ b_diag @ incidence[:, keep]).toarray()  # (n_rows, n_keep)
    rows = np.zeros((weighted.shape[0], n_bus))
    if weighted.shape[0]:
        rows[:, keep] = splu(b_keep).solve(np.ascontiguousarray(weighted.T), trans="T").T
    return rows


def monitored_weights(problem: ControlProblem) -> csr_matrix:
    """(n_monitored, n_branch) sparse branch weights of the monitored quantities: a tie its branch's
    from-end flow, a flowgate the signed sum of its branches."""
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


class LossSensitivity:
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
    return LossSensitivity(problem, ybus)(result)
