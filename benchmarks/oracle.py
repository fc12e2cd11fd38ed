"""Re-dispatch oracle: quality and time of the ``fast`` and ``near_optimal`` presets against today's oracle.

Run: python benchmarks/oracle.py [--grids ieee39,ieee118,activsg2000] [--n 200,200,40] [--seed 0] [--optimum]

Per grid, on the same snapshots (``SnapshotSampler(problem).sample(n, default_rng(seed))``):
  * today: the oracle as it was before the sequential-LP rewrite (kept here, verbatim in substance, as
    the peer: dense PTDF inverse, SciPy ``linprog``, a loss-sensitivity solve per round, stop at the
    first AC-feasible round), timed in the same run;
  * fast (``RedispatchOracle.fast``, the default) and near_optimal (``RedispatchOracle.near_optimal``).
Columns: AC-feasible share; mean losses (over the snapshots every method solved); share of the
benchmark -> today reduction achieved (sum over those snapshots of benchmark - losses, divided by the
same for today); with ``--optimum`` also the share of the benchmark -> AC-optimum reduction
(``ACOptimum``, IPOPT; seconds per snapshot on activsg2000) and the optimum's own figures; ms per
snapshot, median / p90, as wall time and as CPU time of this process (the machine may be shared: CPU
time is less sensitive to other processes), and the load average at the start and end.

One core: ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` are set to 1 before numpy
is imported (unless already set), the power flow runs on one thread (``ControlProblem`` default),
HiGHS is told ``threads=1``; torch is not imported. The three oracles solve the snapshots interleaved
(snapshot by snapshot, in rotating order), after one untimed warm-up solve each (the one-off PTDF /
factorisations per outage are not part of the per-snapshot figures).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gridrl.grid import load_grid  # noqa: E402
from gridrl.grid.matpower import BUS_TYPE, REF_BUS_TYPE  # noqa: E402
from gridrl.powerflow import PowerFlowInputs  # noqa: E402
from gridrl.scenarios.oracle import RedispatchOracle, admittance_matrix, dc_ptdf  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.scenarios.sampler import SnapshotSampler  # noqa: E402


# ---------------------------------------------------------------------------------------------- today's oracle
def _today_loss_sensitivities(problem, result, ybus) -> np.ndarray:
    """Today's loss sensitivities: the Jacobian assembled with sparse products, one ``spsolve``."""
    from scipy.sparse import diags, hstack, vstack
    from scipy.sparse.linalg import spsolve

    g = problem.grid
    v = result.bus_vm_pu[0] * np.exp(1j * np.deg2rad(result.bus_va_deg[0]))
    ref = int(np.flatnonzero(g.case.bus[:, BUS_TYPE] == REF_BUS_TYPE)[0])
    pv = np.zeros(g.n_bus, dtype=bool)
    pv[g.gen_bus[g.gen_in_service]] = True
    non_ref = np.flatnonzero(np.arange(g.n_bus) != ref)
    pq = np.flatnonzero(~pv & (np.arange(g.n_bus) != ref))
    current = ybus @ v
    dv_m = diags(v / np.abs(v))
    ds_dvm = diags(v) @ np.conj(ybus @ dv_m) + diags(np.conj(current)) @ dv_m
    ds_dva = 1j * diags(v) @ np.conj(diags(current) - ybus @ diags(v))
    ds_dva, ds_dvm = ds_dva.tocsr(), ds_dvm.tocsr()
    jac = vstack(
        [
            hstack([ds_dva[non_ref][:, non_ref].real, ds_dvm[non_ref][:, pq].real]),
            hstack([ds_dva[pq][:, non_ref].imag, ds_dvm[pq][:, pq].imag]),
        ]
    ).tocsc()
    grad_ref = np.r_[ds_dva[ref].toarray()[0, non_ref].real, ds_dvm[ref].toarray()[0, pq].real]
    adjoint = spsolve(jac.T.tocsc(), grad_ref)
    lf = np.zeros(g.n_bus)
    lf[non_ref] = 1.0 + adjoint[: len(non_ref)]
    return lf


