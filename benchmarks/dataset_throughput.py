"""Snapshot-dataset throughput against its power-flow bound:
``python benchmarks/dataset_throughput.py --grids ieee39,ieee118,activsg2000 --workers 1,2``.

For every grid and worker count, three timed runs of ``make_dataset`` (to a scratch folder, chunk by
chunk through the work folder as the recipe does):

* train: ``--n`` snapshots with the benchmark's labels only (the train split's labels);
* bare: the identical power flows alone -- every batched ``problem.solve`` call of those chunks, with
  the same inputs and starting voltages (recorded by ``SnapshotSampler.solve_log``), replayed on the
  same number of processes (chunks dealt round-robin; the slowest process's time);
* test: ``--n-test`` snapshots labelled by the re-dispatch oracle too (the test split's labels), once
  per oracle preset (``fast``, the default, and ``near_optimal``).

The one-off cost of a run (processes, building the problem, its starting voltages, the folders) is
measured with a one-snapshot-per-worker run and taken out of the per-snapshot rates. ``bare /
pipeline`` is how close the pipeline runs to its power-flow bound (goal >= 0.7). The projection is
the wall time of 120,000 train + 20,000 test snapshots on 2 workers (targets for activsg2000: the
train split <= 20 min; the test split with near-optimal oracle labels <= 20 min).

All timings are wall clock on whatever else the machine runs: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from gridrl.grid import available_grids, load_grid  # noqa: E402
from gridrl.grid.overlay import bundled_overlay  # noqa: E402
from gridrl.powerflow import auto_algorithm  # noqa: E402
from gridrl.scenarios.dataset import ORACLE_PRESETS, DatasetConfig, chunk_plan, make_dataset  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.scenarios.sampler import SnapshotSampler  # noqa: E402

PROJECT_TRAIN, PROJECT_TEST, PROJECT_WORKERS = 120_000, 20_000, 2
TARGET_MIN = {"activsg2000": 20.0}  # each split
DEFAULT_N = {"ieee39": 8192, "ieee118": 4096, "activsg2000": 1024}
DEFAULT_N_TEST = {"ieee39": 256, "ieee118": 128, "activsg2000": 32}


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def run_dataset(grid, scratch: Path, **config) -> tuple[float, dict]:
    """Wall seconds and meta of one ``make_dataset`` run into a fresh folder under ``scratch``."""
    out = Path(tempfile.mkdtemp(dir=scratch)) / "ds"
    start = time.perf_counter()
    _, _, meta = make_dataset(grid, DatasetConfig(**config), out_dir=out, progress=False)
    return time.perf_counter() - start, meta


# ---------------------------------------------------------------------------------------------- bare replay
def _replay_worker(grid, config: DatasetConfig, chunks: list[int], barrier, queue) -> None:
    """Record the power flows of ``chunks`` (untimed), wait for the other processes, then replay them."""
    import torch

    torch.set_num_threads(1)
    problem = ControlProblem(grid, n_threads=config.n_threads, freq_tolerance_hz=config.freq_tolerance_hz)
    sampler = SnapshotSampler(problem)
    sampler.block_starts()
    plan = chunk_plan(config)
    seeds = np.random.SeedSequence(config.seed).spawn(len(plan))
    logs = []
    for k in chunks:
        sampler.solve_log = []
        problem.engine.reset_solvers()
        sampler.sample(plan[k].size, np.random.default_rng(seeds[k]))
        logs.append(sampler.solve_log)
    barrier.wait()
    engine = problem.engine
    start = time.perf_counter()
    for log in logs:
        engine.reset_solvers()  # as the pipeline does per chunk
        for v_init, inputs in log:
            engine.v_init = v_init
            problem.solve(inputs)
    queue.put(time.perf_counter() - start)


def bare_seconds(grid, config: DatasetConfig) -> float:
    """Wall seconds of the pipeline's power flows alone on ``config.n_workers`` processes."""
    w = config.n_workers
    n_chunks = len(chunk_plan(config))
    ctx = mp.get_context("fork")
    barrier, queue = ctx.Barrier(w), ctx.Queue()
    procs = [
        ctx.Process(target=_replay_worker, args=(grid, config, list(range(i, n_chunks, w)), barrier, queue))
        for i in range(w)
    ]
    for p in procs:
        p.start()
    times = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return max(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="ieee39,ieee118,activsg2000", help="comma-separated grid names")
    ap.add_argument("--n", type=int, default=None, help=f"train snapshots per timed run (default {DEFAULT_N})")
    ap.add_argument("--n-test", type=int, default=None, help=f"oracle-labelled snapshots (default {DEFAULT_N_TEST})")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--chunk-size", type=int, default=DatasetConfig.chunk_size, help="snapshots per chunk")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    workers = [int(w) for w in _csv(args.workers)]
    if not workers or min(workers) <= 0 or (args.n is not None and args.n <= 0):
        ap.error("--n and every --workers entry must be positive")
    print(
        f"workers {workers}, chunk size {args.chunk_size}, {os.cpu_count()} CPUs, load average {_load()}, "
        f"power-flow solver {auto_algorithm()}"
    )

    rows = []
    with tempfile.TemporaryDirectory(prefix="dataset_throughput_") as scratch_dir:
        scratch = Path(scratch_dir)
        for name in _csv(args.grids):
            if bundled_overlay(name) is None:
                print(f"skip {name}: no bundled overlay {name} (available: {', '.join(available_grids())})")
                continue
            grid = load_grid(name)
            n = args.n or DEFAULT_N.get(name, 1024)
            n_test = args.n_test or DEFAULT_N_TEST.get(name, 64)
            print(f"{name}: {grid.n_bus} buses, {grid.n_gen} generators; {n} train, {n_test} test snapshots")
            for w in workers:
                base = dict(seed=args.seed, n_workers=w)
                t_setup, _ = run_dataset(grid, scratch, n_snapshots=w, test_size=0, chunk_size=1, oracle=False, **base)
                train_cfg = dict(n_snapshots=n, test_size=0, chunk_size=args.chunk_size, oracle=False, **base)
                load_before = _load()
                t_train, meta = run_dataset(grid, scratch, **train_cfg)
                t_bare = bare_seconds(grid, DatasetConfig(**train_cfg))
                test_chunk = max(1, -(-n_test // (2 * w)))  # >= 2 chunks per worker
                tests = {
                    preset: run_dataset(
                        grid,
                        scratch,
                        n_snapshots=n_test,
                        test_size=0,
                        chunk_size=test_chunk,
                        oracle_train=True,
                        oracle_preset=preset,
                        **base,
                    )
                    for preset in ORACLE_PRESETS
                }
                pipeline = max(t_train - t_setup, 1e-9)
                timing = meta["timing"]
                row = dict(
                    grid=name,
                    workers=w,
                    pf=timing["power_flows_per_snapshot"],
                    newton=timing["newton_iterations_per_snapshot"],
                    rate=n / pipeline,
                    train_ms=1e3 * pipeline / n,
                    bare_ms=1e3 * t_bare / n,
                    ratio=t_bare / pipeline,
                    oracle_ms={p: m["timing"]["oracle_ms_per_labelled_snapshot"] for p, (_, m) in tests.items()},
                    test_ms={p: 1e3 * max(t - t_setup, 1e-9) / n_test for p, (t, _) in tests.items()},
                    setup_s=t_setup,
                    load=f"{load_before} -> {_load()}",
                )
                rows.append(row)
                print(
                    f"  {w} worker(s): one-off {t_setup:.1f} s, train {t_train:.1f} s, bare power flows "
                    f"{t_bare:.1f} s, test "
                    + ", ".join(f"{t:.1f} s ({p} oracle)" for p, (t, _) in tests.items())
                    + f" (load {row['load']})"
                )
    if not rows:
        print("no grid to time")
        return 1
    for name in dict.fromkeys(r["grid"] for r in rows):
        mine = {r["workers"]: r for r in rows if r["grid"] == name}
        if PROJECT_WORKERS in mine:
            ref, how = mine[PROJECT_WORKERS], "measured"
            scale = 1.0
        else:  # ideal scaling from the largest measured worker count
            ref = mine[max(mine)]
            scale, how = ref["workers"] / PROJECT_WORKERS, f"est. from {ref['workers']} worker(s)"
        train_min = (ref["setup_s"] + PROJECT_TRAIN * ref["train_ms"] * scale / 1e3) / 60
        test_min = {p: (ref["setup_s"] + PROJECT_TEST * ms * scale / 1e3) / 60 for p, ms in ref["test_ms"].items()}
        for r in mine.values():
            r.update(train_min=train_min, test_min=test_min, how=how)

    print()
    presets = " / ".join(ORACLE_PRESETS)
    print(
        "| grid | workers | power flows / snapshot (Newton iterations) | snapshots/s (train labels) | "
        "ms/snapshot pipeline | ms/snapshot bare power flows | bare / pipeline | "
        f"oracle ms / test snapshot, per worker ({presets}) | ms / test snapshot, wall ({presets}) | "
        f"{PROJECT_TRAIN:,} train + {PROJECT_TEST:,} test ({presets}), {PROJECT_WORKERS} workers | target | "
        "load average (1/5/15 min) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        target = TARGET_MIN.get(r["grid"])
        verdict = "-"
        if target is not None:
            verdict = f"train <= {target:.0f} min: " + ("met" if r["train_min"] <= target else "MISSED")
            verdict += f"; {ORACLE_PRESETS[-1]} test <= {target:.0f} min: "
            verdict += "met" if r["test_min"][ORACLE_PRESETS[-1]] <= target else "MISSED"
        print(
            f"| {r['grid']} | {r['workers']} | {r['pf']:.0f} ({r['newton']:.1f}) | {r['rate']:.0f} | "
            f"{r['train_ms']:.2f} | {r['bare_ms']:.2f} | {r['ratio']:.2f} | "
            + " / ".join(f"{r['oracle_ms'][p]:.1f}" for p in ORACLE_PRESETS)
            + " | "
            + " / ".join(f"{r['test_ms'][p]:.1f}" for p in ORACLE_PRESETS)
            + f" | {r['train_min']:.1f} + "
            + " / ".join(f"{r['test_min'][p]:.1f}" for p in ORACLE_PRESETS)
            + f" min ({r['how']}) | {verdict} | {r['load']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
