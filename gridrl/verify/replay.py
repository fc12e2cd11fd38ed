"""Replay a decision in the time domain (ANDES): the HVDC block, the re-dispatch after a delay, the
frequency and every monitored flow from the first second to the settled state.

``TimeDomainSimulator`` replays the decisions of one grid: ``prepare`` builds and initialises the ANDES
system of a snapshot at its pre-disturbance power flow (``andes_case``: network, loads, dispatch, HVDC infeed,
the dynamic-data overlay ``gridrl/conf/dynamics/<grid>.yaml``, the events); ``replay`` sets a decision's
amounts on the events, runs the simulation and measures the run (``result``: the ``Replay``). At
``t_block_s`` the blocked poles' infeed goes to zero; from ``t_block_s + decision_delay_s`` every governor's
``paux0`` moves to the decision's setpoint change in steps of ``ramp_step_s`` over ``ramp_s``, and shed load
goes at the same moment. ``andes`` is imported when first needed: the rest of gridrl runs without it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gridrl.deploy import Decision, Snapshot
from gridrl.errors import InputError
from gridrl.scenarios.problem import ControlProblem
from gridrl.verify.andes_case import (
    AndesLog,
    andes_cache_dir,
    build_case,
    import_andes,
    match_machines,
    prepare_andes,
    quiet_andes,
    read_traces,
)
from gridrl.verify.dynamics import Dynamics, load_dynamics
from gridrl.verify.result import (
    EventTiming,
    MonitoredFlows,
    Replay,
    ReplayCriteria,
    SteadyState,
    Traces,
    empty_replay,
    summarise,
)

__all__ = [
    "PreparedSnapshot",
    "Replay",
    "TimeDomainSimulator",
    "VerifyError",
    "andes_cache_dir",
    "prepare_andes",
    "replay",
]


class VerifyError(InputError):
    """A replay asked for with inputs it cannot use (a decision of the wrong shape, an unknown option)."""


@dataclass
class PreparedSnapshot:
    """An ANDES system built and initialised for one snapshot; replays of its decisions reuse it
    (``TDS.reinit`` and new ``Alter`` amounts). Built by ``TimeDomainSimulator.prepare``."""

    snapshot: Snapshot
    pre_hvdc_p_mw: np.ndarray
    system: object | None
    reason: str
    ref_offset_mw: np.ndarray  # (n_gen,) the ANDES power flow's slack output minus its setpoint
    alter_ramp: np.ndarray  # (n_gen, K) positions in ss.Alter of each unit's ramp steps (-1: none)
    alter_shed: np.ndarray  # (n_load,) positions of each load's shed Alter (-1: none)
    pv0_load: np.ndarray  # (n_load,) FLoad pv0 after init
    build_s: float
    runs: int = 0


class TimeDomainSimulator:
    """Replays decisions of one grid in ANDES.

    Args:
        problem: the grid's ``ControlProblem`` (limits, tolerance, our power flow for the reference).
        dynamics: a ``Dynamics`` (``load_dynamics``), a bundled name or an overlay path; default the grid's name.
        cache_dir: where ANDES's generated code is kept (``andes_cache_dir``).
        t_end_s, decision_delay_s, ramp_s, t_block_s: override the overlay's event and simulation timings (s).
    """

    def __init__(
        self,
        problem: ControlProblem,
        dynamics: Dynamics | str | Path | None = None,
        cache_dir: str | Path | None = None,
        t_end_s: float | None = None,
        decision_delay_s: float | None = None,
        ramp_s: float | None = None,
        t_block_s: float | None = None,
    ):
        self.problem, self.grid = problem, problem.grid
        if not isinstance(dynamics, Dynamics):
            dynamics = load_dynamics(self.grid.name if dynamics is None else dynamics, self.grid)
        self.dynamics = dynamics
        ev, sim = dict(dynamics.event), dict(dynamics.simulation)
        for key, value in (("decision_delay_s", decision_delay_s), ("ramp_s", ramp_s), ("t_block_s", t_block_s)):
            if value is not None:
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                    raise VerifyError(f"replay option {key}={value!r}: expected a number >= 0")
                ev[key] = float(value)
        if t_end_s is not None:
            sim["t_end_s"] = float(t_end_s)
        need = ev["t_block_s"] + ev["decision_delay_s"] + ev["ramp_s"] + dynamics.settle["window_s"]
        if sim["t_end_s"] <= need:
            raise VerifyError(
                f"replay option t_end_s={sim['t_end_s']:g}: needs > {need:g} s (block, delay, ramp, window)"
            )
        self.event, self.simulation = ev, sim
        self.timing = EventTiming.of(ev)
        self.t_block_s = self.timing.t_block_s
        self.t_decision_s = self.timing.t_decision_s
        self.ramp_s = self.timing.ramp_s
        self.n_ramp = self.timing.n_ramp_steps
        self.cache_dir = andes_cache_dir(cache_dir)
        self._flows = MonitoredFlows(problem)
        self._gen_machine = match_machines(self.grid, dynamics)

    # ------------------------------------------------------------------ building
    def _snapshot(self, snapshot) -> tuple[Snapshot, np.ndarray]:
        """``snapshot`` as a validated ``Snapshot`` and its (n_hvdc,) infeed before the block (MW)."""
        pre = None
        if isinstance(snapshot, Snapshot):
            snap = snapshot
        elif isinstance(snapshot, Mapping) or hasattr(snapshot, "keys"):
            snap = Snapshot.from_mapping(snapshot)
            if "pre_hvdc_p_mw" in snapshot.keys():
                value = snapshot["pre_hvdc_p_mw"]
                pre = np.asarray(value.numpy() if hasattr(value, "numpy") else value, dtype=np.float64).reshape(-1)
        else:
            raise VerifyError(
                f"replay: snapshot must be a Snapshot or a mapping / dataset row, got {type(snapshot).__name__}"
            )
        snap.validate(self.grid)
        if pre is None:  # before the block every link delivered its full power (the overlay's p_mw)
            pre = np.array([h.p_mw for h in self.grid.hvdc], dtype=np.float64)
        if pre.shape != (len(self.grid.hvdc),) or not np.all(np.isfinite(pre)):
            raise VerifyError(
                f"snapshot.pre_hvdc_p_mw has shape {pre.shape} or a non-finite value; grid needs "
                f"({len(self.grid.hvdc)},)"
            )
        return snap, pre

    def prepare(self, snapshot, pre_hvdc_p_mw: np.ndarray | None = None) -> PreparedSnapshot:
        """Build the ANDES system of ``snapshot`` (a ``Snapshot`` or a dataset row holding
        ``pre_hvdc_p_mw``) and initialise it at its pre-disturbance power flow."""
        snap, pre = self._snapshot(snapshot)
        if pre_hvdc_p_mw is not None:
            pre = np.asarray(pre_hvdc_p_mw, dtype=np.float64).reshape(-1)
        andes = import_andes()
        t0 = time.perf_counter()
        records = AndesLog()
        g = self.grid
        base = g.base_mva
        n_gen, n_load = g.n_gen, g.n_load
        alter_ramp = np.full((n_gen, self.n_ramp), -1, dtype=np.int64)
        alter_shed = np.full(n_load, -1, dtype=np.int64)
        with quiet_andes(records):
            case = build_case(
                andes,
                self.cache_dir / "pycode",
                g,
                self.dynamics,
                self._gen_machine,
                snap,
                pre,
                self.simulation,
                self.timing,
            )
            ss, slack_gen = case.system, case.slack_gen
            reason = ""
            ok = bool(ss.PFlow.run())
            ref_offset = np.zeros(n_gen)
            if not ok:
                reason = "ANDES power flow of the pre-disturbance state did not converge"
            else:
                if slack_gen >= 0:
                    ref_offset[slack_gen] = float(snap.gen_setpoint_mw[slack_gen]) - float(ss.Slack.p.v[0]) * base
                    ss.Alter.amount.v[ss.Alter.idx2uid("align")] = ref_offset[slack_gen] / base
                init = ss.TDS.init()
                if init is False or ss.exit_code != 0:
                    ok, reason = False, "ANDES time-domain initialisation failed: " + "; ".join(records.messages[-3:])
            if ok:
                for name, (i, k) in case.ramp_events.items():
                    alter_ramp[i, k] = ss.Alter.idx2uid(name)
                for name, j in case.shed_events.items():
                    alter_shed[j] = ss.Alter.idx2uid(name)
            pv0 = np.asarray(ss.FLoad.pv0.v[:n_load], dtype=np.float64).copy() if ok else np.zeros(n_load)
        return PreparedSnapshot(
            snapshot=snap,
            pre_hvdc_p_mw=pre,
            system=ss if ok else None,
            reason=reason,
            ref_offset_mw=ref_offset,
            alter_ramp=alter_ramp,
            alter_shed=alter_shed,
            pv0_load=pv0,
            build_s=time.perf_counter() - t0,
        )

    # ------------------------------------------------------------------ replaying
    def _decision_arrays(self, snap: Snapshot, decision) -> tuple[np.ndarray, np.ndarray]:
        """A decision as its (n_gen,) setpoints and (n_load,) shed (MW), checked against the grid."""
        g = self.grid
        if decision is None:
            return snap.gen_setpoint_mw.copy(), np.zeros(g.n_load)
        if isinstance(decision, Decision) or hasattr(decision, "gen_setpoint_mw"):
            sp = np.asarray(decision.gen_setpoint_mw, dtype=np.float64)
            shed = getattr(decision, "shed_mw", None)
            shed = np.zeros(g.n_load) if shed is None else np.asarray(shed, dtype=np.float64)
        else:
            sp, shed = np.asarray(decision, dtype=np.float64), np.zeros(g.n_load)
        if sp.shape != (g.n_gen,) or not np.all(np.isfinite(sp)):
            raise VerifyError(
                f"decision.gen_setpoint_mw has shape {sp.shape} or a non-finite value; grid {g.name!r} needs "
                f"({g.n_gen},)"
            )
        if shed.shape != (g.n_load,) or not np.all(np.isfinite(shed)):
            raise VerifyError(
                f"decision.shed_mw has shape {shed.shape} or a non-finite value; grid {g.name!r} needs ({g.n_load},)"
            )
        if np.any(shed[np.setdiff1d(np.arange(g.n_load), g.controllable_loads)] != 0):
            raise VerifyError(f"decision.shed_mw sheds load that grid {g.name!r} does not allow to shed")
        return sp, shed

    def replay(self, snapshot, decision=None) -> Replay:
        """Replay ``decision`` (a ``Decision``, an (n_gen,) setpoint array, or None: the block alone) on
        ``snapshot`` (a ``Snapshot``, a dataset row, or a ``PreparedSnapshot`` to reuse its system)."""
        prep = snapshot if isinstance(snapshot, PreparedSnapshot) else self.prepare(snapshot)
        snap = prep.snapshot
        sp, shed = self._decision_arrays(snap, decision)
        ref = self._reference(snap, sp, shed)
        if prep.system is None:
            return empty_replay(prep.reason, ref, self._criteria(), {"build": prep.build_s})
        ss = prep.system
        g, base = self.grid, self.grid.base_mva
        records = AndesLog()
        t0 = time.perf_counter()
        with quiet_andes(records):
            if prep.runs:
                ss.TDS.reinit()
            amount = ss.Alter.amount.v
            change = sp - snap.gen_setpoint_mw
            fractions = np.arange(1, self.n_ramp + 1) / self.n_ramp
            for i in range(g.n_gen):
                for k in range(self.n_ramp):
                    pos = prep.alter_ramp[i, k]
                    if pos >= 0:
                        amount[pos] = (prep.ref_offset_mw[i] + fractions[k] * change[i]) / base
            for j in np.flatnonzero(prep.alter_shed >= 0):
                p = float(snap.load_p_mw[j])
                amount[prep.alter_shed[j]] = prep.pv0_load[j] * ((p - shed[j]) / p if p != 0 else 1.0)
            try:
                done = ss.TDS.run(no_summary=True)
            except Exception as err:  # ANDES raising inside its solver is a failed simulation, reported as such
                done = False
                records.messages.append(f"{type(err).__name__}: {err}")
            prep.runs += 1
            t_end = self.simulation["t_end_s"]
            reached = float(ss.dae.t)
            ok = bool(done) and ss.exit_code == 0 and reached >= t_end - 1e-6
            reason = ""
            if not ok:
                said = "; ".join(dict.fromkeys(records.messages))[-300:] or "no message"
                reason = f"ANDES TDS stopped at t={reached:.3f} s of {t_end:g} s (exit code {ss.exit_code}): {said}"
            traces = read_traces(ss, g)
        run_s = time.perf_counter() - t0
        rep = self._summarise(ok, reason, traces, ref, int(snap.branch_outage))
        rep.timings_s = {"build": prep.build_s if prep.runs == 1 else 0.0, "run": run_s}
        if ok and not np.all(np.isfinite(rep.coi_freq_dev_hz)):
            rep.ok, rep.success, rep.reason = False, False, "NaN in the simulated frequency"
        return rep

    def _reference(self, snap: Snapshot, sp: np.ndarray, shed: np.ndarray) -> SteadyState:
        """Our power flow's solution of the decision (the steady state the replay must settle at)."""
        p = self.problem
        res = p.solve(snap.inputs(sp[None], shed[None]))
        count = p.overflow_count(res)
        return SteadyState(
            converged=bool(res.converged[0]),
            feasible=bool(p.solved(res, sp[None], count)[0]),
            freq_dev_hz=float(res.freq_dev_hz[0]) if res.converged[0] else math.nan,
            flow_mw=p.monitored_flow_mw(res)[0] if res.converged[0] else np.full(self.grid.n_monitored, np.nan),
        )

    def _criteria(self) -> ReplayCriteria:
        """What this simulator's replays are measured against (the problem's limits and tolerance now)."""
        g, p = self.grid, self.problem
        return ReplayCriteria(
            monitored_names=tuple(m.name for m in g.monitored),
            limit_mw=p.limit_mw,
            n_bus=g.n_bus,
            freq_tolerance_hz=p.freq_tolerance_hz,
            timing=self.timing,
            settle_window_s=self.dynamics.settle["window_s"],
            max_drift_hz=self.dynamics.settle["max_drift_hz"],
        )

    def _summarise(self, ok: bool, reason: str, traces: Traces, ref: SteadyState, branch_outage: int = -1) -> Replay:
        """The ``Replay`` of a run's traces; a failed one when ANDES stored fewer than two steps."""
        if traces.t_s.size < 2:
            return empty_replay(reason or "ANDES stored no time steps", ref, self._criteria(), {})
        on = self.grid.branch_in_service.astype(np.float64)
        if branch_outage >= 0:  # the line ANDES switched off (u=0) carries no flow, as in our power flow
            on[branch_outage] = 0.0
        flows = self._flows(traces.bus_voltage_pu, on)
        return summarise(ok, reason, traces, flows, ref, self._criteria())


