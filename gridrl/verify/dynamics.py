"""The dynamic-data overlay of a grid (``gridrl/conf/dynamics/<name>.yaml``), validated before any work.

The overlay names an ANDES case whose dynamic sheets (machines, governors, exciters, stabilisers) are
copied, and states every setting that carries the steady-state power flow's assumptions into the time
domain (droop on Pmax, constant-power loads with damping, no machine losses, timings of the event).
The sheets are read as data (openpyxl, values only); nothing in them is executed.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from gridrl.errors import InputError
from gridrl.grid import Grid

BUNDLED_DYNAMICS = Path(__file__).resolve().parents[1] / "conf" / "dynamics"

_TOP_KEYS = {
    "name",
    "grid",
    "source",
    "description",
    "dynamic_case",
    "machines",
    "governors",
    "models",
    "overrides",
    "governor",
    "loads",
    "bus_frequency",
    "event",
    "simulation",
    "settle",
}
_SECTIONS = {
    "governor": {"droop": "grid", "valve_max_over_pmax": 2.0},
    "loads": {"voltage_exponent": 0.0, "damping": "grid"},
    "bus_frequency": {"tf_s": 0.02, "tw_s": 0.02},
    "event": {"t_block_s": 1.0, "decision_delay_s": 0.5, "ramp_s": 2.0, "ramp_step_s": 0.1},
    "simulation": {"t_end_s": 30.0, "step_s": 1.0 / 30.0},
    "settle": {"window_s": 2.0, "max_drift_hz": 5e-4},
}
#: the models a dynamic case may contribute (and the links between them that are kept by idx)
KNOWN_MODELS = ("GENROU", "TGOV1N", "TGOV1", "IEEEX1", "EXST1", "ESST3A", "SEXS", "IEEEST", "ST2CUT")
#: columns of a sheet that are not device parameters, or that we set from our own grid
_DROPPED_COLUMNS = {"uid", "coi", "coi2", "busr"}


class DynamicsConfigError(InputError):
    """A dynamic-data overlay or dynamic case that cannot be used; the one-line message names the
    file and the key, sheet or row at fault."""


@dataclass(frozen=True)
class Dynamics:
    """A validated dynamic-data overlay and the device rows of its dynamic case.

    sheets: model name -> list of device parameter dicts (as in the case, ``uid``/``coi`` dropped).
    machine_bus: machine idx -> bus number (the ``machines`` sheet's ``bus`` column).
    The sections (``governor``, ``loads``, ``bus_frequency``, ``event``, ``simulation``, ``settle``)
    hold the overlay's values with defaults filled in (seconds ``*_s``, Hz ``*_hz``).
    """

    path: Path
    name: str
    grid: str
    case_path: Path
    machines: str
    governors: str
    models: tuple[str, ...]
    overrides: dict[str, dict[str, float]]
    governor: dict[str, Any]
    loads: dict[str, Any]
    bus_frequency: dict[str, float]
    event: dict[str, float]
    simulation: dict[str, float]
    settle: dict[str, float]
    sheets: dict[str, list[dict]] = field(repr=False)

    @property
    def machine_bus(self) -> dict[str, int]:
        return {str(r["idx"]): int(r["bus"]) for r in self.sheets[self.machines]}


def _number(where: str, key: str, value: Any, low: float | None = None, low_open: bool = False) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok and low is not None:
        ok = float(value) > low if low_open else float(value) >= low
    if not ok:
        bound = "" if low is None else f" {'>' if low_open else '>='} {low:g}"
        raise DynamicsConfigError(f"{where}: {key}: expected a finite number{bound}, got {value!r}")
    return float(value)


def _section(where: str, key: str, value: Any) -> dict:
    defaults = _SECTIONS[key]
    if value is None:
        return dict(defaults)
    if not isinstance(value, dict):
        raise DynamicsConfigError(f"{where}: {key}: expected a mapping, got {value!r}")
    unknown = set(value) - set(defaults)
    if unknown:
        raise DynamicsConfigError(
            f"{where}: {key}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(defaults)}"
        )
    out = dict(defaults)
    out.update(value)
    for k, v in out.items():
        if isinstance(defaults[k], str):
            if v != defaults[k]:
                raise DynamicsConfigError(f"{where}: {key}.{k}: only {defaults[k]!r} is supported, got {v!r}")
        else:
            out[k] = _number(where, f"{key}.{k}", v, low=0.0)
    return out


def _read_sheets(
    where: str, case_path: Path, models: tuple[str, ...], optional: tuple[str, ...] = ("BusFreq",)
) -> dict[str, list[dict]]:
    """Device rows of the case's sheets ``models`` and, when present, ``optional`` (``BusFreq``: where the
    stabilisers' frequency inputs sit); values only, no formula or macro is evaluated."""
    try:
        import openpyxl
    except ImportError as err:  # installed with andes (the ``verify`` extra)
        raise DynamicsConfigError(
            f"{where}: reading {case_path.name} needs openpyxl (pip install 'gridrl[verify]')"
        ) from err
    try:
        book = openpyxl.load_workbook(case_path, read_only=True, data_only=True)
    except Exception as err:  # a file that is not a workbook
        raise DynamicsConfigError(f"{where}: dynamic_case {case_path}: not a readable xlsx file ({err})") from None
    sheets: dict[str, list[dict]] = {}
    try:
        for model in models + tuple(o for o in optional if o in book.sheetnames and o not in models):
            if model not in book.sheetnames:
                raise DynamicsConfigError(
                    f"{where}: models: sheet {model!r} is not in {case_path.name} (sheets: {book.sheetnames})"
                )
            rows = list(book[model].iter_rows(values_only=True))
            if not rows or "idx" not in rows[0]:
                raise DynamicsConfigError(f"{where}: {case_path.name} sheet {model!r} has no 'idx' column")
            header = [str(h) if h is not None else "" for h in rows[0]]
            devices = []
            for k, row in enumerate(rows[1:], start=2):
                values = dict(zip(header, row))
                if values.get("idx") is None:  # trailing empty rows
                    continue
                for col, v in values.items():
                    if v is not None and not isinstance(v, (numbers.Real, str)):
                        raise DynamicsConfigError(
                            f"{where}: {case_path.name} sheet {model!r} row {k} column {col!r}: "
                            f"expected a number or a name, got {v!r}"
                        )
                devices.append({c: v for c, v in values.items() if c and v is not None and c not in _DROPPED_COLUMNS})
            sheets[model] = devices
    finally:
        book.close()
    return sheets


def _case_path(where: str, overlay_dir: Path, value: Any) -> Path:
    if not isinstance(value, str) or not value:
        raise DynamicsConfigError(f"{where}: dynamic_case: expected a case name or path, got {value!r}")
    local = (overlay_dir / value).resolve()
    if local.is_file():
        return local
    try:
        import andes
    except ImportError as err:
        raise DynamicsConfigError(
            f"{where}: dynamic_case {value!r} is not a file next to the overlay and ANDES is not installed to "
            f"look it up among its bundled cases (pip install 'gridrl[verify]')"
        ) from err
    bundled = Path(andes.get_case(value))
    if not bundled.is_file():
        raise DynamicsConfigError(f"{where}: dynamic_case {value!r}: neither {local} nor an ANDES bundled case")
    return bundled


def load_dynamics(name_or_path: str | Path, grid: Grid | None = None) -> Dynamics:
    """The dynamic-data overlay by bundled name (``"ieee39"``) or path, checked (and, given ``grid``,
    checked against it: one machine per in-service unit, matched by bus number).

    Raises ``DynamicsConfigError`` (one line naming the file and key) on anything it cannot use.
    """
    text = str(name_or_path)
    path = Path(text) if text.endswith((".yaml", ".yml")) else BUNDLED_DYNAMICS / f"{text}.yaml"
    if not path.is_file():
        bundled = sorted(p.stem for p in BUNDLED_DYNAMICS.glob("*.yaml"))
        raise DynamicsConfigError(f"{path}: no dynamic-data overlay (bundled: {bundled})")
    where = str(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise DynamicsConfigError(f"{where}: not valid YAML ({' '.join(str(err).split())})") from None
    if not isinstance(data, dict):
        raise DynamicsConfigError(f"{where}: expected a mapping at the top level")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise DynamicsConfigError(f"{where}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(_TOP_KEYS)}")
    for key in ("name", "grid", "dynamic_case", "machines", "governors", "models"):
        if key not in data:
            raise DynamicsConfigError(f"{where}: missing key {key!r}")
    models = data["models"]
    if not isinstance(models, list) or not all(isinstance(m, str) for m in models):
        raise DynamicsConfigError(f"{where}: models: expected a list of sheet names, got {models!r}")
    bad = [m for m in models if m not in KNOWN_MODELS]
    if bad:
        raise DynamicsConfigError(f"{where}: models: {bad} not supported; supported: {list(KNOWN_MODELS)}")
    for key in ("machines", "governors"):
        if data[key] not in models:
            raise DynamicsConfigError(f"{where}: {key}: {data[key]!r} is not among models {models}")
    overrides = data.get("overrides") or {}
    if not isinstance(overrides, dict):
        raise DynamicsConfigError(f"{where}: overrides: expected a mapping model -> {{param: value}}")
    clean: dict[str, dict[str, float]] = {}
    for model, params in overrides.items():
        if model not in models or not isinstance(params, dict):
            raise DynamicsConfigError(
                f"{where}: overrides.{model}: expected one of models {models} with a mapping of parameters"
            )
        clean[model] = {str(k): _number(where, f"overrides.{model}.{k}", v) for k, v in params.items()}
    sections = {key: _section(where, key, data.get(key)) for key in _SECTIONS}
    ev, sim = sections["event"], sections["simulation"]
    if sim["step_s"] <= 0:
        raise DynamicsConfigError(f"{where}: simulation.step_s: expected > 0, got {sim['step_s']!r}")
    if ev["ramp_s"] > 0 and ev["ramp_step_s"] <= 0:
        raise DynamicsConfigError(f"{where}: event.ramp_step_s: expected > 0 with ramp_s > 0")
    if ev["t_block_s"] + ev["decision_delay_s"] + ev["ramp_s"] + sections["settle"]["window_s"] >= sim["t_end_s"]:
        raise DynamicsConfigError(
            f"{where}: simulation.t_end_s={sim['t_end_s']:g} leaves no settling window after the block, the delay "
            f"and the ramp ({ev['t_block_s']:g} + {ev['decision_delay_s']:g} + {ev['ramp_s']:g} s)"
        )
    case_path = _case_path(where, path.parent, data["dynamic_case"])
    sheets = _read_sheets(where, case_path, tuple(models))
    dyn = Dynamics(
        path=path,
        name=str(data["name"]),
        grid=str(data["grid"]),
        case_path=case_path,
        machines=data["machines"],
        governors=data["governors"],
        models=tuple(models),
        overrides=clean,
        sheets=sheets,
        **sections,
    )
    machine_rows = sheets[dyn.machines]
    for k, row in enumerate(machine_rows):
        for col in ("bus", "Sn", "M"):
            if not isinstance(row.get(col), numbers.Real):
                raise DynamicsConfigError(
                    f"{where}: {case_path.name} sheet {dyn.machines!r} device {row.get('idx', k)!r}: no numeric {col!r}"
                )
    governed = {str(r.get("syn")) for r in sheets[dyn.governors]}
    missing = sorted(set(dyn.machine_bus) - governed)
    if missing:
        raise DynamicsConfigError(
            f"{where}: {case_path.name}: machine(s) {missing} have no {dyn.governors} governor: primary response "
            "would differ from the power flow's"
        )
    if grid is not None:
        check_against_grid(dyn, grid)
    return dyn


def check_against_grid(dyn: Dynamics, grid: Grid) -> None:
    """One machine per in-service unit of ``grid`` (by bus number), and no machine at a bus without one."""
    where = str(dyn.path)
    if dyn.grid != grid.name:
        raise DynamicsConfigError(f"{where}: grid: the overlay is for {dyn.grid!r}, not for grid {grid.name!r}")
    numbers_ = grid.bus_numbers[grid.gen_bus]
    on = grid.gen_in_service
    buses = [int(b) for b in numbers_[on]]
    if len(set(buses)) != len(buses):
        raise DynamicsConfigError(
            f"{where}: grid {grid.name!r} has several in-service units at one bus; machines are matched by bus number"
        )
    machines = dyn.machine_bus
    at = {}
    for idx, bus in machines.items():
        if bus in at:
            raise DynamicsConfigError(f"{where}: machines {at[bus]!r} and {idx!r} both sit at bus {bus}")
        at[bus] = idx
    lacking = sorted(set(buses) - set(at))
    if lacking:
        raise DynamicsConfigError(f"{where}: no {dyn.machines} machine at the unit bus(es) {lacking} of {grid.name!r}")
    extra = sorted(set(at) - set(int(b) for b in numbers_))
    if extra:
        raise DynamicsConfigError(
            f"{where}: {dyn.machines} machine(s) at bus(es) {extra}, which hold no unit of {grid.name!r}"
        )
