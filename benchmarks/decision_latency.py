"""Latency of one decision on CPU: the policy alone, and the validated ensemble of five.

Run: python benchmarks/decision_latency.py [--grids ieee39,ieee118,activsg2000] [--repeats 200]

Policies have random weights (latency does not depend on training) with the default network
(128, 128) and the paper's (2048, 1024, 512); the policy alone is also timed with 2 torch threads
and as an int8 copy (``quantize_policy``, one thread). "ensemble + validation" is ``EnsembleDecider.decide``
with five agents: observation, the five policies (one stacked pass), one batched AC power flow of the five
proposals, ranking; "(+ state PF)" also solves the snapshot's own post-disturbance state first
(when the caller does not pass it in). A fallback's time is left out (the decision's own
``timings_ms`` up to validation are summed): the oracle's time is in the evaluation report.
Peer in the same run: one raw lightsim2grid ``ac_pf`` of the grid.

``--report docs/results/<grid> --dataset data/datasets/<test split>`` times the trained ensemble instead:
``EnsembleDecider.from_report`` on the report's saved policies, deciding the split's test snapshots (their
post-disturbance states passed in, solved first where
the split does not store them), p50 / p99 of observation + policies + validation, per
``--validation-threads`` and ``--validation`` mode (``all,ranked``: how many decisions and MW of losses
ranking changes against validating all five) and ``--algorithms`` (``NR_KLU,gridrl.NR_KLU_shared_factor``: one
decider per power-flow algorithm, taking turns decision by decision, so that each sees the same minutes of the host).
"""

import argparse
import copy
import itertools

import numpy as np
import torch

from gridrl.deploy import EnsembleDecider, Snapshot, deterministic_policy, quantize_policy
from gridrl.envs import observation_size
from gridrl.grid import load_grid
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler
from gridrl.training.builders import make_actor
from gridrl.training.evaluation import call_times_ms

NETWORKS = {"default (128, 128)": [128, 128], "paper (2048, 1024, 512)": [2048, 1024, 512]}


def percentiles(times_ms) -> tuple[float, float]:
    return float(np.percentile(times_ms, 50)), float(np.percentile(times_ms, 99))


