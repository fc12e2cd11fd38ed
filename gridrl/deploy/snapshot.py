"""``Snapshot``: one post-disturbance operating point as the decider takes it, checked field by field
(``SnapshotError`` names the field, the rows and the values)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from gridrl.errors import InputError
from gridrl.grid import Grid
from gridrl.powerflow import PowerFlowInputs
from gridrl.scenarios.problem import LIMIT_TOLERANCE_MW

#: the snapshot's array fields, each converted to float64 on construction
ARRAY_FIELDS = ("gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw")


class SnapshotError(InputError):
    """A snapshot with a missing field, a wrong shape, type or value (non-finite, outside the unit
    limits, not a branch row). The message is one line naming the field, the rows and the values."""


def _rows_and_values(value: np.ndarray, rows: np.ndarray) -> str:
    """'rows [3, 7] (values [nan, inf])': the first ten rows at fault and their values, for a message."""
    return f"rows {rows[:10].tolist()} (values {np.round(value[rows[:10]], 6).tolist()})"


def _as_array(name: str, value) -> np.ndarray:
    """A snapshot field as float64: tensors, lists, integer and float arrays convert (losslessly);
    strings, booleans, complex numbers and objects are refused."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as err:  # ragged lists
        raise SnapshotError(f"snapshot.{name} is not a numeric array ({type(value).__name__}: {err})") from None
    if array.dtype.kind not in "iuf":
        raise SnapshotError(
            f"snapshot.{name} has dtype {array.dtype} ({type(value).__name__}); it needs real numbers (float or int)"
        )
    return array.astype(np.float64, copy=False)


