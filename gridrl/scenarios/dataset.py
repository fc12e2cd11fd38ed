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
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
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
from gridrl.scenarios.sampler import SnapshotBatch, SnapshotSampler, SolveStats

log = logging.getLogger(__name__)

# 2: setpoints clipped to unit limits, oracle labels honour them, angles referenced
# 3: oracle labels on the test split only (the train split on request), the optional AC-OPF optimum,
#    post and benchmark states warm-started (the same solutions to solver tolerance), meta["labels"]
DATASET_VERSION = 3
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
#: the labels that only some rows get (the benchmark's are in every row)
EXTRA_LABELS = ("oracle", "optimum")
#: fields of ``test["optimum"]``, as ``ACOptimum.solve_batch`` returns them
OPTIMUM_FIELDS = ("feasible", "loss_mw", "gen_setpoint_mw", "imbalance_mw", "solve_ms")
#: wall-clock timings stored in a dataset: the only leaves that differ between identical runs
TIMING_LEAVES = (("oracle", "solve_ms"), ("optimum", "solve_ms"))
#: ``RedispatchOracle`` presets a dataset may label with (its class methods of those names)
ORACLE_PRESETS = ("fast", "near_optimal")
#: config keys that do not change a dataset (so a run may resume another's chunks with other values)
RUN_ONLY_KEYS = ("n_workers", "n_threads")
#: where the chunks are solved (``make_dataset(executor=)``): processes on this machine, or Ray actors
#: (``gridrl.scenarios.executors``); neither changes the dataset
EXECUTORS = ("local", "ray")


class DatasetConfigError(InputError):
    """A dataset config value out of range; the message names the key."""


class DatasetResumeError(InputError):
    """An unfinished work folder was made by another grid, config or dataset version."""


