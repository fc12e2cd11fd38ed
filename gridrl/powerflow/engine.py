"""AC power flow with primary frequency response, on lightsim2grid.

Primary response is a distributed slack: every in-service generator takes a share of the
imbalance in proportion to its droop stiffness beta_i = Pmax_i / (R_i f0) (MW/Hz), and every
load bus gives up demand in proportion to its damping D P_load,i / f0 (modelled as a lightsim2grid
storage unit at the bus, at zero setpoint, that only takes part in the slack). In steady state all
shares see the same frequency, so the imbalance ``S`` absorbed by the slack implies
``delta_f = -S / beta`` with ``beta = sum beta_i + sum D_i``.

HVDC infeeds are fixed active injections (lightsim2grid static generators), not dc lines: the
converter's own dynamics play no part in the problem and blocking is a change of that injection.

The solver is lightsim2grid's Newton-Raphson (KLU) through ``ScenarioSweepCPP``, which solves many
rows (snapshots) in one call on ``n_threads`` OS threads; a single solve is a one-row batch. On large
grids its chord variant (the Jacobian factorised once per row, then reused) is the default: the
factorisation dominates an iteration there, and the rows it does not bring to the tolerance are solved
again with the full Newton method, so a row is flagged diverged only where full Newton fails too.
Where gridrl's plugin is built (``python -m gridrl.powerflow``) the same Newton-Raphson runs with
a KLU solver that skips refactorising the Jacobian it holds: the rows of a call share their first one
(one starting state), so each thread factorises it once per call; the numbers are bitwise the same.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields

import numpy as np
from scipy.sparse import csr_matrix, diags
from scipy.sparse.linalg import splu

from gridrl.grid import Grid
from gridrl.grid.matpower import BR_R, BS, BUS_TYPE, GS, REF_BUS_TYPE, SHIFT, TAP, VA, VM
from gridrl.powerflow import native

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from lightsim2grid.lightsim2grid_cpp import NR_KLU, RefactorPolicyType, ScenarioSweepCPP
    from lightsim2grid.network import init_from_matpower


#: ``newton="auto"`` takes the chord method from this many buses on. Measured (``ControlProblem.solve``, one
#: row warm-started from the snapshot's state): ACTIVSg2000 5.2 -> 3.0 ms (6.8 chord iterations for 3 full ones),
#: case118 0.16 -> 0.15 ms, case39 0.19 -> 0.24 ms cold-started (8-13 cheap iterations cost more than
#: 4 factorisations of a small Jacobian).
CHORD_MIN_BUSES = 1000
NEWTON_METHODS = ("auto", "full", "chord")
#: ``algorithm="auto"``: gridrl's plugin (``gridrl.powerflow.native``, built on first use), else lightsim2grid's
ALGORITHMS = ("auto", "NR_KLU", native.ALGORITHM)


def auto_algorithm() -> str:
    """What ``algorithm="auto"`` takes here: gridrl's native solver (built on first use), else ``NR_KLU``."""
    return native.ALGORITHM if native.ensure() else "NR_KLU"


