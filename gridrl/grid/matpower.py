"""Reader for MATPOWER ``.m`` case files (format version 2).

Only the numeric matrices are read (``baseMVA``, ``bus``, ``gen``, ``branch``, ``gencost``);
cell arrays such as ``bus_name`` are skipped. Errors are one line that starts with the file (and
line) at fault and names the block, row and column.

Besides the format, the reader checks what every later stage relies on: a finite positive
``baseMVA``; no NaN or Inf in ``bus``, ``gen``, ``branch``, ``gencost`` (except MATPOWER's
"no limit" ``QMAX = Inf`` / ``QMIN = -Inf``); positive integer, unique bus numbers; bus types in
{1, 2, 3, 4} with exactly one reference bus (type 3); integer bus numbers in ``gen`` and ``branch``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gridrl.errors import InputError

# MATPOWER column indices (0-based), see MATPOWER's caseformat.
BUS_I, BUS_TYPE, PD, QD, GS, BS, BUS_AREA, VM, VA, BASE_KV, ZONE, VMAX, VMIN = range(13)
GEN_BUS, PG, QG, QMAX, QMIN, VG, MBASE, GEN_STATUS, PMAX, PMIN = range(10)
F_BUS, T_BUS, BR_R, BR_X, BR_B, RATE_A, RATE_B, RATE_C, TAP, SHIFT, BR_STATUS = range(11)
REF_BUS_TYPE, ISOLATED_BUS_TYPE = 3, 4

PQ_BUS_TYPE, PV_BUS_TYPE = 1, 2
BUS_TYPES = (PQ_BUS_TYPE, PV_BUS_TYPE, REF_BUS_TYPE, ISOLATED_BUS_TYPE)

_MIN_COLUMNS = {"bus": VMIN + 1, "gen": PMIN + 1, "branch": BR_STATUS + 1}

# MATPOWER's column names (caseformat), for messages; OPF result columns included.
COLUMN_NAMES = {
    "bus": (
        "BUS_I",
        "BUS_TYPE",
        "PD",
        "QD",
        "GS",
        "BS",
        "BUS_AREA",
        "VM",
        "VA",
        "BASE_KV",
        "ZONE",
        "VMAX",
        "VMIN",
        "LAM_P",
        "LAM_Q",
        "MU_VMAX",
        "MU_VMIN",
    ),
    "gen": (
        "GEN_BUS",
        "PG",
        "QG",
        "QMAX",
        "QMIN",
        "VG",
        "MBASE",
        "GEN_STATUS",
        "PMAX",
        "PMIN",
        "PC1",
        "PC2",
        "QC1MIN",
        "QC1MAX",
        "QC2MIN",
        "QC2MAX",
        "RAMP_AGC",
        "RAMP_10",
        "RAMP_30",
        "RAMP_Q",
        "APF",
        "MU_PMAX",
        "MU_PMIN",
        "MU_QMAX",
        "MU_QMIN",
    ),
    "branch": (
        "F_BUS",
        "T_BUS",
        "BR_R",
        "BR_X",
        "BR_B",
        "RATE_A",
        "RATE_B",
        "RATE_C",
        "TAP",
        "SHIFT",
        "BR_STATUS",
        "ANGMIN",
        "ANGMAX",
        "PF",
        "QF",
        "PT",
        "QT",
        "MU_SF",
        "MU_ST",
        "MU_ANGMIN",
        "MU_ANGMAX",
    ),
    "gencost": ("MODEL", "STARTUP", "SHUTDOWN", "NCOST"),
}
_CHECKED_BLOCKS = ("bus", "gen", "branch", "gencost")  # no NaN / Inf allowed in these
# MATPOWER writes an absent reactive limit as QMAX = Inf, QMIN = -Inf: the only infinities accepted.
_ALLOWED_INF = {("gen", QMAX): 1.0, ("gen", QMIN): -1.0}


def branch_admittances(branch: np.ndarray, in_service: np.ndarray | None = None) -> tuple:
    """MATPOWER's branch model: (Yff, Yft, Ytf, Ytt), each (n_branch,) complex per unit, from the case's
    ``branch`` rows (R, X, B, TAP, SHIFT); with ``in_service`` (bool per branch) the others are zero."""
    on = np.ones(len(branch), dtype=bool) if in_service is None else np.asarray(in_service, dtype=bool)
    ys = np.where(on, 1.0 / (branch[:, BR_R] + 1j * branch[:, BR_X]), 0.0)
    tap = np.where(branch[:, TAP] == 0, 1.0, branch[:, TAP]) * np.exp(1j * np.deg2rad(branch[:, SHIFT]))
    ytt = ys + 0.5j * np.where(on, branch[:, BR_B], 0.0)
    return ytt / (tap * np.conj(tap)), -ys / np.conj(tap), -ys / tap, ytt


def column_name(block: str, col: int) -> str:
    """``"PMAX"`` for ``("gen", 8)``; ``"COST[2]"`` for gencost's cost columns; else ``"column 31"``."""
    names = COLUMN_NAMES.get(block, ())
    if col < len(names):
        return names[col]
    if block == "gencost":
        return f"COST[{col - len(names) + 1}]"
    return f"column {col + 1}"


