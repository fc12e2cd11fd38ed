"""Env steps/s of the gymnasium env (batch 1) and the TorchRL env (batches) next to raw lightsim2grid power flows/s.

Run: python benchmarks/env_throughput.py [--grids ieee39,ieee118,activsg2000] [--seconds 3] [--threads 2]
[--batches 1,64,256]

Rows, per grid, all measured in the same run:
  * ``gymnasium``: ``gymnasium.make("gridrl/FrequencyControl-v0", ...)``, one env, its NumPy path on one power-flow
    thread: a random action, then a reset to the next snapshot, sampled (``sampler``: a step and a reset solve 3
    power flows, the step's and the snapshot's pre- and post-disturbance states) or drawn from a pre-generated
    dataset with stored states (``dataset``: 1 power flow, the step's);
  * ``torchrl``: ``make_env(FrequencyControlEnv(...))`` at each batch, ``step_and_maybe_reset`` on the dataset
    (1 power flow per step and env) on ``--threads`` power-flow threads.
Peers in the same run: one raw ``ac_pf`` call at a time (the ``bound`` of a row is its power flows per step at
that rate, ``env / bound`` the share of it the env reaches), and the raw threaded sweep replaying the very
injections the env's steps solved (``ScenarioSweepCPP`` inputs set, then ``compute`` alone, no result
extraction, at the row's batch), which bounds a batched env from above. ``overhead ms/step`` is the env's time per
step beyond its power flows at the sweep's rate. The ``torchrl floor`` row is the same TorchRL stack with its
physics frozen (the base env's ``_step`` and ``_reset`` hand out copies of one step's and one reset's outputs): what
``step_and_maybe_reset`` and the transforms cost by themselves, and so the most of the sweep's rate any physics
could reach through them (``ceiling``). With ``grid2op`` importable, its 118-bus example with lightsim2grid (one
env, do-nothing and random re-dispatch steps) is timed too. The 1-minute load average is printed with every grid:
timings taken beside other work are not the machine's.
"""

import argparse
import os
import time
import warnings

import gymnasium
import numpy as np
import torch

import gridrl  # noqa: F401  (registers the gymnasium env)
from gridrl.envs import FrequencyControlEnv, make_env
from gridrl.grid import load_grid
from gridrl.powerflow import auto_algorithm
from gridrl.scenarios.dataset import DatasetConfig, make_dataset
from gridrl.scenarios.problem import ControlProblem

#: power flows one gymnasium step and the reset after it solve, by snapshot source
GYM_POWER_FLOWS = {"sampler": 3, "dataset": 1}


def load_average() -> str:
    return f"{os.getloadavg()[0]:.2f}"


class RecordedSolves:
    """The power-flow inputs of every ``engine.solve`` call while active (the env's steps), for the sweep peer."""

    def __init__(self, engine):
        self.engine, self.inputs, self._solve = engine, [], engine.solve

    def __enter__(self):
        def solve(inputs, *args, **kwargs):
            self.inputs.append(inputs)
            return self._solve(inputs, *args, **kwargs)

        self.engine.solve = solve
        return self

    def __exit__(self, *exc):
        del self.engine.solve  # the bound method again


def env_rate(env, batch: int, seconds: float, record: RecordedSolves | None = None) -> float:
    td = env.reset()
    n_actions = env.base_env.n_actions
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        td["action"] = torch.rand(td.batch_size + (n_actions,)) * 2 - 1
        if record is None:
            _, td = env.step_and_maybe_reset(td)
        else:
            with record:
                _, td = env.step_and_maybe_reset(td)
        steps += max(batch, 1)
    return steps / (time.perf_counter() - start)


def frozen_rate(base: FrequencyControlEnv, batch: int, seconds: float) -> float:
    """Env steps/s of ``make_env(base)`` with ``base``'s physics frozen: its ``_step`` and ``_reset`` return copies
    of one real step's and reset's outputs, so that only TorchRL's step, reset and transforms are timed."""
    env = make_env(base)
    td = env.reset()
    td["action"] = torch.zeros(td.batch_size + (base.n_actions,))
    step_out, reset_out = base._step(td.clone()), base._reset(None)
    base._step = lambda tensordict: step_out.clone()
    base._reset = lambda tensordict=None, **kwargs: reset_out.clone()
    return env_rate(env, batch, seconds)


def gym_rate(env: gymnasium.Env, seconds: float) -> float:
    """Step + reset per second of a gymnasium env, random actions."""
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(1024,) + env.action_space.shape)
    actions = actions.astype(np.float32)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions[steps % 1024])
        env.reset()
        steps += 1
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


def replayed_sweep_rate(problem, recorded: list, seconds: float) -> float:
    """Power flows/s of the bare threaded sweep solving the recorded steps' injections again, in turn: each
    step's loads, setpoints and HVDC set (rows without an outage, as the benchmark's dataset has none), then
    ``compute`` from the env's start."""
    engine = problem.engine
    if any((inputs.branch_outage >= 0).any() for inputs in recorded):
        raise ValueError("replayed_sweep_rate: the recorded steps carry outages, which the replay does not set")
    engine.solve(recorded[0])
    sweep = engine._sweeps[(recorded[0].batch_size, engine.chord)]
    c = np.ascontiguousarray
    count, k, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        inputs = recorded[k % len(recorded)]
        sweep.modify_load_p(c(inputs.load_p_mw))
        sweep.modify_load_q(c(inputs.load_q_mvar))
        sweep.modify_gen_p(c(inputs.gen_p_mw))
        sweep.modify_sgen_p(c(inputs.hvdc_p_mw))
        sweep.compute(engine.v_init, engine.max_iter, engine.tol)
        count += inputs.batch_size
        k += 1
    return count / (time.perf_counter() - start)


