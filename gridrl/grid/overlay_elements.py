"""The grid's elements built from the overlay's checked values (``OverlaySpec``) on the case: areas, monitored
tie-lines and flowgates, plants, droop, HVDC infeeds, controllable loads, outage candidates.

Each builder resolves the overlay's bus, branch and generator references against the case and refuses
(``GridConfigError``, naming the overlay key) what the case cannot hold."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gridrl.grid.matpower import (
    BR_STATUS,
    BUS_AREA,
    GEN_BUS,
    GEN_STATUS,
    PD,
    PG,
    PMAX,
    PMIN,
    QD,
    RATE_A,
    MatpowerCase,
)
from gridrl.grid.model import HvdcInfeed, LimitRule, MonitoredElement, ScenarioConfig, islanding_branch_mask
from gridrl.grid.overlay_case import BranchIndex, BusIndex
from gridrl.grid.overlay_spec import HvdcSpec, OverlaySpec, ScenarioSpec
from gridrl.grid.overlay_values import GridConfigError, as_list, as_number, is_list

HVDC_EXAMPLE = "hvdc: [{name: hvdc1, bus: <bus number>, p_mw: <MW>, poles: 2}]"


def bus_areas(spec, case: MatpowerCase, buses: BusIndex) -> np.ndarray:
    """(n_bus,) the area label of each bus row: the case's area column (``spec`` ``"case"`` / None) or the
    overlay's mapping area -> bus list, which must put every bus in exactly one area."""
    if spec in (None, "case"):
        return case.bus[:, BUS_AREA].astype(int)
    where, numbers = buses.where, buses.numbers
    bus_area = np.full(len(numbers), -1, dtype=int)
    for label, members in spec.items():
        area = as_number(where, f"areas.{label}", label, integer=True)
        rows = buses.rows(f"areas.{label}", members)
        clash = rows[bus_area[rows] >= 0]
        if len(clash):
            raise GridConfigError(f"{where}: areas.{label}: bus {numbers[clash[0]]} is in two areas")
        bus_area[rows] = area
    missing = np.flatnonzero(bus_area < 0)
    if len(missing):
        raise GridConfigError(f"{where}: areas: buses {numbers[missing[:10]].tolist()} belong to no area")
    return bus_area


def monitored_ties(spec, branches: BranchIndex, tie_branches: np.ndarray) -> list[MonitoredElement]:
    """The monitored tie-lines, one branch each in the case's direction: every tie branch (``"all"``), none
    (``"none"`` / None) or the listed branches."""
    if spec == "all":
        rows = list(tie_branches)
    elif spec in (None, "none"):
        rows = []
    else:
        rows = [row for row, _ in (branches.find(f"monitored.ties[{i}]", s) for i, s in enumerate(spec))]
    numbers = branches.buses.numbers
    return [
        MonitoredElement(
            name=f"tie_{numbers[branches.from_rows[row]]}_{numbers[branches.to_rows[row]]}",
            kind="tie",
            branches=np.array([row]),
            signs=np.array([1]),
        )
        for row in rows
    ]


def monitored_flowgate(
    fg: dict, branches: BranchIndex, bus_area: np.ndarray, areas: np.ndarray, tie_branches: np.ndarray
) -> MonitoredElement:
    """One flowgate: the tie branches of area ``into_area`` signed into it, or the listed ``branches`` signed
    as written; each in service."""
    where = branches.buses.where
    item = f"flowgate {fg['name']!r}"
    f_rows, t_rows = branches.from_rows, branches.to_rows
    if "into_area" in fg:
        area = as_number(where, f"{item}.into_area", fg["into_area"], integer=True)
        if area not in areas:
            raise GridConfigError(f"{where}: {item}: unknown area {area}; areas are {areas.tolist()}")
        rows = [r for r in tie_branches if area in (bus_area[f_rows[r]], bus_area[t_rows[r]])]
        signs = [1 if bus_area[t_rows[r]] == area else -1 for r in rows]
    else:
        found = [
            branches.find(f"{item}.branches[{j}]", s)
            for j, s in enumerate(as_list(where, f"{item}.branches", fg.get("branches")))
        ]
        rows, signs = [r for r, _ in found], [s for _, s in found]
    if not rows:
        raise GridConfigError(f"{where}: {item} has no branches")
    out_of_service = [r for r in rows if not branches.in_service[r]]
    if out_of_service:
        raise GridConfigError(f"{where}: {item}: {branches.label(out_of_service[0])} is out of service in the case")
    return MonitoredElement(
        name=str(fg["name"]),
        kind="flowgate",
        branches=np.asarray(rows, dtype=np.int64),
        signs=np.asarray(signs, dtype=np.float64),
    )