@dataclass
class DatasetConfig:
    """What to generate.

    ``oracle``: label the test split with the re-dispatch oracle (``oracle_preset``: "fast", the
    oracle's default, or "near_optimal", closer to the AC optimum for about 3x the time). ``optimum``:
    label it with the AC-OPF optimum. ``oracle_train``: give the train split those labels too.
    ``n_workers`` processes, each solving its power flows on ``n_threads`` threads (neither changes
    the dataset). ``store_states`` None: store post-disturbance states for grids <= 500 buses.
    """

    n_snapshots: int = 1200
    test_size: int = 200
    seed: int = 0
    chunk_size: int = 256
    n_workers: int = 1
    oracle: bool = True
    store_states: bool | None = None
    freq_tolerance_hz: float = 0.02
    optimum: bool = False
    oracle_train: bool = False
    n_threads: int = 1
    oracle_preset: str = "fast"

    def __post_init__(self):
        def integer(key: str, low: int) -> None:
            value = getattr(self, key)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise DatasetConfigError(f"dataset config {key}={value!r}: must be an integer >= {low}")

        for key, low in (
            ("n_snapshots", 1),
            ("test_size", 0),
            ("seed", 0),
            ("chunk_size", 1),
            ("n_workers", 1),
            ("n_threads", 1),
        ):
            integer(key, low)
        if self.test_size >= self.n_snapshots:
            raise DatasetConfigError(
                f"dataset config test_size={self.test_size}: must be below n_snapshots="
                f"{self.n_snapshots} (the rest is the train split)"
            )
        tol = self.freq_tolerance_hz
        if not isinstance(tol, (int, float)) or isinstance(tol, bool) or not np.isfinite(tol) or tol <= 0:
            raise DatasetConfigError(f"dataset config freq_tolerance_hz={tol!r}: must be a positive number of Hz")
        for key, allowed in (
            ("oracle", (True, False)),
            ("store_states", (None, True, False)),
            ("optimum", (True, False)),
            ("oracle_train", (True, False)),
        ):
            if getattr(self, key) not in allowed or not isinstance(getattr(self, key), (bool, type(None))):
                raise DatasetConfigError(f"dataset config {key}={getattr(self, key)!r}: must be one of {list(allowed)}")
        if self.oracle_preset not in ORACLE_PRESETS:
            raise DatasetConfigError(
                f"dataset config oracle_preset={self.oracle_preset!r}: must be one of {list(ORACLE_PRESETS)}"
            )
        if self.oracle_train and not (self.oracle or self.optimum):
            raise DatasetConfigError(
                "dataset config oracle_train=True: gives the train split the test split's oracle / optimum "
                "labels, but oracle and optimum are both false"
            )

    def identity(self) -> dict:
        """The keys that make a dataset (all but ``RUN_ONLY_KEYS``), as stored in a work folder."""
        out = dataclasses.asdict(self)
        for key in RUN_ONLY_KEYS:
            out.pop(key)
        return out

    def labels(self, split: str) -> list[str]:
        """The labels the ``split`` ("train" or "test") rows get (an empty test split: none but the benchmark's)."""
        labelled = (split == "test" and self.test_size > 0) or (split == "train" and self.oracle_train)
        return ["benchmark"] + ([k for k in EXTRA_LABELS if getattr(self, k)] if labelled else [])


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
    post-disturbance inputs and states, checked field by field (``OPTIMUM_FIELDS``)."""
    n, n_gen = len(rows), problem.grid.n_gen
    out = optimum.solve_batch(batch.post_inputs().rows(rows), batch.post.rows(rows))
    fields: Arrays = {}
    for key in OPTIMUM_FIELDS:
        if key not in out:
            raise ValueError(f"ACOptimum.solve_batch returned no {key!r} (fields: {sorted(out)})")
        value = np.asarray(out[key])
        shape = (n, n_gen) if key == "gen_setpoint_mw" else (n,)
        if value.shape != shape:
            raise ValueError(f"ACOptimum.solve_batch {key!r} has shape {value.shape}, expected {shape}")
        fields[(key,)] = value.astype(bool if key == "feasible" else np.float64)
    return fields


# ---------------------------------------------------------------------------------------------- chunks
@dataclass(frozen=True)
class Chunk:
    """Rows ``[start, start + size)`` of a dataset; rows ``>= start + label_from`` get the extra labels."""

    index: int
    start: int
    size: int
    label_from: int

    @property
    def stop(self) -> int:
        return self.start + self.size


def chunk_plan(config: DatasetConfig) -> list[Chunk]:
    """The chunks of a dataset, in row order."""
    n_train = config.n_snapshots - config.test_size
    extra = config.oracle or config.optimum
    plan = []
    for index, start in enumerate(range(0, config.n_snapshots, config.chunk_size)):
        size = min(config.chunk_size, config.n_snapshots - start)
        if not extra:
            label_from = size
        elif config.oracle_train:
            label_from = 0
        else:
            label_from = int(np.clip(n_train - start, 0, size))
        plan.append(Chunk(index, start, size, label_from))
    return plan


# worker-process state: one problem per process, built once
_WORKER: dict = {}


def _store_states(grid: Grid, config: DatasetConfig) -> bool:
    return config.store_states if config.store_states is not None else grid.n_bus <= 500


def _init_worker(
    grid: Grid,
    config: DatasetConfig,
    work_dir: str | None = None,
    problem: ControlProblem | None = None,
    worker_process: bool = False,
    optimum=None,
) -> None:
    if worker_process:  # forked: one core each, and no OpenMP pool (the parent's does not survive a fork)
        torch.set_num_threads(1)
    if problem is None:
        problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    _WORKER.clear()
    _WORKER.update(
        problem=problem,
        sampler=SnapshotSampler(problem),
        oracle=getattr(RedispatchOracle, config.oracle_preset)(problem) if config.oracle else None,
        optimum=(optimum if optimum is not None else make_optimum(problem)) if config.optimum else None,
        config=config,
        store_states=_store_states(grid, config),
        work_dir=None if work_dir is None else Path(work_dir),
    )


def _run_chunk(task: tuple[Chunk, np.random.SeedSequence]) -> tuple[int, dict[str, Arrays] | None, dict]:
    """Sample and label one chunk. Returns (index, parts, stats); with a work folder the parts are
    written there (``parts`` None). ``parts``: "samples" (every row), "oracle" / "optimum" (the rows
    from ``label_from`` on, when asked for)."""
    chunk, seed_seq = task
    w = _WORKER
    problem, sampler = w["problem"], w["sampler"]
    start = time.perf_counter()
    # a reused lightsim2grid sweep carries state between solves (results differ in the last bits with
    # its history): start every chunk from fresh sweeps, so that a chunk does not depend on which
    # chunks its worker solved before
    problem.engine.reset_solvers()
    sampler.stats = SolveStats()
    batch = sampler.sample(chunk.size, np.random.default_rng(seed_seq))
    parts = {"samples": batch_arrays(problem, batch, w["store_states"])}
    sampled = time.perf_counter()
    rows = np.arange(chunk.label_from, chunk.size)
    stats = dict(
        index=chunk.index,
        start=chunk.start,
        size=chunk.size,
        label_from=chunk.label_from,
        labelled_rows=0,
        sample_s=sampled - start,
        pf_s=sampler.stats.seconds,
        pf_calls=sampler.stats.calls,
        pf_rows=sampler.stats.rows,
        pf_iterations=sampler.stats.iterations,
        oracle_s=0.0,
        optimum_s=0.0,
    )
    if w["oracle"] is not None and len(rows):
        t = time.perf_counter()
        parts["oracle"] = oracle_arrays(problem, w["oracle"], batch, rows)
        stats["oracle_s"] = time.perf_counter() - t
    if w["optimum"] is not None and len(rows):
        t = time.perf_counter()
        parts["optimum"] = optimum_arrays(problem, w["optimum"], batch, rows)
        stats["optimum_s"] = time.perf_counter() - t
    stats["labelled_rows"] = len(rows) if len(parts) > 1 else 0
    stats["seconds"] = time.perf_counter() - start
    if w["work_dir"] is not None:
        _write_chunk(w["work_dir"], chunk, parts, stats)
        return chunk.index, None, stats
    return chunk.index, parts, stats


def _chunk_file(work_dir: Path, index: int) -> Path:
    return work_dir / f"chunk_{index:06d}.bin"


def _write_chunk(work_dir: Path, chunk: Chunk, parts: dict[str, Arrays], stats: dict) -> None:
    """Write a finished chunk whole, as one file: an 8-byte header length, a JSON header (stats, and
    per array its part, key, dtype, shape and byte range), the raw bytes; into a temporary file,
    renamed into place at the end."""
    final = _chunk_file(work_dir, chunk.index)
    tmp = work_dir / f".{final.name}.tmp{os.getpid()}"
    arrays, fields, offset = [], [], 0
    for name, part in parts.items():
        for key, value in part.items():
            array = np.ascontiguousarray(value)
            fields.append([name, list(key), array.dtype.str, list(array.shape), offset, array.nbytes])
            arrays.append(array)
            offset += array.nbytes
    header = json.dumps({"stats": stats, "fields": fields, "bytes": offset}).encode()
    with open(tmp, "wb") as f:
        f.write(len(header).to_bytes(8, "little"))
        f.write(header)
        for array in arrays:
            f.write(array.data)
    os.replace(tmp, final)


def _chunk_header(file: Path) -> tuple[dict, int]:
    """A chunk file's header and where its data start; ValueError if the file is not whole."""
    with open(file, "rb") as f:
        length = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(length))
    if file.stat().st_size != 8 + length + header["bytes"]:
        raise ValueError(f"{file}: truncated")
    return header, 8 + length