def _as_outage(value) -> int:
    """branch_outage as an int: an integral number (2 or 2.0, a one-element array or tensor); a bool, a
    fraction (2.7), a non-finite value or a non-number is refused instead of truncated."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if array.size != 1:
        raise SnapshotError(
            f"snapshot.branch_outage must be one branch row or -1, got {array.size} values "
            f"{array.reshape(-1)[:10].tolist()}"
        )
    item = array.reshape(-1)[0]
    if array.dtype.kind == "b":
        raise SnapshotError(f"snapshot.branch_outage={bool(item)!r} is a bool, not a branch row or -1")
    if array.dtype.kind in "iu":
        return int(item)
    if array.dtype.kind != "f":
        raise SnapshotError(f"snapshot.branch_outage={item!r} has dtype {array.dtype}, not an integer branch row")
    if not np.isfinite(item) or item != np.round(item):
        raise SnapshotError(
            f"snapshot.branch_outage={float(item)!r} is not an integer branch row (refusing to truncate it)"
        )
    return int(item)


@dataclass
class Snapshot:
    """One post-disturbance operating point, arrays in the case file's row order.

    gen_setpoint_mw: (n_gen,) setpoints before the correction; load_p_mw, load_q_mvar: (n_load,)
    demand; hvdc_p_mw: (n_hvdc,) what each HVDC infeed still delivers; branch_outage: branch row out
    of service or -1 (any branch, monitored ones included: they trip too).

    Lists, tensors and integer arrays become float64 arrays and an integral float outage (2.0) an
    int, on construction; anything lossy or of the wrong type raises ``SnapshotError``. ``validate``
    checks the values against a grid.
    """

    gen_setpoint_mw: np.ndarray
    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    hvdc_p_mw: np.ndarray
    branch_outage: int = -1

    def __post_init__(self):
        self._normalize()

    def _normalize(self) -> None:
        for name in ARRAY_FIELDS:
            setattr(self, name, _as_array(name, getattr(self, name)))
        self.branch_outage = _as_outage(self.branch_outage)

    @classmethod
    def from_mapping(cls, data: Mapping) -> Snapshot:
        """From a dict or a dataset row (TensorDict) holding the fields by their names."""
        get = lambda k: data[k] if k in data.keys() else None  # noqa: E731
        values = {k: get(k) for k in ARRAY_FIELDS}
        missing = [k for k, v in values.items() if v is None]
        if missing:
            raise SnapshotError(f"snapshot is missing {missing} (has {sorted(map(str, data.keys()))})")
        outage = get("branch_outage")
        return cls(**values, branch_outage=-1 if outage is None else outage)

    @classmethod
    def from_batch(cls, batch, i: int) -> Snapshot:
        """Row ``i`` of a ``SnapshotBatch`` (``SnapshotSampler.sample``'s): the setpoints before the re-dispatch,
        the loads, the HVDC infeeds after the block and the outage."""
        return cls(
            gen_setpoint_mw=batch.gen_setpoint_mw[i],
            load_p_mw=batch.load_p_mw[i],
            load_q_mvar=batch.load_q_mvar[i],
            hvdc_p_mw=batch.hvdc_p_mw[i],
            branch_outage=int(batch.branch_outage[i]),
        )

    def validate(self, grid: Grid) -> None:
        """Refuse (``SnapshotError``) what is not an operating point of ``grid``: a wrong shape, a
        non-finite value, an in-service unit's setpoint outside [Pmin, Pmax] (``LIMIT_TOLERANCE_MW`` of
        round-off allowed) or an out-of-service unit's not 0, a branch_outage that is not a branch row
        or -1. Negative demand is allowed (MATPOWER loads can be negative)."""
        self._normalize()  # fields may have been replaced since construction
        expected = {
            "gen_setpoint_mw": grid.n_gen,
            "load_p_mw": grid.n_load,
            "load_q_mvar": grid.n_load,
            "hvdc_p_mw": len(grid.hvdc),
        }
        for name, size in expected.items():
            value = getattr(self, name)
            if value.shape != (size,):
                raise SnapshotError(f"snapshot.{name} has shape {value.shape}, grid {grid.name!r} needs ({size},)")
            bad = np.flatnonzero(~np.isfinite(value))
            if len(bad):
                raise SnapshotError(
                    f"snapshot.{name} is not finite at {_rows_and_values(value, bad)}; refusing to decide on it"
                )
        sp, on = self.gen_setpoint_mw, grid.gen_in_service
        p_min, p_max = grid.gen_p_min_mw, grid.gen_p_max_mw
        outside = np.flatnonzero(grid.units_outside_limits(sp))
        if len(outside):
            limits = np.c_[p_min[outside[:10]], p_max[outside[:10]]].round(6).tolist()
            raise SnapshotError(
                f"snapshot.gen_setpoint_mw is outside [Pmin, Pmax] of grid {grid.name!r} at "
                f"{_rows_and_values(sp, outside)} (limits {limits}); refusing to decide on it"
            )
        off = np.flatnonzero(~on & (np.abs(sp) > LIMIT_TOLERANCE_MW))
        if len(off):
            raise SnapshotError(
                f"snapshot.gen_setpoint_mw is nonzero for out-of-service units of grid {grid.name!r} "
                f"at {_rows_and_values(sp, off)}; refusing to decide on it"
            )
        if not -1 <= self.branch_outage < grid.n_branch:
            raise SnapshotError(
                f"snapshot.branch_outage={self.branch_outage} is not a branch row of {grid.name!r} "
                f"(0..{grid.n_branch - 1}) or -1"
            )

    def inputs(self, gen_p_mw: np.ndarray | None = None, shed_mw: np.ndarray | None = None) -> PowerFlowInputs:
        """Power-flow inputs, one row per setpoint row (default: the snapshot's own setpoints)."""
        gen = self.gen_setpoint_mw[None] if gen_p_mw is None else np.atleast_2d(gen_p_mw)
        n = gen.shape[0]
        load = np.repeat(self.load_p_mw[None], n, axis=0)
        if shed_mw is not None:
            load = load - shed_mw
        return PowerFlowInputs(
            load_p_mw=load,
            load_q_mvar=np.repeat(self.load_q_mvar[None], n, axis=0),
            gen_p_mw=gen,
            hvdc_p_mw=np.repeat(self.hvdc_p_mw[None], n, axis=0),
            branch_outage=np.full(n, int(self.branch_outage), dtype=np.int64),
        )