def monitored_elements(
    spec: OverlaySpec, branches: BranchIndex, bus_area: np.ndarray, areas: np.ndarray, tie_branches: np.ndarray
) -> tuple[MonitoredElement, ...]:
    """The monitored tie-lines, then the flowgates; refuses a grid with nothing monitored."""
    monitored = monitored_ties(spec.ties, branches, tie_branches)
    monitored += [monitored_flowgate(fg, branches, bus_area, areas, tie_branches) for fg in spec.flowgates]
    if not monitored:
        raise GridConfigError(f"{branches.buses.where}: nothing is monitored (no tie-lines and no flowgates)")
    return tuple(monitored)


def check_ratings(where: str, limit_rule: LimitRule, monitored: Sequence[MonitoredElement], case: MatpowerCase) -> None:
    """Under ``limits.rule=rating`` every monitored branch needs a rateA."""
    if limit_rule.kind == "rating":
        unrated = [m.name for m in monitored if np.any(case.branch[m.branches, RATE_A] <= 0)]
        if unrated:
            raise GridConfigError(f"{where}: limits.rule=rating but {unrated[0]} has a branch without rateA")


def generator_buses(case_path: Path, case: MatpowerCase, buses: BusIndex) -> tuple[np.ndarray, np.ndarray]:
    """((n_gen,) bus row of each generator, (n_gen,) in service); refuses a generator on an unknown bus and a
    case where no in-service generator has PMAX > 0."""
    gen_bus_rows = np.array([buses.row_of.get(int(b), -1) for b in case.gen[:, GEN_BUS]])
    if np.any(gen_bus_rows < 0):
        raise GridConfigError(f"{case_path}: generator row {int(np.argmin(gen_bus_rows)) + 1} sits on an unknown bus")
    gen_on = case.gen[:, GEN_STATUS] > 0
    if not np.any(gen_on & (case.gen[:, PMAX] > 0)):
        raise GridConfigError(
            f"{case_path}: mpc.gen: no in-service generator with PMAX > 0 (nothing could take up an imbalance)"
        )
    return gen_bus_rows, gen_on


def plants(
    where: str, spec, n_gen: int, gen_bus_rows: np.ndarray, gen_on: np.ndarray, bus_numbers: np.ndarray
) -> tuple[tuple[np.ndarray, ...], tuple[str, ...]]:
    """(in-service generator rows of each plant, plant names): one plant per generator bus (``"per_bus"`` /
    None) or the overlay's mapping name -> generator rows (1-based, each generator in one plant at most)."""
    if spec in (None, "per_bus"):
        plant_buses = sorted(set(gen_bus_rows[gen_on].tolist()))
        rows_of_plants = tuple(np.flatnonzero(gen_on & (gen_bus_rows == b)) for b in plant_buses)
        return rows_of_plants, tuple(f"plant_bus{bus_numbers[b]}" for b in plant_buses)
    plants_list, names, taken = [], [], set()
    for pname, gens in spec.items():
        item = f"plants.{pname}"
        gens = list(gens) if is_list(gens) else [gens]
        rows = np.asarray(
            [as_number(where, f"{item}[{j}]", g, integer=True) - 1 for j, g in enumerate(gens)], dtype=np.int64
        )  # 1-based gen rows in the overlay
        bad = [g for g in rows if g < 0 or g >= n_gen]
        if bad:
            raise GridConfigError(f"{where}: {item}: unknown generator row {bad[0] + 1}")
        if taken & set(rows.tolist()):
            raise GridConfigError(f"{where}: {item}: a generator is in two plants")
        taken |= set(rows.tolist())
        plants_list.append(rows[gen_on[rows]])
        names.append(str(pname))
    return tuple(plants_list), tuple(names)


def gen_droop_pu(where: str, droop_pu: float | list[float], n_gen: int, case_path: Path) -> np.ndarray:
    """(n_gen,) each generator's speed droop: the one value everywhere, or the list (one per generator)."""
    if not isinstance(droop_pu, list):
        return np.full(n_gen, droop_pu)
    if len(droop_pu) != n_gen:
        raise GridConfigError(
            f"{where}: droop_pu: expected a positive number or one per generator "
            f"({n_gen} in {case_path.name}), got a list of {len(droop_pu)}"
        )
    return np.asarray(droop_pu, dtype=float)