@dataclass
class PowerFlowInputs:
    """Injections and topology for a batch of ``B`` power flows (rows).

    Attributes:
        load_p_mw, load_q_mvar: (B, n_load) demand at each load (``grid.load_bus`` order).
        gen_p_mw: (B, n_gen) generator active setpoints before primary response.
        hvdc_p_mw: (B, n_hvdc) power each HVDC infeed delivers into the AC grid.
        branch_outage: (B,) branch row taken out of service in that row, -1 for none.
    """

    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    gen_p_mw: np.ndarray
    hvdc_p_mw: np.ndarray
    branch_outage: np.ndarray

    @property
    def batch_size(self) -> int:
        return self.load_p_mw.shape[0]

    def rows(self, index) -> PowerFlowInputs:
        return PowerFlowInputs(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@dataclass
class PowerFlowResult:
    """Solved state of ``B`` rows. Rows that did not converge hold zeros and ``converged=False``.

    Attributes (all numpy, leading dimension B, case row order):
        bus_vm_pu, bus_va_deg: (B, n_bus) voltage magnitude (p.u.) and angle (degrees, the reference bus at
            its case angle).
        bus_p_inj_mw, bus_q_inj_mvar: (B, n_bus) net injection at each bus, generation - demand
            (as MATPOWER's V conj(Ybus V)): the solved branch flows out of the bus plus the shunt's
            consumption (Gs Vm^2, -Bs Vm^2), so sum(bus_p_inj_mw) = loss_mw + shunt consumption.
        branch_p_from_mw, branch_q_from_mvar, branch_p_to_mw, branch_q_to_mvar: (B, n_branch)
            power entering each branch at its from / to end.
        gen_p_mw, gen_q_mvar: (B, n_gen) generator output after primary response.
        loss_mw: (B,) total branch losses, sum of p_from + p_to.
        primary_response_mw: (B,) imbalance taken up by primary response (generation increase plus
            load reduction by damping); positive when the grid was short of power.
        freq_dev_hz: (B,) steady-state frequency deviation, -primary_response_mw / beta.
        converged: (B,) bool. n_iter: (B,) Newton iterations.
    """

    bus_vm_pu: np.ndarray
    bus_va_deg: np.ndarray
    bus_p_inj_mw: np.ndarray
    bus_q_inj_mvar: np.ndarray
    branch_p_from_mw: np.ndarray
    branch_q_from_mvar: np.ndarray
    branch_p_to_mw: np.ndarray
    branch_q_to_mvar: np.ndarray
    gen_p_mw: np.ndarray
    gen_q_mvar: np.ndarray
    loss_mw: np.ndarray
    primary_response_mw: np.ndarray
    freq_dev_hz: np.ndarray
    converged: np.ndarray
    n_iter: np.ndarray

    @property
    def batch_size(self) -> int:
        return self.converged.shape[0]

    def rows(self, index) -> PowerFlowResult:
        return PowerFlowResult(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(parts: list[PowerFlowResult]) -> PowerFlowResult:
        return PowerFlowResult(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(PowerFlowResult)}
        )


class PowerFlowEngine:
    """Solves a ``Grid`` under given injections, with primary frequency response.

    Args:
        grid: the grid. Its case data are used as given (generator setpoints come from inputs).
        n_threads: OS threads per batched call.
        tol: Newton mismatch tolerance (p.u.). max_iter: Newton iteration cap.
        primary_response: False gives a single-slack power flow on the case's reference bus
            (used to cross-check against other engines).
        newton: ``"full"`` (the Jacobian refactorised every iteration), ``"chord"`` (factorised once
            per row; rows that do not reach ``tol`` within ``max_iter`` are solved again with
            ``"full"``) or ``"auto"`` (chord from ``CHORD_MIN_BUSES`` buses on). Both stop at the
            same mismatch tolerance: the states agree to it.
        algorithm: lightsim2grid's ``"NR_KLU"``, gridrl's ``"gridrl.NR_KLU_shared_factor"`` (the same
            numbers, fewer factorisations; it must have been built) or ``"auto"`` (the latter, built first
            where it is not and a compiler is present; ``NR_KLU`` where it cannot be or ``GRIDRL_NATIVE=0``).
    """

    def __init__(
        self,
        grid: Grid,
        n_threads: int = 1,
        tol: float = 1e-8,
        max_iter: int = 20,
        primary_response: bool = True,
        newton: str = "auto",
        algorithm: str = "auto",
    ):
        if newton not in NEWTON_METHODS:
            raise ValueError(f"newton must be one of {list(NEWTON_METHODS)}, got {newton!r}")
        if algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {list(ALGORITHMS)}, got {algorithm!r}")
        if algorithm == native.ALGORITHM and not native.load():
            raise ValueError(
                f"algorithm {algorithm!r} is not available here ({native.library_path()} not built, or refused "
                "by lightsim2grid): run python -m gridrl.powerflow"
            )
        self.algorithm = auto_algorithm() if algorithm == "auto" else algorithm
        self.grid = grid
        self.chord = newton == "chord" or (newton == "auto" and grid.n_bus >= CHORD_MIN_BUSES)
        self.n_threads = int(n_threads)
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.primary_response = primary_response
        case = grid.case
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = init_from_matpower(
                {"bus": case.bus, "gen": case.gen, "branch": case.branch, "baseMVA": case.base_mva}
            )
        n_hvdc = len(grid.hvdc)
        hvdc_bus = np.array([h.bus for h in grid.hvdc], dtype=np.int32)
        zeros = np.zeros(n_hvdc)
        model.init_sgens(zeros, zeros, zeros - 1e9, zeros + 1e9, zeros - 1e9, zeros + 1e9, hvdc_bus)

        self.beta_gen_mw_per_hz = np.where(grid.gen_in_service, grid.gen_beta_mw_per_hz, 0.0)
        self.beta_load_mw_per_hz = grid.load_beta_mw_per_hz
        self.beta_mw_per_hz = float(self.beta_gen_mw_per_hz.sum() + self.beta_load_mw_per_hz.sum())
        if primary_response:
            participating = np.flatnonzero(self.beta_gen_mw_per_hz > 0)
            if len(participating) == 0:
                raise ValueError(f"{grid.case_path}: no in-service generator with Pmax > 0 for primary response")
            for g in participating:
                model.add_gen_slackbus(int(g), float(self.beta_gen_mw_per_hz[g]))
            damped = np.flatnonzero(self.beta_load_mw_per_hz > 0)
            model.init_storages(np.zeros(len(damped)), np.zeros(len(damped)), grid.load_bus[damped].astype(np.int32))
            for k in range(len(damped)):
                model.add_storage_slackbus(k, float(self.beta_load_mw_per_hz[damped[k]]))
            self._slack_gen_weight_share = float(self.beta_gen_mw_per_hz.sum() / self.beta_mw_per_hz)
        else:
            self._slack_gen_weight_share = 1.0
        self.model = model

        # branch rows -> lightsim2grid lines (TAP == 0 and SHIFT == 0) then trafos, as init_from_matpower orders them
        is_trafo = (case.branch[:, TAP] != 0) | (case.branch[:, SHIFT] != 0)
        self._line_rows = np.flatnonzero(~is_trafo)
        self._trafo_rows = np.flatnonzero(is_trafo)
        self._sweep_order = np.concatenate([self._line_rows, self._trafo_rows])
        self._branch_kind_pos = np.empty(grid.n_branch, dtype=np.int64)
        self._branch_kind_pos[self._line_rows] = np.arange(len(self._line_rows))
        self._branch_kind_pos[self._trafo_rows] = np.arange(len(self._trafo_rows))
        self._is_trafo = is_trafo
        # bus injection = sum of the flows leaving the bus: (2 n_bus, 4 n_branch) 0/1 from the sweep's branch results
        # flattened (position k in the sweep's order: 4k + 0, 1, 2, 3 = P, Q at the from end, P, Q at the to end)
        # onto the buses' P (rows 0..n_bus-1) and Q (rows n_bus..)
        k = 4 * np.arange(grid.n_branch)
        from_bus, to_bus = grid.branch_from_bus[self._sweep_order], grid.branch_to_bus[self._sweep_order]
        self._injection_of_flows = csr_matrix(
            (
                np.ones(4 * grid.n_branch),
                (
                    np.concatenate([from_bus, grid.n_bus + from_bus, to_bus, grid.n_bus + to_bus]),
                    np.concatenate([k, k + 1, k + 2, k + 3]),
                ),
            ),
            shape=(2 * grid.n_bus, 4 * grid.n_branch),
        )
        self._case_of_sweep_branch = np.argsort(self._sweep_order)  # case row -> position in the sweep's order
        # DC response (dc_warm_start, dc_loss_change_mw): per outage the LU of the reduced susceptance matrix
        # (None for an island without the reference bus) and the branch susceptances; injections onto buses
        self._dc: dict[int, tuple[object, np.ndarray]] = {}
        self._branch_r_pu = case.branch[:, BR_R]

        def onto(bus: np.ndarray) -> csr_matrix:  # (n_bus, n_elements) 0/1: element values summed per bus
            return csr_matrix((np.ones(len(bus)), (bus, np.arange(len(bus)))), shape=(grid.n_bus, len(bus)))

        self._gen_onto_bus, self._load_onto_bus, self._hvdc_onto_bus = (
            onto(grid.gen_bus),
            onto(grid.load_bus),
            onto(hvdc_bus.astype(np.int64)),
        )
        self._shunt_g_mw = case.bus[:, GS]
        self._shunt_b_mvar = case.bus[:, BS]
        self._gen_on = grid.gen_in_service

        v0 = np.ones(grid.n_bus, dtype=np.complex128)
        ref = np.flatnonzero(case.bus[:, BUS_TYPE] == REF_BUS_TYPE)
        v0[ref] = case.bus[ref, VM] * np.exp(1j * np.deg2rad(case.bus[ref, VA]))
        self._ref_row, self._ref_va_deg = int(ref[0]), float(case.bus[ref[0], VA])
        self._dc_keep = np.flatnonzero(np.arange(grid.n_bus) != self._ref_row)
        if primary_response:  # each bus's share of a mismatch: its units' droop and its loads' damping
            share = np.bincount(grid.gen_bus, self.beta_gen_mw_per_hz, grid.n_bus)
            share += np.bincount(grid.load_bus, self.beta_load_mw_per_hz, grid.n_bus)
            self._slack_share_of_bus = share / share.sum()
        else:
            self._slack_share_of_bus = np.eye(grid.n_bus)[self._ref_row]
        self._v_flat = v0
        self.v_init = v0.copy()
        # batched solvers by (rows, chord), and the contingencies last set on each
        self._sweeps: dict[tuple[int, bool], ScenarioSweepCPP] = {}
        self._sweep_masks: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ inputs
    def case_inputs(self, batch_size: int = 1) -> PowerFlowInputs:
        """The case file's own injections (HVDC at full power, no outage), repeated ``batch_size`` times."""
        g = self.grid
        rep = lambda a: np.repeat(np.asarray(a, dtype=np.float64)[None], batch_size, axis=0)
        return PowerFlowInputs(
            load_p_mw=rep(g.load_p_mw),
            load_q_mvar=rep(g.load_q_mvar),
            gen_p_mw=rep(g.gen_p_case_mw),
            hvdc_p_mw=rep([h.p_mw for h in g.hvdc]),
            branch_outage=np.full(batch_size, -1, dtype=np.int64),
        )

    def _validate(self, inputs: PowerFlowInputs) -> None:
        g = self.grid
        expected = {"load_p_mw": g.n_load, "load_q_mvar": g.n_load, "gen_p_mw": g.n_gen, "hvdc_p_mw": len(g.hvdc)}
        batch = inputs.batch_size
        for name, width in expected.items():
            arr = getattr(inputs, name)
            if arr.shape != (batch, width):
                raise ValueError(f"PowerFlowInputs.{name} has shape {arr.shape}, expected ({batch}, {width})")
            if not np.isfinite(arr).all():
                raise ValueError(f"PowerFlowInputs.{name} contains NaN or inf")
        if inputs.branch_outage.shape != (batch,):
            raise ValueError(
                f"PowerFlowInputs.branch_outage has shape {inputs.branch_outage.shape}, expected ({batch},)"
            )
        outage = inputs.branch_outage
        if outage.dtype.kind not in "iu" or np.any((outage < -1) | (outage >= g.n_branch)):
            raise ValueError(
                f"PowerFlowInputs.branch_outage must hold integer branch rows in [0, {g.n_branch}) "
                f"or -1 (none), got dtype {outage.dtype}, values {np.unique(outage)[:10].tolist()}"
            )

    # ------------------------------------------------------------------ warm start
    def dc_warm_start(
        self, result: PowerFlowResult, inputs: PowerFlowInputs, angles: np.ndarray | None = None
    ) -> np.ndarray:
        """(n_bus,) complex voltages to start ``inputs``' rows from: ``result``'s first row (a solved state of
        the rows' topology, the first row's outage: e.g. a snapshot before its re-dispatch) with its angles
        moved by the DC power-flow response to the rows' mean change of net bus injection (``_dc_angles``;
        ``angles``: the rows' own ``dc_angle_change``, already computed, whose mean it is). Only a starting
        point: the rows are solved to the same tolerance from it, in fewer iterations when the change is large
        (ACTIVSg2000 re-dispatch proposals: 14 -> 9 chord iterations)."""
        angle = np.deg2rad(result.bus_va_deg[0])
        moved = self._dc_angles(result, inputs, mean=True) if angles is None else angles.mean(axis=0, keepdims=True)
        if moved is not None:
            angle = angle + moved[0]
        return (result.bus_vm_pu[0] * np.exp(1j * angle)).astype(np.complex128)

    def dc_angle_change(self, result: PowerFlowResult, inputs: PowerFlowInputs) -> np.ndarray | None:
        """(B, n_bus) DC angle changes (rad) from ``result``'s first row to each row of ``inputs``
        (``_dc_angles``), for ``dc_loss_change_mw`` and ``dc_warm_start`` to share; None where the topology has
        no DC solution."""
        return self._dc_angles(result, inputs, mean=False)

    def dc_loss_change_mw(
        self, result: PowerFlowResult, inputs: PowerFlowInputs, angles: np.ndarray | None = None
    ) -> np.ndarray | None:
        """(B,) estimated change of branch losses (MW) from ``result``'s first row to each row of ``inputs``:
        the solved active flows moved by their DC response (``dc_angle_change``, or ``angles`` where already
        computed), losses r P^2 per branch. A ranking of nearby alternatives, not a loss figure (reactive flows
        and voltages are held); None where the topology has no DC solution (an island without the reference
        bus)."""
        if angles is None:
            angles = self.dc_angle_change(result, inputs)
        if angles is None:
            return None
        b = self._dc[int(inputs.branch_outage[0])][1]
        base = self.grid.base_mva
        flow = (result.branch_p_from_mw[0] - result.branch_p_to_mw[0]) / (2 * base)  # p.u., from -> to
        moved = flow + (self.grid.branch_incidence @ angles.T).T * b
        return ((moved**2 - flow**2) @ self._branch_r_pu) * base

    def _dc_angles(self, result: PowerFlowResult, inputs: PowerFlowInputs, mean: bool) -> np.ndarray | None:
        """(B, n_bus) DC angle changes (rad) from ``result``'s first row to each row of ``inputs`` ((1, n_bus)
        for their mean with ``mean``): each row's net bus injections (setpoints, demand, HVDC) less the
        solved ones, what that leaves unbalanced shared as the distributed slack shares it, through the
        reduced susceptance matrix of the first row's outage (factorised once per outage)."""
        g = self.grid
        outage = int(inputs.branch_outage[0])
        if outage not in self._dc:
            if len(self._dc) > 8:
                self._dc.clear()
            self._dc[outage] = self._dc_factor(outage)
        lu = self._dc[outage][0]
        if lu is None:
            return None
        gen = np.where(self._gen_on, inputs.gen_p_mw, 0.0)
        load, hvdc = inputs.load_p_mw, inputs.hvdc_p_mw
        if mean:
            gen, load, hvdc = gen.mean(axis=0)[None], load.mean(axis=0)[None], hvdc.mean(axis=0)[None]
        new = self._gen_onto_bus @ gen.T - self._load_onto_bus @ load.T + self._hvdc_onto_bus @ hvdc.T
        change = new.T - result.bus_p_inj_mw[0]
        change -= change.sum(axis=1, keepdims=True) * self._slack_share_of_bus
        keep = self._dc_keep
        angles = np.zeros_like(change)
        angles[:, keep] = lu.solve(np.ascontiguousarray(change[:, keep].T / g.base_mva)).T
        return angles

    def _dc_factor(self, outage: int) -> tuple[object, np.ndarray]:
        """(LU of the reduced susceptance matrix or None for an island without the reference bus, the branch
        susceptances) of the branch row ``outage`` out."""
        b = self.grid.dc_susceptance_pu(outage)
        incidence, keep = self.grid.branch_incidence, self._dc_keep
        b_bus = (incidence[:, keep].T @ diags(b) @ incidence[:, keep]).tocsc()
        isolated = np.asarray(b_bus.diagonal() == 0)  # buses no in-service branch reaches: left where they are
        try:
            return splu((b_bus + diags(isolated.astype(float))).tocsc()), b
        except RuntimeError:  # an island without the reference bus: no DC angles, the plain start
            return None, b

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        inputs: PowerFlowInputs,
        chunk_size: int = 4096,
        v_start: np.ndarray | None = None,
        n_threads: int | None = None,
    ) -> PowerFlowResult:
        """Solve every row of ``inputs``; rows that diverge are flagged, never dropped.

        v_start: (n_bus,) complex voltages every row starts Newton from (default ``v_init``, the
        nominal state): a nearby solved state (the snapshot's own, for re-dispatch candidates) saves
        iterations and reaches the same solution. n_threads: threads for this call (default the
        engine's)."""
        self._validate(inputs)
        start = self.v_init if v_start is None else np.ascontiguousarray(v_start, dtype=np.complex128)
        if start.shape != (self.grid.n_bus,):
            raise ValueError(f"v_start has shape {start.shape}, expected ({self.grid.n_bus},)")
        threads = self.n_threads if n_threads is None else int(n_threads)
        parts = [
            self._solve_chunk(inputs.rows(slice(s, s + chunk_size)), start, threads)
            for s in range(0, inputs.batch_size, chunk_size)
        ]
        return parts[0] if len(parts) == 1 else PowerFlowResult.concatenate(parts)

    def reset_solvers(self) -> None:
        """Drop the cached batched solvers. A reused lightsim2grid sweep carries state between solves
        (results differ in the last bits with its history); from here on, solves depend only on
        their inputs and on what is solved after this call."""
        self._sweeps.clear()
        self._sweep_masks.clear()

    def _sweep(self, key: tuple[int, bool]) -> ScenarioSweepCPP:
        sweep = self._sweeps.get(key)
        if sweep is None:
            if len(self._sweeps) > 8:
                self._sweeps.clear()
                self._sweep_masks.clear()
            self._sweep_masks.pop(key, None)
            sweep = ScenarioSweepCPP(self.model)
            sweep.nb_thread = self.n_threads
            sweep.compute_gen_results = True
            if self.algorithm != "NR_KLU":
                sweep.change_algorithm(self.algorithm)
            if key[1]:
                algo = NR_KLU()
                algo.set_config(sweep.get_algo_config())
                algo.set_refactor_policy(RefactorPolicyType.Chord)
                sweep.set_algo_config(algo.get_config())
            self._sweeps[key] = sweep
        return sweep

    def _solve_chunk(self, inputs: PowerFlowInputs, v_start: np.ndarray, n_threads: int) -> PowerFlowResult:
        result = self._solve_rows(inputs, v_start, n_threads, self.chord)
        retry = np.flatnonzero(~result.converged) if self.chord else ()
        if len(retry):  # chord iterations converge linearly and can stall where full Newton does not
            again = self._solve_rows(inputs.rows(retry), v_start, n_threads, False)
            for f in fields(result):
                getattr(result, f.name)[retry] = getattr(again, f.name)
        return result

    def _solve_rows(self, inputs: PowerFlowInputs, v_start: np.ndarray, n_threads: int, chord: bool) -> PowerFlowResult:
        g = self.grid
        batch = inputs.batch_size
        key = (batch, chord)
        sweep = self._sweep(key)
        sweep.nb_thread = n_threads
        c = np.ascontiguousarray
        sweep.modify_load_p(c(inputs.load_p_mw, dtype=np.float64))
        sweep.modify_load_q(c(inputs.load_q_mvar, dtype=np.float64))
        sweep.modify_gen_p(c(inputs.gen_p_mw, dtype=np.float64))
        if len(g.hvdc):
            sweep.modify_sgen_p(c(inputs.hvdc_p_mw, dtype=np.float64))
        outage = inputs.branch_outage
        line_mask = np.zeros((batch, len(self._line_rows)), dtype=bool)
        trafo_mask = np.zeros((batch, len(self._trafo_rows)), dtype=bool)
        hit = np.flatnonzero(outage >= 0)
        if len(hit):
            rows = outage[hit]
            trafo = self._is_trafo[rows]
            line_mask[hit[~trafo], self._branch_kind_pos[rows[~trafo]]] = True
            trafo_mask[hit[trafo], self._branch_kind_pos[rows[trafo]]] = True
        # setting contingencies, even an all-False mask, makes the next compute about twice as slow
        # (measured: +0.1 ms on case39, +15 ms on ACTIVSg2000, one row): only set them when they change
        last = self._sweep_masks.get(key)
        if last is None or not (np.array_equal(last[0], line_mask) and np.array_equal(last[1], trafo_mask)):
            if len(self._line_rows):
                sweep.set_contingency_lines(line_mask)
            if len(self._trafo_rows):
                sweep.set_contingency_trafos(trafo_mask)
            self._sweep_masks[key] = (line_mask, trafo_mask)
        sweep.compute(v_start, self.max_iter, self.tol)

        converged = np.asarray(sweep.converged_mask(), dtype=bool)
        n_iter = np.asarray(sweep.get_row_nb_iter(), dtype=np.int64).reshape(batch)
        voltages = np.asarray(sweep.get_voltages())
        branch = np.asarray(sweep.compute_branch_results())  # (B, n_line + n_trafo, 4), lines then trafos
        gen = np.asarray(sweep.get_gen_results())  # (B, n_gen, 2)

        inj = (self._injection_of_flows @ branch.reshape(batch, -1).T).T  # (B, 2 n_bus): P then Q
        branch = np.take(branch, self._case_of_sweep_branch, axis=1)  # case row order (10x faster than branch[:, idx])
        p_from, q_from = branch[:, :, 0], branch[:, :, 1]
        p_to, q_to = branch[:, :, 2], branch[:, :, 3]
        vm = np.abs(voltages)
        va = np.rad2deg(np.angle(voltages))
        va += self._ref_va_deg - va[:, self._ref_row][:, None]  # the reference bus at its case angle, as MATPOWER
        vm2 = vm * vm
        p_inj = self._shunt_g_mw * vm2 + inj[:, : g.n_bus]
        q_inj = -self._shunt_b_mvar * vm2 + inj[:, g.n_bus :]
        gen_p = gen[:, :, 0] if gen.size else np.zeros((batch, g.n_gen))
        gen_q = gen[:, :, 1] if gen.size else np.zeros((batch, g.n_gen))
        gen_response = (gen_p - np.where(self._gen_on, inputs.gen_p_mw, 0.0)).sum(axis=1)
        primary = gen_response / self._slack_gen_weight_share
        freq_dev = -primary / self.beta_mw_per_hz if self.primary_response else np.zeros(batch)
        result = PowerFlowResult(
            bus_vm_pu=vm,
            bus_va_deg=va,
            bus_p_inj_mw=p_inj,
            bus_q_inj_mvar=q_inj,
            branch_p_from_mw=p_from,
            branch_q_from_mvar=q_from,
            branch_p_to_mw=p_to,
            branch_q_to_mvar=q_to,
            gen_p_mw=gen_p,
            gen_q_mvar=gen_q,
            loss_mw=(p_from + p_to).sum(axis=1),
            primary_response_mw=primary,
            freq_dev_hz=freq_dev,
            converged=converged,
            n_iter=n_iter,
        )
        bad = ~converged | ~np.isfinite(vm).all(axis=1)
        if bad.any():
            result.converged = converged & ~bad
            for f in fields(result):
                arr = getattr(result, f.name)
                if arr.dtype.kind == "f":
                    arr[bad] = 0.0
        return result
