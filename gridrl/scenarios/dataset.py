"""Snapshot datasets: generated in reproducible chunks, labelled, saved as TensorDict memmaps with a
train/test split.

Labels. Every snapshot has the benchmark's (its re-dispatch and solved state). The re-dispatch
oracle (``oracle``) and the AC-OPF optimum (``optimum``, ``gridrl.scenarios.optimum.ACOptimum``) label
the test split only, unless ``oracle_train`` asks for them on the train split too: the agent learns
from the environment and needs only the benchmark's loss there.

Reproducibility: chunk ``k`` holds rows ``[k * chunk_size, (k + 1) * chunk_size)`` and draws from
``SeedSequence(seed).spawn(n_chunks)[k]``; every chunk starts on fresh power-flow solvers, and power
flows and the LP are deterministic, so the dataset depends on (grid, config) only, not on the number
of worker processes or power-flow threads, nor on which worker solved which chunk.

Resuming. With an ``out_dir``, finished chunks go to the work folder ``<out_dir>.work`` (each written
whole or not at all, next to ``work.json``: the dataset version, grid fingerprint and config that made
them). A killed run started again with the same grid and config solves only the missing chunks and
assembles the same dataset as an uninterrupted run; with another grid or config it is refused
(``DatasetResumeError``), unless ``restart=True`` discards the work folder and starts afresh, saying
so. The dataset folder is assembled at the end, streamed chunk by chunk into memmaps, and appears
whole or not at all; the work folder is removed then.

Here: ``make_dataset`` and ``generate_snapshots``, which solve the chunks (in this process, on worker
processes or on Ray actors), and summaries of a dataset. The config, its chunks and the grid
fingerprint are in ``dataset_config``; a row's fields as arrays in ``dataset_arrays``; solving one
chunk in ``dataset_chunks``; the work folder and its chunk files in ``dataset_work``; assembling,
saving and loading the splits in ``dataset_store`` (every public name re-exported here).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from gridrl.grid import Grid
from gridrl.scenarios.dataset_arrays import (
    OPTIMUM_FIELDS,
    RESULT_FIELDS,
    STATE_FIELDS,
    TIMING_LEAVES,
    Arrays,
    batch_arrays,
    batch_to_tensordict,
    label_mask,
    labelled_overflow_counts,
    make_optimum,
    optimum_arrays,
    oracle_arrays,
    result_from_arrays,
    stored_result,
    to_tensordict,
)
from gridrl.scenarios.dataset_chunks import ChunkSolver, ChunkSolverSpec
from gridrl.scenarios.dataset_config import (
    DATASET_VERSION,
    EXECUTORS,
    EXTRA_LABELS,
    ORACLE_PRESETS,
    RUN_ONLY_KEYS,
    Chunk,
    DatasetConfig,
    DatasetConfigError,
    DatasetResumeError,
    chunk_plan,
    grid_fingerprint,
    scenario_identity,
)
from gridrl.scenarios.dataset_store import assemble, load_dataset, save_dataset
from gridrl.scenarios.dataset_work import open_work_dir, work_dir_of
from gridrl.scenarios.dataset_work import read_chunk as _read_chunk
from gridrl.scenarios.dataset_work import write_chunk as _write_chunk
from gridrl.scenarios.executors import check_ray, run_chunks_on_ray
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.workers import ProcessPool

__all__ = [
    "DATASET_VERSION",
    "EXECUTORS",
    "EXTRA_LABELS",
    "OPTIMUM_FIELDS",
    "ORACLE_PRESETS",
    "RESULT_FIELDS",
    "RUN_ONLY_KEYS",
    "STATE_FIELDS",
    "TIMING_LEAVES",
    "Arrays",
    "Chunk",
    "ChunkSolver",
    "ChunkSolverSpec",
    "DatasetConfig",
    "DatasetConfigError",
    "DatasetResumeError",
    "batch_arrays",
    "batch_to_tensordict",
    "chunk_plan",
    "dataset_summary",
    "generate_snapshots",
    "grid_fingerprint",
    "label_mask",
    "labelled_overflow_counts",
    "load_dataset",
    "make_dataset",
    "make_optimum",
    "optimum_arrays",
    "oracle_arrays",
    "overflow_table",
    "result_from_arrays",
    "save_dataset",
    "split_fingerprint",
    "stored_result",
    "to_tensordict",
    "work_dir_of",
]

log = logging.getLogger(__name__)


def _solve_chunks(
    grid: Grid,
    config: DatasetConfig,
    todo: list[Chunk],
    work_dir: Path | None,
    problem: ControlProblem,
    progress: bool,
    done_rows: int = 0,
    optimum=None,
    executor: str = "local",
    ray_address: str | None = None,
) -> tuple[dict[int, dict[str, Arrays]], dict[int, dict]]:
    """Run the chunks ``todo``: in this process (``config.n_workers`` 1), on ``config.n_workers``
    worker processes (``ProcessPool`` of ``ChunkSolverSpec``), or with ``executor="ray"`` on as many
    Ray actors (``gridrl.scenarios.executors``). Each finished chunk is written to the work folder here
    (when there is one). Returns the in-memory parts (empty with a work folder) and the stats, by
    chunk index."""
    seeds = np.random.SeedSequence(config.seed).spawn(len(chunk_plan(config)))
    # the chunks with the expensive labels first, so that no worker is left with one at the end
    order = sorted(todo, key=lambda c: (c.label_from == c.size, c.index))
    tasks = [(c, seeds[c.index]) for c in order]
    chunks = {c.index: c for c in todo}
    from tqdm.auto import tqdm

    bar = tqdm(
        total=config.n_snapshots, initial=done_rows, desc=f"snapshots {grid.name}", unit="snap", disable=not progress
    )
    parts: dict[int, dict[str, Arrays]] = {}
    stats: dict[int, dict] = {}

    def collect(result) -> None:
        index, chunk_parts, chunk_stats = result
        if work_dir is not None:
            _write_chunk(work_dir, chunks[index], chunk_parts, chunk_stats)
        else:
            parts[index] = chunk_parts
        stats[index] = chunk_stats
        bar.update(chunk_stats["size"])

    try:
        if tasks and executor == "ray":
            run_chunks_on_ray(
                grid, config, tasks, collect, ray_address, "dataset config ray_address", DatasetConfigError
            )
        elif tasks and (config.n_workers == 1 or len(tasks) == 1):
            solver = ChunkSolver(grid, config, problem, optimum)
            for task in tasks:
                collect(solver.run(task))
        elif tasks:
            # fork even where another library (TorchRL's multi-process collectors) made spawn the default
            with ProcessPool(ChunkSolverSpec(grid, config), min(config.n_workers, len(tasks)), "fork") as pool:
                for result in pool.imap_unordered(tasks):
                    collect(result)
    finally:
        bar.close()
    return parts, stats


def generate_snapshots(grid: Grid, config: DatasetConfig, progress: bool = True) -> tuple[TensorDict, TensorDict]:
    """Generate the dataset of ``config`` in memory: (train, test), labelled as ``config.labels`` says."""
    problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    parts, _ = _solve_chunks(grid, config, chunk_plan(config), None, problem, progress)
    return assemble(config, lambda c: parts[c.index], None)


def _timing(config: DatasetConfig, stats: list[dict]) -> dict:
    """Sums over the chunks' figures (seconds are per worker process, not wall time)."""
    total = {k: sum(s[k] for s in stats) for k in ("sample_s", "pf_s", "pf_calls", "pf_rows", "pf_iterations")}
    total.update({k: sum(s[k] for s in stats) for k in ("oracle_s", "optimum_s", "labelled_rows", "seconds")})
    n = config.n_snapshots
    total["power_flows_per_snapshot"] = total["pf_rows"] / n
    total["newton_iterations_per_snapshot"] = total["pf_iterations"] / n
    for name in EXTRA_LABELS:
        total[f"{name}_rows"] = sum(s.get(f"{name}_rows", s["labelled_rows"]) for s in stats)
        labelled = max(total[f"{name}_rows"], 1)
        total[f"{name}_ms_per_labelled_snapshot"] = 1e3 * total[f"{name}_s"] / labelled
    return total


