"""The ANDES side of a replay: importing ANDES and keeping its generated code, capturing its log, building the
ANDES system of one snapshot with the replay's events, and reading back the traces of a run.

The system is built from our own grid and the snapshot (network, loads, dispatch, HVDC infeed) plus the
dynamic-data overlay (machines, governors, exciters, stabilisers, and the settings that carry the power
flow's assumptions into the time domain). The events are ANDES ``Alter`` devices: at ``t_block_s`` the
blocked poles' infeed (an ``FLoad`` of negative, constant power) has its ``pv0`` set to what remains; every
governed unit's ``paux0`` moves in the re-dispatch's ramp steps, and every sheddable load's ``pv0`` at
``t_decision_s`` (the amounts are set per decision, ``TimeDomainSimulator.replay``).
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gridrl.deploy import Snapshot
from gridrl.grid import Grid
from gridrl.grid.matpower import BR_B, BR_R, BR_X, BS, BUS_I, BUS_TYPE, GS, SHIFT, TAP, VA, VG, VM
from gridrl.verify.dynamics import Dynamics
from gridrl.verify.result import EventTiming, Traces

#: every bus gets this nominal voltage in ANDES: our case's impedances are per unit already, so one
#: voltage base everywhere makes ANDES's base conversion the identity
_VN_KV = 345.0
ISOLATED = 4
REF = 3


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


def import_andes():
    """The ``andes`` module, or an ImportError saying how to install it."""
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
    andes = import_andes()
    path = andes_cache_dir(cache_dir) / "pycode"
    path.parent.mkdir(parents=True, exist_ok=True)
    with quiet_andes():
        andes.System(pycode_path=str(path), no_output=True, default_config=True)
    return path


class AndesLog(logging.Handler):
    """ANDES's warnings of a build or run, each as one line (``messages``): the reason of a failure."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(" ".join(record.getMessage().split()))


@contextmanager
def quiet_andes(records: AndesLog | None = None):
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


def match_machines(grid: Grid, dyn: Dynamics) -> dict[int, dict]:
    """gen row -> its machine's sheet row (by bus number)."""
    by_bus = {int(r["bus"]): r for r in dyn.sheets[dyn.machines]}
    numbers = grid.bus_numbers[grid.gen_bus]
    return {i: by_bus[int(numbers[i])] for i in range(grid.n_gen) if int(numbers[i]) in by_bus}


@dataclass
class AndesCase:
    """The ANDES system of one snapshot, set up (not yet solved): ``slack_gen`` the gen row on ANDES's slack
    (-1: none); the ``Alter`` events by idx whose amounts each decision sets: ``ramp_events`` -> (gen row,
    ramp step), ``shed_events`` -> load row."""

    system: object
    slack_gen: int
    ramp_events: dict[str, tuple[int, int]]
    shed_events: dict[str, int]


def _add_network(ss, grid: Grid, snap: Snapshot, dyn: Dynamics) -> None:
    """Buses (each with its ``BusFreq``), lines (the snapshot's outage switched off) and shunts."""
    case, base, bus_no = grid.case, grid.base_mva, grid.bus_numbers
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
                fn=grid.frequency_hz,
            ),
        )
    on = grid.branch_in_service.copy()
    if snap.branch_outage >= 0:
        on[snap.branch_outage] = False
    fb, tb = grid.branch_from_bus, grid.branch_to_bus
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
                fn=grid.frequency_hz,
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


