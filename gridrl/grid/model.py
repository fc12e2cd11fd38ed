"""The grid data model: a MATPOWER case plus the control-problem overlay.

Everything is indexed in the case file's row order (bus rows, gen rows, branch rows); bus
*numbers* (MATPOWER's BUS_I) appear only in names and in the overlay files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix

from gridrl.grid.matpower import (
    BR_STATUS,
    BR_X,
    BUS_I,
    BUS_TYPE,
    F_BUS,
    GEN_BUS,
    GEN_STATUS,
    ISOLATED_BUS_TYPE,
    PD,
    PG,
    PMAX,
    PMIN,
    QD,
    RATE_A,
    T_BUS,
    TAP,
    MatpowerCase,
)


def islanding_branch_mask(n_bus: int, from_bus, to_bus, in_service, active_bus=None) -> np.ndarray:
    """(n_branch,) bool: the in-service branches whose outage cuts active buses off from each other
    (adds an island holding active buses).

    ``from_bus`` / ``to_bus`` are bus rows, ``active_bus`` (n_bus,) marks the buses that must stay
    connected (default all; a grid passes its non-isolated buses). Found in one pass (Tarjan's
    bridges, parallel circuits are no bridge) instead of one connectivity check per branch.
    """
    f = np.asarray(from_bus, dtype=np.int64)
    t = np.asarray(to_bus, dtype=np.int64)
    on = np.asarray(in_service, dtype=bool)
    active = (np.ones(n_bus, dtype=bool) if active_bus is None else np.asarray(active_bus, dtype=bool)).tolist()
    edges = np.flatnonzero(on & (f != t))
    ends = np.concatenate([f[edges], t[edges]])
    order = np.argsort(ends, kind="stable")
    other = np.concatenate([t[edges], f[edges]])[order].tolist()
    via = np.concatenate([edges, edges])[order].tolist()
    start = np.searchsorted(ends[order], np.arange(n_bus + 1)).tolist()
    disc, low, below = [-1] * n_bus, [0] * n_bus, [0] * n_bus  # below: active buses in the DFS subtree
    mask = np.zeros(len(f), dtype=bool)
    timer = 0
    for root in range(n_bus):
        if disc[root] >= 0:
            continue
        disc[root] = low[root] = timer
        timer += 1
        below[root] = int(active[root])
        bridges: list[tuple[int, int]] = []  # (branch row, bus row on the far side)
        stack = [[root, -1, start[root]]]
        while stack:
            frame = stack[-1]
            u, parent_edge, i = frame
            if i < start[u + 1]:
                frame[2] += 1
                v, e = other[i], via[i]
                if e == parent_edge:
                    continue
                if disc[v] < 0:
                    disc[v] = low[v] = timer
                    timer += 1
                    below[v] = int(active[v])
                    stack.append([v, e, start[v]])
                else:
                    low[u] = min(low[u], disc[v])
            else:
                stack.pop()
                if stack:
                    p = stack[-1][0]
                    low[p] = min(low[p], low[u])
                    below[p] += below[u]
                    if low[u] > disc[p]:
                        bridges.append((parent_edge, u))
        total = below[root]
        for e, child in bridges:
            if 0 < below[child] < total:
                mask[e] = True
    return mask


#: float round-off allowed on unit limits (MW): a setpoint this far outside [Pmin, Pmax] still counts as inside
LIMIT_TOLERANCE_MW = 1e-6


@dataclass(frozen=True)
class HvdcInfeed:
    """An HVDC link feeding ``p_mw`` into AC bus row ``bus`` (modelled as a fixed injection).

    Blocking one of ``poles`` poles loses ``p_mw / poles``; blocking all of them loses ``p_mw``.
    """

    name: str
    bus: int
    p_mw: float
    poles: int


@dataclass(frozen=True)
class MonitoredElement:
    """A tie-line or flowgate whose active flow is limited.

    The element's flow is ``sum_k sign_k * P_k`` where ``P_k`` is branch ``branches[k]``'s active
    power at its sending end in the direction ``sign_k`` (+1: from -> to as in the case file).
    A ``tie`` (one branch) is limited in both directions (``|P| <= limit``); a ``flowgate`` on its
    signed sum (``sum <= limit``).
    """

    name: str
    kind: str  # "tie" | "flowgate"
    branches: np.ndarray  # (k,) int branch rows
    signs: np.ndarray  # (k,) +1 / -1


@dataclass(frozen=True)
class LimitRule:
    """How monitored limits are set, once per grid, from one written rule.

    ``nominal_plus_margin``: limit = |flow in the nominal (pre-disturbance, HVDC at full power)
    case| + ``margin_mw``. ``rating``: limit = ``scale`` * rateA of the branches (ties only; a
    flowgate takes ``scale`` * the sum of its branches' ratings).
    """

    kind: str
    margin_mw: float = 0.0
    scale: float = 1.0


@dataclass(frozen=True)
class ScenarioConfig:
    """Defaults for snapshot sampling (see ``gridrl.scenarios``)."""

    load_scale_low: float = 0.9
    load_scale_high: float = 1.1
    monopole_probability: float = 0.5  # the rest are bipole blocks
    line_outage_probability: float = 0.0
    outage_candidates: tuple[int, ...] = ()  # branch rows; empty: every non-monitored branch
    hvdc_scale: float = 1.0  # every HVDC infeed's scheduled level before the block, times its overlay p_mw


@dataclass(frozen=True)
class Grid:
    """A multi-area grid ready for the frequency-control problem.

    Sizes: ``n_bus``, ``n_branch``, ``n_gen`` (case rows, out-of-service elements included),
    ``n_area``, ``n_load`` (buses with nonzero demand), ``n_plant``, ``n_monitored``.
    """

    name: str
    case_path: Path
    overlay_path: Path | None
    case: MatpowerCase
    frequency_hz: float
    bus_area: np.ndarray  # (n_bus,) area label per bus row
    areas: np.ndarray  # (n_area,) sorted area labels
    load_bus: np.ndarray  # (n_load,) bus row of each load
    tie_branches: np.ndarray  # (n_tie,) in-service branch rows joining two areas
    monitored: tuple[MonitoredElement, ...]
    limit_rule: LimitRule
    hvdc: tuple[HvdcInfeed, ...]
    hvdc_displaces: str  # "area" | "system" | "none": where the HVDC power replaces generation in the base case
    plants: tuple[np.ndarray, ...]  # gen rows of each plant
    plant_names: tuple[str, ...]
    controllable_loads: np.ndarray  # (m,) load indices that may be shed
    max_shed_fraction: float
    gen_droop_pu: np.ndarray  # (n_gen,) speed droop R on the unit's Pmax base
    load_damping: float  # D: % load change per % frequency change
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)

    @property
    def base_mva(self) -> float:
        return self.case.base_mva

    @property
    def n_bus(self) -> int:
        return self.case.bus.shape[0]

    @property
    def n_branch(self) -> int:
        return self.case.branch.shape[0]

    @property
    def n_gen(self) -> int:
        return self.case.gen.shape[0]

    @property
    def n_area(self) -> int:
        return len(self.areas)

    @property
    def n_load(self) -> int:
        return len(self.load_bus)

    @property
    def n_plant(self) -> int:
        return len(self.plants)

    @property
    def n_monitored(self) -> int:
        return len(self.monitored)

    @property
    def bus_numbers(self) -> np.ndarray:
        return self.case.bus[:, BUS_I].astype(int)

    @property
    def gen_bus(self) -> np.ndarray:
        """(n_gen,) bus row of each generator."""
        return self.bus_row(self.case.gen[:, GEN_BUS])

    @staticmethod
    def _frozen(array: np.ndarray) -> np.ndarray:
        array.setflags(write=False)
        return array

    # per-unit limits and status, read on every step and decision: computed once (read-only; a Grid is frozen
    # and its case is not modified in place, ``dataclasses.replace`` gives a new Grid)
    @cached_property
    def gen_in_service(self) -> np.ndarray:
        return self._frozen(self.case.gen[:, GEN_STATUS] > 0)

    @property
    def branch_in_service(self) -> np.ndarray:
        return self.case.branch[:, BR_STATUS] > 0

    @property
    def branch_from_bus(self) -> np.ndarray:
        return self.bus_row(self.case.branch[:, F_BUS])

    @property
    def branch_to_bus(self) -> np.ndarray:
        return self.bus_row(self.case.branch[:, T_BUS])

    @cached_property
    def branch_incidence(self) -> csr_matrix:
        """(n_branch, n_bus) signed incidence of the DC model: +1 at a branch's from bus, -1 at its to bus."""
        n = self.n_branch
        rows, ends = np.r_[np.arange(n), np.arange(n)], np.r_[self.branch_from_bus, self.branch_to_bus]
        return csr_matrix((np.r_[np.ones(n), -np.ones(n)], (rows, ends)), shape=(n, self.n_bus))

    def dc_susceptance_pu(self, outage: int = -1) -> np.ndarray:
        """(n_branch,) DC branch susceptances 1 / (x tap) (p.u.), 0 for branches out of service and for the
        branch row ``outage`` (-1: none)."""
        branch = self.case.branch
        in_service = self.branch_in_service.copy()
        if outage >= 0:
            in_service[outage] = False
        tap = np.where(branch[:, TAP] == 0, 1.0, branch[:, TAP])
        return np.where(in_service, 1.0 / (branch[:, BR_X] * tap), 0.0)

    @cached_property
    def gen_p_max_mw(self) -> np.ndarray:
        return self._frozen(np.where(self.gen_in_service, self.case.gen[:, PMAX], 0.0))

    @cached_property
    def gen_p_min_mw(self) -> np.ndarray:
        return self._frozen(np.where(self.gen_in_service, self.case.gen[:, PMIN], 0.0))

    @property
    def gen_p_case_mw(self) -> np.ndarray:
        return np.where(self.gen_in_service, self.case.gen[:, PG], 0.0)

    @property
    def load_p_mw(self) -> np.ndarray:
        return self.case.bus[self.load_bus, PD]

    @property
    def load_q_mvar(self) -> np.ndarray:
        return self.case.bus[self.load_bus, QD]

    @property
    def branch_rate_a_mva(self) -> np.ndarray:
        return self.case.branch[:, RATE_A]

    @property
    def gen_beta_mw_per_hz(self) -> np.ndarray:
        """(n_gen,) primary-response stiffness of each unit, Pmax / (R * f0), 0 when out of service."""
        return self.gen_p_max_mw / (self.gen_droop_pu * self.frequency_hz)

    @property
    def load_beta_mw_per_hz(self) -> np.ndarray:
        """(n_load,) load-damping stiffness, D * P_load / f0 (MW/Hz), at the case's demand."""
        return self.load_damping * np.abs(self.load_p_mw) / self.frequency_hz

    @property
    def bus_active(self) -> np.ndarray:
        """(n_bus,) bool: buses that are not isolated (BUS_TYPE 4); these form one island."""
        return self.case.bus[:, BUS_TYPE] != ISOLATED_BUS_TYPE

    @property
    def monitored_branches(self) -> np.ndarray:
        """Sorted branch rows that belong to a monitored element."""
        if not self.monitored:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate([m.branches for m in self.monitored])).astype(np.int64)

    @property
    def islanding_branches(self) -> np.ndarray:
        """(n_branch,) bool: in-service branches whose outage would island active buses."""
        cached = self.__dict__.get("_islanding_cache")
        if cached is None:
            cached = islanding_branch_mask(
                self.n_bus, self.branch_from_bus, self.branch_to_bus, self.branch_in_service, self.bus_active
            )
            cached.setflags(write=False)
            object.__setattr__(self, "_islanding_cache", cached)
        return cached

    def sheddable_mw(self, load_p_mw: np.ndarray) -> np.ndarray:
        """(..., n_controllable) the most each controllable load may shed of the demands ``load_p_mw``
        (..., n_load): ``max_shed_fraction`` of its positive demand."""
        return self.max_shed_fraction * np.clip(load_p_mw[..., self.controllable_loads], 0.0, None)

    def outage_candidate_rows(self) -> np.ndarray:
        """Branch rows a scenario may take out of service.

        The overlay's ``scenario.outage_candidates`` when given (checked at load: in service, not
        monitored, not islanding); otherwise every in-service branch that is not monitored and whose
        outage keeps the active buses connected (possibly none).
        """
        if self.scenario.outage_candidates:
            return np.asarray(self.scenario.outage_candidates, dtype=np.int64)
        monitored = np.zeros(self.n_branch, dtype=bool)
        monitored[self.monitored_branches] = True
        return np.flatnonzero(self.branch_in_service & ~monitored & ~self.islanding_branches).astype(np.int64)

    def units_outside_limits(self, gen_setpoint_mw: np.ndarray) -> np.ndarray:
        """(..., n_gen) in-service units whose setpoint is outside [Pmin, Pmax] by more than
        ``LIMIT_TOLERANCE_MW``; out-of-service units are never flagged."""
        sp = np.asarray(gen_setpoint_mw, dtype=np.float64)
        beyond = (sp < self.gen_p_min_mw - LIMIT_TOLERANCE_MW) | (sp > self.gen_p_max_mw + LIMIT_TOLERANCE_MW)
        return beyond & self.gen_in_service

    @cached_property
    def plant_of_gen(self) -> np.ndarray:
        """(n_gen,) plant index of each generator, -1 for a unit in no plant (read-only; kept: eq. 18 reads it
        on every step)."""
        out = np.full(self.n_gen, -1, dtype=np.int64)
        for k, gens in enumerate(self.plants):
            out[gens] = k
        out.setflags(write=False)
        return out

    def bus_row(self, bus_numbers) -> np.ndarray:
        """Bus rows of MATPOWER bus numbers (vectorised); KeyError names an unknown number."""
        lookup = self._bus_lookup
        numbers = np.atleast_1d(np.asarray(bus_numbers)).astype(int)
        try:
            return np.array([lookup[int(b)] for b in numbers], dtype=np.int64)
        except KeyError as exc:
            raise KeyError(f"{self.case_path}: unknown bus number {exc.args[0]}") from None

    @property
    def _bus_lookup(self) -> dict[int, int]:
        cached = self.__dict__.get("_bus_lookup_cache")
        if cached is None:
            cached = {int(b): k for k, b in enumerate(self.case.bus[:, BUS_I])}
            object.__setattr__(self, "_bus_lookup_cache", cached)
        return cached

    def summary(self) -> str:
        return (
            f"{self.name}: {self.n_bus} buses, {self.n_branch} branches, {self.n_gen} generators, "
            f"{self.n_area} areas, {len(self.tie_branches)} tie-lines, {self.n_monitored} monitored, "
            f"{len(self.hvdc)} HVDC infeeds, {self.n_plant} plants"
        )