def make_dataset(
    grid: Grid,
    config: DatasetConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    restart: bool = False,
    executor: str = "local",
    ray_address: str | None = None,
) -> tuple[TensorDict, TensorDict, dict]:
    """Generate, split (the first ``n - test_size`` train, the rest test) and optionally save.

    With ``out_dir`` the run is resumable (see the module docstring; ``restart``: discard an unfinished
    work folder made by another grid or config instead of refusing it) and the returned splits are the
    saved memmaps. ``executor`` (``EXECUTORS``): "local" (``config.n_workers`` processes here) or "ray"
    (as many Ray actors on the cluster at ``ray_address``, else ``RAY_ADDRESS``, else a local cluster
    started for the run); the same dataset either way. Returns (train, test, meta). ``meta`` holds the
    grid fingerprint, limits, the labels of each split and generation figures.
    """
    start = time.perf_counter()
    if executor not in EXECUTORS:
        raise DatasetConfigError(f"dataset config executor={executor!r}: must be one of {list(EXECUTORS)}")
    if executor == "ray":  # refused before any work: no ray installed, or an address that does not answer
        ray_address = check_ray(
            ray_address, "dataset config ray_address", DatasetConfigError, "dataset config executor='ray'"
        )
    problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    optimum = make_optimum(problem) if config.optimum else None  # refused before any work when missing
    fingerprint = grid_fingerprint(problem)
    plan = chunk_plan(config)
    scenario = scenario_identity(grid.scenario)
    manifest = {
        "version": DATASET_VERSION,
        "grid": grid.name,
        "fingerprint": fingerprint,
        "config": config.identity(),
        "scenario": scenario,
    }
    done: set[int] = set()
    if out_dir is None:
        parts, stats = _solve_chunks(
            grid, config, plan, None, problem, progress, optimum=optimum, executor=executor, ray_address=ray_address
        )
        train, test = assemble(config, lambda c: parts[c.index], None)
    else:
        out_dir = Path(out_dir)
        work_dir = work_dir_of(out_dir)
        done = open_work_dir(work_dir, manifest, plan, restart)
        todo = [c for c in plan if c.index not in done]
        done_rows = sum(c.size for c in plan if c.index in done)
        _, stats = _solve_chunks(
            grid, config, todo, work_dir, problem, progress, done_rows, optimum, executor, ray_address
        )
        stats.update({c.index: _read_chunk(work_dir, c)[1] for c in plan if c.index in done})
    elapsed = time.perf_counter() - start
    n_train = config.n_snapshots - config.test_size
    generated_rows = sum(c.size for c in plan if c.index not in done)
    meta = {
        "version": DATASET_VERSION,
        "grid": grid.name,
        "case_path": str(grid.case_path),
        "fingerprint": fingerprint,
        "limits_mw": problem.limit_mw.tolist(),
        "monitored": [m.name for m in grid.monitored],
        "config": dataclasses.asdict(config),
        "scenario": scenario,
        "n_train": n_train,
        "n_test": config.test_size,
        "labels": {
            "train": config.labels("train"),
            "test": config.labels("test"),
        },
        "chunks": len(plan),
        "generated_chunks": len(plan) - len(done),
        "resumed_chunks": len(done),
        "seconds": elapsed,
        "snapshots_per_s": generated_rows / elapsed,
        "timing": _timing(config, [stats[c.index] for c in plan]),
    }
    if out_dir is None:
        return train, test, meta
    for stale in out_dir.parent.glob(out_dir.name + ".tmp*"):  # an assembly killed before its end
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out_dir.with_name(out_dir.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True)
    assemble(config, lambda c: _read_chunk(work_dir, c)[0], tmp)
    meta["seconds"] = time.perf_counter() - start
    meta["snapshots_per_s"] = generated_rows / meta["seconds"]
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    shutil.rmtree(work_dir)
    return load_dataset(out_dir)


