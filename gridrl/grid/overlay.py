"""``load_grid``: a MATPOWER case plus its YAML overlay, validated before any work starts.

The overlay's own values are checked first (``gridrl.grid.overlay_spec``), then the case is read and each
element built on it (``gridrl.grid.overlay_elements``); errors are one-line ``GridConfigError`` /
``CaseFormatError`` naming the file and the key."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gridrl.grid import overlay_elements as build
from gridrl.grid.matpower import read_matpower
from gridrl.grid.model import Grid
from gridrl.grid.overlay_case import BranchIndex, BusIndex
from gridrl.grid.overlay_spec import read_overlay
from gridrl.grid.overlay_values import GridConfigError, short_repr

PACKAGE_DATA = Path(__file__).parent / "data"
BUNDLED_OVERLAYS = Path(__file__).resolve().parents[1] / "conf" / "grid"  # package data; Hydra group "grid"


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
            raise GridConfigError(f"{overlay_path}: the overlay must be a mapping of keys, got {short_repr(given)}")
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
        raise GridConfigError(f"{where}: case: expected the path of a MATPOWER .m file, got {short_repr(case)}")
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
    built; errors are one-line ``GridConfigError`` / ``CaseFormatError`` naming the file and key. The
    overlay's ``out_of_service`` branches and units are taken out of service in the case first.
    ``require_hvdc=False`` accepts a grid without HVDC infeed (power-flow work only).
    """
    return _build_grid(data, overlay_path, require_hvdc=require_hvdc, case_file_given=False)


def _build_grid(
    data: Mapping[str, Any], overlay_path: Path | str | None, *, require_hvdc: bool, case_file_given: bool
) -> Grid:
    """The overlay's values checked (every one before the case is read), then the case read and the grid's
    elements built on it in order: areas, connectivity, monitored elements, generators and plants, droop,
    loads, HVDC infeeds, controllable loads, outage candidates."""
    overlay_path = Path(overlay_path) if overlay_path is not None else None
    if not isinstance(data, Mapping):
        raise GridConfigError(
            f"{overlay_path or 'overlay'}: the overlay must be a mapping of keys, got {short_repr(data)}"
        )
    where = str(overlay_path) if overlay_path else f"overlay of {data.get('name', '?')}"
    spec = read_overlay(where, data)

    case_path = _resolve_case(where, data.get("case"), overlay_path)
    case = read_matpower(case_path)  # checks the numbers, bus numbers and types, the single reference bus
    buses = BusIndex.of(where, case_path, case)
    # out_of_service.keep_plants: the plants of the case as it was, a taken-out unit's plant kept in the layout
    plant_gen_on = build.generator_buses(case_path, case, buses)[1] if spec.out_keep_plants else None
    case = build.with_outages(where, spec, case, BranchIndex.of(buses, case))
    bus_area = build.bus_areas(spec.areas, case, buses)
    areas = np.unique(bus_area)
    branches = BranchIndex.of(buses, case)
    branches.check_connected()
    tie_branches = np.flatnonzero(branches.in_service & (bus_area[branches.from_rows] != bus_area[branches.to_rows]))
    monitored = build.monitored_elements(spec, branches, bus_area, areas, tie_branches)
    build.check_ratings(where, spec.limit_rule, monitored, case)
    gen_bus_rows, gen_on = build.generator_buses(case_path, case, buses)
    case = build.with_dispatch(where, spec.gen_p_mw, case, gen_on)
    plants, plant_names = build.plants(
        where, spec.plants, len(case.gen), gen_bus_rows, gen_on if plant_gen_on is None else plant_gen_on, buses.numbers
    )
    gen_droop = build.gen_droop_pu(where, spec.droop_pu, len(case.gen), case_path)
    load_bus = build.load_buses(case)
    hvdc = build.hvdc_infeeds(spec.hvdc, buses)
    if not hvdc and require_hvdc:
        raise GridConfigError(build.missing_hvdc_message(where, overlay_path, case_path, case_file_given))
    build.check_reserve(where, case, gen_on, hvdc)
    controllable = build.controllable_loads(spec.controllable_buses, buses, load_bus)
    scenario = build.scenario_config(spec.scenario, branches, monitored)
    return Grid(
        name=str(data.get("name") or case_path.stem),
        case_path=case.path,
        overlay_path=overlay_path.resolve() if overlay_path else None,
        case=case,
        frequency_hz=spec.frequency_hz,
        bus_area=bus_area,
        areas=areas,
        load_bus=load_bus,
        tie_branches=tie_branches,
        monitored=monitored,
        limit_rule=spec.limit_rule,
        hvdc=tuple(hvdc),
        hvdc_displaces=spec.hvdc_displaces,
        plants=plants,
        plant_names=plant_names,
        controllable_loads=controllable,
        max_shed_fraction=spec.max_shed_fraction,
        gen_droop_pu=gen_droop,
        load_damping=spec.load_damping,
        scenario=scenario,
    )


def bundled_overlay(name: str) -> Path | None:
    """The bundled overlay file of grid ``name``, None when there is none."""
    path = BUNDLED_OVERLAYS / f"{name}.yaml"
    return path if name and path.is_file() else None
