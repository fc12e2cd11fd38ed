"""Solving a dataset's chunks: ``ChunkSolver`` holds what one process needs (the grid's problem, its
snapshot sampler, the oracle and the AC-OPF optimum the config asks for), built once, and samples and
labels whole chunks with it; ``ChunkSolverSpec`` is its picklable description, from which a worker
process (``gridrl.scenarios.workers.ProcessPool``) or a Ray actor (``gridrl.scenarios.executors``)
builds its own.

A chunk is a task ``(Chunk, SeedSequence)``: its rows are drawn from that seed on fresh power-flow
solvers, so its arrays depend on the chunk alone, not on the process that solved it nor on the
chunks solved there before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from gridrl.grid import Grid
from gridrl.scenarios.dataset_arrays import (
    Arrays,
    batch_arrays,
    label_arrays,
    make_optimum,
    optimum_arrays,
    oracle_arrays,
)
from gridrl.scenarios.dataset_config import Chunk, DatasetConfig
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler, SolveStats

#: a chunk to solve: the chunk and the seed its rows are drawn from
ChunkTask = tuple[Chunk, np.random.SeedSequence]
#: a solved chunk: (its index, its parts, its figures); parts: "samples" (every row), and "oracle" /
#: "optimum" (the rows from ``label_from`` on, when the config asks for them; each with its ``labelled`` flag)
ChunkResult = tuple[int, dict[str, Arrays], dict]


class ChunkSolver:
    """Samples and labels a dataset's chunks (``run``) for one grid and config.

    ``problem``: the grid's ``ControlProblem`` when one is built already (else built here with the
    config's threads and frequency tolerance); ``optimum``: the AC-OPF optimum when one is built
    already (used only when the config asks for it). ``store_states`` None in the config: store the
    post-disturbance states for grids of at most 500 buses.
    """

    def __init__(
        self, grid: Grid, config: DatasetConfig, problem: ControlProblem | None = None, optimum: object | None = None
    ):
        if problem is None:
            problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
        self.problem = problem
        self.config = config
        self.sampler = SnapshotSampler(problem)
        self.oracle = getattr(RedispatchOracle, config.oracle_preset)(problem) if config.oracle else None
        self.optimum = (optimum if optimum is not None else make_optimum(problem)) if config.optimum else None
        self.store_states = config.store_states if config.store_states is not None else grid.n_bus <= 500

    def run(self, task: ChunkTask) -> ChunkResult:
        """Sample and label one chunk: (index, parts, stats)."""
        chunk, seed_seq = task
        problem, sampler = self.problem, self.sampler
        start = time.perf_counter()
        # a reused lightsim2grid sweep carries state between solves (results differ in the last bits with
        # its history): start every chunk from fresh sweeps, so that a chunk does not depend on which
        # chunks its worker solved before
        problem.engine.reset_solvers()
        sampler.stats = SolveStats()
        batch = sampler.sample(chunk.size, np.random.default_rng(seed_seq))
        parts = {"samples": batch_arrays(problem, batch, self.store_states)}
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
            oracle_rows=0,
            optimum_rows=0,
        )
        labels = (("oracle", self.oracle, oracle_arrays), ("optimum", self.optimum, optimum_arrays))
        for name, solver, solve in labels:
            if solver is None or not len(rows):
                continue
            t = time.perf_counter()
            labelled = self.config.labelled_rows(name, chunk)
            index = np.flatnonzero(labelled)
            solved = solve(problem, solver, batch, rows[index]) if len(index) else None
            parts[name] = label_arrays(problem, name, labelled, solved)
            stats[f"{name}_s"] = time.perf_counter() - t
            stats[f"{name}_rows"] = int(labelled.sum())
        stats["labelled_rows"] = len(rows) if len(parts) > 1 else 0
        stats["seconds"] = time.perf_counter() - start
        return chunk.index, parts, stats


@dataclass(frozen=True)
class ChunkSolverSpec:
    """A ``ChunkSolver`` to build in a worker process of its own (picklable: the grid and the config)."""

    grid: Grid
    config: DatasetConfig

    def build(self) -> ChunkSolver:
        """The solver, in the process that will use it: one core each, and no OpenMP pool (a forked
        parent's does not survive the fork)."""
        torch.set_num_threads(1)
        return ChunkSolver(self.grid, self.config)
