"""``load_grid``: a MATPOWER case plus its YAML overlay, validated before any work starts."""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from gridrl.errors import InputError
from gridrl.grid.matpower import BUS_AREA, BUS_TYPE, ISOLATED_BUS_TYPE, PD, PMAX, QD, _one_line, read_matpower
from gridrl.grid.model import (
    Grid,
    HvdcInfeed,
    LimitRule,
    MonitoredElement,
    ScenarioConfig,
    islanding_branch_mask,
)

PACKAGE_DATA = Path(__file__).parent / "data"
BUNDLED_OVERLAYS = Path(__file__).resolve().parents[1] / "conf" / "grid"  # package data; Hydra group "grid"

_TOP_KEYS = {
    "name",
    "case",
    "frequency_hz",
    "areas",
    "droop_pu",
    "load_damping",
    "hvdc",
    "hvdc_displaces",
    "monitored",
    "limits",
    "plants",
    "controllable_loads",
    "scenario",
    "description",
    "source",
}


class GridConfigError(InputError):
    """An overlay or case that is inconsistent; the one-line message starts with the file (or
    ``overlay of <name>`` for a mapping) and names the key or item at fault."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


_HVDC_KEYS = {"name", "bus", "p_mw", "poles"}
_LIMIT_KEYS = {"rule", "margin_mw", "scale"}
_CONTROLLABLE_KEYS = {"buses", "max_shed_fraction"}
_SCENARIO_KEYS = {"load_scale", "monopole_probability", "line_outage_probability", "outage_candidates"}
_MONITORED_KEYS = {"ties", "flowgates"}
_FLOWGATE_KEYS = {"name", "into_area", "branches"}
_HVDC_EXAMPLE = "hvdc: [{name: hvdc1, bus: <bus number>, p_mw: <MW>, poles: 2}]"


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _number(
    where: str,
    key: str,
    value: Any,
    *,
    integer: bool = False,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> Any:
    """``value`` as a finite float (an int when ``integer``) within the bounds, else a GridConfigError
    naming ``where`` and ``key``. Numbers and numeric strings ("1e3") pass; booleans, None, lists do not."""
    num: float | None = None
    if isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)):
        num = float(value)
    elif isinstance(value, str):
        try:
            num = float(value.strip())
        except ValueError:
            num = None
    ok = num is not None and math.isfinite(num) and (not integer or num == round(num))
    if ok and low is not None:
        ok = num > low if low_open else num >= low
    if ok and high is not None:
        ok = num < high if high_open else num <= high
    if not ok:
        kind = "an integer" if integer else "a number"
        if low is not None and high is not None:
            bounds = f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low is not None:
            bounds = f" {'>' if low_open else '>='} {low:g}"
        elif high is not None:
            bounds = f" {'<' if high_open else '<='} {high:g}"
        else:
            bounds = ""
        raise GridConfigError(f"{where}: {key}: expected {kind}{bounds}, got {_short(value)}")
    return int(round(num)) if integer else num


def _mapping(where: str, key: str, value: Any, allowed: set[str] | None = None) -> dict:
    """A mapping (None: empty) with only ``allowed`` keys."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise GridConfigError(f"{where}: {key}: expected a mapping, got {_short(value)}")
    if allowed is not None:
        unknown = set(value) - allowed
        if unknown:
            raise GridConfigError(
                f"{where}: {key}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(allowed)}"
            )
    return dict(value)


def _is_list(value: Any) -> bool:
    """A list, tuple, array or other sequence (an OmegaConf ListConfig), not a string."""
    return isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes))


def _list(where: str, key: str, value: Any) -> list:
    """A list (None: empty)."""
    if value is None:
        return []
    if _is_list(value):
        return list(value)
    raise GridConfigError(f"{where}: {key}: expected a list, got {_short(value)}")


def available_grids() -> list[str]:
    """Names of the bundled grids (overlays in ``gridrl/conf/grid``)."""
    return sorted(p.stem for p in BUNDLED_OVERLAYS.glob("*.yaml"))