def _read_chunk(work_dir: Path, chunk: Chunk) -> tuple[dict[str, Arrays], dict]:
    """The parts and stats of a chunk file."""
    file = _chunk_file(work_dir, chunk.index)
    header, start = _chunk_header(file)
    with open(file, "rb") as f:
        f.seek(start)
        data = bytearray(f.read())
    parts: dict[str, Arrays] = {}
    for name, key, dtype, shape, offset, nbytes in header["fields"]:
        array = np.frombuffer(data, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize, offset=offset)
        parts.setdefault(name, {})[tuple(key)] = array.reshape(shape)
    return parts, header["stats"]


def _chunk_is_done(work_dir: Path, chunk: Chunk) -> bool:
    """A whole chunk file holding what ``chunk`` asks for (not one left by another plan)."""
    try:
        stats = _chunk_header(_chunk_file(work_dir, chunk.index))[0]["stats"]
    except (OSError, ValueError, KeyError):
        return False
    return all(stats.get(k) == getattr(chunk, k) for k in ("index", "start", "size", "label_from"))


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
    """Run the chunks ``todo``, on ``config.n_workers`` processes (in this one when 1), or with
    ``executor="ray"`` on as many Ray actors (``gridrl.scenarios.executors``; their chunks are written
    to the work folder here). Returns the in-memory parts (empty with a work folder) and the stats, by
    chunk index."""
    seeds = np.random.SeedSequence(config.seed).spawn(len(chunk_plan(config)))
    # the chunks with the expensive labels first, so that no worker is left with one at the end
    order = sorted(todo, key=lambda c: (c.label_from == c.size, c.index))
    tasks = [(c, seeds[c.index]) for c in order]
    from tqdm.auto import tqdm

    bar = tqdm(
        total=config.n_snapshots, initial=done_rows, desc=f"snapshots {grid.name}", unit="snap", disable=not progress
    )
    parts: dict[int, dict[str, Arrays]] = {}
    stats: dict[int, dict] = {}

    def collect(result) -> None:
        index, chunk_parts, chunk_stats = result
        if chunk_parts is not None:
            parts[index] = chunk_parts
        stats[index] = chunk_stats
        bar.update(chunk_stats["size"])

    work = None if work_dir is None else str(work_dir)
    try:
        if tasks and executor == "ray":
            from gridrl.scenarios.executors import run_chunks_on_ray

            chunks = {c.index: c for c in todo}

            def write_and_collect(result) -> None:
                index, chunk_parts, chunk_stats = result
                if work_dir is not None:
                    _write_chunk(work_dir, chunks[index], chunk_parts, chunk_stats)
                    chunk_parts = None
                collect((index, chunk_parts, chunk_stats))

            run_chunks_on_ray(
                grid, config, tasks, write_and_collect, ray_address, "dataset config ray_address", DatasetConfigError
            )
        elif tasks and (config.n_workers == 1 or len(tasks) == 1):
            _init_worker(grid, config, work, problem, optimum=optimum)
            for task in tasks:
                collect(_run_chunk(task))
        elif tasks:
            # fork even where another library (TorchRL's multi-process collectors) made spawn the default
            with ProcessPoolExecutor(
                min(config.n_workers, len(tasks)),
                mp_context=multiprocessing.get_context("fork"),
                initializer=_init_worker,
                initargs=(grid, config, work, None, True),
            ) as pool:
                futures = [pool.submit(_run_chunk, task) for task in tasks]
                pending = set(futures)
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for future in finished:
                        if future.exception() is not None:
                            for other in pending:
                                other.cancel()
                            raise future.exception()
                        collect(future.result())
    finally:
        bar.close()
    return parts, stats