#: the fields of a split that ``split_fingerprint`` hashes: its snapshots and their reference labels
SPLIT_IDENTITY_FIELDS = (
    ("load_p_mw",),
    ("load_q_mvar",),
    ("gen_setpoint_mw",),
    ("hvdc_p_mw",),
    ("branch_outage",),
    ("blocked_hvdc",),
    ("benchmark", "loss_mw"),
    ("oracle", "feasible"),
    ("oracle", "loss_mw"),
    ("optimum", "feasible"),
    ("optimum", "loss_mw"),
)


def split_fingerprint(split: TensorDict) -> str:
    """Hash of a split's snapshots and reference labels (``SPLIT_IDENTITY_FIELDS`` it has): figures measured on
    one split are that split's only."""
    h = hashlib.sha256(str(split.batch_size[0]).encode())
    for key in SPLIT_IDENTITY_FIELDS:
        value = split.get(key, None)
        if value is not None:
            h.update(repr(key).encode())
            h.update(np.ascontiguousarray(value.numpy()).tobytes())
    return h.hexdigest()[:16]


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
    for name in EXTRA_LABELS:
        if name not in data.keys():
            continue
        labelled = label_mask(data, name)
        if not labelled.all():
            out[f"{name}_labelled_snapshots"] = int(labelled.sum())
        rows = data[name][torch.from_numpy(labelled)]
        out[f"{name}_feasible_share"] = float(rows["feasible"].double().mean())
        out[f"{name}_mean_loss_mw"] = float(rows["loss_mw"].mean())
        out[f"{name}_mean_solve_ms"] = float(rows["solve_ms"].mean())
    return out
