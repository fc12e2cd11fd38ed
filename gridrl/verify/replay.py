"""Replay a decision in the time domain (ANDES): the HVDC block, the re-dispatch after a delay, the
frequency and every monitored flow from the first second to the settled state.

The ANDES system is built from our own grid and the snapshot (network, loads, dispatch, HVDC infeed) plus
the dynamic-data overlay (``gridrl/conf/dynamics/<grid>.yaml``: machines, governors, exciters,
stabilisers, and the settings that carry the power flow's assumptions into the time domain). Its
power flow is the snapshot's pre-disturbance state; at ``t_block_s`` the blocked poles' infeed goes to
zero (the infeed is an ANDES ``FLoad`` of negative, constant power; its ``pv0`` is altered); from
``t_block_s + decision_delay_s`` every governor's ``paux0`` moves to the decision's setpoint change in
steps of ``ramp_step_s`` over ``ramp_s`` (``Alter`` devices), and shed load goes at the same moment.

ANDES does not store line flows: they are computed from the bus voltage traces with our case's branch
model (MATPOWER's, as our power flow), so that a settled replay and our power flow are compared on the
same formula. ``andes`` is imported when first needed: the rest of gridrl runs without it.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from gridrl.deploy import Decision, Snapshot
from gridrl.errors import InputError
from gridrl.grid.matpower import BR_B, BR_R, BR_X, BS, BUS_I, BUS_TYPE, GS, SHIFT, TAP, VA, VG, VM, branch_admittances
from gridrl.scenarios.problem import ControlProblem
from gridrl.verify.dynamics import Dynamics, load_dynamics

#: every bus gets this nominal voltage in ANDES: our case's impedances are per unit already, so one
#: voltage base everywhere makes ANDES's base conversion the identity
_VN_KV = 345.0
ISOLATED = 4
REF = 3


class VerifyError(InputError):
    """A replay asked for with inputs it cannot use (a decision of the wrong shape, an unknown option)."""


def andes_cache_dir(cache_dir: str | Path | None = None) -> Path:
    """Where ANDES's generated code goes (never ``~/.andes``): ``cache_dir``, else ``$GRIDRL_ANDES_CACHE``,
    else ``~/.cache/gridrl/andes-<version>``."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("GRIDRL_ANDES_CACHE")
    if env:
        return Path(env)
    import andes

    return Path.home() / ".cache" / "gridrl" / f"andes-{andes.__version__}"


def _import_andes():
    try:
        import andes
    except ImportError as err:
        raise ImportError(
            "gridrl.verify needs ANDES for its time-domain replays: pip install 'gridrl[verify]' (andes==2.0.0)"
        ) from err
    return andes


def prepare_andes(cache_dir: str | Path | None = None) -> Path:
    """Generate ANDES's numerical code once into the cache (about 20 s the first time, then nothing);
    call it before starting worker processes so that they do not generate it at the same time."""
    andes = _import_andes()
    path = andes_cache_dir(cache_dir) / "pycode"
    path.parent.mkdir(parents=True, exist_ok=True)
    with _quiet_andes():
        andes.System(pycode_path=str(path), no_output=True, default_config=True)
    return path


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(" ".join(record.getMessage().split()))


