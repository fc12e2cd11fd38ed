"""Snapshot datasets: generated in reproducible chunks, labelled by benchmark and oracle, saved as
TensorDict memmaps with a train/test split.

Reproducibility: chunk ``k`` draws from ``SeedSequence(seed).spawn(n_chunks)[k]``; power flows and
the LP are deterministic, so the dataset depends on (grid, config, seed, chunk_size) only, not on
the number of worker processes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from gridrl.errors import InputError
from gridrl.grid import Grid
from gridrl.powerflow import PowerFlowResult
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotBatch, SnapshotSampler

DATASET_VERSION = 2  # 2: setpoints clipped to unit limits, oracle labels honour them, angles referenced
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


class DatasetConfigError(InputError):
    """A dataset config value out of range; the message names the key."""


@dataclass
class DatasetConfig:
    """What to generate. ``store_states`` None: store post-disturbance states for grids <= 500 buses."""

    n_snapshots: int = 1200
    test_size: int = 200
    seed: int = 0
    chunk_size: int = 256
    n_workers: int = 1
    oracle: bool = True
    store_states: bool | None = None
    freq_tolerance_hz: float = 0.02

    def __post_init__(self):
        def integer(key: str, low: int) -> None:
            value = getattr(self, key)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise DatasetConfigError(f"dataset config {key}={value!r}: must be an integer >= {low}")

        for key, low in (("n_snapshots", 1), ("test_size", 0), ("seed", 0), ("chunk_size", 1), ("n_workers", 1)):
            integer(key, low)
        if self.test_size >= self.n_snapshots:
            raise DatasetConfigError(
                f"dataset config test_size={self.test_size}: must be below n_snapshots="
                f"{self.n_snapshots} (the rest is the train split)"
            )
        tol = self.freq_tolerance_hz
        if not isinstance(tol, (int, float)) or isinstance(tol, bool) or not np.isfinite(tol) or tol <= 0:
            raise DatasetConfigError(f"dataset config freq_tolerance_hz={tol!r}: must be a positive number of Hz")
        for key, allowed in (("oracle", (True, False)), ("store_states", (None, True, False))):
            if getattr(self, key) not in allowed or not isinstance(getattr(self, key), (bool, type(None))):
                raise DatasetConfigError(f"dataset config {key}={getattr(self, key)!r}: must be one of {list(allowed)}")


def _as_tensor(array: np.ndarray, dtype=None) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype)


def batch_to_tensordict(
    problem: ControlProblem, batch: SnapshotBatch, oracle: RedispatchOracle | None, store_states: bool
) -> TensorDict:
    """Labels and inputs of a solved ``SnapshotBatch`` as a TensorDict with batch size [N]."""
    n = len(batch.lost_mw)
    f64, f32 = torch.float64, torch.float32
    td = TensorDict(
        {
            "load_p_mw": _as_tensor(batch.load_p_mw, f64),
            "load_q_mvar": _as_tensor(batch.load_q_mvar, f64),
            "gen_setpoint_mw": _as_tensor(batch.gen_setpoint_mw, f64),
            "pre_hvdc_p_mw": _as_tensor(batch.pre_hvdc_p_mw, f64),
            "hvdc_p_mw": _as_tensor(batch.hvdc_p_mw, f64),
            "branch_outage": _as_tensor(batch.branch_outage, torch.int64),
            "blocked_hvdc": _as_tensor(batch.blocked_hvdc, torch.int64),
            "blocked_poles": _as_tensor(batch.blocked_poles, torch.int64),
            "lost_mw": _as_tensor(batch.lost_mw, f64),
            "pre": {
                "converged": _as_tensor(batch.pre.converged),
                "monitored_flow_mw": _as_tensor(problem.monitored_flow_mw(batch.pre), f32),
                "overflow_count": _as_tensor(problem.overflow_count(batch.pre), torch.int64),
            },
        },
        batch_size=[n],
    )
    for name, res in (("post", batch.post), ("benchmark", batch.benchmark)):
        sub = {
            "converged": _as_tensor(res.converged),
            "loss_mw": _as_tensor(res.loss_mw, f64),
            "primary_response_mw": _as_tensor(res.primary_response_mw, f64),
            "freq_dev_hz": _as_tensor(res.freq_dev_hz, f64),
            "monitored_flow_mw": _as_tensor(problem.monitored_flow_mw(res), f32),
            "overflow_count": _as_tensor(problem.overflow_count(res), torch.int64),
        }
        if name == "post" and store_states:
            sub.update({k: _as_tensor(getattr(res, k), f32) for k in STATE_FIELDS})
        td[name] = TensorDict(sub, batch_size=[n])
    td["benchmark", "gen_setpoint_mw"] = _as_tensor(batch.benchmark_setpoint_mw, f64)
    if oracle is not None:
        inputs = batch.post_inputs()
        results = [oracle.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))) for i in range(n)]
        td["oracle"] = TensorDict(
            {
                "feasible": torch.tensor([r.feasible for r in results]),
                "loss_mw": torch.tensor([r.loss_mw for r in results], dtype=f64),
                "freq_dev_hz": torch.tensor([float(r.result.freq_dev_hz[0]) for r in results], dtype=f64),
                "overflow_count": torch.tensor([int(problem.overflow_count(r.result)[0]) for r in results]),
                "solve_ms": torch.tensor([r.solve_ms for r in results], dtype=f64),
                "iterations": torch.tensor([r.iterations for r in results]),
                "gen_setpoint_mw": _as_tensor(np.stack([r.gen_setpoint_mw for r in results]), f64),
                "shed_mw": _as_tensor(np.stack([r.shed_mw for r in results]), f64),
            },
            batch_size=[n],
        )
    return td


# worker-process state: one problem per process, built once
_WORKER: dict = {}


def _init_worker(grid: Grid, config: DatasetConfig) -> None:
    problem = ControlProblem(grid, freq_tolerance_hz=config.freq_tolerance_hz)
    _WORKER.update(
        problem=problem,
        sampler=SnapshotSampler(problem),
        oracle=RedispatchOracle(problem) if config.oracle else None,
        config=config,
    )


def _run_chunk(args) -> TensorDict:
    seed_seq, size = args
    w = _WORKER
    # a reused lightsim2grid sweep carries state between solves (results differ in the last bits with
    # its history): start every chunk from fresh sweeps, so that a chunk does not depend on which
    # chunks its worker solved before
    w["problem"].engine.reset_solvers()
    batch = w["sampler"].sample(size, np.random.default_rng(seed_seq))
    return batch_to_tensordict(w["problem"], batch, w["oracle"], _store_states(w["problem"].grid, w["config"]))


def _store_states(grid: Grid, config: DatasetConfig) -> bool:
    return config.store_states if config.store_states is not None else grid.n_bus <= 500


def generate_snapshots(grid: Grid, config: DatasetConfig, progress: bool = True) -> TensorDict:
    """Generate ``config.n_snapshots`` labelled snapshots (all of them, split later)."""
    sizes = [min(config.chunk_size, config.n_snapshots - s) for s in range(0, config.n_snapshots, config.chunk_size)]
    seeds = np.random.SeedSequence(config.seed).spawn(len(sizes))
    tasks = list(zip(seeds, sizes))
    from tqdm.auto import tqdm

    bar = tqdm(total=config.n_snapshots, desc=f"snapshots {grid.name}", unit="snap", disable=not progress)
    parts: list[TensorDict] = []
    if config.n_workers == 1:
        _init_worker(grid, config)
        for task in tasks:
            parts.append(_run_chunk(task))
            bar.update(task[1])
    else:
        with ProcessPoolExecutor(config.n_workers, initializer=_init_worker, initargs=(grid, config)) as pool:
            for part in pool.map(_run_chunk, tasks):
                parts.append(part)
                bar.update(part.batch_size[0])
    bar.close()
    return torch.cat(parts, dim=0)


def grid_fingerprint(problem: ControlProblem) -> str:
    """Hash of the case data, monitored set and limits: a dataset or checkpoint is tied to it."""
    g = problem.grid
    h = hashlib.sha256()
    for arr in (g.case.bus, g.case.gen, g.case.branch, problem.limit_mw):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    h.update(json.dumps([(m.name, m.branches.tolist(), m.signs.tolist()) for m in g.monitored]).encode())
    h.update(json.dumps([(x.name, x.bus, x.p_mw, x.poles) for x in g.hvdc]).encode())
    return h.hexdigest()[:16]


def make_dataset(
    grid: Grid, config: DatasetConfig, out_dir: str | Path | None = None, progress: bool = True
) -> tuple[TensorDict, TensorDict, dict]:
    """Generate, split (the first ``n - test_size`` train, the rest test) and optionally save.

    Returns (train, test, meta). ``meta`` holds the grid fingerprint, limits and generation figures.
    """
    start = time.perf_counter()
    problem = ControlProblem(grid, freq_tolerance_hz=config.freq_tolerance_hz)
    data = generate_snapshots(grid, config, progress=progress)
    elapsed = time.perf_counter() - start
    n_train = config.n_snapshots - config.test_size
    train, test = data[:n_train], data[n_train:]
    meta = {
        "version": DATASET_VERSION,
        "grid": grid.name,
        "case_path": str(grid.case_path),
        "fingerprint": grid_fingerprint(problem),
        "limits_mw": problem.limit_mw.tolist(),
        "monitored": [m.name for m in grid.monitored],
        "config": config.__dict__.copy(),
        "n_train": n_train,
        "n_test": config.test_size,
        "seconds": elapsed,
        "snapshots_per_s": config.n_snapshots / elapsed,
    }
    if out_dir is not None:
        save_dataset(Path(out_dir), train, test, meta)
    return train, test, meta


def save_dataset(out_dir: Path, train: TensorDict, test: TensorDict, meta: dict) -> None:
    """Write ``train/``, ``test/`` memmaps and ``meta.json``; the folder appears whole or not at all."""
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + f".tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    train.memmap(tmp / "train")
    test.memmap(tmp / "test")
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)


def load_dataset(path: str | Path) -> tuple[TensorDict, TensorDict, dict]:
    """Read a dataset written by ``save_dataset`` (memory-mapped)."""
    path = Path(path)
    meta_file = path / "meta.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path}: not a gridrl dataset (no meta.json)")
    meta = json.loads(meta_file.read_text())
    if meta.get("version") != DATASET_VERSION:
        raise DatasetConfigError(
            f"{path}: dataset version {meta.get('version')} is not {DATASET_VERSION}; regenerate it"
        )
    return TensorDict.load_memmap(path / "train"), TensorDict.load_memmap(path / "test"), meta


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


def overflow_table(rows: dict[str, np.ndarray], max_count: int | None = None) -> str:
    """Markdown table in the form of the paper's Table III: snapshots by number of overflows.

    rows: label -> (N,) overflow counts per snapshot.
    """
    top = max(int(max(c.max() for c in rows.values())), 3) if max_count is None else max_count
    header = "| Num. of overflows / case | " + " | ".join(str(k) for k in range(top + 1)) + " |"
    lines = [header, "|" + "---|" * (top + 2)]
    for label, counts in rows.items():
        hist = np.bincount(np.asarray(counts, dtype=np.int64), minlength=top + 1)
        lines.append(f"| {label} | " + " | ".join(str(int(v)) if v else "-" for v in hist) + " |")
    return "\n".join(lines)


def dataset_summary(data: TensorDict) -> dict:
    """Benchmark and oracle figures over a dataset split."""
    out = {
        "snapshots": int(data.batch_size[0]),
        "pre_overflow_share": float((data["pre", "overflow_count"] > 0).double().mean()),
        "post_mean_abs_freq_dev_hz": float(data["post", "freq_dev_hz"].abs().mean()),
        "post_converged_share": float(data["post", "converged"].double().mean()),
        "benchmark_overflow_share": float((data["benchmark", "overflow_count"] > 0).double().mean()),
        "benchmark_mean_loss_mw": float(data["benchmark", "loss_mw"].mean()),
        "benchmark_mean_abs_freq_dev_hz": float(data["benchmark", "freq_dev_hz"].abs().mean()),
    }
    if "oracle" in data.keys():
        out.update(
            {
                "oracle_feasible_share": float(data["oracle", "feasible"].double().mean()),
                "oracle_mean_loss_mw": float(data["oracle", "loss_mw"].mean()),
                "oracle_mean_solve_ms": float(data["oracle", "solve_ms"].mean()),
            }
        )
    return out
