"""Scaling out on one machine: ``python benchmarks/scaling.py [--grid ieee39] [--frames 8192] [--snapshots 32768]``.

Datasets (first, in a fresh process): snapshots/s of ``make_dataset`` (benchmark labels, ``--snapshots``
snapshots in chunks of 256, to a scratch folder) with the local executor on 1 and 2 processes and the Ray
executor on 2 actors (a local cluster started by the run, as ``executor=ray`` does without ``RAY_ADDRESS``),
over the wall time (start-up included) and over the chunks' solve time per worker (start-up excluded).

Collection: env steps/s of the train recipe's collector (``collector=default`` (single), ``multisync`` and
``ray`` with 1 and 2 workers; the recipe's env, 16 envs per worker, the untrained SSAC actor as the policy,
its weights sent to the workers after every batch as in training), over ``--frames`` env steps after the
first batch; the wall time includes starting the workers (and, for Ray, a local cluster).

All are wall-clock figures on whatever else the machine runs: each is printed with the 1-minute load
average at its end (``os.getloadavg``), and every ratio is against the first row of its table.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from gridrl.grid import load_grid  # noqa: E402
from gridrl.scenarios.dataset import DatasetConfig, make_dataset  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.training.builders import WorkerEnvFactory, make_collector, make_loss, make_train_env  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")
CASES = [("single", 1), ("multisync", 1), ("multisync", 2), ("ray", 1), ("ray", 2)]


def load() -> float:
    return os.getloadavg()[0]


def collection(grid_name: str, backend: str, workers: int, frames: int) -> dict:
    """Env steps/s of one collector over ``frames`` env steps after its first batch, and its wall time."""
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose(
            "train",
            overrides=[
                f"grid={grid_name}",
                f"collector={'default' if backend == 'single' else backend}",
                f"collector.num_workers={workers}",
            ],
        )
    grid = load_grid(grid_name)
    problem = ControlProblem(grid, freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    env = make_train_env(grid, problem, cfg.env, seed=0)
    obs_size, n_actions = env.base_env.observation_size(), env.base_env.n_actions
    actor, _, _ = make_loss(cfg.algo, obs_size, n_actions, horizon=1)
    batch = 64 * workers  # 4 steps of 16 envs per worker and batch
    cfg.collector.frames_per_batch = batch
    start = time.perf_counter()
    collector = make_collector(
        lambda: env,
        actor,
        cfg.collector,
        total_frames=frames + batch,
        init_random_frames=0,
        worker_env=lambda seed: WorkerEnvFactory(grid, cfg.env, None, seed),
        seed=0,
    )
    steps, first = 0, None
    for data in collector:
        if first is None:
            first = time.perf_counter()
        else:
            steps += data.numel()
        collector.update_policy_weights_()
    end = time.perf_counter()
    collector.shutdown()
    return dict(steps_per_s=steps / (end - first), wall_s=end - start, startup_s=first - start, load=load())


def dataset(grid_name: str, executor: str, workers: int, n: int) -> dict:
    """Snapshots/s of one ``make_dataset`` run: over its wall time (start-up included), and over the
    chunks' own solve time per worker (``meta["timing"]["seconds"] / workers``: start-up excluded)."""
    grid = load_grid(grid_name)
    config = DatasetConfig(n_snapshots=n, test_size=0, seed=0, chunk_size=256, n_workers=workers, oracle=False)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        meta = make_dataset(grid, config, out_dir=Path(tmp) / "ds", progress=False, executor=executor)[2]
        wall = time.perf_counter() - start
    solve = meta["timing"]["seconds"] / workers
    return dict(snapshots_per_s=n / wall, solve_per_s=n / solve, wall_s=wall, load=load())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="ieee39")
    parser.add_argument("--frames", type=int, default=8192, help="timed env steps per collector")
    parser.add_argument("--snapshots", type=int, default=32768, help="snapshots per dataset run")
    parser.add_argument("--skip", default="", help="comma list: collection, dataset")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{os.cpu_count()} CPUs; load average at the start {load():.2f}\n")
    if "dataset" not in args.skip:
        print(f"datasets on {args.grid}, {args.snapshots} snapshots (benchmark labels)")
        table(
            "| executor | workers | snapshots/s (wall) | ratio | snapshots/s (solving) | wall s | load |",
            (("local", 1), ("local", 2), ("ray", 2)),
            lambda executor, workers: dataset(args.grid, executor, workers, args.snapshots),
            "snapshots_per_s",
            lambda r: f"{r['solve_per_s']:,.0f} | {r['wall_s']:.1f} | {r['load']:.2f}",
        )
    if "collection" not in args.skip:
        print(f"\ncollection on {args.grid}, {args.frames} env steps (after the first batch)")
        table(
            "| collector | workers | env steps/s | ratio | wall s (start-up s) | load |",
            CASES,
            lambda backend, workers: collection(args.grid, backend, workers, args.frames),
            "steps_per_s",
            lambda r: f"{r['wall_s']:.1f} ({r['startup_s']:.1f}) | {r['load']:.2f}",
        )


def table(header: str, cases, measure, rate: str, rest) -> None:
    """One markdown row per (name, workers) case: its ``rate`` and the ratio to the first case's, then ``rest(r)``."""
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    base = None
    for name, workers in cases:
        r = measure(name, workers)
        base = base or r[rate]
        print(f"| {name} | {workers} | {r[rate]:,.0f} | {r[rate] / base:.2f} | {rest(r)} |", flush=True)


if __name__ == "__main__":
    main()