def with_outages(where: str, spec: OverlaySpec, case: MatpowerCase, branches: BranchIndex) -> MatpowerCase:
    """The case with the overlay's ``out_of_service`` branches and generator rows at status 0 (a permanent change
    of the grid, unlike a snapshot's outage; the file stays as it is): each must be in service in the case, listed
    once, and the branches' outage together must leave the network in one island."""
    if not spec.out_branches and not spec.out_gens:
        return case
    branch, gen = case.branch.copy(), case.gen.copy()
    rows: list[int] = []
    for j, item in enumerate(spec.out_branches):
        key = f"out_of_service.branches[{j}]"
        row, _ = branches.find(key, item)
        if row in rows:
            raise GridConfigError(f"{where}: {key}: {branches.label(row)} is listed twice")
        if not branches.in_service[row]:
            raise GridConfigError(f"{where}: {key}: {branches.label(row)} is out of service in the case already")
        rows.append(row)
    on = branches.in_service.copy()
    on[rows] = False
    cut = branches.off_main_island(on)
    if len(cut):
        raise GridConfigError(
            f"{where}: out_of_service.branches: their outage islands the network (bus "
            f"{branches.buses.numbers[cut[:10]].tolist()} cut off)"
        )
    branch[rows, BR_STATUS] = 0.0
    for j, number in enumerate(spec.out_gens):
        key = f"out_of_service.gens[{j}]"
        if number > len(gen):
            raise GridConfigError(f"{where}: {key}: generator row {number}, but {case.path.name} has {len(gen)}")
        if gen[number - 1, GEN_STATUS] <= 0:
            raise GridConfigError(f"{where}: {key}: generator row {number} is out of service in the case already")
        gen[number - 1, GEN_STATUS] = 0.0
        gen[number - 1, PG] = 0.0  # the nominal dispatch covers what it produced
    return dataclasses.replace(case, branch=branch, gen=gen)


def with_dispatch(where: str, gen_p_mw: list[float] | None, case: MatpowerCase, gen_on: np.ndarray) -> MatpowerCase:
    """The case with the overlay's nominal dispatch in its PG column (the file stays as it is); the case itself
    without one. Each in-service unit's value must lie within its [Pmin, Pmax], an out-of-service unit's be 0."""
    if gen_p_mw is None:
        return case
    n_gen = len(case.gen)
    if len(gen_p_mw) != n_gen:
        raise GridConfigError(
            f"{where}: gen_p_mw: expected one value per generator ({n_gen} in {case.path.name}), "
            f"got a list of {len(gen_p_mw)}"
        )
    p = np.asarray(gen_p_mw, dtype=float)
    outside = gen_on & ((p < case.gen[:, PMIN] - 1e-6) | (p > case.gen[:, PMAX] + 1e-6))
    if outside.any():
        row = int(np.flatnonzero(outside)[0])
        raise GridConfigError(
            f"{where}: gen_p_mw[{row}] = {p[row]:g} MW is outside generator row {row + 1}'s limits "
            f"[{case.gen[row, PMIN]:g}, {case.gen[row, PMAX]:g}] MW"
        )
    off = ~gen_on & (p != 0.0)
    if off.any():
        row = int(np.flatnonzero(off)[0])
        raise GridConfigError(f"{where}: gen_p_mw[{row}] = {p[row]:g} MW for generator row {row + 1}, out of service")
    gen = case.gen.copy()
    gen[:, PG] = p
    return dataclasses.replace(case, gen=gen)


def load_buses(case: MatpowerCase) -> np.ndarray:
    """(n_load,) the bus rows with nonzero demand (active or reactive): the grid's loads."""
    return np.flatnonzero((case.bus[:, PD] != 0) | (case.bus[:, QD] != 0))


def hvdc_infeeds(specs: Sequence[HvdcSpec], buses: BusIndex) -> list[HvdcInfeed]:
    """The HVDC infeeds on their bus rows."""
    return [
        HvdcInfeed(name=h.name, bus=int(buses.rows(f"{h.item}.bus", [h.bus_number])[0]), p_mw=h.p_mw, poles=h.poles)
        for h in specs
    ]