def _one_line(message: str) -> str:
    return re.sub(r"\s*\n\s*", " ", str(message)).strip()


class CaseFormatError(InputError):
    """A MATPOWER case file that cannot be read or is unusable; the one-line message starts with the
    file (and line) and names the block, row and column at fault."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


@dataclass(frozen=True)
class MatpowerCase:
    """The numeric content of a MATPOWER case, rows in the file's order.

    Attributes:
        path: the file read.
        base_mva: system base (MVA).
        bus: (n_bus, >=13) bus matrix. gen: (n_gen, >=10). branch: (n_branch, >=11).
        gencost: (n_gen, k) cost matrix or None when the file has none.
    """

    path: Path
    base_mva: float
    bus: np.ndarray
    gen: np.ndarray
    branch: np.ndarray
    gencost: np.ndarray | None


_ASSIGN = re.compile(r"^\s*mpc\.(\w+)\s*=\s*(.*)$")


def _strip_comment(line: str) -> str:
    # MATPOWER numeric blocks never contain quoted '%'; strings only appear in cell arrays.
    return line.split("%", 1)[0]


def read_matpower(path: str | Path) -> MatpowerCase:
    """Read a MATPOWER version-2 ``.m`` file.

    Raises:
        FileNotFoundError: no such file.
        CaseFormatError: a block is missing, unterminated, ragged or holds a non-number.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MATPOWER case file not found: {path}")
    lines = path.read_text(errors="replace").splitlines()
    scalars: dict[str, float] = {}
    matrices: dict[str, np.ndarray] = {}
    row_lines: dict[str, list[int]] = {}
    i = 0
    while i < len(lines):
        match = _ASSIGN.match(_strip_comment(lines[i]))
        i += 1
        if not match:
            continue
        name, rhs = match.group(1), match.group(2).strip()
        if rhs.startswith("{"):  # cell array (names, fuels): skip to its end
            while "}" not in rhs and i < len(lines):
                rhs = _strip_comment(lines[i])
                i += 1
            continue
        if not rhs.startswith("["):
            value = rhs.rstrip(";").strip().strip("'\"")
            try:
                scalars[name] = float(value)
            except ValueError:
                pass  # e.g. mpc.version = '2' is kept only if numeric
            continue
        start_line = i
        body = [rhs[1:]]
        while "]" not in body[-1]:
            if i >= len(lines):
                raise CaseFormatError(f"{path}:{start_line}: mpc.{name} = [ is never closed with ']'")
            if _ASSIGN.match(_strip_comment(lines[i])):
                raise CaseFormatError(
                    f"{path}:{start_line}: mpc.{name} = [ is never closed with ']' "
                    f"(line {i + 1} starts a new assignment)"
                )
            body.append(_strip_comment(lines[i]))
            i += 1
        body[-1] = body[-1].split("]", 1)[0]
        matrices[name], row_lines[name] = _parse_matrix(path, name, start_line, body)
    if "baseMVA" not in scalars:
        raise CaseFormatError(f"{path}: no numeric 'mpc.baseMVA = ...;' assignment found")
    base_mva = scalars["baseMVA"]
    if not (np.isfinite(base_mva) and base_mva > 0):
        raise CaseFormatError(f"{path}: mpc.baseMVA must be a finite number > 0, got {base_mva!r}")
    for block in ("bus", "gen", "branch"):
        if block not in matrices:
            raise CaseFormatError(f"{path}: no 'mpc.{block} = [...]' block found")
        m = matrices[block]
        if m.shape[0] == 0:
            raise CaseFormatError(f"{path}: mpc.{block} is empty")
        if m.shape[1] < _MIN_COLUMNS[block]:
            raise CaseFormatError(
                f"{path}: mpc.{block} has {m.shape[1]} columns, MATPOWER needs at least {_MIN_COLUMNS[block]}"
            )
    gencost = matrices.get("gencost")
    if gencost is not None and gencost.shape[0] < matrices["gen"].shape[0]:
        raise CaseFormatError(
            f"{path}: mpc.gencost has {gencost.shape[0]} rows for {matrices['gen'].shape[0]} generators"
        )
    for block in _CHECKED_BLOCKS:
        if block in matrices and matrices[block].size:
            _check_finite(path, block, matrices[block], row_lines[block])
    _check_buses(path, matrices, row_lines)
    return MatpowerCase(
        path=path.resolve(),
        base_mva=base_mva,
        bus=matrices["bus"],
        gen=matrices["gen"],
        branch=matrices["branch"],
        gencost=gencost,
    )


def _at(path: Path, lines: list[int], row: int) -> str:
    return f"{path}:{lines[row]}" if row < len(lines) else str(path)


