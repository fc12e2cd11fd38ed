"""Reader for MATPOWER ``.m`` case files (format version 2).

Only the numeric matrices are read (``baseMVA``, ``bus``, ``gen``, ``branch``, ``gencost``);
cell arrays such as ``bus_name`` are skipped. Errors name the file and the line at fault.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# MATPOWER column indices (0-based), see MATPOWER's caseformat.
BUS_I, BUS_TYPE, PD, QD, GS, BS, BUS_AREA, VM, VA, BASE_KV, ZONE, VMAX, VMIN = range(13)
GEN_BUS, PG, QG, QMAX, QMIN, VG, MBASE, GEN_STATUS, PMAX, PMIN = range(10)
F_BUS, T_BUS, BR_R, BR_X, BR_B, RATE_A, RATE_B, RATE_C, TAP, SHIFT, BR_STATUS = range(11)
REF_BUS_TYPE, ISOLATED_BUS_TYPE = 3, 4

_MIN_COLUMNS = {"bus": VMIN + 1, "gen": PMIN + 1, "branch": BR_STATUS + 1}


class CaseFormatError(ValueError):
    """A MATPOWER case file that cannot be read; the message names the file and line."""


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
                raise CaseFormatError(f"{path}:{start_line}: mpc.{name} = [ is never closed with ']' "
                                      f"(line {i + 1} starts a new assignment)")
            body.append(_strip_comment(lines[i]))
            i += 1
        body[-1] = body[-1].split("]", 1)[0]
        matrices[name] = _parse_matrix(path, name, start_line, body)
    if "baseMVA" not in scalars:
        raise CaseFormatError(f"{path}: no numeric 'mpc.baseMVA = ...;' assignment found")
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
    return MatpowerCase(
        path=path.resolve(),
        base_mva=scalars["baseMVA"],
        bus=matrices["bus"],
        gen=matrices["gen"],
        branch=matrices["branch"],
        gencost=gencost,
    )


def _parse_matrix(path: Path, name: str, first_line: int, body: list[str]) -> np.ndarray:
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
        return np.zeros((0, 0))
    widths = [len(r) for r in rows]
    if len(set(widths)) != 1:
        usual = max(set(widths), key=widths.count)  # the width most rows have
        bad = next(k for k, w in enumerate(widths) if w != usual)
        raise CaseFormatError(
            f"{path}:{row_lines[bad]}: mpc.{name} row {bad + 1} has {widths[bad]} columns, the other rows have {usual}"
        )
    return np.asarray(rows, dtype=np.float64)
