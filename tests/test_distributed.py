"""Beyond one process: datasets on Ray, collection on worker processes and Ray actors, cluster launchers.

* ``make_dataset(executor="ray")`` on a local Ray cluster writes the local executor's dataset, array for
  array (every leaf of both memmaps) and ``meta.json`` but for the timings; a Ray worker killed while it
  solves a chunk has that chunk run again, and every chunk comes back exactly once.
* Training with ``collector=multisync`` and ``collector=ray`` finishes and writes its checkpoint, policy and
  evaluation; the workers draw distinct snapshot streams.
* Bad input (``executor=foo``, an unreachable Ray address, a backend that does not exist, workers that do
  not split a batch) is refused in one line naming the key, before any work.
* ``hydra/launcher=slurm`` composes to hydra-submitit-launcher's SLURM launcher, requeueing on timeouts.

One local Ray cluster (2 CPUs) serves the whole module.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from gridrl.scenarios import executors
from gridrl.scenarios.dataset import (
    TIMING_LEAVES,
    DatasetConfig,
    DatasetConfigError,
    chunk_plan,
    make_dataset,
)
from gridrl.training import loop
from gridrl.training.builders import WorkerEnvFactory, worker_seed
from gridrl.training.config import ConfigError, validate_config
from tests.conftest import CONF, train_cfg

ray = pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[1]
# 4 chunks of 16; the test split (rows 44..63) starts inside chunk 2
FOUR = dict(n_snapshots=64, test_size=20, seed=5, chunk_size=16, n_workers=2)
#: meta.json entries that are wall-clock timings (the rest must match)
META_TIMINGS = ("seconds", "snapshots_per_s")
TIMING_FIGURES = ("sample_s", "pf_s", "oracle_s", "optimum_s", "seconds")
TINY_RUN = (
    "collector.total_frames=256",
    "eval.every_frames=128",
    "collector.init_random_frames=64",
    "eval.n_snapshots=20",
    "dataset.n_test=20",
)


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        logging_level="WARNING",
        _system_config=executors.LOCAL_SYSTEM_CONFIG,
    )
    yield
    ray.shutdown()


def _leaves(td: TensorDict) -> list:
    return sorted(td.keys(include_nested=True, leaves_only=True), key=str)


def _without_timings(meta: dict) -> dict:
    meta = {k: v for k, v in meta.items() if k not in META_TIMINGS}
    timing = {k: v for k, v in meta["timing"].items() if k not in TIMING_FIGURES and "_ms_" not in k}
    return {**meta, "timing": timing}


def test_ray_dataset_equals_the_local_one(grid, tmp_path, ray_cluster):
    local = tmp_path / "local"
    on_ray = tmp_path / "ray"
    make_dataset(grid, DatasetConfig(**FOUR), out_dir=local, progress=False)
    make_dataset(grid, DatasetConfig(**FOUR), out_dir=on_ray, progress=False, executor="ray")
    for split in ("train", "test"):
        a, b = TensorDict.load_memmap(local / split), TensorDict.load_memmap(on_ray / split)
        assert _leaves(a) == _leaves(b) and a.batch_size == b.batch_size
        for key in _leaves(a):
            assert a[key].dtype == b[key].dtype, key
            if key not in TIMING_LEAVES:
                assert torch.equal(a[key], b[key]), (split, key)
    meta_a, meta_b = (json.loads((d / "meta.json").read_text()) for d in (local, on_ray))
    assert _without_timings(meta_a) == _without_timings(meta_b)
    assert meta_b["timing"]["pf_rows"] > 0 and meta_b["generated_chunks"] == 4


def test_a_killed_ray_worker_has_its_chunk_run_again(grid, ray_cluster):
    config = DatasetConfig(**FOUR)
    seeds = np.random.SeedSequence(config.seed).spawn(4)
    tasks = [(c, seeds[c.index]) for c in chunk_plan(config)]
    workers = executors.start_chunk_workers(grid, config, 2)
    try:
        pids = ray.get([w.pid.remote() for w in workers])  # both built their problem
        results = executors.map_chunks(workers, tasks)
        got = [next(results)]
        for pid in pids:  # one is idle, one is solving the second chunk: both die, both are restarted
            os.kill(pid, signal.SIGKILL)
        got += list(results)
    finally:
        for w in workers:
            ray.kill(w, no_restart=True)
    assert sorted(index for index, _, _ in got) == [0, 1, 2, 3]  # nothing lost, nothing twice
    from gridrl.scenarios.dataset import ChunkSolver

    solver = ChunkSolver(grid, config)
    for index, parts, _ in got:  # the re-run chunk is the chunk
        _, expected, _ = solver.run(tasks[index])
        for name, part in expected.items():
            for key, value in part.items():
                if (name, *key) not in TIMING_LEAVES:
                    assert np.array_equal(parts[name][key], value), (index, name, key)


def test_bad_executor_and_unreachable_address_are_refused(grid, tmp_path):
    with pytest.raises(DatasetConfigError, match=r"executor='foo': must be one of \['local', 'ray'\]"):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=tmp_path / "x", executor="foo")
    with pytest.raises(DatasetConfigError, match=r"ray_address='127.0.0.1:9': Ray cluster not reachable") as err:
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=tmp_path / "x", executor="ray", ray_address="127.0.0.1:9")
    assert "\n" not in str(err.value)
    with pytest.raises(DatasetConfigError, match="not a Ray address"):
        make_dataset(grid, DatasetConfig(**FOUR), executor="ray", ray_address="nowhere")
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.work").exists()


def test_missing_ray_is_refused_naming_the_choice(grid, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the distributed extra were not installed
    with pytest.raises(DatasetConfigError, match=r"executor='ray': needs Ray, which is not installed.*distributed"):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=tmp_path / "x", executor="ray")
    with pytest.raises(ConfigError, match=r"collector.backend='ray': needs Ray"):
        validate_config(train_cfg(tmp_path, "collector=ray"))


def test_recipe_refuses_an_unreachable_ray_address_in_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "recipes/make_dataset.py", "executor=ray", f"out_dir={tmp_path / 'ds'}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "RAY_ADDRESS": "127.0.0.1:9", "HYDRA_FULL_ERROR": "0"},
    )
    assert proc.returncode == 2, proc.stderr
    assert (
        proc.stderr.strip()
        .splitlines()[-1]
        .startswith("error: dataset config ray_address='127.0.0.1:9': Ray cluster not reachable")
    )


@pytest.mark.parametrize("backend", ["multisync", "ray"])
def test_training_with_collector_workers_writes_checkpoint_and_evaluation(tmp_path, backend, request):
    if backend == "ray":
        request.getfixturevalue("ray_cluster")
    cfg = train_cfg(tmp_path, f"collector={backend}", "collector.num_workers=2", *TINY_RUN)
    result = loop.train(cfg, tmp_path / "run")
    assert result["train_frames"] == 256 and result["total_cases"] == 20
    for name in ("checkpoint.pt", "policy.pt", "result.json", "eval_per_snapshot.npz", "progress.csv"):
        assert (tmp_path / "run" / name).is_file(), name
    assert len((tmp_path / "run" / "progress.csv").read_text().splitlines()) == 3  # header + 2 evaluations


def test_collector_workers_draw_distinct_snapshots(grid, tmp_path):
    cfg = train_cfg(tmp_path)
    seeds = [worker_seed(8, i) for i in range(2)] + [worker_seed(8, 0, start_frame=512), worker_seed(10, 0)]
    assert len(set(seeds)) == 4  # per worker, per resume point, per run
    envs = [WorkerEnvFactory(grid, cfg.env, None, s)() for s in seeds[:2]]
    draws = [env.reset()["observation"] for env in envs]
    assert not torch.equal(draws[0], draws[1])


@pytest.mark.parametrize(
    "overrides, match",
    [
        (("collector.backend=foo",), r"collector.backend='foo': must be one of \['single', 'multisync', 'ray'\]"),
        (("collector.num_workers=2",), r"collector.num_workers=2: the single collector steps one env"),
        (("collector=multisync", "collector.num_workers=3"), r"collector.frames_per_batch=64: must be a multiple"),
        (("collector=ray", "collector.ray_address=127.0.0.1:9"), r"collector.ray_address='127.0.0.1:9': Ray cluster"),
    ],
)
def test_bad_collector_config_is_refused(tmp_path, overrides, match):
    with pytest.raises(ConfigError, match=match) as err:
        validate_config(train_cfg(tmp_path, *overrides))
    assert "\n" not in str(err.value)


def test_slurm_launcher_config_composes():
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert launcher.max_num_timeout >= 1 and launcher.cpus_per_task == 1
    assert cfg.hydra.sweep.subdir == "seed8"  # one run folder per seed, as on one machine


@pytest.mark.slow
def test_seed_sweep_on_the_ray_launcher_resumes_like_one_machine(tmp_path):
    """``train.py -m hydra/launcher=ray seed=...``: one run folder per seed; run again, each resumes."""
    args = [
        sys.executable,
        "recipes/train.py",
        "-m",
        "hydra/launcher=ray",
        "+hydra.launcher.ray.init.num_cpus=2",
        "seed=3,4",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        f"dataset.cache_dir={tmp_path / 'cache'}",
        "algo.hidden=[64,64]",
        "collector.frames_per_batch=64",
        "optim.batch_size=64",
        "dataset.oracle=false",
        "progress=false",
        *TINY_RUN,
    ]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    for _ in range(2):
        proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=600, env=env)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        for seed in (3, 4):
            assert (tmp_path / "sweep" / f"seed{seed}" / "result.json").is_file()
    assert proc.stdout.count("resumed from") == 2  # the second sweep found every run's checkpoint