def _check_finite(path: Path, block: str, m: np.ndarray, lines: list[int]) -> None:
    bad = ~np.isfinite(m)
    for (b, col), sign in _ALLOWED_INF.items():
        if b == block and col < m.shape[1]:
            bad[:, col] &= ~(np.isinf(m[:, col]) & (np.sign(m[:, col]) == sign))
    if bad.any():
        row, col = (int(k) for k in np.argwhere(bad)[0])
        extra = f" ({int(bad.sum()) - 1} more)" if bad.sum() > 1 else ""
        raise CaseFormatError(
            f"{_at(path, lines, row)}: mpc.{block} row {row + 1}, column {col + 1} ({column_name(block, col)}) "
            f"is {float(m[row, col])!r}{extra}: NaN and Inf are not allowed (only gen QMAX = Inf / QMIN = -Inf)"
        )


def _check_integer_column(path: Path, block: str, m: np.ndarray, lines: list[int], col: int, what: str) -> None:
    values = m[:, col]
    bad = np.flatnonzero((values != np.round(values)) | (values <= 0))
    if len(bad):
        row = int(bad[0])
        raise CaseFormatError(
            f"{_at(path, lines, row)}: mpc.{block} row {row + 1}, column {col + 1} "
            f"({column_name(block, col)}): {what} must be a positive integer, got {float(values[row])!r}"
        )


def _check_buses(path: Path, matrices: dict[str, np.ndarray], row_lines: dict[str, list[int]]) -> None:
    """Bus numbers, bus types and the single reference bus."""
    bus, lines = matrices["bus"], row_lines["bus"]
    _check_integer_column(path, "bus", bus, lines, BUS_I, "a bus number")
    _check_integer_column(path, "gen", matrices["gen"], row_lines["gen"], GEN_BUS, "a bus number")
    for col in (F_BUS, T_BUS):
        _check_integer_column(path, "branch", matrices["branch"], row_lines["branch"], col, "a bus number")
    numbers = bus[:, BUS_I].astype(np.int64)
    unique, counts = np.unique(numbers, return_counts=True)
    if np.any(counts > 1):
        dup = unique[counts > 1]
        rows = np.flatnonzero(numbers == dup[0]) + 1
        raise CaseFormatError(
            f"{_at(path, lines, int(rows[1]) - 1)}: mpc.bus: duplicate bus number(s) {dup[:10].tolist()}"
            f"{' ...' if len(dup) > 10 else ''} (bus {int(dup[0])} is in rows {rows.tolist()}); bus numbers "
            "(BUS_I) must be unique"
        )
    types = bus[:, BUS_TYPE]
    bad = np.flatnonzero(~np.isin(types, BUS_TYPES))
    if len(bad):
        row = int(bad[0])
        raise CaseFormatError(
            f"{_at(path, lines, row)}: mpc.bus row {row + 1} (bus {int(numbers[row])}), column {BUS_TYPE + 1} "
            f"(BUS_TYPE): {float(types[row]):g} is not a bus type; use 1 (PQ), 2 (PV), 3 (reference) or 4 (isolated)"
        )
    ref = np.flatnonzero(types == REF_BUS_TYPE)
    if len(ref) == 0:
        raise CaseFormatError(
            f"{path}: mpc.bus has no reference bus (BUS_TYPE 3); exactly one is needed "
            "(the slack of the power flow and the angle reference)"
        )
    if len(ref) > 1:
        raise CaseFormatError(
            f"{_at(path, lines, int(ref[1]))}: mpc.bus has {len(ref)} reference buses (BUS_TYPE 3): buses "
            f"{numbers[ref[:10]].tolist()}; exactly one is needed (make the others type 2, PV)"
        )


def _parse_matrix(path: Path, name: str, first_line: int, body: list[str]) -> tuple[np.ndarray, list[int]]:
    rows: list[list[float]] = []
    row_lines: list[int] = []
    for offset, text in enumerate(body):
        for row_text in text.split(";"):
            tokens = row_text.replace(",", " ").split()
            if not tokens:
                continue
            try:
                rows.append([float(tok) for tok in tokens])
                row_lines.append(first_line + offset)
            except ValueError as exc:
                raise CaseFormatError(
                    f"{path}:{first_line + offset}: mpc.{name} holds a non-number in row {len(rows) + 1}: {exc}"
                ) from None
    if not rows:
        return np.zeros((0, 0)), row_lines
    widths = [len(r) for r in rows]
    if len(set(widths)) != 1:
        usual = max(set(widths), key=widths.count)  # the width most rows have
        bad = next(k for k, w in enumerate(widths) if w != usual)
        raise CaseFormatError(
            f"{path}:{row_lines[bad]}: mpc.{name} row {bad + 1} has {widths[bad]} columns, the other rows have {usual}"
        )
    return np.asarray(rows, dtype=np.float64), row_lines