def load_grid(
    name_or_path: str | Path, overlay: str | Path | Mapping[str, Any] | None = None, *, require_hvdc: bool = True
) -> Grid:
    """Load a grid by bundled name (``"ieee39"``), overlay path, or MATPOWER ``.m`` path.

    Args:
        name_or_path: a bundled grid name, a path to an overlay ``.yaml`` (whose ``case`` key names
            the ``.m`` file: relative to the overlay's folder, else among the bundled cases), or a
            path to a ``.m`` file (its overlay: ``overlay``, else the ``.yaml`` of the same name next
            to it, else the defaults with areas from the case's area column).
        overlay: an overlay file or mapping that replaces the bundled/adjacent one (not with an
            overlay path as ``name_or_path``).
        require_hvdc: refuse a grid without HVDC infeed (the disturbance is an HVDC block); False
            only for work that needs no disturbance, such as power-flow checks.

    Raises:
        GridConfigError, CaseFormatError: one-line messages naming the file and the key or row.
    """
    text = str(name_or_path)
    case_file: Path | None = None
    data: dict[str, Any] = {}
    if text.endswith(".m"):
        case_file = Path(text).expanduser().absolute()
        data = {"name": case_file.stem, "case": str(case_file)}
        if overlay is None and case_file.with_suffix(".yaml").is_file():
            overlay = case_file.with_suffix(".yaml")
    elif text.endswith((".yaml", ".yml")):
        if overlay is not None:
            raise GridConfigError(f"{text}: overlay=... given as well as the overlay file; pass only one")
        overlay = text
    elif (BUNDLED_OVERLAYS / f"{text}.yaml").is_file():
        if overlay is None:
            overlay = BUNDLED_OVERLAYS / f"{text}.yaml"
    else:
        raise GridConfigError(
            f"unknown grid {text!r}; available: {', '.join(available_grids())} "
            "(or give a path to a MATPOWER .m file or an overlay .yaml)"
        )
    overlay_path: Path | None = None
    if isinstance(overlay, Mapping):
        given = dict(overlay)
    elif overlay is not None:
        overlay_path = Path(overlay).expanduser()
        if not overlay_path.is_file():
            raise GridConfigError(f"{overlay_path}: overlay file not found")
        try:
            given = yaml.safe_load(overlay_path.read_text())
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f":{mark.line + 1}" if mark is not None else ""
            raise GridConfigError(
                f"{overlay_path}{at}: not valid YAML: {getattr(exc, 'problem', None) or exc}"
            ) from None
        given = {} if given is None else given
        if not isinstance(given, dict):
            raise GridConfigError(f"{overlay_path}: the overlay must be a mapping of keys, got {_short(given)}")
    else:
        given = {}
    if case_file is not None and given.get("case") is not None:
        where = str(overlay_path) if overlay_path else f"overlay of {given.get('name', case_file.stem)}"
        named = _resolve_case(where, given["case"], overlay_path)
        if named.resolve() != case_file.resolve():
            raise GridConfigError(
                f"{where}: case: {given['case']!r} is {named}, but load_grid was given {case_file}; "
                "drop 'case' from the overlay or load the overlay itself"
            )
        given = {k: v for k, v in given.items() if k != "case"}
    data.update(given)
    return _build_grid(data, overlay_path, require_hvdc=require_hvdc, case_file_given=case_file is not None)


def _resolve_case(where: str, case: Any, overlay_path: Path | None) -> Path:
    """The case file: an absolute path as is; a relative one in the overlay's folder when there is an
    overlay file, else in the working directory; then among the bundled cases."""
    if case is None:
        raise GridConfigError(f"{where}: case: key 'case' (the MATPOWER .m file) is missing")
    if not isinstance(case, (str, Path)) or not str(case).strip():
        raise GridConfigError(f"{where}: case: expected the path of a MATPOWER .m file, got {_short(case)}")
    path = Path(case).expanduser()
    if path.is_absolute():
        candidates = [path]
    elif overlay_path is not None:
        candidates = [overlay_path.parent.absolute() / path, PACKAGE_DATA / path]
    else:
        candidates = [Path.cwd() / path, PACKAGE_DATA / path]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise GridConfigError(f"{where}: case: file {str(case)!r} not found (looked in {[str(c) for c in candidates]})")


