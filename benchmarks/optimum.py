#!/usr/bin/env python
"""The AC optimum (``gridrl.scenarios.optimum.ACOptimum``) against the benchmark and the LP oracle.

For each grid, ``--n`` snapshots from ``SnapshotSampler(problem).sample(n, default_rng(seed))``; on
each, the paper's benchmark (solved by the sampler), ``RedispatchOracle.solve`` and
``ACOptimum.solve`` warm-started from the snapshot's post-disturbance state. Printed per grid:

* converged / feasible: shares of snapshots where IPOPT succeeded / where the optimum's setpoints,
  re-solved by the engine, pass ``ControlProblem.solved``; the same for the oracle and the benchmark;
* mean losses of benchmark, oracle and optimum over the snapshots where oracle and optimum are both
  feasible (``common``);
* ``oracle share``: (bench - oracle) / (bench - optimum), the part of the benchmark->optimum loss
  reduction the oracle achieves, averaged over ``common``;
* ms per solve (median / p90) of the optimum (``solve``: NLP set-up, IPOPT, engine re-solve) and of the
  oracle, IPOPT iterations (median / max), and the NLP build time.

Timings on one core: the BLAS/OpenMP thread counts are set to 1 before numpy is imported. The load
average (``os.getloadavg``) is printed with the table, the machine may be shared.

Run: ``python benchmarks/optimum.py [--grids ieee39,ieee118] [--n 50] [--seed 0]``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gridrl.grid import load_grid  # noqa: E402
from gridrl.scenarios.optimum import ACOptimum  # noqa: E402
from gridrl.scenarios.oracle import RedispatchOracle  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.scenarios.sampler import SnapshotSampler  # noqa: E402


def bench_grid(name: str, n: int, seed: int) -> dict:
    problem = ControlProblem(load_grid(name))
    batch = SnapshotSampler(problem).sample(n, np.random.default_rng(seed))
    t = time.perf_counter()
    optimum = ACOptimum(problem)
    build_s = time.perf_counter() - t
    oracle = RedispatchOracle(problem)
    inputs = batch.post_inputs()
    opt, orc = [], []
    for i in range(n):
        row, post = inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))
        orc.append(oracle.solve(row, post))
        opt.append(optimum.solve(row, post))
    bench_ok = problem.solved(batch.benchmark, batch.benchmark_setpoint_mw)
    opt_ok = np.array([r.feasible for r in opt])
    orc_ok = np.array([r.feasible for r in orc])
    common = opt_ok & orc_ok & batch.benchmark.converged
    bench_loss = batch.benchmark.loss_mw
    orc_loss = np.array([r.loss_mw for r in orc])
    opt_loss = np.array([r.loss_mw for r in opt])
    gap = bench_loss - opt_loss
    share = np.where(common & (gap > 1e-9), (bench_loss - orc_loss) / np.where(gap > 1e-9, gap, 1.0), np.nan)
    # the optimum must never lose to a feasible heuristic
    beaten_by = int(((orc_ok & opt_ok) & (orc_loss < opt_loss - 1e-6)).sum()) + int(
        ((bench_ok & opt_ok) & (bench_loss < opt_loss - 1e-6)).sum()
    )
    ms = np.array([r.solve_ms for r in opt])
    orc_ms = np.array([r.solve_ms for r in orc])
    its = np.array([r.iterations for r in opt])
    band = problem.freq_tolerance_hz * problem.engine.beta_mw_per_hz
    at_edge = np.array([abs(r.imbalance_mw) for r in opt]) >= 0.999 * band
    on = problem.grid.gen_in_service
    before = batch.gen_setpoint_mw[:, on]
    moved_opt = np.abs(np.stack([r.gen_setpoint_mw[on] for r in opt]) - before).sum(axis=1)
    moved_orc = np.abs(np.stack([r.gen_setpoint_mw[on] for r in orc]) - before).sum(axis=1)
    return {
        "grid": name,
        "n_bus": problem.grid.n_bus,
        "n": n,
        "converged": np.mean([r.converged for r in opt]),
        "feasible": opt_ok.mean(),
        "oracle_feasible": orc_ok.mean(),
        "bench_feasible": bench_ok.mean(),
        "common": int(common.sum()),
        "bench_loss": bench_loss[common].mean() if common.any() else np.nan,
        "oracle_loss": orc_loss[common].mean() if common.any() else np.nan,
        "opt_loss": opt_loss[common].mean() if common.any() else np.nan,
        "moved_opt": moved_opt[common].mean() if common.any() else np.nan,
        "moved_orc": moved_orc[common].mean() if common.any() else np.nan,
        "lost": batch.lost_mw.mean(),
        "oracle_share": np.nanmean(share) if np.isfinite(share).any() else np.nan,
        "max_engine_gap": np.nanmax(np.abs(opt_loss - np.array([r.opf_loss_mw for r in opt]))),
        "beaten": beaten_by,
        "band_edge": at_edge.mean(),
        "ms_med": np.median(ms),
        "ms_p90": np.percentile(ms, 90),
        "orc_ms_med": np.median(orc_ms),
        "it_med": np.median(its),
        "it_max": its.max(),
        "build_s": build_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grids", default="ieee39,ieee118", help="comma-separated bundled grids")
    ap.add_argument("--n", type=int, default=50, help="snapshots per grid")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = []
    for name in args.grids.split(","):
        rows.append(bench_grid(name.strip(), args.n, args.seed))
    load = os.getloadavg()
    print(
        f"# AC optimum vs benchmark and oracle; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; seed {args.seed}"
    )
    print(
        "| grid | buses | snapshots | converged | feasible | oracle feas. | bench feas. | common | "
        "bench loss MW | oracle loss MW | optimum loss MW | oracle share | MW moved oracle / optimum (lost) | "
        "|eng-NLP| MW | beaten | S at band edge | "
        "optimum ms med / p90 | oracle ms med | IPOPT it med / max | build s |"
    )
    print("|" + "---|" * 21)
    for r in rows:
        print(
            f"| {r['grid']} | {r['n_bus']} | {r['n']} | {r['converged']:.0%} | {r['feasible']:.0%} | "
            f"{r['oracle_feasible']:.0%} | {r['bench_feasible']:.0%} | {r['common']} | {r['bench_loss']:.2f} | "
            f"{r['oracle_loss']:.2f} | {r['opt_loss']:.2f} | {r['oracle_share']:.1%} | "
            f"{r['moved_orc']:.0f} / {r['moved_opt']:.0f} ({r['lost']:.0f}) | {r['max_engine_gap']:.1e} | "
            f"{r['beaten']} | {r['band_edge']:.0%} | {r['ms_med']:.0f} / {r['ms_p90']:.0f} | {r['orc_ms_med']:.0f} | "
            f"{r['it_med']:.0f} / {r['it_max']} | {r['build_s']:.2f} |"
        )
    print(
        "\nlosses: means over 'common' (oracle and optimum feasible, benchmark converged); 'oracle share': "
        "(bench - oracle) / (bench - optimum) averaged there; 'MW moved': sum over units of |new - old "
        "setpoint| (mean over 'common'), 'lost' the mean HVDC power lost; '|eng-NLP|': max |engine - NLP "
        "losses|; 'beaten': snapshots where a feasible oracle or "
        "benchmark has lower losses than the optimum (must be 0); optimum ms: whole ACOptimum.solve (warm start "
        "from the post-disturbance state, IPOPT, engine re-solve)."
    )


if __name__ == "__main__":
    main()
