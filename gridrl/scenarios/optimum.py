"""The true optimum of the re-dispatch decision: a full AC optimal power flow, solved by IPOPT via casadi.

The decision is the one the agents and ``RedispatchOracle`` make for one post-disturbance snapshot:
new setpoints for the in-service units, so that the HVDC block's imbalance is covered (frequency back
within ``freq_tolerance_hz``), every monitored tie-line and flowgate stays within its limit, every
setpoint stays within [Pmin, Pmax], and the system losses are as small as possible. It is written with
the project's own physics (``PowerFlowEngine``):

* variables: the setpoint ``P_set_i`` of every in-service unit, in [Pmin_i, Pmax_i]; the imbalance
  ``S`` left to primary response, |S| <= freq_tolerance_hz * beta; the bus voltage angles (the
  reference bus at its case angle) and the magnitudes of the PQ buses (buses without an in-service
  unit). Buses with an in-service unit hold their units' VG, as lightsim2grid does; reactive
  generation is free (no Q limits, as in the engine).
* primary response: unit i produces ``P_set_i + (beta_i / beta) S``; the demand of load j drops by
  ``(beta_load_j / beta) S`` (load damping), so delta f = -S / beta;
* AC power balance (P at every bus, Q at every PQ bus) with MATPOWER's branch model (taps, phase
  shifts, line charging, bus shunts, as ``oracle.admittance_matrix``), the snapshot's branch outage
  applied; HVDC infeeds are fixed injections;
* monitored limits as ``ControlProblem.monitored_flow_mw``: a tie on max(|P_from|, |P_to|) (four
  inequalities), a flowgate on the sum of its sending-end flows (one);
* objective: the engine's ``loss_mw``, the sum over branches of P_from + P_to (on the bundled grids,
  which have no bus conductance Gs, exactly total generation + HVDC - actual demand).

Inner margins: the frequency band and the monitored limits are, at the optimum, usually at their
bounds, and the engine's re-solve of the optimum's setpoints (Newton tolerance 1e-8 p.u.) lands within
about 1e-6 of the NLP's state, i.e. possibly a hair outside. The NLP is therefore solved with
|S| <= (1 - ``freq_margin``) * freq_tolerance_hz * beta (``freq_margin`` = 1e-4 by default) and
flows <= limit - ``limit_margin_mw`` (1e-3 MW by default); the setpoint bounds are exact (IPOPT's
result is clipped onto them, moving it by at most its bound relaxation, 1e-8 relative, ~1e-5 MW). ``feasible`` is
reported from the engine's re-solve only (``ControlProblem.solved``), never from IPOPT.

The NLP (casadi SX, sparse, exact Hessian, MUMPS) is built once per problem with the snapshot data
(loads P and Q, HVDC powers, branch in-service status) as parameters; a solve sets the parameters and
warm-starts IPOPT from the snapshot's solved state (or a given one).

Units versus plants: the optimum moves every in-service unit on its own, the oracle does so too; the
agents move plants (a common fraction of the units' reserves). Units at one bus are one injection for
the physics, and a common fraction reaches every plant total in [sum Pmin, sum Pmax], so with plants
of one bus each (``per_bus``, every bundled grid) the agents can reach the optimum's state exactly;
with plants spanning buses, or in-service units in no plant, the optimum is a relaxation (a lower
bound on the agents' losses): ``ACOptimum.exact_for_plants`` says which.

Load shedding (grids with controllable loads): each controllable load j may shed ``sigma_j`` in
[0, max_shed_fraction * P_load_j] of its active demand (its reactive demand stays, as in the env's eq. 18), and
the objective becomes ``shed_weight * sum(sigma) + losses``: minimum shed first, then losses. With
``shed_weight`` (default 1,000) far above any MW of losses a MW of shed could save (a marginal loss factor is
well below 1), the optimum sheds only what the frequency band and the limits need, and among the re-dispatches
with that shed the one with the least losses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix

from gridrl.errors import InputError
from gridrl.grid.matpower import BS, BUS_TYPE, GS, REF_BUS_TYPE, VA, VG, branch_admittances
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import SHED_RANK_WEIGHT, ControlProblem


class OptimumUnsupportedError(InputError):
    """The grid has a feature the AC optimum does not model (the message names it)."""


@dataclass
class OptimumResult:
    """The AC optimum of one snapshot.

    converged: IPOPT reported success. feasible: the optimum's setpoints, re-solved by the project's
        engine, satisfy ``ControlProblem.solved`` (converged, |delta f| within tolerance, no overflow,
        units within limits).
    gen_setpoint_mw: (n_gen,) the optimum's setpoints (out-of-service units keep the input's values).
    loss_mw: losses of the engine's re-solve. opf_loss_mw: the NLP's losses.
    imbalance_mw: S, the NLP's imbalance left to primary response (delta f = -S / beta).
    solve_ms: wall time of ``solve`` (NLP and engine re-solve); ipopt_ms: IPOPT's part.
    iterations: IPOPT iterations. status: IPOPT's return status string.
    result: the engine's re-solve (one row).
    shed_mw: (n_load,) the active demand shed at each load (0 without controllable loads).
    opf_monitored_flow_mw: (n_monitored,) the NLP's monitored flows, measured as
        ``ControlProblem.monitored_flow_mw`` measures the engine's.
    """

    converged: bool
    feasible: bool
    gen_setpoint_mw: np.ndarray
    loss_mw: float
    opf_loss_mw: float
    imbalance_mw: float
    solve_ms: float
    iterations: int
    status: str
    result: PowerFlowResult
    ipopt_ms: float = 0.0
    opf_monitored_flow_mw: np.ndarray | None = None
    shed_mw: np.ndarray | None = None


class ACOptimum:
    """AC-OPF optimum of the re-dispatch for snapshots of a ``ControlProblem``.

    Args:
        problem: the problem (grid, engine, limits, frequency tolerance).
        tol: IPOPT's convergence tolerance. max_iter: IPOPT's iteration cap. print_level: IPOPT's
            verbosity (0: silent).
        freq_margin: fraction of the frequency band kept free (see the module docstring); 1 closes the
            band: S = 0, frequency exactly recovered (a plain AC OPF, used to cross-check against PYPOWER).
        limit_margin_mw: MW kept free below each monitored limit.
        ipopt_options: extra IPOPT options (names without the ``ipopt.`` prefix).
        shed_weight: MW of losses one MW of shed load counts as in the objective (grids with controllable
            loads; see the module docstring).
    """

    def __init__(
        self,
        problem: ControlProblem,
        tol: float = 1e-8,
        max_iter: int = 300,
        print_level: int = 0,
        freq_margin: float = 1e-4,
        limit_margin_mw: float = 1e-3,
        ipopt_options: dict | None = None,
        shed_weight: float = SHED_RANK_WEIGHT,
    ):
        try:
            import casadi as ca
        except ImportError as exc:
            raise ImportError("ACOptimum needs casadi (IPOPT), a dependency of gridrl: pip install casadi") from exc

        start = time.perf_counter()
        self.problem = problem
        self.freq_margin = float(freq_margin)
        self.limit_margin_mw = float(limit_margin_mw)
        g, e = problem.grid, problem.engine
        if not shed_weight > 0:
            raise ValueError(f"shed_weight must be positive, got {shed_weight}")
        self.shed_weight = float(shed_weight)
        if not g.bus_active.all():
            raise OptimumUnsupportedError(
                f"{g.case_path}: bus type 4 (isolated) on {int((~g.bus_active).sum())} bus(es): the AC optimum "
                "needs every bus in the one island"
            )
        plant_of_gen = g.plant_of_gen
        #: every in-service unit in a plant whose units share one bus (see the module docstring)
        self.exact_for_plants = bool(
            (plant_of_gen[g.gen_in_service] >= 0).all() and all(len(np.unique(g.gen_bus[p])) <= 1 for p in g.plants)
        )
        case, base = g.case, g.base_mva
        self._base = base
        n_bus, n_br = g.n_bus, g.n_branch
        ref = np.flatnonzero(case.bus[:, BUS_TYPE] == REF_BUS_TYPE)
        self._ref = int(ref[0])

        # voltage-controlled buses: those with an in-service unit, at the units' VG (lightsim2grid's rule)
        on = np.flatnonzero(g.gen_in_service)
        self._gen_on = on
        vset = np.full(n_bus, np.nan)
        for i in on:
            b, vg = g.gen_bus[i], case.gen[i, VG]
            if np.isfinite(vset[b]) and abs(vset[b] - vg) > 1e-12:
                raise OptimumUnsupportedError(
                    f"{g.case_path}: bus row {b} has in-service units with different VG ({vset[b]} and {vg})"
                )
            vset[b] = vg
        if not np.isfinite(vset[self._ref]):
            raise OptimumUnsupportedError(f"{g.case_path}: the reference bus has no in-service unit")
        controlled = np.isfinite(vset)
        # the engine holds exactly these magnitudes (a guard against a change in lightsim2grid's rule)
        engine_vm = problem.nominal.result.bus_vm_pu[0][controlled]
        if not np.allclose(engine_vm, vset[controlled], rtol=0.0, atol=1e-9):
            raise RuntimeError(
                f"{g.case_path}: the engine's voltage magnitudes at voltage-controlled buses differ from their "
                f"units' VG by up to {np.abs(engine_vm - vset[controlled]).max():.2e} p.u."
            )
        self._pq = np.flatnonzero(~controlled)
        self._va_free = np.flatnonzero(np.arange(n_bus) != self._ref)
        self._vset = vset
        self._va_ref = np.deg2rad(case.bus[self._ref, VA])

        yff, yft, ytf, ytt = branch_admittances(case.branch)  # per unit, without the status
        f, t = g.branch_from_bus, g.branch_to_bus
        self._branch_on_case = g.branch_in_service.astype(np.float64)

        # units, loads, HVDC
        self._beta = e.beta_mw_per_hz
        share_gen = e.beta_gen_mw_per_hz[on] / self._beta
        share_load = e.beta_load_mw_per_hz / self._beta
        self._share_gen = share_gen
        self._p_min = g.gen_p_min_mw[on] / base
        self._p_max = g.gen_p_max_mw[on] / base
        hvdc_bus = np.array([h.bus for h in g.hvdc], dtype=np.int64)
        n_on, n_load, n_hvdc = len(on), g.n_load, len(hvdc_bus)

        def incidence(buses, n_cols):
            return ca.DM(csr_matrix((np.ones(n_cols), (buses, np.arange(n_cols))), shape=(n_bus, n_cols)))

        # ---------------------------------------------------------------- the NLP
        va_x = ca.SX.sym("va", len(self._va_free))
        vm_x = ca.SX.sym("vm", len(self._pq))
        pset = ca.SX.sym("pset", n_on)
        s = ca.SX.sym("s")
        controllable = np.asarray(g.controllable_loads, dtype=np.int64)
        self._controllable = controllable
        shed = ca.SX.sym("shed", len(controllable))
        p_load = ca.SX.sym("p_load", n_load)
        q_load = ca.SX.sym("q_load", n_load)
        p_hvdc = ca.SX.sym("p_hvdc", n_hvdc)
        status = ca.SX.sym("status", n_br)

        va = ca.SX(n_bus, 1)
        va[self._ref] = self._va_ref
        va[self._va_free.tolist()] = va_x
        vm = ca.SX(n_bus, 1)
        vm[np.flatnonzero(controlled).tolist()] = vset[controlled]
        vm[self._pq.tolist()] = vm_x

        vf, vt = vm[f.tolist()], vm[t.tolist()]
        dth = va[f.tolist()] - va[t.tolist()]
        cos, sin = ca.cos(dth), ca.sin(dth)
        vv = vf * vt
        dm = lambda a: ca.DM(np.asarray(a, dtype=np.float64))
        gff, bff, gft, bft = dm(yff.real), dm(yff.imag), dm(yft.real), dm(yft.imag)
        gtt, btt, gtf, btf = dm(ytt.real), dm(ytt.imag), dm(ytf.real), dm(ytf.imag)
        p_from = status * (gff * vf**2 + vv * (gft * cos + bft * sin))
        q_from = status * (-bff * vf**2 + vv * (gft * sin - bft * cos))
        p_to = status * (gtt * vt**2 + vv * (gtf * cos - btf * sin))
        q_to = status * (-btt * vt**2 + vv * (-gtf * sin - btf * cos))

        c_from, c_to = incidence(f, n_br), incidence(t, n_br)
        c_gen, c_load = incidence(g.gen_bus[on], n_on), incidence(g.load_bus, n_load)
        gs, bs = dm(case.bus[:, GS] / base), dm(case.bus[:, BS] / base)
        p_inj = ca.mtimes(c_from, p_from) + ca.mtimes(c_to, p_to) + gs * vm**2
        q_inj = ca.mtimes(c_from, q_from) + ca.mtimes(c_to, q_to) - bs * vm**2
        demand = p_load
        if len(controllable):
            shed_of_load = ca.DM(
                csr_matrix(
                    (np.ones(len(controllable)), (controllable, np.arange(len(controllable)))),
                    shape=(n_load, len(controllable)),
                )
            )
            demand = p_load - ca.mtimes(shed_of_load, shed)
        p_supply = ca.mtimes(c_gen, pset + dm(share_gen) * s) - ca.mtimes(c_load, demand - dm(share_load) * s)
        if n_hvdc:
            p_supply = p_supply + ca.mtimes(incidence(hvdc_bus, n_hvdc), p_hvdc)
        q_balance = (q_inj + ca.mtimes(c_load, q_load))[self._pq.tolist()]

        # monitored limits (as ControlProblem.monitored_flow_mw)
        tie = problem.is_tie
        tie_br = problem.tie_branch[tie]
        fg = ~tie
        mon = []
        if tie.any():
            mon += [p_from[tie_br.tolist()], p_to[tie_br.tolist()]]
        if fg.any():
            mf = ca.DM(problem._mon_from[np.flatnonzero(fg)])
            mt = ca.DM(problem._mon_to[np.flatnonzero(fg)])
            mon.append(ca.mtimes(mf, p_from) + ca.mtimes(mt, p_to))
        limit = problem.limit_mw / base
        margin = self.limit_margin_mw / base
        lim_tie, lim_fg = limit[tie] - margin, limit[fg] - margin
        self._lbg = np.concatenate(
            [np.zeros(n_bus + len(self._pq)), -lim_tie, -lim_tie, np.full(int(fg.sum()), -np.inf)]
        )
        self._ubg = np.concatenate([np.zeros(n_bus + len(self._pq)), lim_tie, lim_tie, lim_fg])

        constraints = ca.vertcat(p_inj - p_supply, q_balance, *mon)
        x = ca.vertcat(va_x, vm_x, pset, s, shed)
        params = ca.vertcat(p_load, q_load, p_hvdc, status)
        loss = ca.sum1(p_from + p_to)
        objective = loss + self.shed_weight * ca.sum1(shed) if len(controllable) else loss
        self._n_va, self._n_vm, self._n_on = len(self._va_free), len(self._pq), n_on
        opts = {
            "print_time": False,
            "ipopt": {
                "tol": float(tol),
                "max_iter": int(max_iter),
                "print_level": int(print_level),
                "sb": "yes",
                "linear_solver": "mumps",
                **(ipopt_options or {}),
            },
        }
        self._solver = ca.nlpsol("ac_optimum", "ipopt", {"x": x, "p": params, "f": objective, "g": constraints}, opts)
        s_max = (1.0 - self.freq_margin) * problem.freq_tolerance_hz * self._beta / base
        # x = [va, vm, pset, s, shed]; a solve sets the shed's upper bounds from the snapshot's demand
        n_shed = len(controllable)
        self._lbx = np.concatenate(
            [np.full(self._n_va, -np.inf), np.full(self._n_vm, 0.0), self._p_min, [-s_max], np.zeros(n_shed)]
        )
        self._ubx = np.concatenate(
            [np.full(self._n_va, np.inf), np.full(self._n_vm, np.inf), self._p_max, [s_max], np.zeros(n_shed)]
        )
        self._i_s = self._n_va + self._n_vm + n_on  # where s sits in x; the shed follows it
        self._monitored_fn = ca.Function("monitored", [x, params], [ca.vertcat(*mon)])
        self._loss_fn = ca.Function("loss", [x, params], [loss])
        self._n_tie = int(tie.sum())
        self.build_s = time.perf_counter() - start

    # ------------------------------------------------------------------ helpers
    def _params(self, inputs: PowerFlowInputs) -> np.ndarray:
        status = self._branch_on_case.copy()
        outage = int(inputs.branch_outage[0])
        if outage >= 0:
            status[outage] = 0.0
        b = self._base
        return np.concatenate([inputs.load_p_mw[0] / b, inputs.load_q_mvar[0] / b, inputs.hvdc_p_mw[0] / b, status])

    def _start_point(self, inputs: PowerFlowInputs, start: PowerFlowResult, setpoint_mw: np.ndarray) -> np.ndarray:
        """x0 from a solved state: its voltages; the setpoints moved so that, with S clipped into the
        frequency band, the units take up what primary response took beyond the band."""
        b, on = self._base, self._gen_on
        s_start = float(start.primary_response_mw[0]) / b
        s_max = self._ubx[-1]
        s0 = float(np.clip(s_start, -s_max, s_max))
        share = self._share_gen / max(self._share_gen.sum(), 1e-12)
        pset0 = np.clip(setpoint_mw[on] / b + share * (s_start - s0), self._p_min, self._p_max)
        va = np.deg2rad(start.bus_va_deg[0])
        shed0 = np.zeros(len(self._controllable))
        return np.concatenate([va[self._va_free], start.bus_vm_pu[0][self._pq], pset0, [s0], shed0])

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        inputs: PowerFlowInputs,
        start: PowerFlowResult | None = None,
        start_setpoint_mw: np.ndarray | None = None,
    ) -> OptimumResult:
        """The AC optimum of one snapshot.

        inputs: one row (its ``gen_p_mw`` are the setpoints before the correction). start: a solved
        state to warm-start from (one row), by default the engine's solve of ``inputs`` (the
        post-disturbance state). start_setpoint_mw: (n_gen,) the setpoints ``start`` was solved
        with, by default ``inputs.gen_p_mw``.
        """
        t0 = time.perf_counter()
        p = self.problem
        if inputs.batch_size != 1:
            raise ValueError(f"ACOptimum.solve takes one row, got {inputs.batch_size}; use solve_batch")
        p.engine._validate(inputs)
        if start is None:
            start = p.solve(inputs)
        if not start.converged[0]:
            start = p.nominal.result
            start_setpoint_mw = p.nominal.gen_p_mw
        setpoint0 = inputs.gen_p_mw[0] if start_setpoint_mw is None else np.asarray(start_setpoint_mw, np.float64)
        x0 = self._start_point(inputs, start, setpoint0)
        params = self._params(inputs)
        ubx = self._ubx
        if len(self._controllable):
            ubx = ubx.copy()
            ubx[self._i_s + 1 :] = p.grid.sheddable_mw(inputs.load_p_mw[0]) / self._base
        t1 = time.perf_counter()
        sol = self._solver(x0=x0, p=params, lbx=self._lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        ipopt_ms = 1e3 * (time.perf_counter() - t1)
        stats = self._solver.stats()
        xs = np.asarray(sol["x"]).ravel()
        i0 = self._n_va + self._n_vm
        pset = np.clip(xs[i0 : i0 + self._n_on], self._p_min, self._p_max) * self._base
        setpoint = inputs.gen_p_mw[0].astype(np.float64).copy()
        setpoint[self._gen_on] = pset
        shed_mw = np.zeros(p.grid.n_load)
        shed_mw[self._controllable] = np.clip(xs[self._i_s + 1 :], 0.0, ubx[self._i_s + 1 :]) * self._base
        check = PowerFlowInputs(
            load_p_mw=inputs.load_p_mw - shed_mw[None],
            load_q_mvar=inputs.load_q_mvar,
            gen_p_mw=setpoint[None],
            hvdc_p_mw=inputs.hvdc_p_mw,
            branch_outage=inputs.branch_outage,
        )
        result = p.solve(check)
        mon = np.asarray(self._monitored_fn(xs, params)).ravel() * self._base
        k = self._n_tie
        monitored = np.empty(p.grid.n_monitored)
        monitored[p.is_tie] = np.maximum(np.abs(mon[:k]), np.abs(mon[k : 2 * k]))
        monitored[~p.is_tie] = mon[2 * k :]
        feasible = bool(p.solved(result, setpoint[None])[0])
        return OptimumResult(
            converged=bool(stats["success"]),
            feasible=feasible,
            gen_setpoint_mw=setpoint,
            loss_mw=float(result.loss_mw[0]) if result.converged[0] else float("nan"),
            opf_loss_mw=float(self._loss_fn(xs, params)) * self._base,
            imbalance_mw=float(xs[self._i_s]) * self._base,
            solve_ms=1e3 * (time.perf_counter() - t0),
            iterations=int(stats["iter_count"]),
            status=str(stats["return_status"]),
            result=result,
            ipopt_ms=ipopt_ms,
            opf_monitored_flow_mw=monitored,
            shed_mw=shed_mw,
        )

    def solve_batch(self, inputs: PowerFlowInputs, results: PowerFlowResult) -> dict[str, np.ndarray]:
        """The optimum of every row of ``inputs``, each warm-started from its row of ``results`` (the
        solved post-disturbance states). Returns arrays with leading dimension B: feasible, converged,
        loss_mw, opf_loss_mw, gen_setpoint_mw (B, n_gen), imbalance_mw, solve_ms, iterations, shed_mw (B, n_load)."""
        rows = [
            self.solve(inputs.rows(slice(i, i + 1)), results.rows(slice(i, i + 1))) for i in range(inputs.batch_size)
        ]
        n_gen = self.problem.grid.n_gen
        return {
            "feasible": np.array([r.feasible for r in rows], dtype=bool),
            "converged": np.array([r.converged for r in rows], dtype=bool),
            "loss_mw": np.array([r.loss_mw for r in rows], dtype=np.float64),
            "opf_loss_mw": np.array([r.opf_loss_mw for r in rows], dtype=np.float64),
            "gen_setpoint_mw": np.stack([r.gen_setpoint_mw for r in rows]) if rows else np.zeros((0, n_gen)),
            "imbalance_mw": np.array([r.imbalance_mw for r in rows], dtype=np.float64),
            "solve_ms": np.array([r.solve_ms for r in rows], dtype=np.float64),
            "iterations": np.array([r.iterations for r in rows], dtype=np.int64),
            "shed_mw": np.stack([r.shed_mw for r in rows]) if rows else np.zeros((0, self.problem.grid.n_load)),
        }
