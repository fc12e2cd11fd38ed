"""What a time-domain replay gives: the ``Replay`` (traces, nadir, RoCoF, settled values, overloads, the
steady-state reference and the success criterion) and how its metrics are computed from the simulated traces.

Monitored flows are computed from the bus voltage traces with our case's branch model (MATPOWER's, as our
power flow: ``MonitoredFlows``), so that a settled replay and our power flow are compared on the same formula.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from gridrl.grid.matpower import branch_admittances
from gridrl.scenarios.problem import ControlProblem


@dataclass(frozen=True)
class EventTiming:
    """When a replay's events happen (s): the HVDC block at ``t_block_s``, the re-dispatch from ``t_decision_s``
    in ``n_ramp_steps`` equal steps over ``ramp_s`` (one step at ``t_decision_s`` when ``ramp_s`` is 0)."""

    t_block_s: float
    t_decision_s: float
    ramp_s: float
    n_ramp_steps: int

    @classmethod
    def of(cls, event: dict) -> EventTiming:
        """The timing of an overlay's ``event`` section (``t_block_s``, ``decision_delay_s``, ``ramp_s``,
        ``ramp_step_s``)."""
        ramp_s = event["ramp_s"]
        n_steps = max(1, int(math.ceil(ramp_s / event["ramp_step_s"] - 1e-9))) if ramp_s > 0 else 1
        return cls(event["t_block_s"], event["t_block_s"] + event["decision_delay_s"], ramp_s, n_steps)

    def ramp_step_t_s(self, k: int) -> float:
        """The time (s) of the re-dispatch's step ``k`` (0-based)."""
        n = self.n_ramp_steps
        return self.t_decision_s + (k * self.ramp_s / n if n > 1 else 0.0)


@dataclass(frozen=True)
class SteadyState:
    """Our power flow's solution of a decision: the steady state a replay must settle at. ``freq_dev_hz`` and
    ``flow_mw`` (n_monitored,) are NaN when it did not converge."""

    converged: bool
    feasible: bool
    freq_dev_hz: float
    flow_mw: np.ndarray


@dataclass(frozen=True)
class Traces:
    """What ANDES stored of a run, (T,) time steps ``t_s``; the rest is None when no step was stored:
    ``coi_freq_dev_hz`` (T,), ``bus_freq_dev_hz`` (T, n_bus) and ``bus_voltage_pu`` (T, n_bus) complex,
    buses in case row order."""

    t_s: np.ndarray
    coi_freq_dev_hz: np.ndarray | None = None
    bus_freq_dev_hz: np.ndarray | None = None
    bus_voltage_pu: np.ndarray | None = None


@dataclass(frozen=True)
class ReplayCriteria:
    """What a replay is measured against: the monitored elements (``names``, ``limit_mw`` (n_monitored,)), the
    number of buses, the frequency tolerance (Hz), the event timing, and the settle criterion (the last
    ``settle_window_s`` seconds, drifting at most ``max_drift_hz``)."""

    monitored_names: tuple[str, ...]
    limit_mw: np.ndarray
    n_bus: int
    freq_tolerance_hz: float
    timing: EventTiming
    settle_window_s: float
    max_drift_hz: float


