"""The overlay's own values, read and checked before the case file is opened (``read_overlay``).

References into the case (bus numbers, branches, generator rows) are kept as written here; the builders of
``gridrl.grid.overlay_elements`` resolve them against the case."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gridrl.grid.model import LimitRule
from gridrl.grid.overlay_values import GridConfigError, as_list, as_mapping, as_number, is_list, short_repr

TOP_KEYS = {
    "name",
    "case",
    "frequency_hz",
    "areas",
    "droop_pu",
    "gen_p_mw",
    "load_damping",
    "hvdc",
    "hvdc_displaces",
    "monitored",
    "limits",
    "plants",
    "controllable_loads",
    "scenario",
    "out_of_service",
    "description",
    "source",
}
_HVDC_KEYS = {"name", "bus", "p_mw", "poles"}
#: where the HVDC infeeds' MW replace generation in the base case: the receiving area's units, every unit, or
#: nowhere (the case's or ``gen_p_mw``'s dispatch already carries them)
HVDC_DISPLACES = ("area", "system", "none")
_LIMIT_KEYS = {"rule", "margin_mw", "scale"}
_CONTROLLABLE_KEYS = {"buses", "max_shed_fraction"}
_SCENARIO_KEYS = {"load_scale", "monopole_probability", "line_outage_probability", "outage_candidates", "hvdc_scale"}
_MONITORED_KEYS = {"ties", "flowgates"}
_OUT_OF_SERVICE_KEYS = {"branches", "gens", "keep_plants"}
_FLOWGATE_KEYS = {"name", "into_area", "branches"}


@dataclass(frozen=True)
class HvdcSpec:
    """One ``hvdc:`` item as written: ``item`` (``hvdc[<i>]``, named in messages), its bus *number*."""

    item: str
    name: str
    bus_number: int
    p_mw: float
    poles: int


@dataclass(frozen=True)
class ScenarioSpec:
    """The ``scenario:`` defaults; ``outage_candidates`` are branches as written ([from_bus, to_bus(, circuit)])."""

    load_scale_low: float
    load_scale_high: float
    monopole_probability: float
    line_outage_probability: float
    outage_candidates: list
    hvdc_scale: float


@dataclass(frozen=True)
class OverlaySpec:
    """An overlay's checked values, the case not yet read.

    ``droop_pu``: one number, or one per generator row (its count is checked against the case). ``gen_p_mw``:
    None (the case's PG column) or the nominal dispatch, one MW value per generator row.
    ``ties``: ``"all"``, ``"none"`` / None or a list of branches; ``flowgates``: mappings with a ``name`` and
    ``into_area`` or ``branches``. ``areas``: ``"case"`` / None or a mapping area -> bus list; ``plants``:
    ``"per_bus"`` / None or a mapping name -> generator rows (1-based). ``controllable_buses``: ``"all"``,
    ``"none"`` / None or a bus list. ``out_branches`` / ``out_gens``: branches (as written) and generator rows
    (1-based) taken out of service in the case before anything is built on it (``out_of_service:``);
    ``out_keep_plants``: the plants are formed as in the case as it was, so that a plant whose units are out
    stays in the action layout with no reserve (the layout of the grid before the change).
    """

    frequency_hz: float
    droop_pu: float | list[float]
    gen_p_mw: list[float] | None
    load_damping: float
    hvdc: tuple[HvdcSpec, ...]
    hvdc_displaces: str
    limit_rule: LimitRule
    controllable_buses: Any
    max_shed_fraction: float
    scenario: ScenarioSpec
    ties: Any
    flowgates: list[dict]
    areas: Any
    plants: Any
    out_branches: list = field(default_factory=list)
    out_gens: list = field(default_factory=list)
    out_keep_plants: bool = False


def read_overlay(where: str, data: Mapping[str, Any]) -> OverlaySpec:
    """Check every value of the overlay mapping ``data`` (named ``where`` in messages), in the order of the
    keys below; the first fault raises ``GridConfigError``."""
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise GridConfigError(f"{where}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(TOP_KEYS)}")
    frequency_hz = as_number(where, "frequency_hz", data.get("frequency_hz", 60.0), low=0, low_open=True)
    droop_pu = _read_droop(where, data.get("droop_pu", 0.05))
    gen_p_mw = data.get("gen_p_mw")
    if gen_p_mw is not None:
        if not is_list(gen_p_mw):
            raise GridConfigError(
                f"{where}: gen_p_mw must be a list of MW, one per generator row, got {short_repr(gen_p_mw)}"
            )
        gen_p_mw = [as_number(where, f"gen_p_mw[{i}]", v) for i, v in enumerate(gen_p_mw)]
    load_damping = as_number(where, "load_damping", data.get("load_damping", 1.0), low=0)
    hvdc = _read_hvdc(where, data.get("hvdc"))
    displaces = data.get("hvdc_displaces", "area")
    if displaces not in HVDC_DISPLACES:
        raise GridConfigError(
            f"{where}: hvdc_displaces must be one of {list(HVDC_DISPLACES)}, got {short_repr(displaces)}"
        )
    limit_rule = _read_limits(where, data.get("limits") or {"rule": "nominal_plus_margin", "margin_mw": 100.0})
    cl = as_mapping(where, "controllable_loads", data.get("controllable_loads"), _CONTROLLABLE_KEYS)
    max_shed = as_number(where, "controllable_loads.max_shed_fraction", cl.get("max_shed_fraction", 0.1), low=0, high=1)
    scenario = _read_scenario(where, data.get("scenario"))
    ties, flowgates = _read_monitored(where, data.get("monitored"))
    areas = data.get("areas", "case")
    if not (areas in (None, "case") or isinstance(areas, Mapping)):
        raise GridConfigError(f"{where}: areas must be 'case' or a mapping area -> bus list, got {short_repr(areas)}")
    plants = data.get("plants", "per_bus")
    if not (plants in (None, "per_bus") or isinstance(plants, Mapping)):
        raise GridConfigError(
            f"{where}: plants must be 'per_bus' or a mapping name -> generator rows (1-based), got {short_repr(plants)}"
        )
    out = as_mapping(where, "out_of_service", data.get("out_of_service"), _OUT_OF_SERVICE_KEYS)
    out_gens = [
        as_number(where, f"out_of_service.gens[{k}]", v, integer=True, low=1)
        for k, v in enumerate(as_list(where, "out_of_service.gens", out.get("gens")))
    ]
    keep_plants = out.get("keep_plants", False)
    if not isinstance(keep_plants, bool):
        raise GridConfigError(
            f"{where}: out_of_service.keep_plants must be true or false, got {short_repr(keep_plants)}"
        )
    return OverlaySpec(
        out_branches=as_list(where, "out_of_service.branches", out.get("branches")),
        out_gens=out_gens,
        out_keep_plants=keep_plants,
        frequency_hz=frequency_hz,
        droop_pu=droop_pu,
        gen_p_mw=gen_p_mw,
        load_damping=load_damping,
        hvdc=hvdc,
        hvdc_displaces=displaces,
        limit_rule=limit_rule,
        controllable_buses=cl.get("buses", "none"),
        max_shed_fraction=max_shed,
        scenario=scenario,
        ties=ties,
        flowgates=flowgates,
        areas=areas,
        plants=plants,
    )


def _read_droop(where: str, spec: Any) -> float | list[float]:
    """``droop_pu``: one positive number, or a list of them (one per generator row)."""
    if is_list(spec):
        return [as_number(where, f"droop_pu[{i}]", v, low=0, low_open=True) for i, v in enumerate(spec)]
    return as_number(where, "droop_pu", spec, low=0, low_open=True)


def _read_hvdc(where: str, spec: Any) -> tuple[HvdcSpec, ...]:
    """``hvdc:``: items with a bus number and a positive ``p_mw`` (name ``hvdc<i>`` and 2 poles by default),
    each name used once."""
    infeeds = []
    for i, h in enumerate(as_list(where, "hvdc", spec)):
        item = f"hvdc[{i}]"
        h = as_mapping(where, item, h, _HVDC_KEYS)
        for key in ("bus", "p_mw"):
            if key not in h:
                raise GridConfigError(f"{where}: {item}: missing key {key!r}")
        infeeds.append(
            HvdcSpec(
                item=item,
                name=str(h.get("name", f"hvdc{i}")),
                bus_number=as_number(where, f"{item}.bus", h["bus"], integer=True),
                p_mw=as_number(where, f"{item}.p_mw", h["p_mw"], low=0, low_open=True),
                poles=as_number(where, f"{item}.poles", h.get("poles", 2), integer=True, low=1),
            )
        )
    seen: dict[str, str] = {}
    for h in infeeds:
        if h.name in seen:
            raise GridConfigError(f"{where}: {h.item}.name: {h.name!r} is also the name of {seen[h.name]}")
        seen[h.name] = h.item
    return tuple(infeeds)


def _read_limits(where: str, spec: Any) -> LimitRule:
    """``limits:``: the rule (``nominal_plus_margin`` or ``rating``) with its ``margin_mw`` and ``scale``."""
    limits = as_mapping(where, "limits", spec)
    kind = limits.pop("rule", None)
    if kind not in ("nominal_plus_margin", "rating"):
        raise GridConfigError(f"{where}: limits.rule must be 'nominal_plus_margin' or 'rating', got {short_repr(kind)}")
    unknown = set(limits) - (_LIMIT_KEYS - {"rule"})
    if unknown:
        raise GridConfigError(
            f"{where}: limits: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(_LIMIT_KEYS)}"
        )
    return LimitRule(
        kind=kind,
        margin_mw=as_number(where, "limits.margin_mw", limits.get("margin_mw", 0.0), low=0),
        scale=as_number(where, "limits.scale", limits.get("scale", 1.0), low=0, low_open=True),
    )


def _read_scenario(where: str, spec: Any) -> ScenarioSpec:
    """``scenario:``: the load scale range [low, high], the monopole and line-outage probabilities, the
    outage candidates (a list; each checked against the case), the HVDC infeeds' scheduled level."""
    sc = as_mapping(where, "scenario", spec, _SCENARIO_KEYS)
    load_scale = sc.get("load_scale", [0.9, 1.1])
    if not is_list(load_scale) or len(load_scale) != 2:
        raise GridConfigError(
            f"{where}: scenario.load_scale: expected [low, high], two numbers with 0 < low <= high, "
            f"got {short_repr(load_scale)}"
        )
    low, high = (
        as_number(where, f"scenario.load_scale[{k}]", v, low=0, low_open=True) for k, v in enumerate(load_scale)
    )
    if low > high:
        raise GridConfigError(
            f"{where}: scenario.load_scale: expected [low, high] with low <= high, got {short_repr(load_scale)}"
        )
    monopole_probability = as_number(
        where, "scenario.monopole_probability", sc.get("monopole_probability", 0.5), low=0, high=1
    )
    line_outage_probability = as_number(
        where, "scenario.line_outage_probability", sc.get("line_outage_probability", 0.0), low=0, high=1
    )
    return ScenarioSpec(
        load_scale_low=low,
        load_scale_high=high,
        monopole_probability=monopole_probability,
        line_outage_probability=line_outage_probability,
        outage_candidates=as_list(where, "scenario.outage_candidates", sc.get("outage_candidates")),
        hvdc_scale=as_number(where, "scenario.hvdc_scale", sc.get("hvdc_scale", 1.0), low=0, low_open=True),
    )


def _read_monitored(where: str, spec: Any) -> tuple[Any, list[dict]]:
    """``monitored:``: the ties (``"all"``, ``"none"`` or a list of branches) and the flowgates (each with a
    ``name`` and ``into_area`` or ``branches``, not both)."""
    monitored = as_mapping(where, "monitored", spec, _MONITORED_KEYS)
    ties = monitored.get("ties", "all")
    if isinstance(ties, str) and ties not in ("all", "none"):
        raise GridConfigError(f"{where}: monitored.ties must be 'all', 'none' or a list of branches, got {ties!r}")
    if ties is not None and not isinstance(ties, str):
        ties = as_list(where, "monitored.ties", ties)
    flowgates = []
    for i, fg in enumerate(as_list(where, "monitored.flowgates", monitored.get("flowgates"))):
        fg = as_mapping(where, f"monitored.flowgates[{i}]", fg, _FLOWGATE_KEYS)
        if "name" not in fg:
            raise GridConfigError(f"{where}: monitored.flowgates[{i}]: a flowgate needs a 'name'")
        if "into_area" in fg and fg.get("branches"):
            raise GridConfigError(f"{where}: flowgate {fg['name']!r}: give 'into_area' or 'branches', not both")
        flowgates.append(fg)
    return ties, flowgates