@contextmanager
def _quiet_andes(records: _Records | None = None):
    """ANDES's warnings go to ``records`` (the reason of a failed run) instead of the terminal; numpy's
    floating-point warnings of its generated code are silenced (a NaN is caught from the result)."""
    logger = logging.getLogger("andes")
    saved = logger.handlers[:], logger.level, logger.propagate
    logger.handlers = [records] if records is not None else []
    logger.setLevel(logging.WARNING)
    logger.propagate = False
    try:
        with np.errstate(all="ignore"):
            yield
    finally:
        logger.handlers, logger.level, logger.propagate = saved[0], saved[1], saved[2]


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
        self.t_block_s = ev["t_block_s"]
        self.t_decision_s = ev["t_block_s"] + ev["decision_delay_s"]
        self.ramp_s = ev["ramp_s"]
        self.n_ramp = max(1, int(math.ceil(ev["ramp_s"] / ev["ramp_step_s"] - 1e-9))) if ev["ramp_s"] > 0 else 1
        self.cache_dir = andes_cache_dir(cache_dir)
        self._yff, self._yft, self._ytf, self._ytt = branch_admittances(self.grid.case.branch)
        self._sheet_busfreq = {}
        self._gen_machine = self._match_machines()

    # ------------------------------------------------------------------ building
    def _match_machines(self) -> dict[int, dict]:
        """gen row -> its machine's sheet row (by bus number)."""
        g, dyn = self.grid, self.dynamics
        by_bus = {int(r["bus"]): r for r in dyn.sheets[dyn.machines]}
        numbers = g.bus_numbers[g.gen_bus]
        return {i: by_bus[int(numbers[i])] for i in range(g.n_gen) if int(numbers[i]) in by_bus}

    def _snapshot(self, snapshot) -> tuple[Snapshot, np.ndarray]:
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
        andes = _import_andes()
        t0 = time.perf_counter()
        records = _Records()
        g, dyn, case = self.grid, self.dynamics, self.grid.case
        base = g.base_mva
        n_gen, n_load = g.n_gen, g.n_load
        alter_ramp = np.full((n_gen, self.n_ramp), -1, dtype=np.int64)
        alter_shed = np.full(n_load, -1, dtype=np.int64)
        with _quiet_andes(records):
            pycode = self.cache_dir / "pycode"
            ss = andes.System(pycode_path=str(pycode), no_output=True, default_config=True)
            ss.TDS.config.tf = self.simulation["t_end_s"]
            ss.TDS.config.tstep = self.simulation["step_s"]
            ss.TDS.config.no_tqdm = 1
            ss.TDS.config.criteria = 1
            ss.PFlow.config.report = 0
            bus_no = g.bus_numbers
            for b in case.bus:
                ss.add(
                    "Bus",
                    dict(
                        idx=int(b[BUS_I]),
                        name=f"bus{int(b[BUS_I])}",
                        Vn=_VN_KV,
                        v0=float(b[VM]),
                        a0=float(np.deg2rad(b[VA])),
                        u=int(b[BUS_TYPE] != ISOLATED),
                    ),
                )
                ss.add(
                    "BusFreq",
                    dict(
                        idx=f"bf{int(b[BUS_I])}",
                        bus=int(b[BUS_I]),
                        Tf=dyn.bus_frequency["tf_s"],
                        Tw=dyn.bus_frequency["tw_s"],
                        fn=g.frequency_hz,
                    ),
                )
            on = g.branch_in_service.copy()
            if snap.branch_outage >= 0:
                on[snap.branch_outage] = False
            fb, tb = g.branch_from_bus, g.branch_to_bus
            for k, br in enumerate(case.branch):
                ss.add(
                    "Line",
                    dict(
                        idx=f"br{k}",
                        bus1=int(bus_no[fb[k]]),
                        bus2=int(bus_no[tb[k]]),
                        Vn1=_VN_KV,
                        Vn2=_VN_KV,
                        Sn=base,
                        fn=g.frequency_hz,
                        r=float(br[BR_R]),
                        x=float(br[BR_X]),
                        b=float(br[BR_B]),
                        trans=int(br[TAP] != 0 or br[SHIFT] != 0),
                        tap=float(br[TAP]) if br[TAP] != 0 else 1.0,
                        phi=float(np.deg2rad(br[SHIFT])),
                        u=int(on[k]),
                    ),
                )
            for r, b in enumerate(case.bus):
                if b[GS] != 0 or b[BS] != 0:
                    ss.add(
                        "Shunt",
                        dict(idx=f"sh{r}", bus=int(b[BUS_I]), Vn=_VN_KV, Sn=base, g=b[GS] / base, b=b[BS] / base),
                    )
            ap = dyn.loads["voltage_exponent"]
            case_p = g.load_p_mw
            for j, lb in enumerate(g.load_bus):
                p = float(snap.load_p_mw[j])
                ss.add(
                    "PQ",
                    dict(
                        idx=f"load{j}",
                        bus=int(bus_no[lb]),
                        Vn=_VN_KV,
                        p0=p / base,
                        q0=float(snap.load_q_mvar[j]) / base,
                    ),
                )
                # damping D P_case / f0 MW/Hz as the power flow: P = P_j f^bp, dP/df = bp P_j / f0
                bp = g.load_damping * abs(case_p[j]) / abs(p) if p != 0 else 0.0
                ss.add(
                    "FLoad",
                    dict(idx=f"fload{j}", pq=f"load{j}", busf=f"bf{int(bus_no[lb])}", ap=ap, aq=ap, bp=bp, bq=0.0),
                )
            for h, link in enumerate(g.hvdc):
                bus = int(bus_no[link.bus])
                ss.add("PQ", dict(idx=f"hvdc{h}", bus=bus, Vn=_VN_KV, p0=-float(pre[h]) / base, q0=0.0))
                ss.add("FLoad", dict(idx=f"fhvdc{h}", pq=f"hvdc{h}", busf=f"bf{bus}", ap=0.0, aq=0.0, bp=0.0, bq=0.0))
            ref_rows = np.flatnonzero(case.bus[:, BUS_TYPE] == REF)
            ref_bus = int(case.bus[ref_rows[0], BUS_I])
            gen_on = g.gen_in_service
            slack_gen = -1
            for i in range(n_gen):
                machine = self._gen_machine.get(i)
                bus = int(bus_no[g.gen_bus[i]])
                d = dict(
                    idx=f"gen{i}",
                    bus=bus,
                    Sn=float(machine["Sn"]) if machine else base,
                    Vn=_VN_KV,
                    p0=float(snap.gen_setpoint_mw[i]) / base,
                    q0=0.0,
                    v0=float(case.gen[i, VG]),
                    qmax=1e3,
                    qmin=-1e3,  # our power flow holds the PV voltages with free reactive power
                    pmax=1e3,
                    pmin=-1e3,
                    ra=0.0,
                    xs=0.01,
                    u=int(gen_on[i]),
                )
                if bus == ref_bus and slack_gen < 0 and gen_on[i]:
                    slack_gen = i
                    ss.add("Slack", {**d, "a0": float(np.deg2rad(case.bus[ref_rows[0], VA]))})
                else:
                    ss.add("PV", d)
            machine_gen = {str(m["idx"]): i for i, m in self._gen_machine.items()}
            busfreq_bus = {str(r["idx"]): int(r["bus"]) for r in dyn.sheets.get("BusFreq", [])}
            for model in dyn.models:
                for row in dyn.sheets[model]:
                    d = dict(row)
                    if model == dyn.machines:
                        i = machine_gen.get(str(d["idx"]))
                        if i is None:
                            continue
                        d.update(gen=f"gen{i}", bus=int(bus_no[g.gen_bus[i]]), Vn=_VN_KV, u=int(gen_on[i]))
                    if "busf" in d and str(d["busf"]) in busfreq_bus:
                        d["busf"] = f"bf{busfreq_bus[str(d['busf'])]}"
                    if model == dyn.governors:
                        i = machine_gen.get(str(d.get("syn")))
                        if i is None:
                            continue
                        sn = float(self._gen_machine[i]["Sn"])
                        p_max = float(g.gen_p_max_mw[i]) or sn
                        d.pop("Tn", None)  # the turbine rating is the machine's Sn
                        d["R"] = float(g.gen_droop_pu[i]) * sn / p_max
                        d["VMAX"] = dyn.governor["valve_max_over_pmax"] * p_max / sn
                    d.update(dyn.overrides.get(model, {}))
                    ss.add(model, d)
            gov_of_gen = {
                machine_gen[str(r["syn"])]: str(r["idx"])
                for r in dyn.sheets[dyn.governors]
                if str(r["syn"]) in machine_gen
            }

            def alter(idx: str, model: str, dev: str, src: str, t: float, amount: float = 0.0) -> None:
                """An ANDES ``Alter`` event: set ``dev``'s ``src`` to ``amount`` (p.u.) at ``t`` seconds."""
                ss.add("Alter", dict(idx=idx, model=model, dev=dev, src=src, attr="v", t=t, method="=", amount=amount))

            for h in range(len(g.hvdc)):
                alter(f"block{h}", "FLoad", f"fhvdc{h}", "pv0", self.t_block_s, -float(snap.hvdc_p_mw[h]) / base)
            ramp_names, shed_names = {}, {}
            for i in range(n_gen):
                if not gen_on[i] or i not in gov_of_gen:
                    continue
                for k in range(self.n_ramp):
                    t = self.t_decision_s + (k * self.ramp_s / self.n_ramp if self.n_ramp > 1 else 0.0)
                    name = f"rd{i}_{k}"
                    ramp_names[name] = (i, k)
                    alter(name, dyn.governors, gov_of_gen[i], "paux0", t)
            if slack_gen >= 0 and slack_gen in gov_of_gen:
                alter("align", dyn.governors, gov_of_gen[slack_gen], "paux0", self.t_block_s)
            for j in g.controllable_loads:
                name = f"shed{j}"
                shed_names[name] = int(j)
                alter(name, "FLoad", f"fload{j}", "pv0", self.t_decision_s)
            ss.setup()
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
                for name, (i, k) in ramp_names.items():
                    alter_ramp[i, k] = ss.Alter.idx2uid(name)
                for name, j in shed_names.items():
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
            return self._failed(prep.reason, ref, {"build": prep.build_s})
        ss = prep.system
        g, base = self.grid, self.grid.base_mva
        records = _Records()
        t0 = time.perf_counter()
        with _quiet_andes(records):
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
            traces = self._traces(ss)
        run_s = time.perf_counter() - t0
        rep = self._summarise(ok, reason, traces, ref)
        rep.timings_s = {"build": prep.build_s if prep.runs == 1 else 0.0, "run": run_s}
        if ok and not np.all(np.isfinite(rep.coi_freq_dev_hz)):
            rep.ok, rep.success, rep.reason = False, False, "NaN in the simulated frequency"
        return rep

    def _reference(self, snap: Snapshot, sp: np.ndarray, shed: np.ndarray) -> dict:
        """Our power flow's solution of the decision (the steady state the replay must settle at)."""
        p = self.problem
        res = p.solve(snap.inputs(sp[None], shed[None]))
        count = p.overflow_count(res)
        return {
            "converged": bool(res.converged[0]),
            "feasible": bool(p.solved(res, sp[None], count)[0]),
            "freq_dev_hz": float(res.freq_dev_hz[0]) if res.converged[0] else math.nan,
            "flow_mw": p.monitored_flow_mw(res)[0] if res.converged[0] else np.full(self.grid.n_monitored, np.nan),
        }

    def _traces(self, ss) -> dict:
        ts = ss.dae.ts
        t = np.asarray(ts.t, dtype=np.float64)
        x, y = np.asarray(ts.x), np.asarray(ts.y)
        if t.size == 0:
            return {"t": t}
        omega = x[:, ss.GENROU.omega.a]
        weight = np.asarray(ss.GENROU.M.v, dtype=np.float64) * np.asarray(ss.GENROU.u.v, dtype=np.float64)
        f0 = self.grid.frequency_hz
        coi = (omega * weight).sum(axis=1) / weight.sum()
        vm, va = y[:, ss.Bus.v.a], y[:, ss.Bus.a.a]
        order = [ss.Bus.idx2uid(int(b)) for b in self.grid.bus_numbers]
        v = (vm * np.exp(1j * va))[:, order]
        busfreq = y[:, ss.BusFreq.f.a][:, [ss.BusFreq.idx2uid(f"bf{int(b)}") for b in self.grid.bus_numbers]]
        return {"t": t, "coi": (coi - 1.0) * f0, "bus_f": (busfreq - 1.0) * f0, "v": v}

    def _flows(self, v: np.ndarray, on: np.ndarray) -> np.ndarray:
        g = self.grid
        vf, vt = v[:, g.branch_from_bus], v[:, g.branch_to_bus]
        i_f = self._yff * vf + self._yft * vt
        i_t = self._ytf * vf + self._ytt * vt
        base = g.base_mva
        p_from = (vf * np.conj(i_f)).real * base * on
        p_to = (vt * np.conj(i_t)).real * base * on
        return self.problem.monitored_flow_mw(SimpleNamespace(branch_p_from_mw=p_from, branch_p_to_mw=p_to))

    def _failed(self, reason: str, ref: dict, timings: dict) -> Replay:
        n_mon = self.grid.n_monitored
        return Replay(
            ok=False,
            reason=reason,
            t_s=np.zeros(0),
            coi_freq_dev_hz=np.zeros(0),
            bus_freq_dev_hz=np.zeros((0, self.grid.n_bus)),
            monitored_flow_mw=np.zeros((0, n_mon)),
            monitored_names=tuple(m.name for m in self.grid.monitored),
            limit_mw=self.problem.limit_mw.copy(),
            t_block_s=self.t_block_s,
            t_decision_s=self.t_decision_s,
            ramp_s=self.ramp_s,
            freq_tolerance_hz=self.problem.freq_tolerance_hz,
            pf_converged=ref["converged"],
            pf_feasible=ref["feasible"],
            pf_freq_dev_hz=ref["freq_dev_hz"],
            pf_flow_mw=np.asarray(ref["flow_mw"], dtype=np.float64),
            timings_s=timings,
        )

    def _summarise(self, ok: bool, reason: str, tr: dict, ref: dict) -> Replay:
        if tr["t"].size < 2:
            return self._failed(reason or "ANDES stored no time steps", ref, {})
        g, p = self.grid, self.problem
        t, coi = tr["t"], tr["coi"]
        on = g.branch_in_service.astype(np.float64)
        flows = self._flows(tr["v"], on)  # outage: the line's u=0 in ANDES, and zero flow here
        tol = p.freq_tolerance_hz
        rep = self._failed(reason, ref, {})
        rep.ok = ok
        rep.t_s, rep.coi_freq_dev_hz, rep.bus_freq_dev_hz, rep.monitored_flow_mw = t, coi, tr["bus_f"], flows
        k = int(np.argmin(coi))
        rep.nadir_hz, rep.nadir_t_s = float(coi[k]), float(t[k])
        after = t >= self.t_block_s - 1e-9
        lag = np.searchsorted(t, t + 0.1)
        valid = lag < t.size
        if valid.any():
            idx = np.flatnonzero(valid & after)
            rate = np.abs(coi[lag[idx]] - coi[idx]) / np.maximum(t[lag[idx]] - t[idx], 1e-9)
            rep.rocof_hz_per_s = float(rate.max()) if rate.size else math.nan
        dt = np.diff(t, append=t[-1])
        limit = p.limit_mw
        above = flows > limit[None] + 1e-9
        rep.peak_flow_mw = flows[after].max(axis=0) if after.any() else flows.max(axis=0)
        rep.overload_s = (above * dt[:, None]).sum(axis=0)
        late = dt * (t >= self.t_decision_s - 1e-9)
        rep.overload_after_decision_s = (above * late[:, None]).sum(axis=0)
        rep.overload_mw_s = float((np.clip(flows - limit[None], 0.0, None) * late[:, None]).sum())
        window = self.dynamics.settle["window_s"]
        last = t >= t[-1] - window - 1e-9
        rep.settled_freq_dev_hz = float(coi[last].mean())
        rep.settled_flow_mw = flows[last].mean(axis=0)
        rep.settle_drift_hz = float(abs(coi[-1] - coi[last][0]))
        rep.settled = bool(ok and rep.settle_drift_hz <= self.dynamics.settle["max_drift_hz"])
        outside = np.flatnonzero(np.abs(coi) > tol)
        if abs(coi[-1]) <= tol:
            back = t[outside[-1] + 1] if outside.size else t[0]
            rep.recovered_after_s = float(max(back - self.t_decision_s, 0.0))
        rep.success = bool(
            rep.ok
            and rep.settled
            and abs(rep.settled_freq_dev_hz) <= tol
            and np.all(rep.settled_flow_mw <= limit + 1e-9)
        )
        return rep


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