@dataclass
class Replay:
    """A decision replayed in the time domain.

    Traces (leading dimension T, the stored time steps): ``t_s`` (T,) s; ``coi_freq_dev_hz`` (T,) the
    centre-of-inertia frequency deviation (machines' speeds weighted by M Sn); ``bus_freq_dev_hz``
    (T, n_bus) ANDES ``BusFreq`` at every bus (case row order); ``monitored_flow_mw`` (T, n_monitored) as
    ``ControlProblem.monitored_flow_mw`` (ties max(|P_from|, |P_to|), flowgates the signed sum).

    Summary: ``nadir_hz`` (most negative COI deviation, its time ``nadir_t_s``), ``rocof_hz_per_s``
    (largest |COI change| over 100 ms, per second), ``settled_freq_dev_hz`` (mean over the last
    ``settle window``, with ``settle_drift_hz`` its change over that window), ``recovered_after_s`` (seconds
    after the re-dispatch starts until |COI deviation| stays within the tolerance to the end; NaN if it
    does not), per monitored element (n_monitored,) ``peak_flow_mw``, ``overload_s`` (seconds above its
    limit over the run), ``settled_flow_mw``; the steady-state reference of the same decision from our
    power flow (``pf_freq_dev_hz``, ``pf_flow_mw``, ``pf_feasible``) and the gaps. ``overload_mw_s``: the
    integral of every monitored element's excess above its limit after the re-dispatch starts (MW s).

    ``ok`` is False when the simulation failed (ANDES power flow not converged, TDS stopped before the end,
    NaN, loss of synchronism) with ``reason`` saying what ANDES reported; then the traces hold what was
    simulated and ``success`` is False. ``success`` is the time-domain criterion (README): ok, settled
    (drift within ``max_drift_hz``), |settled COI delta f| <= tolerance and every settled monitored flow
    within its limit.
    """

    ok: bool
    reason: str
    t_s: np.ndarray
    coi_freq_dev_hz: np.ndarray
    bus_freq_dev_hz: np.ndarray
    monitored_flow_mw: np.ndarray
    monitored_names: tuple[str, ...]
    limit_mw: np.ndarray
    t_block_s: float
    t_decision_s: float
    ramp_s: float
    freq_tolerance_hz: float
    nadir_hz: float = math.nan
    nadir_t_s: float = math.nan
    rocof_hz_per_s: float = math.nan
    settled_freq_dev_hz: float = math.nan
    settle_drift_hz: float = math.nan
    settled: bool = False
    recovered_after_s: float = math.nan
    peak_flow_mw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    overload_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    overload_after_decision_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    settled_flow_mw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    overload_mw_s: float = 0.0
    pf_converged: bool = False
    pf_feasible: bool = False
    pf_freq_dev_hz: float = math.nan
    pf_flow_mw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    success: bool = False
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def freq_gap_hz(self) -> float:
        """|settled COI delta f - our power flow's delta f| (Hz); NaN when either is missing."""
        return abs(self.settled_freq_dev_hz - self.pf_freq_dev_hz)

    @property
    def flow_gap_mw(self) -> float:
        """max over monitored elements of |settled flow - our power flow's flow| (MW)."""
        if not self.settled_flow_mw.size or not self.pf_flow_mw.size:
            return math.nan
        return float(np.max(np.abs(self.settled_flow_mw - self.pf_flow_mw)))

    @property
    def transient_overload_s(self) -> float:
        """Longest time (s) any monitored element spends above its limit after the re-dispatch starts."""
        return float(self.overload_after_decision_s.max()) if self.overload_after_decision_s.size else 0.0

    def agrees(self, freq_hz: float = 1e-3, flow_mw: float = 2.0) -> bool:
        """Settled state within ``freq_hz`` and ``flow_mw`` of our power flow (both simulated and converged)."""
        return bool(self.ok and self.pf_converged and self.freq_gap_hz <= freq_hz and self.flow_gap_mw <= flow_mw)

    def summary(self) -> dict:
        """Scalars and per-element lists (JSON-ready); no traces."""
        out = {}
        for name in (
            "ok",
            "reason",
            "nadir_hz",
            "nadir_t_s",
            "rocof_hz_per_s",
            "settled_freq_dev_hz",
            "settle_drift_hz",
            "settled",
            "recovered_after_s",
            "pf_converged",
            "pf_feasible",
            "pf_freq_dev_hz",
            "success",
            "overload_mw_s",
        ):
            value = getattr(self, name)
            out[name] = value.item() if isinstance(value, np.generic) else value
        for name in ("peak_flow_mw", "overload_s", "overload_after_decision_s", "settled_flow_mw", "pf_flow_mw"):
            out[name] = [float(v) for v in getattr(self, name)]
        out["freq_gap_hz"] = self.freq_gap_hz
        out["flow_gap_mw"] = self.flow_gap_mw
        out["transient_overload_s"] = self.transient_overload_s
        out["timings_s"] = dict(self.timings_s)
        return out


class MonitoredFlows:
    """Monitored flows (MW) from complex bus voltage traces with our case's branch model (MATPOWER's), as
    ``ControlProblem.monitored_flow_mw`` computes them from a power flow."""

    def __init__(self, problem: ControlProblem):
        self.problem = problem
        self._yff, self._yft, self._ytf, self._ytt = branch_admittances(problem.grid.case.branch)

    def __call__(self, v: np.ndarray, on: np.ndarray) -> np.ndarray:
        """(T, n_monitored) flows of voltages ``v`` (T, n_bus) with branches weighted by ``on`` (n_branch,)."""
        g = self.problem.grid
        vf, vt = v[:, g.branch_from_bus], v[:, g.branch_to_bus]
        i_f = self._yff * vf + self._yft * vt
        i_t = self._ytf * vf + self._ytt * vt
        base = g.base_mva
        p_from = (vf * np.conj(i_f)).real * base * on
        p_to = (vt * np.conj(i_t)).real * base * on
        return self.problem.monitored_flow_mw(SimpleNamespace(branch_p_from_mw=p_from, branch_p_to_mw=p_to))


