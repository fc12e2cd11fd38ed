"""A dataset's fields as flat arrays: the inputs and benchmark labels of a solved ``SnapshotBatch``,
the oracle's and the AC-OPF optimum's labels of some of its rows, and a stored solved state read
back as a ``PowerFlowResult``."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from gridrl.powerflow import PowerFlowResult
from gridrl.scenarios.dataset_config import DatasetConfigError
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotBatch

#: fields of a stored solved state (``DatasetConfig.store_states``)
STATE_FIELDS = (
    "bus_vm_pu",
    "bus_va_deg",
    "bus_p_inj_mw",
    "bus_q_inj_mvar",
    "branch_p_from_mw",
    "branch_q_from_mvar",
    "branch_p_to_mw",
    "branch_q_to_mvar",
    "gen_p_mw",
    "gen_q_mvar",
)
#: float fields of a stored solved state (plus its ``converged`` flag)
RESULT_FIELDS = STATE_FIELDS + ("loss_mw", "primary_response_mw", "freq_dev_hz")
#: the fields of each extra label, ``oracle_arrays``'s and ``optimum_arrays``'s: name -> (dtype, the grid's size
#: of a row's vector, None for a scalar)
LABEL_FIELDS = {
    "oracle": {
        "feasible": (bool, None),
        "loss_mw": (np.float64, None),
        "freq_dev_hz": (np.float64, None),
        "overflow_count": (np.int64, None),
        "solve_ms": (np.float64, None),
        "iterations": (np.int64, None),
        "gen_setpoint_mw": (np.float64, "n_gen"),
        "shed_mw": (np.float64, "n_load"),
    },
    "optimum": {
        "feasible": (bool, None),
        "loss_mw": (np.float64, None),
        "gen_setpoint_mw": (np.float64, "n_gen"),
        "imbalance_mw": (np.float64, None),
        "solve_ms": (np.float64, None),
        "shed_mw": (np.float64, "n_load"),
    },
}
#: fields of ``test["optimum"]``, as ``ACOptimum.solve_batch`` returns them
OPTIMUM_FIELDS = tuple(LABEL_FIELDS["optimum"])
#: the value a label's field holds in a row the label was not computed for (its ``labelled`` flag False)
UNLABELLED_FILL = {np.dtype(bool): False, np.dtype(np.float64): np.nan, np.dtype(np.int64): -1}
#: wall-clock timings stored in a dataset: the only leaves that differ between identical runs
TIMING_LEAVES = (("oracle", "solve_ms"), ("optimum", "solve_ms"))

#: a dataset's fields as flat arrays: nested key (a tuple) -> (N, ...) array
Arrays = dict[tuple[str, ...], np.ndarray]


def to_tensordict(arrays: Arrays, n: int) -> TensorDict:
    """A TensorDict with batch size [n] holding ``arrays`` (nested keys make nested TensorDicts)."""
    td = TensorDict({}, batch_size=[n])
    for key, value in arrays.items():
        td.set(key, torch.from_numpy(np.ascontiguousarray(value)))
    return td


def batch_arrays(problem: ControlProblem, batch: SnapshotBatch, store_states: bool = False) -> Arrays:
    """Inputs and benchmark labels of a solved ``SnapshotBatch`` (the fields of every dataset row)."""
    f64, f32, i64 = np.float64, np.float32, np.int64
    out: Arrays = {
        ("load_p_mw",): batch.load_p_mw.astype(f64),
        ("load_q_mvar",): batch.load_q_mvar.astype(f64),
        ("gen_setpoint_mw",): batch.gen_setpoint_mw.astype(f64),
        ("pre_hvdc_p_mw",): batch.pre_hvdc_p_mw.astype(f64),
        ("hvdc_p_mw",): batch.hvdc_p_mw.astype(f64),
        ("branch_outage",): batch.branch_outage.astype(i64),
        ("blocked_hvdc",): batch.blocked_hvdc.astype(i64),
        ("blocked_poles",): batch.blocked_poles.astype(i64),
        ("lost_mw",): batch.lost_mw.astype(f64),
        ("pre", "converged"): batch.pre.converged.astype(bool),
        ("pre", "monitored_flow_mw"): problem.monitored_flow_mw(batch.pre).astype(f32),
        ("pre", "overflow_count"): problem.overflow_count(batch.pre).astype(i64),
    }
    for name, res in (("post", batch.post), ("benchmark", batch.benchmark)):
        out[name, "converged"] = res.converged.astype(bool)
        out[name, "loss_mw"] = res.loss_mw.astype(f64)
        out[name, "primary_response_mw"] = res.primary_response_mw.astype(f64)
        out[name, "freq_dev_hz"] = res.freq_dev_hz.astype(f64)
        out[name, "monitored_flow_mw"] = problem.monitored_flow_mw(res).astype(f32)
        out[name, "overflow_count"] = problem.overflow_count(res).astype(i64)
        if name == "post" and store_states:
            out.update({(name, k): getattr(res, k).astype(f32) for k in STATE_FIELDS})
    out["benchmark", "gen_setpoint_mw"] = batch.benchmark_setpoint_mw.astype(f64)
    return out


def batch_to_tensordict(
    problem: ControlProblem, batch: SnapshotBatch, oracle: RedispatchOracle | None = None, store_states: bool = False
) -> TensorDict:
    """Inputs and benchmark labels of a solved ``SnapshotBatch`` as a TensorDict with batch size [N]
    (and, given an ``oracle``, its labels of every row under "oracle")."""
    n = len(batch.lost_mw)
    arrays = batch_arrays(problem, batch, store_states)
    if oracle is not None:
        arrays.update({("oracle",) + k: v for k, v in oracle_arrays(problem, oracle, batch, np.arange(n)).items()})
    return to_tensordict(arrays, n)


def oracle_arrays(problem: ControlProblem, oracle: RedispatchOracle, batch: SnapshotBatch, rows: np.ndarray) -> Arrays:
    """The re-dispatch oracle's labels of ``batch`` rows ``rows`` (leading dim len(rows))."""
    inputs = batch.post_inputs()
    results = [oracle.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))) for i in rows]
    n_gen, n_load = problem.grid.n_gen, problem.grid.n_load
    return {
        ("feasible",): np.array([r.feasible for r in results], dtype=bool),
        ("loss_mw",): np.array([r.loss_mw for r in results], dtype=np.float64),
        ("freq_dev_hz",): np.array([float(r.result.freq_dev_hz[0]) for r in results], dtype=np.float64),
        ("overflow_count",): np.array([int(problem.overflow_count(r.result)[0]) for r in results], dtype=np.int64),
        ("solve_ms",): np.array([r.solve_ms for r in results], dtype=np.float64),
        ("iterations",): np.array([r.iterations for r in results], dtype=np.int64),
        ("gen_setpoint_mw",): np.array([r.gen_setpoint_mw for r in results], dtype=np.float64).reshape(-1, n_gen),
        ("shed_mw",): np.array([r.shed_mw for r in results], dtype=np.float64).reshape(-1, n_load),
    }


