"""Snapshot-dataset throughput:
``python benchmarks/dataset_throughput.py --grids ieee39,ieee118,activsg2000 --n 512 --workers 1,2``.

For every bundled grid (overlays in ``gridrl/conf/grid``), times ``generate_snapshots`` without the oracle
(sampling only: pre, post and benchmark power flows) and with it, on each worker count, and projects
the wall time of a 120,000-snapshot dataset with benchmark and oracle labels on 2 workers (the
paper's dataset size; target for activsg2000: <= 20 minutes).

ms/snapshot figures are wall time divided by snapshots (so they shrink with workers); the oracle's
share is the difference between the two runs. The setup (building the problem: nominal power flow
and limits) is timed once in-process and kept out of the per-snapshot rate, then added back once in
the projection.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gridrl.grid import available_grids, load_grid  # noqa: E402
from gridrl.grid.overlay import bundled_overlay  # noqa: E402
from gridrl.scenarios.dataset import DatasetConfig, generate_snapshots  # noqa: E402
from gridrl.scenarios.oracle import RedispatchOracle  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402

PROJECT_N = 120_000
PROJECT_WORKERS = 2
TARGET_MIN = {"activsg2000": 20.0}


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def time_setup(grid) -> float:
    """Seconds to build what each worker builds once: the problem (nominal state, limits) and PTDFs."""
    start = time.perf_counter()
    problem = ControlProblem(grid)
    RedispatchOracle(problem).ptdf(-1)
    return time.perf_counter() - start


def time_generate(grid, n: int, workers: int, oracle: bool, chunk_size: int, seed: int):
    config = DatasetConfig(
        n_snapshots=n, test_size=0, seed=seed, chunk_size=chunk_size, n_workers=workers, oracle=oracle
    )
    start = time.perf_counter()
    data = generate_snapshots(grid, config, progress=False)
    return time.perf_counter() - start, data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="ieee39,ieee118,activsg2000", help="comma-separated grid names")
    ap.add_argument("--n", type=int, default=512, help="snapshots per timed run")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help=f"snapshots per chunk (default: {DatasetConfig.chunk_size}, or less so that every worker "
        "gets at least 4 chunks; one chunk is one worker's task)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    workers = [int(w) for w in _csv(args.workers)]
    if args.n <= 0 or not workers or min(workers) <= 0:
        ap.error("--n and every --workers entry must be positive")
    chunk = args.chunk_size or max(1, min(DatasetConfig.chunk_size, -(-args.n // (4 * max(workers)))))
    print(f"{args.n} snapshots per run, chunk size {chunk}, workers {workers}")

    rows = []
    for name in _csv(args.grids):
        if bundled_overlay(name) is None:
            print(f"skip {name}: no bundled overlay {name} (available: {', '.join(available_grids())})")
            continue
        grid = load_grid(name)
        setup_s = time_setup(grid)
        print(
            f"{name}: {grid.n_bus} buses, {grid.n_gen} generators, {grid.n_monitored} monitored; setup {setup_s:.2f} s"
        )
        measured = {}
        for w in workers:
            t_sample, _ = time_generate(grid, args.n, w, False, chunk, args.seed)
            t_full, data = time_generate(grid, args.n, w, True, chunk, args.seed)
            # per-snapshot wall time, with the one-off setup taken out (it is paid once per run)
            per_sample = max(t_sample - setup_s, 1e-9) / args.n
            per_full = max(t_full - setup_s, 1e-9) / args.n
            measured[w] = per_full
            rows.append(
                dict(
                    grid=name,
                    workers=w,
                    sample_s=t_sample,
                    full_s=t_full,
                    rate_sample=args.n / t_sample,
                    rate_full=args.n / t_full,
                    ms_sampling=1e3 * per_sample,
                    ms_oracle=1e3 * max(per_full - per_sample, 0.0),
                    oracle_solve_ms=float(data["oracle", "solve_ms"].mean()),
                    feasible=float(data["oracle", "feasible"].double().mean()),
                )
            )
            print(f"  {w} worker(s): sampling {t_sample:.2f} s, with oracle {t_full:.2f} s")
        if PROJECT_WORKERS in measured:
            per, how = measured[PROJECT_WORKERS], "measured"
        else:  # ideal scaling from the largest measured worker count
            w_ref = max(measured)
            per, how = measured[w_ref] * w_ref / PROJECT_WORKERS, f"est. from {w_ref} worker(s)"
        minutes = (setup_s + PROJECT_N * per) / 60.0
        for r in rows:
            if r["grid"] == name:
                r["project_min"], r["project_how"] = minutes, how

    if not rows:
        print("no grid to time")
        return 1
    print()
    print(
        f"| grid | workers | snapshots/s (sampling) | snapshots/s (+oracle) | ms/snap sampling (3 PF) | "
        f"ms/snap oracle | oracle solve ms (per worker) | oracle feasible | "
        f"{PROJECT_N:,} snapshots, benchmark+oracle labels, {PROJECT_WORKERS} workers | target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        target = TARGET_MIN.get(r["grid"])
        verdict = (
            "-" if target is None else (f"<= {target:.0f} min: " + ("met" if r["project_min"] <= target else "MISSED"))
        )
        print(
            f"| {r['grid']} | {r['workers']} | {r['rate_sample']:.0f} | {r['rate_full']:.0f} | "
            f"{r['ms_sampling']:.2f} | "
            f"{r['ms_oracle']:.2f} | {r['oracle_solve_ms']:.2f} | {r['feasible']:.1%} | "
            f"{r['project_min']:.1f} min ({r['project_how']}) | {verdict} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