class TodayOracle:
    """The oracle before the rewrite (the peer): iterated LP, stop at the first AC-feasible round."""

    def __init__(self, problem, margin=0.01, max_rounds=4, move_penalty=1e-2, shed_penalty=10.0, trust=0.3):
        self.problem, self.margin, self.max_rounds = problem, margin, max_rounds
        self.move_penalty, self.shed_penalty, self.trust, self.trust_mw = move_penalty, shed_penalty, trust, 10.0
        g = problem.grid
        self._ptdf, self._ybus = {}, {}
        self._gen_on = np.flatnonzero(g.gen_in_service & (g.gen_p_max_mw > 0))
        self._beta_load = problem.engine.beta_load_mw_per_hz
        self._beta = problem.engine.beta_mw_per_hz

    def ptdf(self, outage):
        if outage not in self._ptdf:
            self._ptdf[outage] = dc_ptdf(self.problem, outage)
        return self._ptdf[outage]

    def ybus(self, outage):
        if outage not in self._ybus:
            self._ybus[outage] = admittance_matrix(self.problem, outage)
        return self._ybus[outage]

    def _monitored_rows(self, ptdf, result):
        p = self.problem
        rows, flows, two_sided = [], [], []
        for i, m in enumerate(p.grid.monitored):
            rows.append((m.signs[:, None] * ptdf[m.branches]).sum(axis=0))
            if m.kind == "tie":
                flows.append(result.branch_p_from_mw[0, m.branches[0]])
                two_sided.append(True)
            else:
                flows.append(p.monitored_flow_mw(result)[0, i])
                two_sided.append(False)
        return np.array(rows), np.array(flows), np.array(two_sided)

    def solve(self, inputs, result):
        start = time.perf_counter()
        p, g = self.problem, self.problem.grid
        setpoint = inputs.gen_p_mw[0].copy()
        load_p = inputs.load_p_mw[0].copy()
        shed = np.zeros(g.n_load)
        controllable = g.controllable_loads
        max_shed = g.max_shed_fraction * np.clip(load_p, 0.0, None)
        ptdf = self.ptdf(int(inputs.branch_outage[0]))
        p_min, p_max = g.gen_p_min_mw, g.gen_p_max_mw
        outside = g.gen_in_service & ((setpoint > p_max) | (setpoint < p_min))
        gens = np.union1d(self._gen_on, np.flatnonzero(outside)) if outside.any() else self._gen_on
        gen_bus, load_bus = g.gen_bus[gens], g.load_bus[controllable]
        limit = p.limit_mw * (1.0 - self.margin)
        current = result
        for rounds in range(1, self.max_rounds + 1):
            if not current.converged[0] or (rounds > 1 and p.solved(current, setpoint[None])[0]):
                break
            imbalance = current.primary_response_mw[0]
            gen_response = current.gen_p_mw[0] - np.where(g.gen_in_service, setpoint, 0.0)
            damping = imbalance * self._beta_load / self._beta
            const_inj = -np.bincount(g.gen_bus, gen_response, g.n_bus) - np.bincount(g.load_bus, damping, g.n_bus)
            lf = _today_loss_sensitivities(p, current, self.ybus(int(inputs.branch_outage[0])))
            sens, mon_flow, two_sided = self._monitored_rows(ptdf, current)
            lf_gen, lf_load = lf[gen_bus], lf[load_bus]
            n_g, n_l = len(gens), len(load_bus)
            c = np.r_[lf_gen + self.move_penalty, -lf_gen + self.move_penalty, lf_load + self.shed_penalty]
            a_eq = np.r_[1.0 - lf_gen, -(1.0 - lf_gen), 1.0 - lf_load][None]
            b_eq = np.array([imbalance + lf @ const_inj])
            s_gen, s_load = sens[:, gen_bus], sens[:, load_bus]
            a_flow = np.hstack([s_gen, -s_gen, s_load])
            base = mon_flow + sens @ const_inj
            force_up = np.clip(p_min[gens] - setpoint[gens], 0.0, None)
            force_down = np.clip(setpoint[gens] - p_max[gens], 0.0, None)
            a_ub = [a_flow, np.r_[np.ones(2 * n_g), np.zeros(n_l)][None]]
            b_ub = [
                limit - base,
                [(1.0 + self.trust) * abs(imbalance) + self.trust_mw + force_up.sum() + force_down.sum()],
            ]
            if two_sided.any():
                a_ub.append(-a_flow[two_sided])
                b_ub.append(limit[two_sided] + base[two_sided])
            upper = np.r_[
                np.clip(p_max[gens] - setpoint[gens], 0, None),
                np.clip(setpoint[gens] - p_min[gens], 0, None),
                np.clip(max_shed[controllable] - shed[controllable], 0, None),
            ]
            lower = np.r_[force_up, force_down, np.zeros(n_l)]
            lp = linprog(
                c,
                A_ub=np.vstack(a_ub),
                b_ub=np.concatenate(b_ub),
                A_eq=a_eq,
                b_eq=b_eq,
                bounds=np.c_[lower, np.maximum(upper, lower)],
                method="highs",
            )
            if lp.status != 0:
                break
            x = lp.x
            setpoint[gens] = np.clip(setpoint[gens] + x[:n_g] - x[n_g : 2 * n_g], p_min[gens], p_max[gens])
            shed[controllable] += x[2 * n_g :]
            current = p.solve(
                PowerFlowInputs(
                    load_p_mw=(load_p - shed)[None],
                    load_q_mvar=inputs.load_q_mvar,
                    gen_p_mw=setpoint[None],
                    hvdc_p_mw=inputs.hvdc_p_mw,
                    branch_outage=inputs.branch_outage,
                )
            )
        feasible = bool(p.solved(current, setpoint[None])[0])
        return dict(feasible=feasible, loss_mw=float(current.loss_mw[0]), solve_ms=1e3 * (time.perf_counter() - start))