# ---------------------------------------------------------------------------------------------- assembly
def _leaves(td: TensorDict) -> list[tuple[str, ...]]:
    return [k if isinstance(k, tuple) else (k,) for k in td.keys(include_nested=True, leaves_only=True)]


def _split_template(config: DatasetConfig, split: str, parts_of) -> TensorDict:
    """One row holding every field of ``split``: the samples' fields and its labels (``config.labels``)."""
    plan = chunk_plan(config)
    first = {k: v[:1] for k, v in parts_of(plan[0])["samples"].items()}
    names = config.labels(split)[1:]
    if names:
        parts = parts_of(next(c for c in plan if c.label_from < c.size))
        for name in names:
            first.update({(name,) + k: v[:1] for k, v in parts[name].items()})
    return to_tensordict(first, 1)


def _assemble(config: DatasetConfig, parts_of, dest: Path | None) -> tuple[TensorDict, TensorDict]:
    """The train and test splits from the chunks (``parts_of(chunk)`` -> its parts), written into
    memmaps under ``dest`` (``dest/train``, ``dest/test``) one chunk at a time, or in memory."""
    n_train = config.n_snapshots - config.test_size
    splits, leaves, files = {}, {}, {}
    for split, n in (("train", n_train), ("test", config.test_size)):
        shaped = _split_template(config, split, parts_of).expand(n)
        splits[split] = shaped.memmap_like(dest / split) if dest is not None else shaped.apply(torch.clone)
        leaves[split] = {key: splits[split].get(key) for key in _leaves(splits[split])}
        if dest is not None:  # written with pwrite: several times faster than through the memory map
            files[split] = {k: os.open(t.filename, os.O_WRONLY) for k, t in leaves[split].items() if t.numel()}
    try:
        _fill(config, parts_of, leaves, files)
    finally:
        for fds in files.values():
            for fd in fds.values():
                os.close(fd)
    return splits["train"], splits["test"]


