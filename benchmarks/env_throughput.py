"""Env steps/s of FrequencyControlEnv (with reward and cost transforms) next to raw lightsim2grid power flows/s.

Run: python benchmarks/env_throughput.py [--grids ieee39,ieee118,activsg2000] [--seconds 3] [--threads 2]
Each env step here is one action and one AC power flow; with max_steps=1 every step also resets the
env to a fresh snapshot drawn from a pre-generated dataset (stored states: no power flow at reset).
Peers in the same run: one raw ``ac_pf`` call at a time, and the raw threaded sweep over the same
64 injections (``ScenarioSweepCPP.compute`` alone, no result extraction), which bounds the env from above.
The "overhead" column is the env's time per step beyond the raw sweep (TorchRL, transforms, NumPy).
"""

import argparse
import time

import numpy as np
import torch

from gridrl.envs import FrequencyControlEnv, make_env
from gridrl.grid import load_grid
from gridrl.powerflow import auto_algorithm
from gridrl.scenarios.dataset import DatasetConfig, make_dataset
from gridrl.scenarios.problem import ControlProblem


def env_rate(env, batch: int, seconds: float) -> float:
    td = env.reset()
    n_actions = env.base_env.n_actions
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        td["action"] = torch.rand(td.batch_size + (n_actions,)) * 2 - 1
        _, td = env.step_and_maybe_reset(td)
        steps += max(batch, 1)
    return steps / (time.perf_counter() - start)


def raw_rate(problem, seconds: float) -> float:
    model, v0 = problem.engine.model, problem.engine.v_init
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.ac_pf(v0.copy(), 20, 1e-8)
        count += 1
    return count / (time.perf_counter() - start)


def raw_sweep_rate(problem, env: FrequencyControlEnv, seconds: float) -> float:
    """Power flows/s of the bare threaded sweep on the env's current injections (batch of the env)."""
    engine = problem.engine
    engine.solve(env._inputs(np.arange(env.n_envs)))
    sweep = engine._sweeps[(env.n_envs, engine.chord)]  # the sweep that solve() just used
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        sweep.compute(engine.v_init, engine.max_iter, engine.tol)
        count += env.n_envs
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--grids", default="ieee39,ieee118,activsg2000")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--threads", type=int, default=2, help="power-flow threads of the env")
    parser.add_argument("--batches", default="1,64,256")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"power-flow threads: {args.threads}; torch threads: 1; power-flow solver: {auto_algorithm()}")
    print("| grid | batch | env steps/s | raw ac_pf/s | raw sweep pf/s (batch) | env / raw sweep | overhead ms/step |")
    print("|---|---|---|---|---|---|---|")
    for name in args.grids.split(","):
        grid = load_grid(name)
        problem = ControlProblem(grid, n_threads=args.threads)
        n = 256 if grid.n_bus < 500 else 64
        train, _, _ = make_dataset(
            grid,
            DatasetConfig(n_snapshots=n + 1, test_size=1, oracle=False, chunk_size=n, store_states=True),
            progress=False,
        )
        raw = raw_rate(problem, args.seconds)
        for batch in map(int, args.batches.split(",")):
            if batch > n:
                continue
            base = FrequencyControlEnv(grid, dataset=train, batch_size=(batch,), problem=problem, seed=0)
            rate = env_rate(make_env(base), batch, args.seconds)
            sweep = raw_sweep_rate(problem, base, args.seconds)
            overhead_ms = (1 / rate - 1 / sweep) * 1e3
            print(
                f"| {name} | {batch} | {rate:,.0f} | {raw:,.0f} | {sweep:,.0f} | {rate / sweep:.2f} | "
                f"{overhead_ms:.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