def grid2op_rates(seconds: float) -> str:
    """grid2op with lightsim2grid on its 118-bus example, one env: do-nothing and random re-dispatch steps/s (five
    re-dispatchable units, each by up to its ramp), resetting where an episode ends."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import grid2op
        from lightsim2grid import LightSimBackend

        env = grid2op.make("rte_case118_example", test=True, backend=LightSimBackend())
        env.reset()
        rng = np.random.default_rng(0)
        movable = np.flatnonzero(env.gen_redispatchable)

        def rate(redispatch: bool) -> float:
            steps, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds:
                if redispatch:
                    amount = np.zeros(env.n_gen)
                    units = rng.choice(movable, size=min(5, len(movable)), replace=False)
                    amount[units] = rng.uniform(-1.0, 1.0, size=len(units)) * env.gen_max_ramp_up[units]
                    action = env.action_space({"redispatch": amount})
                else:
                    action = env.action_space({})
                *_, done, _ = env.step(action)
                steps += 1
                if done:
                    env.reset()
            return steps / (time.perf_counter() - start)

        return (
            f"grid2op {grid2op.__version__} + LightSimBackend, rte_case118_example, one env: "
            f"do-nothing {rate(False):,.0f} steps/s, random re-dispatch {rate(True):,.0f} steps/s"
        )


def row(grid, env, batch, flows, rate, raw, sweep) -> str:
    bound = raw / flows
    overhead_ms = (1 / rate - flows / sweep) * 1e3
    return (
        f"| {grid} | {env} | {batch} | {flows} | {rate:,.0f} | {raw:,.0f} | {bound:,.0f} | {rate / bound:.2f} | "
        f"{sweep:,.0f} | {rate * flows / sweep:.2f} | {overhead_ms:.3f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grids", default="ieee39,ieee118,activsg2000")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per measurement")
    parser.add_argument("--threads", type=int, default=2, help="power-flow threads of the TorchRL env")
    parser.add_argument("--batches", default="1,64,256", help="TorchRL env batch sizes")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"power-flow solver: {auto_algorithm()}; power-flow threads: 1 (gymnasium), {args.threads} (torchrl); "
        f"torch threads: 1; CPUs: {os.cpu_count()}; load average (1 min): {load_average()}"
    )
    print(
        "| grid | env | batch | power flows / step | env steps/s | raw ac_pf/s | bound steps/s | env / bound | "
        "raw sweep pf/s (batch) | env / sweep | overhead ms/step |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.grids.split(","):
        grid = load_grid(name)
        problem = ControlProblem(grid, n_threads=args.threads)
        n = 256 if grid.n_bus < 500 else 64
        train, _, _ = make_dataset(
            grid,
            DatasetConfig(n_snapshots=n + 1, test_size=1, oracle=False, chunk_size=n, store_states=True),
            progress=False,
        )
        load = load_average()
        raw = raw_rate(problem, args.seconds)
        single = FrequencyControlEnv(grid, dataset=train, batch_size=(1,), problem=problem, seed=0)
        sweep_1 = raw_sweep_rate(problem, single, args.seconds)
        for source, dataset in (("sampler", None), ("dataset", train)):
            env = gymnasium.make("gridrl/FrequencyControl-v0", grid=grid, dataset=dataset, n_threads=1)
            rate = gym_rate(env, args.seconds)
            print(row(name, f"gymnasium ({source})", 1, GYM_POWER_FLOWS[source], rate, raw, sweep_1), flush=True)
        for batch in map(int, args.batches.split(",")):
            if batch > n:
                continue
            base = FrequencyControlEnv(grid, dataset=train, batch_size=(batch,), problem=problem, seed=0)
            record = RecordedSolves(problem.engine)
            rate = env_rate(make_env(base), batch, args.seconds, record)
            sweep = replayed_sweep_rate(problem, record.inputs, args.seconds)
            print(row(name, "torchrl (dataset)", batch, 1, rate, raw, sweep), flush=True)
            floor = frozen_rate(base, batch, args.seconds)
            ceiling = 1.0 / (1.0 + sweep / floor)  # physics at the sweep's rate plus the frozen stack's time
            print(
                f"| {name} | torchrl floor (frozen physics) | {batch} | 0 | {floor:,.0f} | | | | {sweep:,.0f} | "
                f"ceiling {ceiling:.2f} | {1e3 / floor:.3f} |",
                flush=True,
            )
        print(f"{name}: load average (1 min) {load} before, {load_average()} after", flush=True)
    try:
        import grid2op  # noqa: F401
    except ImportError:
        print("grid2op peer: skipped (grid2op is not installed)")
    else:
        print(grid2op_rates(args.seconds), flush=True)
    print(f"load average (1 min) at the end: {load_average()}")


if __name__ == "__main__":
    main()