# ---------------------------------------------------------------------------------------------- measurement
def _run(solvers: dict, batch, n: int) -> dict:
    """Solve every snapshot with every solver, interleaved (snapshot by snapshot, the order rotating, so
    that a change in the machine's load hits them alike); each solver first solves snapshot 0 once
    untimed (warm-up: the one-off PTDF / factorisations, reported as ``setup_s``)."""
    inputs = batch.post_inputs()
    row = lambda i: (inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1)))
    out = {k: dict(feasible=[], loss=[], wall_ms=[], cpu_ms=[], rounds=[]) for k in solvers}
    for label, solver in solvers.items():
        t0 = time.perf_counter()
        solver.solve(*row(0))
        out[label]["setup_s"] = time.perf_counter() - t0
    labels = list(solvers)
    for i in range(n):
        for label in labels[i % len(labels) :] + labels[: i % len(labels)]:
            w, c = time.perf_counter(), time.process_time()
            res = solvers[label].solve(*row(i))
            r = out[label]
            r["wall_ms"].append(1e3 * (time.perf_counter() - w))
            r["cpu_ms"].append(1e3 * (time.process_time() - c))
            if not isinstance(res, dict):
                res = dict(feasible=res.feasible, loss_mw=res.loss_mw, iterations=res.iterations)
            r["feasible"].append(res["feasible"])
            r["loss"].append(res["loss_mw"])
            r["rounds"].append(res.get("iterations", np.nan))
    for r in out.values():
        for key in ("feasible", "loss", "wall_ms", "cpu_ms", "rounds"):
            r[key] = np.array(r[key], dtype=bool if key == "feasible" else float)
    return out