def label_fields(problem: ControlProblem, name: str) -> dict[tuple[str, ...], tuple[type, tuple[int, ...]]]:
    """The fields of label ``name`` (``LABEL_FIELDS``): key -> (dtype, shape of one row) on ``problem``'s grid."""
    g = problem.grid
    return {(k,): (dtype, (getattr(g, dim),) if dim else ()) for k, (dtype, dim) in LABEL_FIELDS[name].items()}


def label_arrays(problem: ControlProblem, name: str, labelled: np.ndarray, solved: Arrays | None) -> Arrays:
    """Label ``name``'s fields (``label_fields``) of ``len(labelled)`` rows and their ``labelled`` flag: ``solved``
    (the label's arrays of the ``labelled`` rows, from ``oracle_arrays`` or ``optimum_arrays``; None for none) in
    those rows, ``UNLABELLED_FILL`` in the others."""
    fields = label_fields(problem, name)
    out: Arrays = {
        key: np.full((len(labelled),) + shape, UNLABELLED_FILL[np.dtype(dtype)], dtype=dtype)
        for key, (dtype, shape) in fields.items()
    }
    if solved is not None:
        if set(solved) != set(fields):
            raise ValueError(f"{name} labels: fields {sorted(solved)}, expected {sorted(fields)}")
        for key, value in solved.items():
            out[key][labelled] = value
    out["labelled",] = np.asarray(labelled, dtype=bool)
    return out