def _add_loads(ss, grid: Grid, snap: Snapshot, dyn: Dynamics, pre_hvdc_p_mw: np.ndarray) -> None:
    """Every load as a ``PQ`` with its frequency-dependent ``FLoad``, and every HVDC infeed as a negative load
    of constant power (its infeed before the block, ``pre_hvdc_p_mw``)."""
    base, bus_no = grid.base_mva, grid.bus_numbers
    ap = dyn.loads["voltage_exponent"]
    case_p = grid.load_p_mw
    for j, lb in enumerate(grid.load_bus):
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
        bp = grid.load_damping * abs(case_p[j]) / abs(p) if p != 0 else 0.0
        ss.add(
            "FLoad",
            dict(idx=f"fload{j}", pq=f"load{j}", busf=f"bf{int(bus_no[lb])}", ap=ap, aq=ap, bp=bp, bq=0.0),
        )
    for h, link in enumerate(grid.hvdc):
        bus = int(bus_no[link.bus])
        ss.add("PQ", dict(idx=f"hvdc{h}", bus=bus, Vn=_VN_KV, p0=-float(pre_hvdc_p_mw[h]) / base, q0=0.0))
        ss.add("FLoad", dict(idx=f"fhvdc{h}", pq=f"hvdc{h}", busf=f"bf{bus}", ap=0.0, aq=0.0, bp=0.0, bq=0.0))


def _add_generators(ss, grid: Grid, snap: Snapshot, gen_machine: dict[int, dict]) -> int:
    """Every unit as a ``PV`` at its setpoint (the first in-service unit at the reference bus as the
    ``Slack``); returns the slack's gen row (-1: none)."""
    case, base, bus_no = grid.case, grid.base_mva, grid.bus_numbers
    ref_rows = np.flatnonzero(case.bus[:, BUS_TYPE] == REF)
    ref_bus = int(case.bus[ref_rows[0], BUS_I])
    gen_on = grid.gen_in_service
    slack_gen = -1
    for i in range(grid.n_gen):
        machine = gen_machine.get(i)
        bus = int(bus_no[grid.gen_bus[i]])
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
    return slack_gen


def _add_dynamic_models(ss, grid: Grid, dyn: Dynamics, gen_machine: dict[int, dict]) -> dict[int, str]:
    """The overlay's dynamic devices, linked to our units (machines by bus, governors' droop on Pmax and
    valve limit from the grid); returns gen row -> its governor's idx."""
    bus_no, gen_on = grid.bus_numbers, grid.gen_in_service
    machine_gen = {str(m["idx"]): i for i, m in gen_machine.items()}
    busfreq_bus = {str(r["idx"]): int(r["bus"]) for r in dyn.sheets.get("BusFreq", [])}
    for model in dyn.models:
        for row in dyn.sheets[model]:
            d = dict(row)
            if model == dyn.machines:
                i = machine_gen.get(str(d["idx"]))
                if i is None:
                    continue
                d.update(gen=f"gen{i}", bus=int(bus_no[grid.gen_bus[i]]), Vn=_VN_KV, u=int(gen_on[i]))
            if "busf" in d and str(d["busf"]) in busfreq_bus:
                d["busf"] = f"bf{busfreq_bus[str(d['busf'])]}"
            if model == dyn.governors:
                i = machine_gen.get(str(d.get("syn")))
                if i is None:
                    continue
                sn = float(gen_machine[i]["Sn"])
                p_max = float(grid.gen_p_max_mw[i]) or sn
                d.pop("Tn", None)  # the turbine rating is the machine's Sn
                d["R"] = float(grid.gen_droop_pu[i]) * sn / p_max
                d["VMAX"] = dyn.governor["valve_max_over_pmax"] * p_max / sn
            d.update(dyn.overrides.get(model, {}))
            ss.add(model, d)
    return {
        machine_gen[str(r["syn"])]: str(r["idx"]) for r in dyn.sheets[dyn.governors] if str(r["syn"]) in machine_gen
    }


