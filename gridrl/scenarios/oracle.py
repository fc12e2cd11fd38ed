"""Sensitivity-based security-constrained re-dispatch: the industry's present method, as an oracle.

A linear program over generator setpoint changes (and load shedding where allowed) minimises the
change in system losses, linearised with loss sensitivities from the AC solution, subject to
  * power balance including those sensitivities (so frequency returns to nominal), and
  * DC PTDF limits on every monitored tie-line and flowgate (with a safety margin),
solved with SciPy's HiGHS, then checked with an AC power flow and re-linearised at the AC result
until the AC state is within limits and frequency is recovered (or the iteration budget ends).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import csr_matrix

from gridrl.grid.matpower import BR_X, BUS_TYPE, REF_BUS_TYPE, TAP
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import ControlProblem


def dc_ptdf(problem: ControlProblem, outage: int = -1) -> np.ndarray:
    """(n_branch, n_bus) DC power transfer distribution factors, reference bus as slack (MW/MW).

    ``outage``: a branch row taken out of service (its row is zero).
    """
    g = problem.grid
    x = g.case.branch[:, BR_X]
    tap = np.where(g.case.branch[:, TAP] == 0, 1.0, g.case.branch[:, TAP])
    in_service = g.branch_in_service.copy()
    if outage >= 0:
        in_service[outage] = False
    b = np.where(in_service, 1.0 / (x * tap), 0.0)
    n_br, n_bus = g.n_branch, g.n_bus
    incidence = csr_matrix(
        (
            np.r_[np.ones(n_br), -np.ones(n_br)],
            (np.r_[np.arange(n_br), np.arange(n_br)], np.r_[g.branch_from_bus, g.branch_to_bus]),
        ),
        shape=(n_br, n_bus),
    )
    b_bus = (
        incidence.T @ csr_matrix((b, (np.arange(n_br), np.arange(n_br))), shape=(n_br, n_br)) @ incidence
    ).toarray()
    ref = int(np.flatnonzero(g.case.bus[:, BUS_TYPE] == REF_BUS_TYPE)[0])
    keep = np.flatnonzero(np.arange(n_bus) != ref)
    theta = np.zeros((n_bus, n_bus))
    theta[np.ix_(keep, keep)] = np.linalg.inv(b_bus[np.ix_(keep, keep)])
    return b[:, None] * (incidence @ theta)


def admittance_matrix(problem: ControlProblem, outage: int = -1):
    """(n_bus, n_bus) sparse complex bus admittance matrix (p.u.), MATPOWER's branch model."""
    g = problem.grid
    br = g.case.branch
    in_service = g.branch_in_service.copy()
    if outage >= 0:
        in_service[outage] = False
    ys = np.where(in_service, 1.0 / (br[:, 2] + 1j * br[:, BR_X]), 0.0)
    bc = np.where(in_service, br[:, 4], 0.0)
    tap = np.where(br[:, TAP] == 0, 1.0, br[:, TAP]) * np.exp(1j * np.deg2rad(br[:, 9]))
    ytt = ys + 0.5j * bc
    yff = ytt / (tap * np.conj(tap))
    yft = -ys / np.conj(tap)
    ytf = -ys / tap
    f, t = g.branch_from_bus, g.branch_to_bus
    shunt = (g.case.bus[:, 4] + 1j * g.case.bus[:, 5]) / g.base_mva
    n = g.n_bus
    rows = np.r_[f, f, t, t, np.arange(n)]
    cols = np.r_[f, t, f, t, np.arange(n)]
    return csr_matrix((np.r_[yff, yft, ytf, ytt, shunt], (rows, cols)), shape=(n, n))