def build_grid(data: Mapping[str, Any], overlay_path: Path | None = None, *, require_hvdc: bool = True) -> Grid:
    """Validate an overlay mapping and build the ``Grid``. See ``gridrl/conf/grid/ieee39.yaml``.

    ``overlay_path`` is the file ``data`` came from (named in messages; a relative ``case`` is looked
    up in its folder). Every value is checked before the case is read, the case before anything is
    built; errors are one-line ``GridConfigError`` / ``CaseFormatError`` naming the file and key.
    ``require_hvdc=False`` accepts a grid without HVDC infeed (power-flow work only).
    """
    return _build_grid(data, overlay_path, require_hvdc=require_hvdc, case_file_given=False)


def _build_grid(
    data: Mapping[str, Any], overlay_path: Path | str | None, *, require_hvdc: bool, case_file_given: bool
) -> Grid:
    overlay_path = Path(overlay_path) if overlay_path is not None else None
    if not isinstance(data, Mapping):
        raise GridConfigError(f"{overlay_path or 'overlay'}: the overlay must be a mapping of keys, got {_short(data)}")
    where = str(overlay_path) if overlay_path else f"overlay of {data.get('name', '?')}"
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise GridConfigError(f"{where}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(_TOP_KEYS)}")

    # ------------------------------------------------------------------ 1. the overlay's own values
    frequency_hz = _number(where, "frequency_hz", data.get("frequency_hz", 60.0), low=0, low_open=True)
    droop_spec = data.get("droop_pu", 0.05)
    if _is_list(droop_spec):
        droop_values = [_number(where, f"droop_pu[{i}]", v, low=0, low_open=True) for i, v in enumerate(droop_spec)]
    else:
        droop_values = _number(where, "droop_pu", droop_spec, low=0, low_open=True)
    load_damping = _number(where, "load_damping", data.get("load_damping", 1.0), low=0)

    hvdc_specs = []
    for i, h in enumerate(_list(where, "hvdc", data.get("hvdc"))):
        item = f"hvdc[{i}]"
        h = _mapping(where, item, h, _HVDC_KEYS)
        for key in ("bus", "p_mw"):
            if key not in h:
                raise GridConfigError(f"{where}: {item}: missing key {key!r}")
        hvdc_specs.append(
            dict(
                item=item,
                name=str(h.get("name", f"hvdc{i}")),
                bus=_number(where, f"{item}.bus", h["bus"], integer=True),
                p_mw=_number(where, f"{item}.p_mw", h["p_mw"], low=0, low_open=True),
                poles=_number(where, f"{item}.poles", h.get("poles", 2), integer=True, low=1),
            )
        )
    seen: dict[str, str] = {}
    for h in hvdc_specs:
        if h["name"] in seen:
            raise GridConfigError(f"{where}: {h['item']}.name: {h['name']!r} is also the name of {seen[h['name']]}")
        seen[h["name"]] = h["item"]
    displaces = data.get("hvdc_displaces", "area")
    if displaces not in ("area", "system"):
        raise GridConfigError(f"{where}: hvdc_displaces must be 'area' or 'system', got {_short(displaces)}")

    limits_spec = _mapping(where, "limits", data.get("limits") or {"rule": "nominal_plus_margin", "margin_mw": 100.0})
    rule_kind = limits_spec.pop("rule", None)
    if rule_kind not in ("nominal_plus_margin", "rating"):
        raise GridConfigError(
            f"{where}: limits.rule must be 'nominal_plus_margin' or 'rating', got {_short(rule_kind)}"
        )
    unknown = set(limits_spec) - (_LIMIT_KEYS - {"rule"})
    if unknown:
        raise GridConfigError(
            f"{where}: limits: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(_LIMIT_KEYS)}"
        )
    limit_rule = LimitRule(
        kind=rule_kind,
        margin_mw=_number(where, "limits.margin_mw", limits_spec.get("margin_mw", 0.0), low=0),
        scale=_number(where, "limits.scale", limits_spec.get("scale", 1.0), low=0, low_open=True),
    )

    cl = _mapping(where, "controllable_loads", data.get("controllable_loads"), _CONTROLLABLE_KEYS)
    max_shed = _number(where, "controllable_loads.max_shed_fraction", cl.get("max_shed_fraction", 0.1), low=0, high=1)

    sc = _mapping(where, "scenario", data.get("scenario"), _SCENARIO_KEYS)
    load_scale = sc.get("load_scale", [0.9, 1.1])
    if not _is_list(load_scale) or len(load_scale) != 2:
        raise GridConfigError(
            f"{where}: scenario.load_scale: expected [low, high], two numbers with 0 < low <= high, "
            f"got {_short(load_scale)}"
        )
    low, high = (_number(where, f"scenario.load_scale[{k}]", v, low=0, low_open=True) for k, v in enumerate(load_scale))
    if low > high:
        raise GridConfigError(
            f"{where}: scenario.load_scale: expected [low, high] with low <= high, got {_short(load_scale)}"
        )
    monopole_probability = _number(
        where, "scenario.monopole_probability", sc.get("monopole_probability", 0.5), low=0, high=1
    )
    line_outage_probability = _number(
        where, "scenario.line_outage_probability", sc.get("line_outage_probability", 0.0), low=0, high=1
    )
    outage_specs = _list(where, "scenario.outage_candidates", sc.get("outage_candidates"))

    monitored_spec = _mapping(where, "monitored", data.get("monitored"), _MONITORED_KEYS)
    ties_spec = monitored_spec.get("ties", "all")
    if isinstance(ties_spec, str) and ties_spec not in ("all", "none"):
        raise GridConfigError(f"{where}: monitored.ties must be 'all', 'none' or a list of branches, got {ties_spec!r}")
    if ties_spec is not None and not isinstance(ties_spec, str):
        ties_spec = _list(where, "monitored.ties", ties_spec)
    flowgate_specs = []
    for i, fg in enumerate(_list(where, "monitored.flowgates", monitored_spec.get("flowgates"))):
        fg = _mapping(where, f"monitored.flowgates[{i}]", fg, _FLOWGATE_KEYS)
        if "name" not in fg:
            raise GridConfigError(f"{where}: monitored.flowgates[{i}]: a flowgate needs a 'name'")
        if "into_area" in fg and fg.get("branches"):
            raise GridConfigError(f"{where}: flowgate {fg['name']!r}: give 'into_area' or 'branches', not both")
        flowgate_specs.append(fg)

    areas_spec = data.get("areas", "case")
    if not (areas_spec in (None, "case") or isinstance(areas_spec, Mapping)):
        raise GridConfigError(f"{where}: areas must be 'case' or a mapping area -> bus list, got {_short(areas_spec)}")
    plants_spec = data.get("plants", "per_bus")
    if not (plants_spec in (None, "per_bus") or isinstance(plants_spec, Mapping)):
        raise GridConfigError(
            f"{where}: plants must be 'per_bus' or a mapping name -> generator rows (1-based), "
            f"got {_short(plants_spec)}"
        )

    # ------------------------------------------------------------------ 2. the case
    case_path = _resolve_case(where, data.get("case"), overlay_path)
    case = read_matpower(case_path)  # checks the numbers, bus numbers and types, the single reference bus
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
    if areas_spec in (None, "case"):
        bus_area = case.bus[:, BUS_AREA].astype(int)
    else:
        bus_area = np.full(len(bus_numbers), -1, dtype=int)
        for label, members in areas_spec.items():
            area = _number(where, f"areas.{label}", label, integer=True)
            rows = bus_rows(f"areas.{label}", members)
            clash = rows[bus_area[rows] >= 0]
            if len(clash):
                raise GridConfigError(f"{where}: areas.{label}: bus {bus_numbers[clash[0]]} is in two areas")
            bus_area[rows] = area
        missing = np.flatnonzero(bus_area < 0)
        if len(missing):
            raise GridConfigError(f"{where}: areas: buses {bus_numbers[missing[:10]].tolist()} belong to no area")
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
        if not _is_list(spec) or len(spec) not in (2, 3):
            raise GridConfigError(
                f"{where}: {item}: a branch is [from_bus, to_bus] or [from_bus, to_bus, circuit], got {_short(spec)}"
            )
        f = _number(where, f"{item}[0]", spec[0], integer=True)
        t = _number(where, f"{item}[1]", spec[1], integer=True)
        circuit = _number(where, f"{item}[2]", spec[2], integer=True, low=1) if len(spec) == 3 else 1
        for key, sign in (((f, t), 1), ((t, f), -1)):
            rows = branch_index.get(key)
            if rows:
                if circuit > len(rows):
                    raise GridConfigError(f"{where}: {item}: branch {f}-{t} has no circuit {circuit}")
                return rows[circuit - 1], sign
        raise GridConfigError(f"{where}: {item}: unknown branch {f}-{t} (no such branch in {case_path.name})")

    def branch_label(row: int) -> str:
        return f"branch {bus_numbers[f_rows[row]]}-{bus_numbers[t_rows[row]]} (row {row + 1} of mpc.branch)"

    # monitored elements
    monitored: list[MonitoredElement] = []
    if ties_spec == "all":
        tie_rows = list(tie_branches)
        tie_signs = [1] * len(tie_rows)
    elif ties_spec in (None, "none"):
        tie_rows, tie_signs = [], []
    else:
        found = [find_branch(f"monitored.ties[{i}]", s) for i, s in enumerate(ties_spec)]
        tie_rows, tie_signs = [r for r, _ in found], [1] * len(found)
    for row, sign in zip(tie_rows, tie_signs):
        monitored.append(
            MonitoredElement(
                name=f"tie_{bus_numbers[f_rows[row]]}_{bus_numbers[t_rows[row]]}",
                kind="tie",
                branches=np.array([row]),
                signs=np.array([sign]),
            )
        )
    for fg in flowgate_specs:
        item = f"flowgate {fg['name']!r}"
        if "into_area" in fg:
            area = _number(where, f"{item}.into_area", fg["into_area"], integer=True)
            if area not in areas:
                raise GridConfigError(f"{where}: {item}: unknown area {area}; areas are {areas.tolist()}")
            rows = [r for r in tie_branches if area in (bus_area[f_rows[r]], bus_area[t_rows[r]])]
            signs = [1 if bus_area[t_rows[r]] == area else -1 for r in rows]
        else:
            found = [
                find_branch(f"{item}.branches[{j}]", s)
                for j, s in enumerate(_list(where, f"{item}.branches", fg.get("branches")))
            ]
            rows, signs = [r for r, _ in found], [s for _, s in found]
        if not rows:
            raise GridConfigError(f"{where}: {item} has no branches")
        out_of_service = [r for r in rows if not in_service[r]]
        if out_of_service:
            raise GridConfigError(f"{where}: {item}: {branch_label(out_of_service[0])} is out of service in the case")
        monitored.append(
            MonitoredElement(
                name=str(fg["name"]),
                kind="flowgate",
                branches=np.asarray(rows, dtype=np.int64),
                signs=np.asarray(signs, dtype=np.float64),
            )
        )
    if not monitored:
        raise GridConfigError(f"{where}: nothing is monitored (no tie-lines and no flowgates)")

    if rule_kind == "rating":
        unrated = [m.name for m in monitored if np.any(case.branch[m.branches, 5] <= 0)]
        if unrated:
            raise GridConfigError(f"{where}: limits.rule=rating but {unrated[0]} has a branch without rateA")

    # generators, plants, droop
    gen_rows_bus = np.array([lookup.get(int(b), -1) for b in case.gen[:, 0]])
    if np.any(gen_rows_bus < 0):
        raise GridConfigError(f"{case_path}: generator row {int(np.argmin(gen_rows_bus)) + 1} sits on an unknown bus")
    gen_on = case.gen[:, 7] > 0
    if not np.any(gen_on & (case.gen[:, PMAX] > 0)):
        raise GridConfigError(
            f"{case_path}: mpc.gen: no in-service generator with PMAX > 0 (nothing could take up an imbalance)"
        )
    if plants_spec in (None, "per_bus"):
        plant_buses = sorted(set(gen_rows_bus[gen_on].tolist()))
        plants = tuple(np.flatnonzero(gen_on & (gen_rows_bus == b)) for b in plant_buses)
        plant_names = tuple(f"plant_bus{bus_numbers[b]}" for b in plant_buses)
    else:
        plants_list, names, taken = [], [], set()
        for pname, gens in plants_spec.items():
            item = f"plants.{pname}"
            gens = list(gens) if _is_list(gens) else [gens]
            rows = np.asarray(
                [_number(where, f"{item}[{j}]", g, integer=True) - 1 for j, g in enumerate(gens)], dtype=np.int64
            )  # 1-based gen rows in the overlay
            bad = [g for g in rows if g < 0 or g >= len(case.gen)]
            if bad:
                raise GridConfigError(f"{where}: {item}: unknown generator row {bad[0] + 1}")
            if taken & set(rows.tolist()):
                raise GridConfigError(f"{where}: {item}: a generator is in two plants")
            taken |= set(rows.tolist())
            plants_list.append(rows[gen_on[rows]])
            names.append(str(pname))
        plants, plant_names = tuple(plants_list), tuple(names)
    if isinstance(droop_values, list):
        if len(droop_values) != len(case.gen):
            raise GridConfigError(
                f"{where}: droop_pu: expected a positive number or one per generator "
                f"({len(case.gen)} in {case_path.name}), got a list of {len(droop_values)}"
            )
        gen_droop = np.asarray(droop_values, dtype=float)
    else:
        gen_droop = np.full(len(case.gen), droop_values)

    load_bus = np.flatnonzero((case.bus[:, PD] != 0) | (case.bus[:, QD] != 0))

    # HVDC infeeds
    hvdc = [
        HvdcInfeed(
            name=h["name"], bus=int(bus_rows(f"{h['item']}.bus", [h["bus"]])[0]), p_mw=h["p_mw"], poles=h["poles"]
        )
        for h in hvdc_specs
    ]
    if not hvdc and require_hvdc:
        fix = (
            "no HVDC infeed: the disturbance is an HVDC block, so the overlay must list at least one under "
            f"'hvdc:' (e.g. {_HVDC_EXAMPLE})"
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
        raise GridConfigError(message + " (require_hvdc=False builds a grid without one, for power-flow work only)")
    total_demand = case.bus[:, PD].sum()
    reserve_mw = np.where(gen_on, case.gen[:, PMAX], 0.0).sum() - (total_demand - sum(h.p_mw for h in hvdc))
    for h in hvdc:
        if h.p_mw > reserve_mw:
            raise GridConfigError(
                f"{where}: HVDC infeed {h.name!r} ({h.p_mw:.0f} MW) is larger than the system's reserve "
                f"({reserve_mw:.0f} MW): its bipole block could never be covered"
            )

    # controllable loads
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

    # line outages: each candidate in service, not monitored, and its outage must not island the network
    outage_candidates: list[int] = []
    if outage_specs or line_outage_probability > 0:
        islanding = islanding_branch_mask(n_bus, f_rows, t_rows, in_service, active_bus)
        monitored_rows = {int(b): m for m in reversed(monitored) for b in m.branches}
        for j, spec in enumerate(outage_specs):
            item = f"scenario.outage_candidates[{j}]"
            row, _ = find_branch(item, spec)
            label = branch_label(row)
            if row in outage_candidates:
                raise GridConfigError(f"{where}: {item}: {label} is listed twice")
            if not in_service[row]:
                raise GridConfigError(f"{where}: {item}: {label} is out of service in the case")
            if row in monitored_rows:
                m = monitored_rows[row]
                raise GridConfigError(
                    f"{where}: {item}: {label} is monitored ({m.kind} {m.name!r}); a monitored "
                    "element's own outage is not a candidate"
                )
            if islanding[row]:
                raise GridConfigError(
                    f"{where}: {item}: {label}: its outage islands the network "
                    f"({_cut_off(n_bus, f_rows, t_rows, in_service, active_bus, row, bus_numbers)})"
                )
            outage_candidates.append(int(row))
        if line_outage_probability > 0 and not outage_candidates:
            free = in_service & ~islanding
            free[list(monitored_rows)] = False
            if not free.any():
                raise GridConfigError(
                    f"{where}: scenario.line_outage_probability is {line_outage_probability:g} but no branch can be "
                    "taken out (every in-service branch is monitored or its outage islands the network)"
                )
    scenario = ScenarioConfig(
        load_scale_low=low,
        load_scale_high=high,
        monopole_probability=monopole_probability,
        line_outage_probability=line_outage_probability,
        outage_candidates=tuple(outage_candidates),
    )
    return Grid(
        name=name,
        case_path=case.path,
        overlay_path=overlay_path.resolve() if overlay_path else None,
        case=case,
        frequency_hz=frequency_hz,
        bus_area=bus_area,
        areas=areas,
        load_bus=load_bus,
        tie_branches=tie_branches,
        monitored=tuple(monitored),
        limit_rule=limit_rule,
        hvdc=tuple(hvdc),
        hvdc_displaces=displaces,
        plants=plants,
        plant_names=plant_names,
        controllable_loads=controllable,
        max_shed_fraction=max_shed,
        gen_droop_pu=gen_droop,
        load_damping=load_damping,
        scenario=scenario,
    )


def _cut_off(n_bus: int, f_rows, t_rows, in_service, active_bus, row: int, bus_numbers) -> str:
    """'bus [30] would be cut off': the active buses outside the main island once ``row`` is out."""
    on = in_service.copy()
    on[row] = False
    adjacency = coo_matrix((np.ones(on.sum()), (f_rows[on], t_rows[on])), shape=(n_bus, n_bus))
    _, labels = connected_components(adjacency, directed=False)
    main = np.bincount(labels[active_bus]).argmax()
    cut = np.flatnonzero(active_bus & (labels != main))
    return f"bus {bus_numbers[cut[:10]].tolist()}{' ...' if len(cut) > 10 else ''} would be cut off"


_RANGE = re.compile(r"^\s*(\d+)\s*-\s*(\d+)\s*$")


def _expand_bus_list(where: str, item: str, spec) -> list[int]:
    """Bus numbers from a list of numbers and 'a-b' ranges (inclusive)."""
    if isinstance(spec, (numbers.Real, str)) and not isinstance(spec, bool):
        spec = [spec]
    out: list[int] = []
    for entry in _list(where, item, spec):
        if isinstance(entry, str):
            m = _RANGE.match(entry)
            if m:
                a, b = int(m.group(1)), int(m.group(2))
                if a > b:
                    raise GridConfigError(f"{where}: {item}: range {entry!r} is empty (write it low-high)")
                out.extend(range(a, b + 1))
                continue
            if not entry.strip().isdigit():
                raise GridConfigError(f"{where}: {item}: {entry!r} is neither a bus number nor a range 'a-b'")
        out.append(_number(where, item, entry, integer=True))
    return out


def bundled_overlay(name: str) -> Path | None:
    """The bundled overlay file of grid ``name``, None when there is none."""
    path = BUNDLED_OVERLAYS / f"{name}.yaml"
    return path if name and path.is_file() else None