def empty_replay(reason: str, ref: SteadyState, criteria: ReplayCriteria, timings: dict) -> Replay:
    """A replay with no traces (``ok`` False, ``reason``), holding the steady-state reference ``ref``."""
    n_mon = len(criteria.monitored_names)
    timing = criteria.timing
    return Replay(
        ok=False,
        reason=reason,
        t_s=np.zeros(0),
        coi_freq_dev_hz=np.zeros(0),
        bus_freq_dev_hz=np.zeros((0, criteria.n_bus)),
        monitored_flow_mw=np.zeros((0, n_mon)),
        monitored_names=criteria.monitored_names,
        limit_mw=criteria.limit_mw.copy(),
        t_block_s=timing.t_block_s,
        t_decision_s=timing.t_decision_s,
        ramp_s=timing.ramp_s,
        freq_tolerance_hz=criteria.freq_tolerance_hz,
        pf_converged=ref.converged,
        pf_feasible=ref.feasible,
        pf_freq_dev_hz=ref.freq_dev_hz,
        pf_flow_mw=np.asarray(ref.flow_mw, dtype=np.float64),
        timings_s=timings,
    )


def summarise(
    ok: bool, reason: str, traces: Traces, flows: np.ndarray, ref: SteadyState, criteria: ReplayCriteria
) -> Replay:
    """The ``Replay`` of a simulated run (at least two stored steps): its ``traces`` and monitored ``flows``
    (T, n_monitored) MW, measured against ``criteria``, with ``ok`` and ``reason`` as the run ended."""
    t, coi = traces.t_s, traces.coi_freq_dev_hz
    timing = criteria.timing
    tol = criteria.freq_tolerance_hz
    rep = empty_replay(reason, ref, criteria, {})
    rep.ok = ok
    rep.t_s, rep.coi_freq_dev_hz, rep.bus_freq_dev_hz, rep.monitored_flow_mw = t, coi, traces.bus_freq_dev_hz, flows
    k = int(np.argmin(coi))
    rep.nadir_hz, rep.nadir_t_s = float(coi[k]), float(t[k])
    after = t >= timing.t_block_s - 1e-9
    lag = np.searchsorted(t, t + 0.1)
    valid = lag < t.size
    if valid.any():
        idx = np.flatnonzero(valid & after)
        rate = np.abs(coi[lag[idx]] - coi[idx]) / np.maximum(t[lag[idx]] - t[idx], 1e-9)
        rep.rocof_hz_per_s = float(rate.max()) if rate.size else math.nan
    dt = np.diff(t, append=t[-1])
    limit = criteria.limit_mw
    above = flows > limit[None] + 1e-9
    rep.peak_flow_mw = flows[after].max(axis=0) if after.any() else flows.max(axis=0)
    rep.overload_s = (above * dt[:, None]).sum(axis=0)
    late = dt * (t >= timing.t_decision_s - 1e-9)
    rep.overload_after_decision_s = (above * late[:, None]).sum(axis=0)
    rep.overload_mw_s = float((np.clip(flows - limit[None], 0.0, None) * late[:, None]).sum())
    last = t >= t[-1] - criteria.settle_window_s - 1e-9
    rep.settled_freq_dev_hz = float(coi[last].mean())
    rep.settled_flow_mw = flows[last].mean(axis=0)
    rep.settle_drift_hz = float(abs(coi[-1] - coi[last][0]))
    rep.settled = bool(ok and rep.settle_drift_hz <= criteria.max_drift_hz)
    outside = np.flatnonzero(np.abs(coi) > tol)
    if abs(coi[-1]) <= tol:
        back = t[outside[-1] + 1] if outside.size else t[0]
        rep.recovered_after_s = float(max(back - timing.t_decision_s, 0.0))
    rep.success = bool(
        rep.ok and rep.settled and abs(rep.settled_freq_dev_hz) <= tol and np.all(rep.settled_flow_mw <= limit + 1e-9)
    )
    return rep