def _fill(config: DatasetConfig, parts_of, leaves: dict, files: dict) -> None:
    """Copy every chunk's rows into the splits' leaves (``files``: their open files, when on disk)."""
    n_train = config.n_snapshots - config.test_size
    for chunk in chunk_plan(config):
        parts = parts_of(chunk)
        for split, lo, hi, offset in (
            ("train", chunk.start, min(chunk.stop, n_train), 0),
            ("test", max(chunk.start, n_train), chunk.stop, n_train),
        ):
            if hi <= lo:
                continue
            r0, r1 = lo - chunk.start, hi - chunk.start  # rows within the chunk
            t0, t1 = lo - offset, hi - offset  # rows within the split
            for key, target in leaves[split].items():
                if key[0] in EXTRA_LABELS:
                    label = parts.get(key[0])
                    if label is None or r0 < chunk.label_from:
                        raise RuntimeError(f"chunk {chunk.index}: {split} rows {r0}..{r1} have no {key[0]} labels")
                    source = label[key[1:]][r0 - chunk.label_from : r1 - chunk.label_from]
                else:
                    source = parts["samples"][key][r0:r1]
                source = np.ascontiguousarray(source)
                if split in files:
                    if source.size:
                        _pwrite_all(files[split][key], source, t0 * source[:1].nbytes)
                else:
                    target[t0:t1] = torch.from_numpy(source)


def _pwrite_all(fd: int, array: np.ndarray, offset: int) -> None:
    view = memoryview(array).cast("B")
    while len(view):
        written = os.pwrite(fd, view, offset)
        view, offset = view[written:], offset + written


def generate_snapshots(grid: Grid, config: DatasetConfig, progress: bool = True) -> tuple[TensorDict, TensorDict]:
    """Generate the dataset of ``config`` in memory: (train, test), labelled as ``config.labels`` says."""
    problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    parts, _ = _solve_chunks(grid, config, chunk_plan(config), None, problem, progress)
    return _assemble(config, lambda c: parts[c.index], None)


def grid_fingerprint(problem: ControlProblem) -> str:
    """Hash of the case data, monitored set and limits: a dataset or checkpoint is tied to it."""
    g = problem.grid
    h = hashlib.sha256()
    for arr in (g.case.bus, g.case.gen, g.case.branch, problem.limit_mw):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    h.update(json.dumps([(m.name, m.branches.tolist(), m.signs.tolist()) for m in g.monitored]).encode())
    h.update(json.dumps([(x.name, x.bus, x.p_mw, x.poles) for x in g.hvdc]).encode())
    return h.hexdigest()[:16]


def work_dir_of(out_dir: str | Path) -> Path:
    """The work folder of a dataset folder: ``<out_dir>.work``, next to it."""
    out_dir = Path(out_dir)
    return out_dir.with_name(out_dir.name + ".work")


