"""The re-dispatch oracle's linear program: the layout of its variables (``LPLayout``) and the LP of
one set of units and loads on HiGHS (``LinearProgram``), warm-started round after round, its limit
rows added lazily."""

from __future__ import annotations

import os
from dataclasses import dataclass

import highspy
import numpy as np

INF = highspy.kHighsInf


@dataclass(frozen=True)
class LPLayout:
    """Where the LP's variables sit in a solution vector: ``[up, down, shed, s]``.

    ``up``, ``down``: MW each of ``n_gen`` units moves up, down (both >= 0); ``shed``: MW shed at
    each of ``n_load`` controllable loads; ``s``: the imbalance left to primary response (MW; 0 in
    restoration), the last variable. ``moves``: every variable but ``s`` (the MW moved, bounded in
    total by the LP's first row); ``units``: ``up`` and ``down`` together.
    """

    n_gen: int
    n_load: int

    @property
    def n_var(self) -> int:
        return 2 * self.n_gen + self.n_load + 1

    @property
    def up(self) -> slice:
        return slice(0, self.n_gen)

    @property
    def down(self) -> slice:
        return slice(self.n_gen, 2 * self.n_gen)

    @property
    def units(self) -> slice:
        return slice(0, 2 * self.n_gen)

    @property
    def shed(self) -> slice:
        return slice(2 * self.n_gen, 2 * self.n_gen + self.n_load)

    @property
    def s(self) -> int:
        return self.n_var - 1

    @property
    def moves(self) -> slice:
        return slice(0, self.n_var - 1)

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(up, down, shed, s) of a solution ``x`` (n_var,)."""
        return x[self.up], x[self.down], x[self.shed], x[self.s]

    def stack(self, up: np.ndarray, down: np.ndarray, shed: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Coefficients per variable, (..., n_var), from the parts' (..., n_gen), (..., n_gen),
        (..., n_load) and (..., 1) columns."""
        return np.concatenate([up, down, shed, s], axis=-1)


def new_highs() -> highspy.Highs:
    """A silent HiGHS instance (the library prints its banner on the first construction in a process:
    that one is constructed with stdout redirected)."""
    global _BANNER_DONE
    if _BANNER_DONE:
        h = highspy.Highs()
    else:
        try:
            fd = os.dup(1)
        except OSError:
            fd = -1
        try:
            if fd >= 0:
                with open(os.devnull, "w") as null:
                    os.dup2(null.fileno(), 1)
            h = highspy.Highs()
        finally:
            if fd >= 0:
                os.dup2(fd, 1)
                os.close(fd)
        _BANNER_DONE = True
    h.setOptionValue("output_flag", False)
    h.setOptionValue("log_to_console", False)
    h.setOptionValue("presolve", "off")  # small LPs, warm-started: presolve costs more than it saves
    h.setOptionValue("solver", "simplex")
    h.setOptionValue("threads", 1)
    return h


_BANNER_DONE = False


class LinearProgram:
    """The LP of one set of units and loads (its variables: ``layout``, see ``LPLayout``).

    Rows (row-wise): 0 the total movement (coefficients 1 on ``layout.moves``), 1 the power balance
    (coefficients 1 - loss factor), then the monitored-limit rows added lazily (``rows_in``: the
    monitored index of each). A round's costs, bounds and balance row are passed as one model (numpy
    arrays straight to HiGHS: one call, not one per changed coefficient) with the last round's basis
    (``setBasis``: a warm start); rows found violated within a round are added to the solved model
    (HiGHS keeps its basis). ``reset`` forgets the rows and the basis, so that each snapshot starts
    from the same state.
    """

    def __init__(self, layout: LPLayout):
        self.layout = layout
        self.n_var = n_var = layout.n_var
        self.cols = np.arange(n_var, dtype=np.int32)
        self.trust_index = self.cols[layout.moves]
        self.no_integrality = np.zeros(n_var, dtype=np.int32)  # all continuous
        self.h = new_highs()
        self.reset()

    def reset(self) -> None:
        self.h.clearSolver()
        self.rows_in: list[int] = []
        self.row_index: list[np.ndarray] = []  # the flow rows' nonzero columns and values
        self.row_value: list[np.ndarray] = []
        self.row_lower = np.zeros(0)
        self.row_upper = np.zeros(0)
        self.basis = None

    def set_round(self, cost, balance, rhs, lower, upper, total_max, flow_lower, flow_upper) -> None:
        """A new round's costs, bounds, power-balance row, bound on the total movement and bounds of
        the flow rows (``flow_lower``, ``flow_upper``: per monitored element)."""
        n, n_moves, n_flow = self.n_var, len(self.trust_index), len(self.rows_in)
        if n_flow:
            idx = np.asarray(self.rows_in)
            self.row_lower, self.row_upper = flow_lower[idx], flow_upper[idx]
        lengths = np.array([n_moves, n] + [len(i) for i in self.row_index], dtype=np.int32)
        start = np.zeros(len(lengths), dtype=np.int32)
        np.cumsum(lengths[:-1], out=start[1:])
        index = np.concatenate([self.trust_index, self.cols] + self.row_index)
        value = np.concatenate([np.ones(n_moves), balance] + self.row_value)
        row_lower = np.concatenate([[-INF, rhs], self.row_lower])
        row_upper = np.concatenate([[total_max, rhs], self.row_upper])
        self.h.passModel(
            n, 2 + n_flow, len(index), 2, 1, 0.0,  # row-wise matrix, minimise, no offset
            cost, lower, upper, row_lower, row_upper, start, index, value, self.no_integrality,
        )  # fmt: skip
        if self.basis is not None:
            self.h.setBasis(self.basis)

    def add_rows(self, new: np.ndarray, coefficients: np.ndarray, lower, upper) -> None:
        """Add monitored rows ``new`` with dense (n_new, n_var) ``coefficients``."""
        nz = coefficients != 0.0
        counts = nz.sum(axis=1)
        starts = np.zeros(len(new), dtype=np.int32)
        np.cumsum(counts[:-1], out=starts[1:])
        index = np.nonzero(nz)[1].astype(np.int32)
        values = coefficients[nz]
        self.h.addRows(len(new), lower[new], upper[new], len(index), starts, index, values)
        self.rows_in.extend(int(i) for i in new)
        ends = starts + counts
        self.row_index.extend(index[s:e] for s, e in zip(starts, ends))
        self.row_value.extend(values[s:e] for s, e in zip(starts, ends))
        self.row_lower = np.concatenate([self.row_lower, lower[new]])
        self.row_upper = np.concatenate([self.row_upper, upper[new]])

    def run(self):
        """Solve: (the solution (n_var,), "") or (None, HiGHS's model status)."""
        h = self.h
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            self.basis = None
            return None, h.modelStatusToString(status)
        self.basis = h.getBasis()
        return np.asarray(h.getSolution().col_value), ""