def label_mask(split: TensorDict, name: str) -> np.ndarray:
    """(N,) bool: the rows of ``split`` that label ``name`` ("oracle", "optimum") was computed for (its
    ``labelled`` flag; every row of a split stored without one)."""
    labelled = split.get((name, "labelled"), None)
    return np.ones(split.batch_size[0], dtype=bool) if labelled is None else labelled.numpy().astype(bool)


def labelled_overflow_counts(split: TensorDict) -> tuple[str, np.ndarray]:
    """Table III's row of a split's oracle labels: its name ("Oracle", with the number of rows where the label
    covers only some) and the overflow counts of the rows it labelled."""
    labelled = label_mask(split, "oracle")
    name = "Oracle" if labelled.all() else f"Oracle ({int(labelled.sum())} labelled snapshots)"
    return name, split["oracle", "overflow_count"].numpy()[labelled]


def make_optimum(problem: ControlProblem):
    """``gridrl.scenarios.optimum.ACOptimum(problem)``, imported when first asked for (it is optional:
    a DatasetConfigError says why it is not available)."""
    try:
        from gridrl.scenarios.optimum import ACOptimum

        return ACOptimum(problem)
    except ImportError as err:
        raise DatasetConfigError(
            f"dataset config optimum=True: the AC-OPF reference gridrl.scenarios.optimum.ACOptimum is not "
            f"available ({err})"
        ) from None


def optimum_arrays(problem: ControlProblem, optimum, batch: SnapshotBatch, rows: np.ndarray) -> Arrays:
    """The AC-OPF optimum's labels of ``batch`` rows ``rows``: ``optimum.solve_batch`` on their
    post-disturbance inputs and states, checked field by field (``label_fields``)."""
    out = optimum.solve_batch(batch.post_inputs().rows(rows), batch.post.rows(rows))
    fields: Arrays = {}
    for (key,), (_, shape) in label_fields(problem, "optimum").items():
        if key not in out:
            raise ValueError(f"ACOptimum.solve_batch returned no {key!r} (fields: {sorted(out)})")
        value = np.asarray(out[key])
        shape = (len(rows),) + shape
        if value.shape != shape:
            raise ValueError(f"ACOptimum.solve_batch {key!r} has shape {value.shape}, expected {shape}")
        fields[(key,)] = value.astype(bool if key == "feasible" else np.float64)
    return fields


def stored_result(snapshots: TensorDict, name: str = "post") -> PowerFlowResult | None:
    """The solved state ``name`` ("pre", "post", "benchmark") of dataset rows as a ``PowerFlowResult``
    (leading dim: the rows; a single row gets one), or None when the dataset did not store states."""
    sub = snapshots.get(name, None)
    if sub is None or "bus_vm_pu" not in sub.keys():
        return None
    as_rows = lambda t: t.numpy().reshape((-1,) + tuple(t.shape[snapshots.batch_dims :]))  # noqa: E731
    return result_from_arrays({f: as_rows(sub[f]) for f in RESULT_FIELDS + ("converged",)})


def result_from_arrays(arrays) -> PowerFlowResult:
    """A ``PowerFlowResult`` from stored arrays (``RESULT_FIELDS`` and ``converged``, leading dim the rows)."""
    converged = np.asarray(arrays["converged"], dtype=bool)
    return PowerFlowResult(
        **{f: np.asarray(arrays[f], dtype=np.float64) for f in RESULT_FIELDS},
        converged=converged,
        n_iter=np.zeros(converged.shape[0], dtype=np.int64),
    )