def _add_events(
    ss, grid: Grid, snap: Snapshot, dyn: Dynamics, timing: EventTiming, gov_of_gen: dict[int, str], slack_gen: int
) -> tuple[dict[str, tuple[int, int]], dict[str, int]]:
    """The ``Alter`` events: the HVDC block, each governed unit's ramp steps, the slack governor's alignment
    at the block and each sheddable load's shed; returns the ramp and shed events by idx."""
    base, gen_on = grid.base_mva, grid.gen_in_service

    def alter(idx: str, model: str, dev: str, src: str, t: float, amount: float = 0.0) -> None:
        """An ANDES ``Alter`` event: set ``dev``'s ``src`` to ``amount`` (p.u.) at ``t`` seconds."""
        ss.add("Alter", dict(idx=idx, model=model, dev=dev, src=src, attr="v", t=t, method="=", amount=amount))

    for h in range(len(grid.hvdc)):
        alter(f"block{h}", "FLoad", f"fhvdc{h}", "pv0", timing.t_block_s, -float(snap.hvdc_p_mw[h]) / base)
    ramp_events, shed_events = {}, {}
    for i in range(grid.n_gen):
        if not gen_on[i] or i not in gov_of_gen:
            continue
        for k in range(timing.n_ramp_steps):
            name = f"rd{i}_{k}"
            ramp_events[name] = (i, k)
            alter(name, dyn.governors, gov_of_gen[i], "paux0", timing.ramp_step_t_s(k))
    if slack_gen >= 0 and slack_gen in gov_of_gen:
        alter("align", dyn.governors, gov_of_gen[slack_gen], "paux0", timing.t_block_s)
    for j in grid.controllable_loads:
        name = f"shed{j}"
        shed_events[name] = int(j)
        alter(name, "FLoad", f"fload{j}", "pv0", timing.t_decision_s)
    return ramp_events, shed_events


def build_case(
    andes,
    pycode: Path,
    grid: Grid,
    dyn: Dynamics,
    gen_machine: dict[int, dict],
    snap: Snapshot,
    pre_hvdc_p_mw: np.ndarray,
    simulation: dict,
    timing: EventTiming,
) -> AndesCase:
    """The ANDES system of ``snap`` (HVDC infeed ``pre_hvdc_p_mw`` before the block) with the replay's events,
    set up for ``simulation`` (``t_end_s``, ``step_s``); call inside ``quiet_andes``."""
    ss = andes.System(pycode_path=str(pycode), no_output=True, default_config=True)
    ss.TDS.config.tf = simulation["t_end_s"]
    ss.TDS.config.tstep = simulation["step_s"]
    ss.TDS.config.no_tqdm = 1
    ss.TDS.config.criteria = 1
    ss.PFlow.config.report = 0
    _add_network(ss, grid, snap, dyn)
    _add_loads(ss, grid, snap, dyn, pre_hvdc_p_mw)
    slack_gen = _add_generators(ss, grid, snap, gen_machine)
    gov_of_gen = _add_dynamic_models(ss, grid, dyn, gen_machine)
    ramp_events, shed_events = _add_events(ss, grid, snap, dyn, timing, gov_of_gen, slack_gen)
    ss.setup()
    return AndesCase(system=ss, slack_gen=slack_gen, ramp_events=ramp_events, shed_events=shed_events)


def read_traces(ss, grid: Grid) -> Traces:
    """The stored steps of a run: the centre-of-inertia frequency (machines' speeds weighted by M, in
    service), every bus's ``BusFreq`` and complex voltage, buses in case row order."""
    ts = ss.dae.ts
    t = np.asarray(ts.t, dtype=np.float64)
    x, y = np.asarray(ts.x), np.asarray(ts.y)
    if t.size == 0:
        return Traces(t_s=t)
    omega = x[:, ss.GENROU.omega.a]
    weight = np.asarray(ss.GENROU.M.v, dtype=np.float64) * np.asarray(ss.GENROU.u.v, dtype=np.float64)
    f0 = grid.frequency_hz
    coi = (omega * weight).sum(axis=1) / weight.sum()
    vm, va = y[:, ss.Bus.v.a], y[:, ss.Bus.a.a]
    order = [ss.Bus.idx2uid(int(b)) for b in grid.bus_numbers]
    v = (vm * np.exp(1j * va))[:, order]
    busfreq = y[:, ss.BusFreq.f.a][:, [ss.BusFreq.idx2uid(f"bf{int(b)}") for b in grid.bus_numbers]]
    return Traces(t_s=t, coi_freq_dev_hz=(coi - 1.0) * f0, bus_freq_dev_hz=(busfreq - 1.0) * f0, bus_voltage_pu=v)