def time_calls(fn, repeats: int) -> tuple[float, float]:
    return percentiles(call_times_ms(fn, repeats))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--grids", default="ieee39,ieee118,activsg2000")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--snapshots", type=int, default=8)
    parser.add_argument("--report", default=None, help="a report folder with saved policies (trained ensemble)")
    parser.add_argument("--dataset", default=None, help="with --report: the dataset whose test snapshots to decide")
    parser.add_argument(
        "--validation-threads", default=None, help="with --report: comma-separated thread counts to compare"
    )
    parser.add_argument(
        "--projection-threads",
        default=None,
        help="with --report: comma-separated thread counts of the shared projection to compare (default: the "
        "validation's)",
    )
    parser.add_argument(
        "--validation", default="all", help="with --report: comma-separated EnsembleDecider validation modes"
    )
    parser.add_argument(
        "--algorithms",
        default="auto",
        help="with --report: comma-separated PowerFlowEngine algorithms, their deciders taking turns decision by "
        "decision (NR_KLU,gridrl.NR_KLU_shared_factor: the native solver against lightsim2grid's in the same minutes)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.report:
        trained_ensemble(args)
        return
    print("torch threads: 1 unless said; milliseconds, p50 / p99")
    print(
        "| grid | network | policy alone | policy alone, 2 threads | policy alone, int8 | ensemble of 5 + validation "
        "| (+ state PF) | raw ac_pf |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.grids.split(","):
        grid = load_grid(name)
        problem = ControlProblem(grid)
        batch = SnapshotSampler(problem).sample(args.snapshots, np.random.default_rng(0))
        snaps = [Snapshot.from_batch(batch, i) for i in range(args.snapshots)]
        posts = [batch.post.rows(slice(i, i + 1)) for i in range(args.snapshots)]
        model, v0 = problem.engine.model, problem.engine.v_init
        raw = time_calls(lambda: model.ac_pf(v0.copy(), 20, 1e-8), max(args.repeats // 4, 20))
        n_obs = observation_size(grid)
        for label, hidden in NETWORKS.items():
            policies = []
            for seed in range(5):
                torch.manual_seed(seed)
                policies.append(deterministic_policy(make_actor(n_obs, grid.n_plant, hidden), grid.n_plant))
            obs = torch.randn(1, n_obs)
            with torch.no_grad():
                alone = time_calls(lambda: policies[0](obs), args.repeats)
                torch.set_num_threads(2)
                alone2 = time_calls(lambda: policies[0](obs), args.repeats)
                torch.set_num_threads(1)
                int8 = quantize_policy(policies[0])
                alone8 = time_calls(lambda: int8(obs), args.repeats)
            decider = EnsembleDecider(problem, policies, fallback="benchmark")

            def ensemble_ms(with_state: bool) -> tuple[float, float]:
                times = []
                for r in range(max(args.repeats // 4, 20) + 5):
                    i = r % len(snaps)
                    t = decider.decide(snaps[i], post=posts[i] if with_state else None).timings_ms
                    times.append(t["observation"] + t["policies"] + t["validation"])
                return percentiles(times[5:])

            ensemble, with_pf = ensemble_ms(True), ensemble_ms(False)
            print(
                f"| {name} | {label} | {alone[0]:.3f} / {alone[1]:.3f} | {alone2[0]:.3f} / {alone2[1]:.3f} | "
                f"{alone8[0]:.3f} / {alone8[1]:.3f} | {ensemble[0]:.2f} / {ensemble[1]:.2f} | "
                f"{with_pf[0]:.2f} / {with_pf[1]:.2f} | {raw[0]:.3f} / {raw[1]:.3f} |",
                flush=True,
            )


def trained_ensemble(args) -> None:
    import json
    from pathlib import Path

    from gridrl.powerflow import PowerFlowEngine
    from gridrl.scenarios.dataset import load_dataset, stored_result

    report = json.loads(Path(args.report, "report.json").read_text())
    problem = ControlProblem(load_grid(report["grid"]), freq_tolerance_hz=report["freq_tolerance_hz"])
    test = load_dataset(args.dataset)[1]
    n = min(args.repeats, test.batch_size[0])
    cases = []
    for i in range(n):
        snap = Snapshot.from_mapping(test[i])
        post = stored_result(test[i], "post")  # large grids' splits keep no states: solved here, not timed
        cases.append((snap, post if post is not None else problem.solve(snap.inputs())))
    problems = {}  # per algorithm: the problem itself for the one its engine took, else a copy with its own engine
    for algorithm in args.algorithms.split(","):
        name = problem.engine.algorithm if algorithm == "auto" else algorithm
        if algorithm == "auto" and name == "NR_KLU":
            print("native solver not built here (python -m gridrl.powerflow): lightsim2grid's NR_KLU", flush=True)
        if name in problems:
            continue
        other = problem
        if name != problem.engine.algorithm:
            other = copy.copy(problem)
            other.engine = PowerFlowEngine(problem.grid, n_threads=problem.engine.n_threads, algorithm=name)
            other.engine.v_init = problem.engine.v_init.copy()
        problems[name] = other
    threads = [None] if args.validation_threads is None else [int(t) for t in args.validation_threads.split(",")]
    reference = {}  # validation="all"'s decisions, for what the other modes change
    projections = [None] if args.projection_threads is None else [int(t) for t in args.projection_threads.split(",")]
    for mode, n_threads, projection_threads in itertools.product(args.validation.split(","), threads, projections):
        deciders = {
            algorithm: EnsembleDecider.from_report(
                p,
                args.report,
                fallback="oracle",
                validation_threads=n_threads,
                validation=mode,
                projection_threads=projection_threads,
            )
            for algorithm, p in problems.items()
        }
        runs = {
            algorithm: {"parts": {"observation": [], "policies": [], "validation": []}, "sources": {}}
            for algorithm in deciders
        }
        for run in runs.values():
            run.update(validated=[], picks=[])
        for i in range(n + 5):
            snap, post = cases[i % n]
            for algorithm, decider in deciders.items():  # taking turns: the same minutes of the host for each
                d = decider.decide(snap, post=post)
                if i < 5:
                    continue
                run = runs[algorithm]
                for key, values in run["parts"].items():
                    values.append(d.timings_ms[key])
                kind = d.source.split()[0]
                run["sources"][kind] = run["sources"].get(kind, 0) + 1
                run["validated"].append(sum(bool(c.get("validated")) for c in d.candidates))
                run["picks"].append((d.source, d.loss_mw))
        for algorithm, run in runs.items():
            decider, parts, picks = deciders[algorithm], run["parts"], run["picks"]
            p50, p99 = percentiles(np.sum(list(parts.values()), axis=0))
            detail = ", ".join(f"{k} p50 {np.percentile(v, 50):.2f}" for k, v in parts.items())
            line = (
                f"{report['grid']}: trained ensemble of {len(decider.policies)} ({args.report}), {n} test "
                "snapshots, "
                f"validation {mode!r} on {decider.validation_threads} threads, projection on "
                f"{decider._stack.projection_threads if decider._stack else 1}, {algorithm}: observation + policies "
                f"+ validation p50 {p50:.2f} / p99 {p99:.2f} ms ({detail}); power flows per decision "
                f"{np.mean(run['validated']):.2f}; decisions by source {run['sources']}"
            )
            if mode == "all":
                reference.setdefault("picks", picks)
            if "picks" in reference and picks is not reference["picks"]:
                same = [a[0] == b[0] for a, b in zip(picks, reference["picks"])]
                gap = max((abs(a[1] - b[1]) for a, b, s in zip(picks, reference["picks"], same) if s), default=0.0)
                extra = np.mean([b[1] - a[1] for a, b in zip(reference["picks"], picks)])
                line += (
                    f"; the same decision as the first 'all' in {sum(same)}/{len(picks)} (losses apart by at most "
                    f"{gap:.1e} MW there), {extra:+.3f} MW of losses on average"
                )
            print(line, flush=True)


if __name__ == "__main__":
    main()
