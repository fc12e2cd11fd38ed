"""Layer 1: network data (MATPOWER cases) and the control-problem overlay (areas, limits, HVDC, plants)."""

from gridrl.grid.matpower import CaseFormatError, MatpowerCase, read_matpower
from gridrl.grid.model import Grid, HvdcInfeed, LimitRule, MonitoredElement, ScenarioConfig
from gridrl.grid.overlay import GridConfigError, available_grids, build_grid, load_grid

__all__ = [
    "CaseFormatError",
    "Grid",
    "GridConfigError",
    "HvdcInfeed",
    "LimitRule",
    "MatpowerCase",
    "MonitoredElement",
    "ScenarioConfig",
    "available_grids",
    "build_grid",
    "load_grid",
    "read_matpower",
]
