"""The frequency-control problem on one grid: nominal state, limits, monitored flows, reserves.

Shared by the snapshot sampler, the baselines, the environment and the decision API, so that all of
them measure overflows and frequency the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix

from gridrl.grid import Grid
from gridrl.grid.model import LIMIT_TOLERANCE_MW  # noqa: F401  (re-exported: the tolerance of solved())
from gridrl.powerflow import PowerFlowEngine, PowerFlowInputs, PowerFlowResult


class InfeasibleDispatchError(ValueError):
    """The base dispatch cannot be balanced within generator limits."""


@dataclass
class NominalState:
    """The pre-disturbance operating point every snapshot is drawn around.

    gen_p_mw: (n_gen,) balanced setpoints (HVDC at full power displacing generation); load_p_mw,
    load_q_mvar: (n_load,) the case's demand; result: its solved power flow.
    """

    gen_p_mw: np.ndarray
    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    hvdc_p_mw: np.ndarray
    result: PowerFlowResult


def share_change(gen_p_mw: np.ndarray, delta_mw: np.ndarray, p_min_mw: np.ndarray, p_max_mw: np.ndarray) -> np.ndarray:
    """Move a batch of setpoints by ``delta_mw`` in proportion to each unit's headroom in that direction.

    gen_p_mw: (B, n_gen); delta_mw: (B,). A unit's headroom is ``p_max - p`` when rising and
    ``p - p_min`` when falling, so no unit leaves its limits while the total headroom suffices; the
    part beyond the total headroom is not dispatched. Returns the new (B, n_gen) setpoints.
    """
    headroom = np.maximum(np.where(delta_mw[:, None] >= 0, p_max_mw - gen_p_mw, gen_p_mw - p_min_mw), 0.0)
    total = headroom.sum(axis=1)
    step = np.copysign(np.minimum(np.abs(delta_mw), total), delta_mw)  # what the headroom can take, signed
    return gen_p_mw + np.divide(step, total, out=np.zeros_like(total), where=total > 0)[:, None] * headroom


#: MW of losses one MW of shed load counts as where feasible decisions are ranked (the AC optimum's objective, the
#: validated ensemble's choice): far above any MW of losses a MW of shed could save, so the least shed comes first,
#: then the least losses
SHED_RANK_WEIGHT = 1000.0
#: monitored-element x branch matrices up to this many entries are kept dense (``ControlProblem.monitored_flow_mw``)
DENSE_MONITORED_ENTRIES = 20_000


class ControlProblem:
    """A grid, its power-flow engine, and the monitored limits fixed by the overlay's rule.

    Args:
        grid: the grid.
        n_threads: threads per batched power flow.
        freq_tolerance_hz: |delta f| at or below which frequency counts as recovered.
    """

    def __init__(self, grid: Grid, n_threads: int = 1, freq_tolerance_hz: float = 0.02):
        self.grid = grid
        self.engine = PowerFlowEngine(grid, n_threads=n_threads)
        self.freq_tolerance_hz = float(freq_tolerance_hz)
        n_mon, n_br = grid.n_monitored, grid.n_branch
        rows_f, cols_f, vals_f, rows_t, cols_t, vals_t = [], [], [], [], [], []
        for i, element in enumerate(grid.monitored):
            for branch, sign in zip(element.branches, element.signs):
                if sign > 0:
                    rows_f.append(i)
                    cols_f.append(branch)
                    vals_f.append(1.0)
                else:
                    rows_t.append(i)
                    cols_t.append(branch)
                    vals_t.append(1.0)
        # flowgate flow = sum of sending-end powers in the listed direction; dense where small (ieee118: 8 x 186),
        # where scipy's sparse product costs more in dispatch than the product itself
        self._mon_from = csr_matrix((vals_f, (rows_f, cols_f)), shape=(n_mon, n_br))
        self._mon_to = csr_matrix((vals_t, (rows_t, cols_t)), shape=(n_mon, n_br))
        if n_mon * n_br <= DENSE_MONITORED_ENTRIES:
            self._mon_from, self._mon_to = self._mon_from.toarray(), self._mon_to.toarray()
        self.is_tie = np.array([m.kind == "tie" for m in grid.monitored])
        self.tie_branch = np.array([m.branches[0] if m.kind == "tie" else -1 for m in grid.monitored])
        self._tie_rows = np.flatnonzero(self.is_tie)  # the ties' rows and branches, for monitored_flow_mw
        self._tie_branches = self.tie_branch[self._tie_rows]
        self.nominal = self._nominal_state()
        self.limit_mw = self._limits()

    # ------------------------------------------------------------ nominal and limits
    def _nominal_state(self) -> NominalState:
        g = self.grid
        inputs = self.engine.case_inputs(1)
        p_min, p_max = g.gen_p_min_mw, g.gen_p_max_mw
        gen_p = np.clip(inputs.gen_p_mw, p_min, p_max)
        if g.hvdc and g.hvdc_displaces != "none":  # "none": the dispatch already carries the infeeds
            gen_area = g.bus_area[g.gen_bus]
            for h in g.hvdc:
                mask = (gen_area == g.bus_area[h.bus]) if g.hvdc_displaces == "area" else np.ones(g.n_gen, bool)
                local = np.where(mask, gen_p, p_min)
                moved = share_change(local, np.array([-h.p_mw]), p_min, p_max)
                if (local - moved).sum() < h.p_mw - 1e-6:
                    raise InfeasibleDispatchError(
                        f"{g.overlay_path or g.name}: HVDC infeed {h.name!r} ({h.p_mw:.0f} MW) cannot displace "
                        f"that much generation in "
                        f"{'area ' + str(g.bus_area[h.bus]) if g.hvdc_displaces == 'area' else 'the system'}"
                    )
                gen_p = np.where(mask, moved, gen_p)
        # balance demand and an estimate of losses, then let the solve settle the remaining mismatch
        losses_guess = 0.02 * inputs.load_p_mw.sum()
        for _ in range(3):
            need = inputs.load_p_mw.sum() + losses_guess - inputs.hvdc_p_mw.sum() - gen_p.sum()
            gen_p = share_change(gen_p, np.array([need]), p_min, p_max)
            inputs.gen_p_mw = gen_p
            result = self.engine.solve(inputs)
            if not result.converged[0]:
                raise InfeasibleDispatchError(f"{g.case_path}: the nominal case power flow does not converge")
            losses_guess = result.loss_mw[0]
        gen_p = result.gen_p_mw.copy()  # adopt the primary response as the balanced dispatch
        inputs.gen_p_mw = gen_p
        result = self.engine.solve(inputs)
        self.engine.v_init = complex_voltage(result)
        return NominalState(
            gen_p_mw=gen_p[0],
            load_p_mw=inputs.load_p_mw[0],
            load_q_mvar=inputs.load_q_mvar[0],
            hvdc_p_mw=inputs.hvdc_p_mw[0],
            result=result,
        )

    def _limits(self) -> np.ndarray:
        rule = self.grid.limit_rule
        if rule.kind == "nominal_plus_margin":
            flow = self.monitored_flow_mw(self.nominal.result)[0]
            return np.where(self.is_tie, np.abs(flow), flow) + rule.margin_mw
        rating = self.grid.branch_rate_a_mva
        return np.array([rule.scale * rating[m.branches].sum() for m in self.grid.monitored])

    # ------------------------------------------------------------ measurements
    def monitored_flow_mw(self, result: PowerFlowResult) -> np.ndarray:
        """(B, n_monitored): ties max(|P_from|, |P_to|); flowgates the signed sum of sending-end flows."""
        p_from, p_to = result.branch_p_from_mw, result.branch_p_to_mw
        fg = (self._mon_from @ p_from.T + self._mon_to @ p_to.T).T
        if len(self._tie_rows):
            b = self._tie_branches
            fg[:, self._tie_rows] = np.maximum(np.abs(p_from[:, b]), np.abs(p_to[:, b]))
        return fg

    def loading(self, result: PowerFlowResult) -> np.ndarray:
        """(B, n_monitored) flow / limit (a flowgate flowing against its direction reads negative)."""
        return self.monitored_flow_mw(result) / self.limit_mw

    def overflow_mw(self, result: PowerFlowResult) -> np.ndarray:
        """(B, n_monitored) max(flow - limit, 0)."""
        return np.clip(self.monitored_flow_mw(result) - self.limit_mw, 0.0, None)

    def overflow_count(self, result: PowerFlowResult) -> np.ndarray:
        """(B,) number of monitored elements above their limit (eq. 13's indicator sum)."""
        return (self.monitored_flow_mw(result) > self.limit_mw).sum(axis=1)

    def frequency_ok(self, result: PowerFlowResult) -> np.ndarray:
        return np.abs(result.freq_dev_hz) <= self.freq_tolerance_hz

    def units_within_limits(self, gen_setpoint_mw: np.ndarray) -> np.ndarray:
        """(B,) every in-service unit's setpoint within [Pmin, Pmax] (``LIMIT_TOLERANCE_MW`` of float
        round-off allowed); out-of-service units are not looked at. gen_setpoint_mw: (B, n_gen)."""
        g = self.grid
        sp = np.atleast_2d(np.asarray(gen_setpoint_mw, dtype=np.float64))
        if sp.ndim != 2 or sp.shape[1] != g.n_gen:
            raise ValueError(
                f"gen_setpoint_mw has shape {np.shape(gen_setpoint_mw)}, grid {g.name!r} needs (B, {g.n_gen})"
            )
        return ~g.units_outside_limits(sp).any(axis=1)

    def solved(
        self, result: PowerFlowResult, gen_setpoint_mw: np.ndarray, overflow_count: np.ndarray | None = None
    ) -> np.ndarray:
        """(B,) the success criterion: converged, no monitored element above its limit, |delta f| within
        tolerance, and every in-service unit's dispatched setpoint within [Pmin, Pmax].

        gen_setpoint_mw: (B, n_gen) the setpoints the rows were solved with (required: a state is only
        a solution if what is dispatched is). ``overflow_count``: the rows' counts when already computed.

        The unit check is on the dispatched setpoints, not on the solved outputs ``result.gen_p_mw``:
        those differ from the setpoints by the primary response, unit i taking -beta_i * delta_f with
        beta_i = Pmax_i / (R_i f0). At a recovered frequency (|delta f| <= ``freq_tolerance_hz``) that is
        at most beta_i * freq_tolerance_hz per unit, i.e. Pmax_i * tol / (R_i f0) (0.67 % of Pmax at
        R = 0.05, f0 = 60 Hz, tol = 0.02 Hz; 0.8 % at 50 Hz), so a solved row's outputs lie within
        [Pmin_i - beta_i tol, Pmax_i + beta_i tol].
        """
        if gen_setpoint_mw is None:
            raise TypeError("solved() needs the rows' dispatched gen_setpoint_mw (B, n_gen) to check unit limits")
        sp = np.atleast_2d(np.asarray(gen_setpoint_mw, dtype=np.float64))
        if sp.shape != (result.converged.shape[0], self.grid.n_gen):
            raise ValueError(
                f"gen_setpoint_mw has shape {np.shape(gen_setpoint_mw)}, the result has "
                f"{result.converged.shape[0]} row(s) of {self.grid.n_gen} units"
            )
        count = self.overflow_count(result) if overflow_count is None else overflow_count
        return result.converged & (count == 0) & self.frequency_ok(result) & self.units_within_limits(sp)

    # ------------------------------------------------------------ reserves
    def up_reserve_mw(self, gen_p_mw: np.ndarray) -> np.ndarray:
        return np.maximum(self.grid.gen_p_max_mw - gen_p_mw, 0.0)

    def down_reserve_mw(self, gen_p_mw: np.ndarray) -> np.ndarray:
        return np.maximum(gen_p_mw - self.grid.gen_p_min_mw, 0.0)

    def benchmark_setpoints(self, gen_p_mw: np.ndarray, imbalance_mw: np.ndarray) -> np.ndarray:
        """The paper's benchmark: every unit covers the imbalance in proportion to its reserve.

        gen_p_mw: (B, n_gen) setpoints before the correction; imbalance_mw: (B,) power to add.
        """
        return share_change(gen_p_mw, imbalance_mw, self.grid.gen_p_min_mw, self.grid.gen_p_max_mw)

    def solve(self, inputs: PowerFlowInputs, **kwargs) -> PowerFlowResult:
        """``PowerFlowEngine.solve`` (keywords ``v_start``, ``n_threads``, ``chunk_size``)."""
        return self.engine.solve(inputs, **kwargs)


def complex_voltage(result: PowerFlowResult) -> np.ndarray:
    """(n_bus,) complex bus voltages (p.u.) of the first row of ``result``: a warm start for later solves."""
    return (result.bus_vm_pu[0] * np.exp(1j * np.deg2rad(result.bus_va_deg[0]))).astype(np.complex128)