def _share(bench, loss, ref, mask) -> float:
    gain = (bench - ref)[mask].sum()
    return float((bench - loss)[mask].sum() / gain) if gain > 0 else float("nan")


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="ieee39,ieee118,activsg2000", help="comma-separated grid names")
    ap.add_argument("--n", default="200,200,40", help="snapshots per grid (one value, or one per grid)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--optimum", action="store_true", help="also solve the AC optimum (ACOptimum, IPOPT)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    args = ap.parse_args(argv)
    grids = _csv(args.grids)
    ns = [int(v) for v in _csv(args.n)]
    ns = ns * len(grids) if len(ns) == 1 else ns
    if len(ns) != len(grids) or min(ns) <= 0:
        ap.error("--n: one positive value, or one per grid")
    load_start = os.getloadavg()
    print(
        f"load average at start {load_start[0]:.2f} (1 min), {os.cpu_count()} CPUs; "
        "threads: OMP 1, power flow 1, HiGHS 1"
    )

    table, dump = [], {}
    for name, n in zip(grids, ns):
        problem = ControlProblem(load_grid(name))
        batch = SnapshotSampler(problem).sample(n, np.random.default_rng(args.seed))
        bench = batch.benchmark.loss_mw
        g = problem.grid
        print(f"{name}: {g.n_bus} buses, {g.n_gen} units, {g.n_monitored} monitored; {n} snapshots")
        solvers = {
            "today": TodayOracle(problem),
            "fast": RedispatchOracle.fast(problem),
            "near_optimal": RedispatchOracle.near_optimal(problem),
        }
        runs = _run(solvers, batch, n)
        optimum = None
        if args.optimum:
            from gridrl.scenarios.optimum import ACOptimum

            opt = ACOptimum(problem)
            inputs = batch.post_inputs()
            out = [opt.solve(inputs.rows(slice(i, i + 1)), start=batch.post.rows(slice(i, i + 1))) for i in range(n)]
            optimum = dict(
                feasible=np.array([o.feasible for o in out]),
                loss=np.array([o.loss_mw for o in out]),
                wall_ms=np.array([o.solve_ms for o in out]),
            )
        today = runs["today"]
        every = np.logical_and.reduce([r["feasible"] for r in runs.values()])
        with_opt = every & optimum["feasible"] if optimum is not None else None
        for label, r in runs.items():
            row = dict(
                grid=name,
                method=label,
                n=n,
                feasible=float(r["feasible"].mean()),
                feasible_where_today=bool((r["feasible"] | ~today["feasible"]).all()),
                loss=float(r["loss"][every].mean()),
                bench_loss=float(bench[every].mean()),
                share_today=_share(bench, r["loss"], today["loss"], every),
                share_opt=_share(bench, r["loss"], optimum["loss"], with_opt) if optimum is not None else None,
                wall_med=float(np.median(r["wall_ms"])),
                wall_p90=float(np.percentile(r["wall_ms"], 90)),
                cpu_med=float(np.median(r["cpu_ms"])),
                cpu_p90=float(np.percentile(r["cpu_ms"], 90)),
                rounds=float(np.nanmean(r["rounds"])) if np.isfinite(r["rounds"]).any() else float("nan"),
                setup_s=r["setup_s"],
            )
            table.append(row)
            print(
                f"  {label:>12}: feasible {row['feasible']:.1%}, loss {row['loss']:.2f} MW, "
                f"share of today's gain {row['share_today']:.3f}"
                + (f", of the optimum's {row['share_opt']:.3f}" if optimum is not None else "")
                + f", {row['wall_med']:.2f} ms wall / {row['cpu_med']:.2f} ms CPU (median)"
                + f", setup {row['setup_s']:.2f} s"
            )
        if optimum is not None:
            table.append(
                dict(
                    grid=name,
                    method="AC optimum",
                    n=n,
                    feasible=float(optimum["feasible"].mean()),
                    feasible_where_today=bool((optimum["feasible"] | ~today["feasible"]).all()),
                    loss=float(optimum["loss"][with_opt].mean()),
                    bench_loss=float(bench[with_opt].mean()),
                    share_today=_share(bench, optimum["loss"], today["loss"], with_opt),
                    share_opt=1.0,
                    wall_med=float(np.median(optimum["wall_ms"])),
                    wall_p90=float(np.percentile(optimum["wall_ms"], 90)),
                    cpu_med=float("nan"),
                    cpu_p90=float("nan"),
                    rounds=float("nan"),
                    setup_s=float("nan"),
                )
            )
        dump[name] = {
            k: {kk: vv.tolist() for kk, vv in v.items() if isinstance(vv, np.ndarray)} for k, v in runs.items()
        }
    load_end = os.getloadavg()
    print()
    print(f"load average (1 min): {load_start[0]:.2f} at start, {load_end[0]:.2f} at end")
    print(
        "| grid | method | snapshots | AC-feasible | feasible wherever today is | mean loss MW (benchmark) | "
        "share of benchmark->today | share of benchmark->optimum | ms/snapshot wall median / p90 | "
        "ms CPU median / p90 | AC rounds |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v, f: "-" if v is None or not np.isfinite(v) else format(v, f)
    for r in table:
        print(
            f"| {r['grid']} | {r['method']} | {r['n']} | {r['feasible']:.1%} | "
            f"{'yes' if r['feasible_where_today'] else 'NO'} | {r['loss']:.2f} ({r['bench_loss']:.2f}) | "
            f"{fmt(r['share_today'], '.3f')} | {fmt(r['share_opt'], '.3f')} | "
            f"{fmt(r['wall_med'], '.2f')} / {fmt(r['wall_p90'], '.2f')} | {fmt(r['cpu_med'], '.2f')} / "
            f"{fmt(r['cpu_p90'], '.2f')} | {fmt(r['rounds'], '.1f')} |"
        )
    if args.json:
        args.json.write_text(json.dumps(dict(table=table, per_snapshot=dump, load=[load_start, load_end]), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
