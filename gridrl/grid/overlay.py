"""``load_grid``: a MATPOWER case plus its YAML overlay, validated before any work starts."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from gridrl.grid.matpower import BUS_AREA, BUS_TYPE, ISOLATED_BUS_TYPE, PD, PMAX, QD, read_matpower
from gridrl.grid.model import Grid, HvdcInfeed, LimitRule, MonitoredElement, ScenarioConfig

PACKAGE_DATA = Path(__file__).parent / "data"
REPO_CONF = Path(__file__).resolve().parents[2] / "conf" / "grid"

_TOP_KEYS = {
    "name", "case", "frequency_hz", "areas", "droop_pu", "load_damping", "hvdc", "hvdc_displaces",
    "monitored", "limits", "plants", "controllable_loads", "scenario", "description", "source",
}


class GridConfigError(ValueError):
    """An overlay or case that is inconsistent; the message names the file and the item."""


def available_grids() -> list[str]:
    """Names of the bundled grids (overlays in ``conf/grid``)."""
    return sorted(p.stem for p in REPO_CONF.glob("*.yaml"))


def load_grid(name_or_path: str | Path, overlay: str | Path | Mapping[str, Any] | None = None) -> Grid:
    """Load a grid by bundled name (``"ieee39"``), overlay path, or MATPOWER ``.m`` path.

    Args:
        name_or_path: a bundled grid name, a path to an overlay ``.yaml`` (whose ``case`` key names
            the ``.m`` file, relative to the overlay or bundled), or a path to a ``.m`` file (its
            areas from the case's area column, default overlay settings).
        overlay: an overlay file or mapping that replaces the bundled/adjacent one.
    """
    text = str(name_or_path)
    if text.endswith(".m"):
        case_path = Path(text)
        overlay_path = None
        data: dict[str, Any] = {"name": case_path.stem, "case": str(case_path)}
        if overlay is None and case_path.with_suffix(".yaml").is_file():
            overlay = case_path.with_suffix(".yaml")
    elif text.endswith((".yaml", ".yml")):
        overlay, data, overlay_path = text, {}, None
    else:
        if (REPO_CONF / f"{text}.yaml").is_file():
            overlay = overlay if overlay is not None else REPO_CONF / f"{text}.yaml"
            data = {}
            overlay_path = None
        else:
            raise GridConfigError(f"unknown grid {text!r}; available: {', '.join(available_grids())} "
                                  "(or give a path to a MATPOWER .m file or an overlay .yaml)")
    if isinstance(overlay, Mapping):
        data.update(dict(overlay))
    elif overlay is not None:
        overlay_path = Path(overlay)
        if not overlay_path.is_file():
            raise GridConfigError(f"overlay file not found: {overlay_path}")
        loaded = yaml.safe_load(overlay_path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise GridConfigError(f"{overlay_path}: the overlay must be a mapping")
        data.update(loaded)
    return build_grid(data, overlay_path)


def _resolve_case(where: str, case: Any, overlay_path: Path | None) -> Path:
    if case is None:
        raise GridConfigError(f"{where}: key 'case' (the MATPOWER .m file) is missing")
    candidates = [Path(case)]
    if overlay_path is not None:
        candidates.append(overlay_path.parent / case)
    candidates.append(PACKAGE_DATA / case)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise GridConfigError(f"{where}: case file {case!r} not found (looked in {[str(c) for c in candidates]})")


def build_grid(data: Mapping[str, Any], overlay_path: Path | None = None) -> Grid:
    """Validate an overlay mapping and build the ``Grid``. See ``conf/grid/ieee39.yaml``."""
    where = str(overlay_path) if overlay_path else f"overlay of {data.get('name', '?')}"
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise GridConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    case_path = _resolve_case(where, data.get("case"), overlay_path)
    case = read_matpower(case_path)
    name = str(data.get("name") or case_path.stem)
    bus_numbers = case.bus[:, 0].astype(int)
    lookup = {int(b): k for k, b in enumerate(bus_numbers)}

    def bus_rows(item: str, numbers) -> np.ndarray:
        rows = []
        for b in _expand_bus_list(where, item, numbers):
            if b not in lookup:
                raise GridConfigError(f"{where}: {item}: unknown bus {b} (not in {case_path.name})")
            rows.append(lookup[b])
        return np.asarray(rows, dtype=np.int64)

    # areas
    areas_spec = data.get("areas", "case")
    if areas_spec in (None, "case"):
        bus_area = case.bus[:, BUS_AREA].astype(int)
    elif isinstance(areas_spec, Mapping):
        bus_area = np.full(len(bus_numbers), -1, dtype=int)
        for label, members in areas_spec.items():
            rows = bus_rows(f"areas.{label}", members)
            clash = rows[bus_area[rows] >= 0]
            if len(clash):
                raise GridConfigError(f"{where}: areas.{label}: bus {bus_numbers[clash[0]]} is in two areas")
            bus_area[rows] = int(label)
        missing = np.flatnonzero(bus_area < 0)
        if len(missing):
            raise GridConfigError(f"{where}: areas: buses {bus_numbers[missing[:10]].tolist()} belong to no area")
    else:
        raise GridConfigError(f"{where}: areas must be 'case' or a mapping area -> bus list")
    areas = np.unique(bus_area)

    # topology checks
    br = case.branch
    try:
        f_rows = np.array([lookup[int(b)] for b in br[:, 0]])
        t_rows = np.array([lookup[int(b)] for b in br[:, 1]])
    except KeyError as exc:
        raise GridConfigError(f"{case_path}: a branch ends at unknown bus {exc.args[0]}") from None
    in_service = br[:, 10] > 0
    active_bus = case.bus[:, BUS_TYPE] != ISOLATED_BUS_TYPE
    n_bus = len(bus_numbers)
    adjacency = coo_matrix((np.ones(in_service.sum()), (f_rows[in_service], t_rows[in_service])), shape=(n_bus, n_bus))
    _, labels = connected_components(adjacency, directed=False)
    main = np.bincount(labels[active_bus]).argmax()
    islanded = np.flatnonzero(active_bus & (labels != main))
    if len(islanded):
        raise GridConfigError(
            f"{case_path}: the network is islanded: {len(islanded)} bus(es) are not connected to the main "
            f"island, e.g. bus {bus_numbers[islanded[:10]].tolist()}"
        )
    tie_branches = np.flatnonzero(in_service & (bus_area[f_rows] != bus_area[t_rows]))

    branch_index: dict[tuple[int, int], list[int]] = {}
    for k in range(len(br)):
        branch_index.setdefault((int(br[k, 0]), int(br[k, 1])), []).append(k)

    def find_branch(item: str, spec) -> tuple[int, int]:
        if not isinstance(spec, (list, tuple)) or len(spec) not in (2, 3):
            raise GridConfigError(f"{where}: {item}: a branch is [from_bus, to_bus] or [from_bus, to_bus, circuit], got {spec!r}")
        f, t = int(spec[0]), int(spec[1])
        circuit = int(spec[2]) if len(spec) == 3 else 1
        for key, sign in (((f, t), 1), ((t, f), -1)):
            rows = branch_index.get(key)
            if rows:
                if circuit > len(rows):
                    raise GridConfigError(f"{where}: {item}: branch {f}-{t} has no circuit {circuit}")
                return rows[circuit - 1], sign
        raise GridConfigError(f"{where}: {item}: unknown branch {f}-{t} (no such branch in {case_path.name})")

    # monitored elements
    monitored_spec = data.get("monitored") or {}
    monitored: list[MonitoredElement] = []
    ties_spec = monitored_spec.get("ties", "all")
    if ties_spec == "all":
        tie_rows = list(tie_branches)
        tie_signs = [1] * len(tie_rows)
    elif ties_spec in (None, "none"):
        tie_rows, tie_signs = [], []
    else:
        found = [find_branch(f"monitored.ties[{i}]", s) for i, s in enumerate(ties_spec)]
        tie_rows, tie_signs = [r for r, _ in found], [1] * len(found)
    for row, sign in zip(tie_rows, tie_signs):
        monitored.append(MonitoredElement(
            name=f"tie_{bus_numbers[f_rows[row]]}_{bus_numbers[t_rows[row]]}", kind="tie",
            branches=np.array([row]), signs=np.array([sign])))
    for i, fg in enumerate(monitored_spec.get("flowgates") or []):
        item = f"monitored.flowgates[{i}]"
        if not isinstance(fg, Mapping) or "name" not in fg:
            raise GridConfigError(f"{where}: {item}: a flowgate needs a 'name'")
        item = f"flowgate {fg['name']!r}"
        if "into_area" in fg:
            area = int(fg["into_area"])
            if area not in areas:
                raise GridConfigError(f"{where}: {item}: unknown area {area}; areas are {areas.tolist()}")
            rows = [r for r in tie_branches if area in (bus_area[f_rows[r]], bus_area[t_rows[r]])]
            signs = [1 if bus_area[t_rows[r]] == area else -1 for r in rows]
        else:
            found = [find_branch(f"{item}.branches[{j}]", s) for j, s in enumerate(fg.get("branches") or [])]
            rows, signs = [r for r, _ in found], [s for _, s in found]
        if not rows:
            raise GridConfigError(f"{where}: {item} has no branches")
        out_of_service = [r for r in rows if not in_service[r]]
        if out_of_service:
            raise GridConfigError(f"{where}: {item}: branch row {out_of_service[0]} is out of service in the case")
        monitored.append(MonitoredElement(name=str(fg["name"]), kind="flowgate",
                                          branches=np.asarray(rows, dtype=np.int64),
                                          signs=np.asarray(signs, dtype=np.float64)))
    if not monitored:
        raise GridConfigError(f"{where}: nothing is monitored (no tie-lines and no flowgates)")

    limits_spec = dict(data.get("limits") or {"rule": "nominal_plus_margin", "margin_mw": 100.0})
    rule_kind = limits_spec.pop("rule", None)
    if rule_kind not in ("nominal_plus_margin", "rating"):
        raise GridConfigError(f"{where}: limits.rule must be 'nominal_plus_margin' or 'rating', got {rule_kind!r}")
    unknown = set(limits_spec) - {"margin_mw", "scale"}
    if unknown:
        raise GridConfigError(f"{where}: limits: unknown key(s) {sorted(unknown)}")
    limit_rule = LimitRule(kind=rule_kind, margin_mw=float(limits_spec.get("margin_mw", 0.0)),
                           scale=float(limits_spec.get("scale", 1.0)))
    if rule_kind == "rating":
        unrated = [m.name for m in monitored if np.any(case.branch[m.branches, 5] <= 0)]
        if unrated:
            raise GridConfigError(f"{where}: limits.rule=rating but {unrated[0]} has a branch without rateA")

    # generators, plants, droop
    gen_rows_bus = np.array([lookup.get(int(b), -1) for b in case.gen[:, 0]])
    if np.any(gen_rows_bus < 0):
        raise GridConfigError(f"{case_path}: generator row {int(np.argmin(gen_rows_bus)) + 1} sits on an unknown bus")
    gen_on = case.gen[:, 7] > 0
    plants_spec = data.get("plants", "per_bus")
    if plants_spec in (None, "per_bus"):
        plant_buses = sorted(set(gen_rows_bus[gen_on].tolist()))
        plants = tuple(np.flatnonzero(gen_on & (gen_rows_bus == b)) for b in plant_buses)
        plant_names = tuple(f"plant_bus{bus_numbers[b]}" for b in plant_buses)
    elif isinstance(plants_spec, Mapping):
        plants_list, names, taken = [], [], set()
        for pname, gens in plants_spec.items():
            rows = np.asarray([int(g) - 1 for g in gens], dtype=np.int64)  # 1-based gen rows in the overlay
            bad = [g for g in rows if g < 0 or g >= len(case.gen)]
            if bad:
                raise GridConfigError(f"{where}: plants.{pname}: unknown generator row {bad[0] + 1}")
            if taken & set(rows.tolist()):
                raise GridConfigError(f"{where}: plants.{pname}: a generator is in two plants")
            taken |= set(rows.tolist())
            plants_list.append(rows[gen_on[rows]])
            names.append(str(pname))
        plants, plant_names = tuple(plants_list), tuple(names)
    else:
        raise GridConfigError(f"{where}: plants must be 'per_bus' or a mapping name -> generator rows (1-based)")
    droop = data.get("droop_pu", 0.05)
    gen_droop = np.full(len(case.gen), float(droop)) if np.isscalar(droop) else np.asarray(droop, dtype=float)
    if gen_droop.shape != (len(case.gen),) or np.any(gen_droop <= 0):
        raise GridConfigError(f"{where}: droop_pu must be a positive number or one per generator")
    load_damping = float(data.get("load_damping", 1.0))
    if load_damping < 0:
        raise GridConfigError(f"{where}: load_damping must be >= 0, got {load_damping}")

    load_bus = np.flatnonzero((case.bus[:, PD] != 0) | (case.bus[:, QD] != 0))

    # HVDC infeeds
    hvdc: list[HvdcInfeed] = []
    for i, h in enumerate(data.get("hvdc") or []):
        item = f"hvdc[{i}]"
        for key in ("bus", "p_mw"):
            if key not in h:
                raise GridConfigError(f"{where}: {item}: missing key {key!r}")
        row = bus_rows(f"{item}.bus", [h["bus"]])[0]
        poles = int(h.get("poles", 2))
        if poles < 1 or float(h["p_mw"]) <= 0:
            raise GridConfigError(f"{where}: {item}: p_mw must be > 0 and poles >= 1")
        hvdc.append(HvdcInfeed(name=str(h.get("name", f"hvdc{i}")), bus=int(row), p_mw=float(h["p_mw"]), poles=poles))
    displaces = data.get("hvdc_displaces", "area")
    if displaces not in ("area", "system"):
        raise GridConfigError(f"{where}: hvdc_displaces must be 'area' or 'system', got {displaces!r}")
    total_demand = case.bus[:, PD].sum()
    reserve_mw = np.where(gen_on, case.gen[:, PMAX], 0.0).sum() - (total_demand - sum(h.p_mw for h in hvdc))
    for h in hvdc:
        if h.p_mw > reserve_mw:
            raise GridConfigError(
                f"{where}: HVDC infeed {h.name!r} ({h.p_mw:.0f} MW) is larger than the system's reserve "
                f"({reserve_mw:.0f} MW): its bipole block could never be covered")

    # controllable loads
    cl = data.get("controllable_loads") or {}
    cl_buses = cl.get("buses", "none")
    if cl_buses == "all":
        controllable = np.arange(len(load_bus))
    elif cl_buses in (None, "none"):
        controllable = np.zeros(0, dtype=np.int64)
    else:
        rows = bus_rows("controllable_loads.buses", cl_buses)
        pos = {int(b): k for k, b in enumerate(load_bus)}
        missing = [int(bus_numbers[r]) for r in rows if int(r) not in pos]
        if missing:
            raise GridConfigError(f"{where}: controllable_loads.buses: bus {missing[0]} has no load")
        controllable = np.asarray([pos[int(r)] for r in rows], dtype=np.int64)
    max_shed = float(cl.get("max_shed_fraction", 0.1))

    sc = dict(data.get("scenario") or {})
    low, high = sc.pop("load_scale", [0.9, 1.1])
    outage_candidates = tuple(find_branch(f"scenario.outage_candidates[{j}]", s)[0]
                              for j, s in enumerate(sc.pop("outage_candidates", []) or []))
    allowed = {"monopole_probability", "line_outage_probability"}
    if set(sc) - allowed:
        raise GridConfigError(f"{where}: scenario: unknown key(s) {sorted(set(sc) - allowed)}")
    if not 0 < low <= high:
        raise GridConfigError(f"{where}: scenario.load_scale must be [low, high] with 0 < low <= high")
    scenario = ScenarioConfig(load_scale_low=float(low), load_scale_high=float(high),
                              monopole_probability=float(sc.get("monopole_probability", 0.5)),
                              line_outage_probability=float(sc.get("line_outage_probability", 0.0)),
                              outage_candidates=outage_candidates)
    return Grid(
        name=name, case_path=case.path, overlay_path=overlay_path.resolve() if overlay_path else None, case=case,
        frequency_hz=float(data.get("frequency_hz", 60.0)), bus_area=bus_area, areas=areas, load_bus=load_bus,
        tie_branches=tie_branches, monitored=tuple(monitored), limit_rule=limit_rule, hvdc=tuple(hvdc),
        hvdc_displaces=displaces, plants=plants, plant_names=plant_names, controllable_loads=controllable,
        max_shed_fraction=max_shed, gen_droop_pu=gen_droop, load_damping=load_damping, scenario=scenario,
    )


_RANGE = re.compile(r"^\s*(\d+)\s*-\s*(\d+)\s*$")


def _expand_bus_list(where: str, item: str, spec) -> list[int]:
    """Bus numbers from a list of numbers and 'a-b' ranges (inclusive)."""
    if isinstance(spec, (int, str)):
        spec = [spec]
    out: list[int] = []
    for entry in spec:
        if isinstance(entry, str):
            m = _RANGE.match(entry)
            if m:
                out.extend(range(int(m.group(1)), int(m.group(2)) + 1))
                continue
            if not entry.strip().isdigit():
                raise GridConfigError(f"{where}: {item}: {entry!r} is neither a bus number nor a range 'a-b'")
            entry = int(entry)
        out.append(int(entry))
    return out