def loss_sensitivities(problem: ControlProblem, result: PowerFlowResult, ybus) -> np.ndarray:
    """(n_bus,) d(system losses)/d(active injection) at each bus, from the AC Jacobian at ``result``.

    Injections are balanced by the reference bus; voltage magnitudes at generator buses and reactive
    injections elsewhere are held. LF = 1 + dP_ref/dP_i, with dP_ref/dP = J^-T (dP_ref/dx).
    """
    from scipy.sparse import diags, hstack, vstack
    from scipy.sparse.linalg import spsolve

    g = problem.grid
    v = result.bus_vm_pu[0] * np.exp(1j * np.deg2rad(result.bus_va_deg[0]))
    ref = int(np.flatnonzero(g.case.bus[:, BUS_TYPE] == REF_BUS_TYPE)[0])
    pv = np.zeros(g.n_bus, dtype=bool)
    pv[g.gen_bus[g.gen_in_service]] = True
    non_ref = np.flatnonzero(np.arange(g.n_bus) != ref)
    pq = np.flatnonzero(~pv & (np.arange(g.n_bus) != ref))
    current = ybus @ v
    dv_m = diags(v / np.abs(v))
    ds_dvm = diags(v) @ np.conj(ybus @ dv_m) + diags(np.conj(current)) @ dv_m
    ds_dva = 1j * diags(v) @ np.conj(diags(current) - ybus @ diags(v))
    ds_dva, ds_dvm = ds_dva.tocsr(), ds_dvm.tocsr()
    jac = vstack(
        [
            hstack([ds_dva[non_ref][:, non_ref].real, ds_dvm[non_ref][:, pq].real]),
            hstack([ds_dva[pq][:, non_ref].imag, ds_dvm[pq][:, pq].imag]),
        ]
    ).tocsc()
    grad_ref = np.r_[ds_dva[ref].toarray()[0, non_ref].real, ds_dvm[ref].toarray()[0, pq].real]
    adjoint = spsolve(jac.T.tocsc(), grad_ref)
    lf = np.zeros(g.n_bus)
    lf[non_ref] = 1.0 + adjoint[: len(non_ref)]
    return lf


@dataclass
class OracleResult:
    """Outcome of one re-dispatch.

    feasible: AC state within every monitored limit, |delta f| within tolerance and every in-service
        unit's setpoint within [Pmin, Pmax] (``ControlProblem.solved``).
    gen_setpoint_mw: (n_gen,) final setpoints (within the unit limits whenever ``feasible``).
    shed_mw: (n_load,) load shed.
    loss_mw: AC losses of the final state. iterations: LP + AC rounds. solve_ms: wall time.
    result: the final AC power flow (one row). reason: why it is infeasible, '' otherwise.
    """

    feasible: bool
    gen_setpoint_mw: np.ndarray
    shed_mw: np.ndarray
    loss_mw: float
    iterations: int
    solve_ms: float
    result: PowerFlowResult
    reason: str = ""