def missing_hvdc_message(where: str, overlay_path: Path | None, case_path: Path, case_file_given: bool) -> str:
    """The message refusing a grid without HVDC infeed, naming where to write one: the overlay file, else the
    ``.yaml`` beside a case file given to ``load_grid``, else the overlay mapping."""
    fix = (
        "no HVDC infeed: the disturbance is an HVDC block, so the overlay must list at least one under "
        f"'hvdc:' (e.g. {HVDC_EXAMPLE})"
    )
    if overlay_path is not None:
        message = f"{overlay_path}: hvdc: {fix}"
    elif case_file_given:
        message = (
            f"{case_path}: {fix}; write it in {case_path.with_suffix('.yaml').name} next to the case "
            "or pass overlay=..."
        )
    else:
        message = f"{where}: hvdc: {fix}"
    return message + " (require_hvdc=False builds a grid without one, for power-flow work only)"


def check_reserve(where: str, case: MatpowerCase, gen_on: np.ndarray, hvdc: Sequence[HvdcInfeed]) -> None:
    """Refuse an HVDC infeed larger than the system's reserve (in-service PMAX less the demand the AC
    generators carry): its bipole block could never be covered."""
    total_demand = case.bus[:, PD].sum()
    reserve_mw = np.where(gen_on, case.gen[:, PMAX], 0.0).sum() - (total_demand - sum(h.p_mw for h in hvdc))
    for h in hvdc:
        if h.p_mw > reserve_mw:
            raise GridConfigError(
                f"{where}: HVDC infeed {h.name!r} ({h.p_mw:.0f} MW) is larger than the system's reserve "
                f"({reserve_mw:.0f} MW): its bipole block could never be covered"
            )


def controllable_loads(spec, buses: BusIndex, load_bus: np.ndarray) -> np.ndarray:
    """(m,) the indices into ``load_bus`` of the loads that may be shed: all (``"all"``), none (``"none"`` /
    None) or those at the listed buses (each must hold a load)."""
    if spec == "all":
        return np.arange(len(load_bus))
    if spec in (None, "none"):
        return np.zeros(0, dtype=np.int64)
    rows = buses.rows("controllable_loads.buses", spec)
    pos = {int(b): k for k, b in enumerate(load_bus)}
    missing = [int(buses.numbers[r]) for r in rows if int(r) not in pos]
    if missing:
        raise GridConfigError(f"{buses.where}: controllable_loads.buses: bus {missing[0]} has no load")
    return np.asarray([pos[int(r)] for r in rows], dtype=np.int64)


def scenario_config(spec: ScenarioSpec, branches: BranchIndex, monitored: Sequence[MonitoredElement]) -> ScenarioConfig:
    """The sampling defaults with the outage candidates' branch rows: each candidate in service, listed once,
    not monitored, and its outage must not island the network; a positive line-outage probability needs a
    branch that can be taken out."""
    where = branches.buses.where
    probability = spec.line_outage_probability
    rows: list[int] = []
    if spec.outage_candidates or probability > 0:
        islanding = islanding_branch_mask(
            branches.n_bus, branches.from_rows, branches.to_rows, branches.in_service, branches.active_bus
        )
        monitored_rows = {int(b): m for m in reversed(monitored) for b in m.branches}
        for j, candidate in enumerate(spec.outage_candidates):
            item = f"scenario.outage_candidates[{j}]"
            row, _ = branches.find(item, candidate)
            label = branches.label(row)
            if row in rows:
                raise GridConfigError(f"{where}: {item}: {label} is listed twice")
            if not branches.in_service[row]:
                raise GridConfigError(f"{where}: {item}: {label} is out of service in the case")
            if row in monitored_rows:
                m = monitored_rows[row]
                raise GridConfigError(
                    f"{where}: {item}: {label} is monitored ({m.kind} {m.name!r}); a monitored "
                    "element's own outage is not a candidate"
                )
            if islanding[row]:
                raise GridConfigError(
                    f"{where}: {item}: {label}: its outage islands the network ({branches.cut_off(row)})"
                )
            rows.append(int(row))
        if probability > 0 and not rows:
            free = branches.in_service & ~islanding
            free[list(monitored_rows)] = False
            if not free.any():
                raise GridConfigError(
                    f"{where}: scenario.line_outage_probability is {probability:g} but no branch can be "
                    "taken out (every in-service branch is monitored or its outage islands the network)"
                )
    return ScenarioConfig(
        load_scale_low=spec.load_scale_low,
        load_scale_high=spec.load_scale_high,
        monopole_probability=spec.monopole_probability,
        line_outage_probability=probability,
        outage_candidates=tuple(rows),
        hvdc_scale=spec.hvdc_scale,
    )