def _open_work_dir(work_dir: Path, manifest: dict, plan: list[Chunk], restart: bool) -> set[int]:
    """Create the work folder, or reuse one made by the same manifest; returns the finished chunks."""
    if work_dir.exists():
        try:
            made = json.loads((work_dir / "work.json").read_text())
        except (OSError, ValueError):
            made = {}
        if made != manifest:
            differing = _manifest_diff(made, manifest)
            if not restart:
                raise DatasetResumeError(
                    f"{work_dir}: unfinished dataset made by another {differing}; delete that folder, or run "
                    f"with restart=true to discard it and start afresh"
                )
            log.warning("%s: made by another %s: discarded, starting afresh", work_dir, differing)
            shutil.rmtree(work_dir)
    if not work_dir.exists():
        tmp = work_dir.with_name(work_dir.name + f".tmp{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        (tmp / "work.json").write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, work_dir)
        return set()
    for stale in work_dir.glob(".chunk_*.tmp*"):  # a chunk being written when the run was killed
        stale.unlink()
    done = {c.index for c in plan if _chunk_is_done(work_dir, c)}
    if done:
        log.warning("%s: resuming, %d of %d chunks already done", work_dir, len(done), len(plan))
    return done


def _manifest_diff(made: dict, wanted: dict) -> str:
    if not made:
        return "run (no readable work.json)"
    if made.get("version") != wanted["version"]:
        return f"dataset version ({made.get('version')}, this one is {wanted['version']})"
    if made.get("fingerprint") != wanted["fingerprint"] or made.get("grid") != wanted["grid"]:
        return (
            f"grid ({made.get('grid')} {made.get('fingerprint')}, this one is {wanted['grid']} {wanted['fingerprint']})"
        )
    old, new = made.get("config", {}), wanted["config"]
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return "config (" + ", ".join(f"{k}={old.get(k)!r}, now {new.get(k)!r}" for k in keys) + ")"


def _timing(config: DatasetConfig, stats: list[dict]) -> dict:
    """Sums over the chunks' figures (seconds are per worker process, not wall time)."""
    total = {k: sum(s[k] for s in stats) for k in ("sample_s", "pf_s", "pf_calls", "pf_rows", "pf_iterations")}
    total.update({k: sum(s[k] for s in stats) for k in ("oracle_s", "optimum_s", "labelled_rows", "seconds")})
    n = config.n_snapshots
    total["power_flows_per_snapshot"] = total["pf_rows"] / n
    total["newton_iterations_per_snapshot"] = total["pf_iterations"] / n
    labelled = max(total["labelled_rows"], 1)
    total["oracle_ms_per_labelled_snapshot"] = 1e3 * total["oracle_s"] / labelled
    total["optimum_ms_per_labelled_snapshot"] = 1e3 * total["optimum_s"] / labelled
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
        from gridrl.scenarios.executors import check_ray

        ray_address = check_ray(
            ray_address, "dataset config ray_address", DatasetConfigError, "dataset config executor='ray'"
        )
    problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    optimum = make_optimum(problem) if config.optimum else None  # refused before any work when missing
    fingerprint = grid_fingerprint(problem)
    plan = chunk_plan(config)
    manifest = {"version": DATASET_VERSION, "grid": grid.name, "fingerprint": fingerprint, "config": config.identity()}
    done: set[int] = set()
    if out_dir is None:
        parts, stats = _solve_chunks(
            grid, config, plan, None, problem, progress, optimum=optimum, executor=executor, ray_address=ray_address
        )
        train, test = _assemble(config, lambda c: parts[c.index], None)
    else:
        out_dir = Path(out_dir)
        work_dir = work_dir_of(out_dir)
        done = _open_work_dir(work_dir, manifest, plan, restart)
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
    _assemble(config, lambda c: _read_chunk(work_dir, c)[0], tmp)
    meta["seconds"] = time.perf_counter() - start
    meta["snapshots_per_s"] = generated_rows / meta["seconds"]
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    shutil.rmtree(work_dir)
    return load_dataset(out_dir)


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
    """Read a dataset written by ``save_dataset`` or ``make_dataset`` (memory-mapped)."""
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
    if "optimum" in data.keys():
        out.update(
            {
                "optimum_feasible_share": float(data["optimum", "feasible"].double().mean()),
                "optimum_mean_loss_mw": float(data["optimum", "loss_mw"].mean()),
                "optimum_mean_solve_ms": float(data["optimum", "solve_ms"].mean()),
            }
        )
    return out
