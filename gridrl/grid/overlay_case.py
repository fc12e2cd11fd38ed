"""The case's buses and branches by row, through which the overlay's bus and branch references are resolved,
and the case's connectivity checks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from gridrl.grid.matpower import BR_STATUS, BUS_I, BUS_TYPE, F_BUS, ISOLATED_BUS_TYPE, T_BUS, MatpowerCase
from gridrl.grid.overlay_values import GridConfigError, as_number, expand_bus_list, is_list, short_repr


@dataclass(frozen=True)
class BusIndex:
    """The case's bus numbers (``numbers``: (n_bus,) BUS_I per row) and the row of each; ``where`` (the
    overlay) and ``case_path`` are named in messages."""

    where: str
    case_path: Path
    numbers: np.ndarray
    row_of: dict[int, int]

    @classmethod
    def of(cls, where: str, case_path: Path, case: MatpowerCase) -> BusIndex:
        numbers = case.bus[:, BUS_I].astype(int)
        return cls(where, case_path, numbers, {int(b): k for k, b in enumerate(numbers)})

    def rows(self, item: str, spec) -> np.ndarray:
        """The bus rows of the bus numbers and 'a-b' ranges ``spec`` (overlay key ``item``)."""
        rows = []
        for b in expand_bus_list(self.where, item, spec):
            if b not in self.row_of:
                raise GridConfigError(f"{self.where}: {item}: unknown bus {b} (not in {self.case_path.name})")
            rows.append(self.row_of[b])
        return np.asarray(rows, dtype=np.int64)


@dataclass(frozen=True)
class BranchIndex:
    """The case's branches by row: their end bus rows, whether each is in service, the rows of each
    (from_bus, to_bus) pair of bus numbers in case order (parallel circuits), and the active (not isolated)
    buses."""

    buses: BusIndex
    from_rows: np.ndarray
    to_rows: np.ndarray
    in_service: np.ndarray
    active_bus: np.ndarray
    rows_of_ends: dict[tuple[int, int], list[int]]

    @classmethod
    def of(cls, buses: BusIndex, case: MatpowerCase) -> BranchIndex:
        br = case.branch
        try:
            from_rows = np.array([buses.row_of[int(b)] for b in br[:, F_BUS]])
            to_rows = np.array([buses.row_of[int(b)] for b in br[:, T_BUS]])
        except KeyError as exc:
            raise GridConfigError(f"{buses.case_path}: a branch ends at unknown bus {exc.args[0]}") from None
        rows_of_ends: dict[tuple[int, int], list[int]] = {}
        for k in range(len(br)):
            rows_of_ends.setdefault((int(br[k, F_BUS]), int(br[k, T_BUS])), []).append(k)
        return cls(
            buses=buses,
            from_rows=from_rows,
            to_rows=to_rows,
            in_service=br[:, BR_STATUS] > 0,
            active_bus=case.bus[:, BUS_TYPE] != ISOLATED_BUS_TYPE,
            rows_of_ends=rows_of_ends,
        )

    @property
    def n_bus(self) -> int:
        return len(self.buses.numbers)

    def find(self, item: str, spec) -> tuple[int, int]:
        """(branch row, +1 or -1) of the branch ``spec`` = [from_bus, to_bus] or [from_bus, to_bus, circuit]
        (overlay key ``item``): -1 where it is written against the case's direction."""
        where = self.buses.where
        if not is_list(spec) or len(spec) not in (2, 3):
            raise GridConfigError(
                f"{where}: {item}: a branch is [from_bus, to_bus] or [from_bus, to_bus, circuit], "
                f"got {short_repr(spec)}"
            )
        f = as_number(where, f"{item}[0]", spec[0], integer=True)
        t = as_number(where, f"{item}[1]", spec[1], integer=True)
        circuit = as_number(where, f"{item}[2]", spec[2], integer=True, low=1) if len(spec) == 3 else 1
        for key, sign in (((f, t), 1), ((t, f), -1)):
            rows = self.rows_of_ends.get(key)
            if rows:
                if circuit > len(rows):
                    raise GridConfigError(f"{where}: {item}: branch {f}-{t} has no circuit {circuit}")
                return rows[circuit - 1], sign
        raise GridConfigError(
            f"{where}: {item}: unknown branch {f}-{t} (no such branch in {self.buses.case_path.name})"
        )

    def label(self, row: int) -> str:
        """'branch 2-30 (row 5 of mpc.branch)': the branch at ``row`` as messages name it."""
        numbers = self.buses.numbers
        return f"branch {numbers[self.from_rows[row]]}-{numbers[self.to_rows[row]]} (row {row + 1} of mpc.branch)"

    def off_main_island(self, in_service: np.ndarray) -> np.ndarray:
        """The active bus rows outside the main island (the one holding most active buses) when the branches
        ``in_service`` are."""
        n_bus = self.n_bus
        adjacency = coo_matrix(
            (np.ones(in_service.sum()), (self.from_rows[in_service], self.to_rows[in_service])), shape=(n_bus, n_bus)
        )
        _, labels = connected_components(adjacency, directed=False)
        main = np.bincount(labels[self.active_bus]).argmax()
        return np.flatnonzero(self.active_bus & (labels != main))

    def check_connected(self) -> None:
        """Refuse a case whose in-service branches leave active buses off the main island."""
        islanded = self.off_main_island(self.in_service)
        if len(islanded):
            raise GridConfigError(
                f"{self.buses.case_path}: the network is islanded: {len(islanded)} bus(es) are not connected to the "
                f"main island, e.g. bus {self.buses.numbers[islanded[:10]].tolist()}"
            )

    def cut_off(self, row: int) -> str:
        """'bus [30] would be cut off': the active buses outside the main island once ``row`` is out."""
        on = self.in_service.copy()
        on[row] = False
        cut = self.off_main_island(on)
        return f"bus {self.buses.numbers[cut[:10]].tolist()}{' ...' if len(cut) > 10 else ''} would be cut off"