_SIMULATORS: dict[tuple, TimeDomainSimulator] = {}


def replay(
    snapshot,
    decision=None,
    problem: ControlProblem | None = None,
    grid: str = "ieee39",
    dynamics: Dynamics | str | Path | None = None,
    **options,
) -> Replay:
    """Replay ``decision`` on ``snapshot`` in the time domain (see ``TimeDomainSimulator``).

    snapshot: a ``Snapshot`` or a dataset row (its ``pre_hvdc_p_mw`` is the infeed before the block; a
    ``Snapshot`` has none, and the links are taken at their full ``p_mw``). decision: a ``Decision``
    (``EnsembleDecider.decide``), an (n_gen,) array of setpoints (MW), or None for the block without
    re-dispatch. problem: the grid's ``ControlProblem`` (default ``ControlProblem(load_grid(grid))``).
    options: ``t_end_s``, ``decision_delay_s`` (default 0.5 s), ``ramp_s``, ``t_block_s``, ``cache_dir``.
    """
    if problem is None:
        from gridrl.grid import load_grid

        problem = ControlProblem(load_grid(grid))
    key = (id(problem), str(dynamics), tuple(sorted(options.items())))
    sim = _SIMULATORS.get(key)
    if sim is None or sim.problem is not problem:
        if len(_SIMULATORS) > 4:
            _SIMULATORS.clear()
        sim = _SIMULATORS[key] = TimeDomainSimulator(problem, dynamics, **options)
    return sim.replay(snapshot, decision)