class RedispatchOracle:
    """Iterated LP + AC re-dispatch for snapshots of a ``ControlProblem``.

    Args:
        margin: fraction of each limit kept free in the LP (AC and DC flows differ a little).
        max_rounds: LP + AC iterations.
        move_penalty: objective cost per MW moved (MW of losses per MW), so that among equal-loss
            re-dispatches the smallest is chosen.
        trust: the total MW moved in a round is at most (1 + trust) * |imbalance| + ``trust_mw``;
            the loss linearisation holds only near the operating point, and without this bound the
            LP trades hundreds of MW between units of opposite loss factor for losses it cannot win.
        shed_penalty: objective cost per MW shed (load is shed only when needed).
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
    ):
        self.problem = problem
        self.margin = margin
        self.max_rounds = max_rounds
        self.move_penalty = move_penalty
        self.shed_penalty = shed_penalty
        self.trust = trust
        self.trust_mw = trust_mw
        g = problem.grid
        self._ptdf: dict[int, np.ndarray] = {}
        self._ybus: dict[int, object] = {}
        self._gen_on = np.flatnonzero(g.gen_in_service & (g.gen_p_max_mw > 0))
        self._beta_load = problem.engine.beta_load_mw_per_hz
        self._beta = problem.engine.beta_mw_per_hz

    def ptdf(self, outage: int) -> np.ndarray:
        if outage not in self._ptdf:
            if len(self._ptdf) > 16:
                self._ptdf.clear()
            self._ptdf[outage] = dc_ptdf(self.problem, outage)
        return self._ptdf[outage]

    def ybus(self, outage: int):
        if outage not in self._ybus:
            if len(self._ybus) > 16:
                self._ybus.clear()
            self._ybus[outage] = admittance_matrix(self.problem, outage)
        return self._ybus[outage]

    def _monitored_rows(self, ptdf: np.ndarray, result: PowerFlowResult):
        """Sensitivities (n_mon, n_bus) and present values (n_mon,) of the LP's monitored quantities.

        Ties are limited in both directions on their from-end flow; flowgates on their signed sum.
        """
        p = self.problem
        rows, flows, two_sided = [], [], []
        for i, m in enumerate(p.grid.monitored):
            rows.append((m.signs[:, None] * ptdf[m.branches]).sum(axis=0))
            if m.kind == "tie":
                flows.append(result.branch_p_from_mw[0, m.branches[0]])
                two_sided.append(True)
            else:
                flows.append(p.monitored_flow_mw(result)[0, i])
                two_sided.append(False)
        return np.array(rows), np.array(flows), np.array(two_sided)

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
        p, g = self.problem, self.problem.grid
        setpoint = inputs.gen_p_mw[0].copy()
        load_p = inputs.load_p_mw[0].copy()
        shed = np.zeros(g.n_load)
        controllable = g.controllable_loads if controllable_loads is None else controllable_loads
        max_shed = g.max_shed_fraction * np.clip(load_p, 0.0, None)
        ptdf = self.ptdf(int(inputs.branch_outage[0]))
        p_min, p_max = g.gen_p_min_mw, g.gen_p_max_mw
        outside = g.gen_in_service & ((setpoint > p_max) | (setpoint < p_min))
        gens = np.union1d(self._gen_on, np.flatnonzero(outside)) if outside.any() else self._gen_on
        gen_bus = g.gen_bus[gens]
        load_bus = g.load_bus[controllable]
        limit = p.limit_mw * (1.0 - self.margin)
        current = result
        reason = "no AC-feasible re-dispatch found"
        rounds = 0
        for rounds in range(1, self.max_rounds + 1):
            if not current.converged[0]:
                reason = "AC power flow diverged"
                break
            if rounds > 1 and p.solved(current, setpoint[None])[0]:
                break
            imbalance = current.primary_response_mw[0]
            # present primary-response deviations, which vanish once the imbalance is covered
            gen_response = current.gen_p_mw[0] - np.where(g.gen_in_service, setpoint, 0.0)
            damping = imbalance * self._beta_load / self._beta
            const_inj = -np.bincount(g.gen_bus, gen_response, g.n_bus) - np.bincount(g.load_bus, damping, g.n_bus)
            loss_factor = loss_sensitivities(p, current, self.ybus(int(inputs.branch_outage[0])))
            sens, mon_flow, two_sided = self._monitored_rows(ptdf, current)
            lf_gen, lf_load = loss_factor[gen_bus], loss_factor[load_bus]
            n_g, n_l = len(gens), len(load_bus)
            # variables: [up (n_g), down (n_g), shed (n_l)]; injection change = up - down + shed + const
            c = np.r_[lf_gen + self.move_penalty, -lf_gen + self.move_penalty, lf_load + self.shed_penalty]
            a_eq = np.r_[1.0 - lf_gen, -(1.0 - lf_gen), 1.0 - lf_load][None]
            b_eq = np.array([imbalance + loss_factor @ const_inj])
            s_gen, s_load = sens[:, gen_bus], sens[:, load_bus]
            a_flow = np.hstack([s_gen, -s_gen, s_load])
            base = mon_flow + sens @ const_inj
            # movement forced by the limits: down by at least setpoint - Pmax, up by at least Pmin - setpoint
            force_up = np.clip(p_min[gens] - setpoint[gens], 0.0, None)
            force_down = np.clip(setpoint[gens] - p_max[gens], 0.0, None)
            a_ub = [a_flow, np.r_[np.ones(2 * n_g), np.zeros(n_l)][None]]
            b_ub = [
                limit - base,
                [(1.0 + self.trust) * abs(imbalance) + self.trust_mw + force_up.sum() + force_down.sum()],
            ]
            if two_sided.any():
                a_ub.append(-a_flow[two_sided])
                b_ub.append(limit[two_sided] + base[two_sided])
            upper = np.r_[
                np.clip(p_max[gens] - setpoint[gens], 0, None),
                np.clip(setpoint[gens] - p_min[gens], 0, None),
                np.clip(max_shed[controllable] - shed[controllable], 0, None),
            ]
            lower = np.r_[force_up, force_down, np.zeros(n_l)]
            lp = linprog(
                c,
                A_ub=np.vstack(a_ub),
                b_ub=np.concatenate(b_ub),
                A_eq=a_eq,
                b_eq=b_eq,
                bounds=np.c_[lower, np.maximum(upper, lower)],
                method="highs",
            )
            if lp.status != 0:
                reason = f"LP {('infeasible' if lp.status == 2 else lp.message)} in round {rounds}"
                break
            x = lp.x
            setpoint[gens] = np.clip(setpoint[gens] + x[:n_g] - x[n_g : 2 * n_g], p_min[gens], p_max[gens])
            shed[controllable] += x[2 * n_g :]
            step_inputs = PowerFlowInputs(
                load_p_mw=(load_p - shed)[None],
                load_q_mvar=inputs.load_q_mvar,
                gen_p_mw=setpoint[None],
                hvdc_p_mw=inputs.hvdc_p_mw,
                branch_outage=inputs.branch_outage,
            )
            current = p.solve(step_inputs)
        feasible = bool(p.solved(current, setpoint[None])[0])
        return OracleResult(
            feasible=feasible,
            gen_setpoint_mw=setpoint,
            shed_mw=shed,
            loss_mw=float(current.loss_mw[0]),
            iterations=rounds,
            solve_ms=1e3 * (time.perf_counter() - start),
            result=current,
            reason="" if feasible else reason,
        )
