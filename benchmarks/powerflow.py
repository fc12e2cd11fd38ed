#!/usr/bin/env python
"""Speed of the power-flow adapter (``gridrl.powerflow.PowerFlowEngine``) against raw lightsim2grid.

For each grid, on the adapter's own lightsim2grid model (``engine.model``: distributed slack for
primary response, HVDC static generators, load-damping storages) and with the same injections
(the case's, HVDC at 0 MW as the model holds them) and the same start ``engine.v_init``:

* ``adapter``: ``engine.solve`` on 1 row, and on batches of 64 / 1024 rows with 1 and 2 threads
  (ms per power flow = call time / rows). Outputs are the full ``PowerFlowResult``.
* ``raw ac_pf``: ``LSGrid.ac_pf(V0.copy(), max_iter, tol)`` alone, and followed by reading the
  results (``get_line_res1/2``, ``get_trafo_res1/2``, ``get_gen_res``) for a fair comparison.
* ``raw sweep``: for batches, lightsim2grid's ``ScenarioSweepCPP`` driven directly (set
  injections, compute, read voltages, branch and generator results), no Python around it.

Ratios are adapter / (raw ac_pf + read) and, for batches, adapter / raw sweep. The target is <= 1.5.
All times are medians of ``time.perf_counter`` samples, adapter and raw interleaved, after one
warm-up round; a sample budget per measurement keeps the whole run to about two minutes on 2 cores
(the 1024-row batches of the 2000-bus case are then timed once, cold: ``samples`` = 1).

Run: ``python benchmarks/powerflow.py [--grids ieee39,ieee118,activsg2000] [--repeats 200]``
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gridrl.grid import available_grids, build_grid, load_grid  # noqa: E402
from gridrl.powerflow import PowerFlowEngine, auto_algorithm  # noqa: E402

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import lightsim2grid
    from lightsim2grid.lightsim2grid_cpp import ScenarioSweepCPP

# Fallbacks while there is no bundled overlay for a grid: the bundled case with a minimal mapping.
FALLBACK = {
    "ieee118": {
        "name": "ieee118",
        "case": "pglib_opf_case118_ieee.m",
        "monitored": {"ties": "none", "flowgates": [{"name": "f_1_2", "branches": [[1, 2]]}]},
    },
    "activsg2000": {"name": "activsg2000", "case": "case_ACTIVSg2000.m"},
}
BATCHES = (64, 1024)
THREADS = (1, 2)


def get_grid(name: str):
    if name in available_grids() or name.endswith((".m", ".yaml", ".yml")):
        return load_grid(name), "overlay"
    if name in FALLBACK:
        return build_grid(FALLBACK[name], require_hvdc=False), f"mapping ({FALLBACK[name]['case']})"
    raise SystemExit(f"unknown grid {name!r}; overlays: {available_grids()}, fallbacks: {sorted(FALLBACK)}")


def measure(fns: dict, repeats: int, budget_s: float) -> dict:
    """Median seconds per call of each function in ``fns``, sampled interleaved (one call of each in
    turn, so that a noisy machine hits them alike) after one warm-up round, up to ``repeats``
    rounds or until ``budget_s`` is spent. When a single call takes more than half the budget,
    the first (cold) round is the only sample. Returns {name: (median_s, n_samples)}."""
    first = {}
    for key, fn in fns.items():
        t = time.perf_counter()
        fn()
        first[key] = time.perf_counter() - t
    if max(first.values()) > budget_s / 2:
        return {key: (t, 1) for key, t in first.items()}
    samples: dict = {key: [] for key in fns}
    start = time.perf_counter()
    for _ in range(repeats):
        for key, fn in fns.items():
            t = time.perf_counter()
            fn()
            samples[key].append(time.perf_counter() - t)
        if time.perf_counter() - start > budget_s:
            break
    return {key: (float(np.median(v)), len(v)) for key, v in samples.items()}


def bench_grid(name: str, repeats: int, budget_s: float) -> tuple[list[tuple], str]:
    grid, source = get_grid(name)
    rows = []
    engines = {t: PowerFlowEngine(grid, n_threads=t) for t in THREADS}
    e1 = engines[1]
    model, v0, max_iter, tol = e1.model, e1.v_init, e1.max_iter, e1.tol

    def inputs(batch: int):
        inp = e1.case_inputs(batch)
        inp.hvdc_p_mw[:] = 0.0  # the model's static generators hold 0 MW: the same injections as raw
        return inp

    # raw lightsim2grid on the adapter's model
    def raw():
        v = model.ac_pf(v0.copy(), max_iter, tol)
        if v.shape[0] == 0:
            raise RuntimeError(f"{name}: raw ac_pf diverged")
        return v

    def raw_read():
        v = raw()
        model.get_line_res1()
        model.get_line_res2()
        model.get_trafo_res1()
        model.get_trafo_res2()
        model.get_gen_res()
        return v

    one = inputs(1)
    check = e1.solve(one)
    assert check.converged.all(), f"{name}: adapter did not converge on the case"
    dvm = float(np.max(np.abs(np.abs(raw()) - check.bus_vm_pu[0])))
    nit_raw = model.get_algo().get_nb_iter()
    m = measure({"adapter": lambda: e1.solve(one), "raw": raw, "raw_read": raw_read}, repeats, budget_s)
    t_raw, t_raw_read = m["raw"][0], m["raw_read"][0]
    rows.append(
        (
            name,
            grid.n_bus,
            "single row",
            1,
            m["adapter"][0] * 1e3,
            t_raw * 1e3,
            t_raw_read * 1e3,
            m["adapter"][0] / t_raw_read,
            None,
            None,
            m["adapter"][1],
        )
    )

    n_line, n_trafo = len(e1._line_rows), len(e1._trafo_rows)
    for batch in BATCHES:
        inp = inputs(batch)
        for threads in THREADS:
            eng = engines[threads]
            sweep = ScenarioSweepCPP(model)
            sweep.nb_thread = threads
            sweep.compute_gen_results = True
            c = np.ascontiguousarray
            lp, lq, gp, hp = (
                c(a, dtype=np.float64) for a in (inp.load_p_mw, inp.load_q_mvar, inp.gen_p_mw, inp.hvdc_p_mw)
            )
            no_lines, no_trafos = np.zeros((batch, n_line), bool), np.zeros((batch, n_trafo), bool)
            state = {"contingencies_set": False, "converged": []}

            def adapter():
                state["converged"].append(bool(eng.solve(inp).converged.all()))

            def raw_sweep():
                sweep.modify_load_p(lp)
                sweep.modify_load_q(lq)
                sweep.modify_gen_p(gp)
                if hp.shape[1]:
                    sweep.modify_sgen_p(hp)
                if not state["contingencies_set"]:  # as the adapter: set once, they do not change
                    if n_line:
                        sweep.set_contingency_lines(no_lines)
                    if n_trafo:
                        sweep.set_contingency_trafos(no_trafos)
                    state["contingencies_set"] = True
                sweep.compute(v0, max_iter, tol)
                sweep.converged_mask()
                sweep.get_voltages()
                sweep.compute_branch_results()
                sweep.get_gen_results()

            m = measure({"adapter": adapter, "sweep": raw_sweep}, max(1, repeats // 20), budget_s)
            assert all(state["converged"]), f"{name}: batch {batch} did not converge"
            per_row, sweep_row = m["adapter"][0] / batch, m["sweep"][0] / batch
            rows.append(
                (
                    name,
                    grid.n_bus,
                    f"batch {batch}",
                    threads,
                    per_row * 1e3,
                    t_raw * 1e3,
                    t_raw_read * 1e3,
                    per_row / t_raw_read,
                    sweep_row * 1e3,
                    per_row / sweep_row,
                    m["adapter"][1],
                )
            )
    note = (
        f"{name}: {grid.summary()}; from {source}; Newton iterations {nit_raw} (raw) / "
        f"{int(check.n_iter[0])} (adapter); max |dVm| adapter vs raw {dvm:.1e} p.u."
    )
    return rows, note


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--grids",
        default="ieee39,ieee118,activsg2000",
        help="comma-separated grid names (bundled overlays, or ieee118/activsg2000 fallbacks)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=200,
        help="samples per single-row measurement (batches take repeats/20, at least 1)",
    )
    ap.add_argument(
        "--budget",
        type=float,
        default=2.0,
        help="seconds of sampling per measurement at most (a call longer than half of it is timed once)",
    )
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    print(
        f"lightsim2grid {lightsim2grid.__version__}, numpy {np.__version__}, Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs; the adapter's power-flow solver: {auto_algorithm()}"
    )
    all_rows, notes = [], []
    for name in [g.strip() for g in args.grids.split(",") if g.strip()]:
        rows, note = bench_grid(name, args.repeats, args.budget)
        all_rows += rows
        notes.append(note)
        print(f"done {name} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    print(
        "\nms per AC power flow (median). adapter = PowerFlowEngine.solve (primary response on);"
        "\nraw = LSGrid.ac_pf on engine.model, same V0 and injections; +read = with get_line/trafo_res1/2, get_gen_res;"
        "\nraw sweep = ScenarioSweepCPP driven directly with the same rows and threads.\n"
    )
    hdr = (
        "grid",
        "buses",
        "mode",
        "threads",
        "adapter",
        "raw ac_pf",
        "raw ac_pf+read",
        "adapter/(raw+read)",
        "raw sweep",
        "adapter/sweep",
        "samples",
    )
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    fmt = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"
    for r in all_rows:
        cells = [
            r[0],
            str(r[1]),
            r[2],
            str(r[3]),
            fmt(r[4]),
            fmt(r[5]),
            fmt(r[6]),
            fmt(r[7], 2) + "x",
            fmt(r[8]),
            "-" if r[9] is None else fmt(r[9], 2) + "x",
            str(r[10]),
        ]
        print("| " + " | ".join(cells) + " |")
    print()
    for n in notes:
        print(n)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
