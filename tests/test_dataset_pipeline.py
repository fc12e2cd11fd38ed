"""The dataset pipeline on ieee39: resuming, labels per split, workers and threads, warm starts.

* A run killed (SIGKILL) after 2 of 4 chunks and started again reuses those chunks and assembles the
  same dataset, array for array, as a run in one go; a changed config is refused, or with
  ``restart=True`` discarded with a message and generated afresh.
* 1 or 2 worker processes, 1 or 2 power-flow threads: the same dataset.
* The train split has the benchmark's labels only by default, the test split the oracle's too (and
  the AC-OPF optimum's on request, here from a stub of ``ACOptimum``).
* Warm-started power flows converge to the flat start's solutions; three power flows per snapshot,
  one batched call per stage and block class.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from gridrl.scenarios import dataset as ds
from gridrl.scenarios.dataset import (
    OPTIMUM_FIELDS,
    TIMING_LEAVES,
    DatasetConfig,
    DatasetConfigError,
    DatasetResumeError,
    generate_snapshots,
    make_dataset,
    stored_result,
    work_dir_of,
)
from gridrl.scenarios.sampler import SnapshotSampler
from gridrl.training.evaluation import References

REPO = Path(__file__).resolve().parents[1]
# 4 chunks of 16; the test split (rows 44..63) starts inside chunk 2
FOUR = dict(n_snapshots=64, test_size=20, seed=5, chunk_size=16)
ENV_FIELDS = ["gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw", "branch_outage", ("benchmark", "loss_mw")]

KILL_AFTER_2 = """
import os, sys
from gridrl.grid import load_grid
from gridrl.scenarios import dataset as ds
write, written = ds._write_chunk, []
def killing_write(*args):
    write(*args)
    written.append(args[1].index)
    if len(written) == 2:
        os.kill(os.getpid(), 9)
ds._write_chunk = killing_write
ds.make_dataset(load_grid("ieee39"), ds.DatasetConfig(**{config}), out_dir=sys.argv[1], progress=False)
"""


def _leaves(td) -> list:
    return sorted(td.keys(include_nested=True, leaves_only=True), key=str)


def _assert_same(a, b, allow=TIMING_LEAVES) -> None:
    """Same fields, dtypes and values (torch.equal) but for the wall-clock timings ``allow``."""
    assert _leaves(a) == _leaves(b)
    assert a.batch_size == b.batch_size
    for key in _leaves(a):
        assert a[key].dtype == b[key].dtype, key
        if key not in allow:
            assert torch.equal(a[key], b[key]), key


def _kill_after_two_chunks(out: Path, config: dict) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", KILL_AFTER_2.format(config=repr(config)), str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == -9, proc.stdout + proc.stderr


def _fail_after(monkeypatch, n_chunks: int) -> None:
    """Make the in-process run stop (as if killed) when it starts its chunk number ``n_chunks + 1``."""
    run, calls = ds.ChunkSolver.run, []

    class Killed(BaseException):
        pass

    def run_chunk(solver, task):
        if len(calls) == n_chunks:
            raise Killed
        calls.append(task[0].index)
        return run(solver, task)

    monkeypatch.setattr(ds.ChunkSolver, "run", run_chunk)
    return Killed


@pytest.fixture(scope="module")
def one_go(grid, tmp_path_factory):
    out = tmp_path_factory.mktemp("one_go") / "ds"
    return make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)


# ---------------------------------------------------------------------------------------------- resuming
def test_killed_run_resumes_to_the_same_dataset(grid, tmp_path, one_go):
    out = tmp_path / "ds"
    _kill_after_two_chunks(out, FOUR)
    work = work_dir_of(out)
    assert not out.exists(), "a killed run left a dataset folder"
    finished = sorted(p.name for p in work.glob("chunk_*"))
    assert len(finished) == 2, finished
    assert json.loads((work / "work.json").read_text())["config"] == DatasetConfig(**FOUR).identity()
    # a chunk being written at the kill, and an assembly cut short, are left over too
    (work / ".chunk_000001.bin.tmp123").write_text("half a chunk")
    (tmp_path / "ds.tmp123").mkdir()
    saved_timing = {
        name: ds._read_chunk(work, ds.chunk_plan(DatasetConfig(**FOUR))[int(name[6:12])])[0] for name in finished
    }

    train, test, meta = make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)
    assert (meta["resumed_chunks"], meta["generated_chunks"], meta["chunks"]) == (2, 2, 4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"], "work or temporary folders left behind"
    train1, test1, meta1 = one_go
    _assert_same(train, train1)
    _assert_same(test, test1)
    # the reused chunks were not solved again: their oracle timings are the killed run's
    for name, parts in saved_timing.items():
        chunk = ds.chunk_plan(DatasetConfig(**FOUR))[int(name[6:12])]
        if "oracle" in parts:
            rows = slice(chunk.start + chunk.label_from - 44, chunk.stop - 44)
            assert np.array_equal(test["oracle", "solve_ms"][rows].numpy(), parts["oracle"][("solve_ms",)])
    assert meta["labels"] == meta1["labels"] and meta["fingerprint"] == meta1["fingerprint"]


def test_changed_config_is_refused_then_restarted(grid, tmp_path, monkeypatch, caplog):
    out = tmp_path / "ds"
    killed = _fail_after(monkeypatch, 2)
    with pytest.raises(killed):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)
    monkeypatch.undo()
    work = work_dir_of(out)
    assert len(list(work.glob("chunk_*"))) == 2

    changed = DatasetConfig(**{**FOUR, "seed": 6, "n_workers": 2})  # n_workers alone would not matter
    with pytest.raises(DatasetResumeError, match=r"another config \(seed=5, now 6\).*restart=true"):
        make_dataset(grid, changed, out_dir=out, progress=False)
    assert len(list(work.glob("chunk_*"))) == 2, "a refused run touched the work folder"
    assert not out.exists()

    with caplog.at_level(logging.WARNING, logger="gridrl.scenarios.dataset"):
        train, test, meta = make_dataset(grid, changed, out_dir=out, progress=False, restart=True)
    assert "discarded, starting afresh" in caplog.text and "seed=5, now 6" in caplog.text
    assert meta["resumed_chunks"] == 0 and not work.exists()
    fresh_train, fresh_test = generate_snapshots(grid, changed, progress=False)
    _assert_same(train, fresh_train)
    _assert_same(test, fresh_test)


def test_other_scenario_is_refused_and_recorded(grid, tmp_path, monkeypatch):
    """A work folder made under other sampling settings (here the HVDC schedule) is not resumed; the finished
    dataset's meta records the settings its snapshots come from."""
    out = tmp_path / "ds"
    killed = _fail_after(monkeypatch, 2)
    with pytest.raises(killed):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)
    monkeypatch.undo()
    other = dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, hvdc_scale=0.7))
    with pytest.raises(DatasetResumeError, match=r"another scenario .*'hvdc_scale': 1\.0.*'hvdc_scale': 0\.7"):
        make_dataset(other, DatasetConfig(**FOUR), out_dir=out, progress=False)
    assert len(list(work_dir_of(out).glob("chunk_*"))) == 2, "a refused run touched the work folder"
    _, _, meta = make_dataset(other, DatasetConfig(**FOUR), out_dir=out, progress=False, restart=True)
    assert meta["scenario"]["hvdc_scale"] == 0.7 and meta["scenario"]["load_scale"] == [0.9, 1.1]
    assert json.loads((out / "meta.json").read_text())["scenario"] == meta["scenario"]


def test_other_grid_or_version_is_refused(grid, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    killed = _fail_after(monkeypatch, 1)
    with pytest.raises(killed):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)
    monkeypatch.undo()
    manifest_file = work_dir_of(out) / "work.json"
    manifest = json.loads(manifest_file.read_text())
    manifest_file.write_text(json.dumps({**manifest, "fingerprint": "0123456789abcdef"}))
    with pytest.raises(DatasetResumeError, match="another grid"):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)
    manifest_file.write_text(json.dumps({**manifest, "version": 1}))
    with pytest.raises(DatasetResumeError, match="another dataset version"):
        make_dataset(grid, DatasetConfig(**FOUR), out_dir=out, progress=False)


# ---------------------------------------------------------------------------------------------- workers, threads
def test_workers_and_threads_do_not_change_dataset(grid, tmp_path, one_go):
    train1, test1, _ = one_go
    train2, test2, _ = make_dataset(grid, DatasetConfig(**FOUR, n_workers=2), out_dir=tmp_path / "w2", progress=False)
    _assert_same(train2, train1)
    _assert_same(test2, test1)
    train3, test3 = generate_snapshots(grid, DatasetConfig(**FOUR, n_threads=2), progress=False)
    _assert_same(train3, train1)
    _assert_same(test3, test1)


# ---------------------------------------------------------------------------------------------- labels
def test_train_has_benchmark_labels_only_by_default(one_go):
    train, test, meta = one_go
    assert "oracle" not in train.keys() and "optimum" not in train.keys()
    assert "oracle" in test.keys() and "optimum" not in test.keys()
    assert meta["labels"] == {"train": ["benchmark"], "test": ["benchmark", "oracle"]}
    assert (train.batch_size[0], test.batch_size[0]) == (44, 20)
    for split in (train, test):
        for key in ENV_FIELDS:  # what the environment reads
            assert key in split.keys(include_nested=True), key
        assert stored_result(split) is not None  # ieee39 stores the post-disturbance states
    assert test["oracle", "feasible"].shape == (20,) and torch.isfinite(test["oracle", "loss_mw"]).all()
    assert meta["timing"]["power_flows_per_snapshot"] == 3.0
    assert meta["timing"]["labelled_rows"] == 20
    assert meta["version"] == ds.DATASET_VERSION and meta["config"]["oracle"] is True


def test_oracle_train_labels_the_train_split_too(grid):
    train, test = generate_snapshots(
        grid, DatasetConfig(n_snapshots=24, test_size=8, chunk_size=16, oracle_train=True), progress=False
    )
    assert "oracle" in train.keys() and "oracle" in test.keys()
    assert train["oracle", "feasible"].shape == (16,)
    train, test = generate_snapshots(grid, DatasetConfig(n_snapshots=24, test_size=8, oracle=False), progress=False)
    assert "oracle" not in train.keys() and "oracle" not in test.keys()
    with pytest.raises(DatasetConfigError, match="oracle_train=True"):
        DatasetConfig(oracle=False, oracle_train=True)
    assert DatasetConfig(n_snapshots=10, test_size=0).labels("test") == ["benchmark"]  # no test rows: no oracle


def test_near_optimal_preset_labels_closer_to_the_optimum(grid, one_go):
    _, fast, meta = one_go
    _, near, near_meta = make_dataset(grid, DatasetConfig(**FOUR, oracle_preset="near_optimal"), progress=False)
    _assert_same(near.exclude("oracle"), fast.exclude("oracle"))  # the same snapshots, other oracle labels
    both = (fast["oracle", "feasible"] & near["oracle", "feasible"]).numpy()
    assert both.sum() >= 15
    assert near["oracle", "loss_mw"].numpy()[both].mean() <= fast["oracle", "loss_mw"].numpy()[both].mean() + 1e-6
    assert near_meta["config"]["oracle_preset"] == "near_optimal" and meta["config"]["oracle_preset"] == "fast"
    with pytest.raises(DatasetConfigError, match="oracle_preset='slow'"):
        DatasetConfig(oracle_preset="slow")


class StubOptimum:
    """Stands in for ``gridrl.scenarios.optimum.ACOptimum``: deterministic figures from the inputs."""

    def __init__(self, problem):
        self.problem = problem

    def solve_batch(self, inputs, post):
        n = inputs.batch_size
        return {
            "feasible": post.converged.copy(),
            "loss_mw": post.loss_mw - 1.0,
            "gen_setpoint_mw": inputs.gen_p_mw + 1.0,
            "imbalance_mw": np.zeros(n),
            "solve_ms": np.full(n, 12.5),
            "shed_mw": np.full((n, self.problem.grid.n_load), 0.5),
        }


def test_optimum_labels_the_test_split(grid, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "gridrl.scenarios.optimum", types.SimpleNamespace(ACOptimum=StubOptimum))
    config = DatasetConfig(**FOUR, optimum=True)
    train, test, meta = make_dataset(grid, config, out_dir=tmp_path / "ds", progress=False)
    assert "optimum" not in train.keys() and "oracle" not in train.keys()
    assert sorted(test["optimum"].keys()) == sorted(OPTIMUM_FIELDS + ("labelled",))
    assert test["optimum", "labelled"].all()
    assert test["optimum", "gen_setpoint_mw"].shape == (20, grid.n_gen)
    assert test["optimum", "shed_mw"].shape == (20, grid.n_load) and (test["optimum", "shed_mw"] == 0.5).all()
    assert test["optimum", "feasible"].dtype == torch.bool and test["optimum", "feasible"].all()
    np.testing.assert_array_equal(test["optimum", "gen_setpoint_mw"].numpy(), test["gen_setpoint_mw"].numpy() + 1.0)
    np.testing.assert_array_equal(test["optimum", "loss_mw"].numpy(), test["post", "loss_mw"].numpy() - 1.0)
    assert meta["labels"]["test"] == ["benchmark", "oracle", "optimum"]
    # the optimum adds a label, and leaves the rest of the dataset as it was
    plain_train, plain_test = generate_snapshots(grid, DatasetConfig(**FOUR), progress=False)
    _assert_same(train, plain_train)
    _assert_same(test.exclude("optimum"), plain_test)


def test_labels_on_the_test_splits_first_rows_only(grid, one_go, monkeypatch):
    """oracle_test_size / optimum_test_size: those rows carry the labels of a dataset labelled throughout (the
    same snapshots, bit for bit), the others the unlabelled fill; the references and summaries count the
    labelled rows alone."""
    monkeypatch.setitem(sys.modules, "gridrl.scenarios.optimum", types.SimpleNamespace(ACOptimum=StubOptimum))
    # test rows 44..63: the oracle's 7 cross from chunk 2 into chunk 3, the optimum's 3 stay in chunk 2
    _, full, _ = make_dataset(grid, DatasetConfig(**FOUR, optimum=True), progress=False)
    _, part, meta = make_dataset(
        grid, DatasetConfig(**FOUR, optimum=True, oracle_test_size=7, optimum_test_size=3), progress=False
    )
    _assert_same(part.exclude("oracle", "optimum"), full.exclude("oracle", "optimum"))
    for name, n in (("oracle", 7), ("optimum", 3)):
        np.testing.assert_array_equal(part[name, "labelled"].numpy(), np.arange(20) < n)
        _assert_same(part[name][:n], full[name][:n], allow=("solve_ms",))
        assert not part[name, "feasible"][n:].any() and torch.isnan(part[name, "loss_mw"][n:]).all()
        assert meta["timing"][f"{name}_rows"] == n
    assert (part["oracle", "overflow_count"][7:] == -1).all()
    ref, full_ref = References.of(part), References.of(full[:7])
    np.testing.assert_array_equal(ref.oracle_ok, np.r_[full_ref.oracle_ok, np.zeros(13, bool)])
    loss, solved = full["benchmark", "loss_mw"].numpy() - 0.5, np.ones(20, bool)
    assert ref.shares(loss, solved)["oracle_share"] == full_ref.shares(loss[:7], solved[:7])["oracle_share"]
    assert (
        ref.shares(loss, solved)["optimum_gap_pct"]
        == References.of(full[:3]).shares(loss[:3], solved[:3])["optimum_gap_pct"]
    )
    summary = ds.dataset_summary(part)
    assert summary["oracle_labelled_snapshots"] == 7 and summary["optimum_labelled_snapshots"] == 3
    assert summary["oracle_feasible_share"] == ds.dataset_summary(full[:7])["oracle_feasible_share"]
    name, counts = ds.labelled_overflow_counts(part)
    assert name == "Oracle (7 labelled snapshots)"
    np.testing.assert_array_equal(counts, full["oracle", "overflow_count"][:7].numpy())
    assert "oracle_labelled_snapshots" not in ds.dataset_summary(full)
    for bad, match in (
        (dict(oracle_test_size=0), r"oracle_test_size=0: must be an integer in \[1, test_size=20\]"),
        (dict(optimum=True, optimum_test_size=21), r"optimum_test_size=21: must be an integer in"),
        (dict(optimum_test_size=5), "optimum_test_size=5: optimum is false"),
    ):
        with pytest.raises(DatasetConfigError, match=match):
            DatasetConfig(**FOUR, **bad)


def test_missing_optimum_is_refused_before_work(grid, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "gridrl.scenarios.optimum", None)  # import fails
    with pytest.raises(DatasetConfigError, match="optimum=True: the AC-OPF reference"):
        make_dataset(grid, DatasetConfig(**FOUR, optimum=True), out_dir=tmp_path / "ds", progress=False)
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------- power flows
def test_warm_start_converges_to_the_flat_start_solution(problem):
    batches, stats = {}, {}
    for mode in ("flat", "nominal", "block"):
        sampler = SnapshotSampler(problem, warm_start=mode)
        problem.engine.reset_solvers()
        batches[mode] = sampler.sample(96, np.random.default_rng(21))
        stats[mode] = sampler.stats
    flat = batches["flat"]
    for mode in ("nominal", "block"):
        for stage in ("pre", "post", "benchmark"):
            a, b = getattr(batches[mode], stage), getattr(flat, stage)
            assert a.converged.all() and b.converged.all()
            assert np.abs(a.bus_vm_pu - b.bus_vm_pu).max() <= 1e-9, (mode, stage)
            assert np.deg2rad(np.abs(a.bus_va_deg - b.bus_va_deg)).max() <= 1e-9, (mode, stage)
            assert np.abs(a.gen_p_mw - b.gen_p_mw).max() <= 1e-9 * problem.grid.base_mva * 10, (mode, stage)
    assert stats["block"].iterations < stats["nominal"].iterations < stats["flat"].iterations
    # three power flows per snapshot; one batched call for the pre state, one per block class after it
    classes = len({(h, p) for h, p in zip(batches["block"].blocked_hvdc, batches["block"].blocked_poles)})
    assert stats["block"].rows == 3 * 96 and stats["block"].calls == 1 + 2 * classes
    assert stats["nominal"].calls == 3


def test_solve_log_replays_the_identical_solves(problem):
    sampler = SnapshotSampler(problem)
    sampler.solve_log = []
    problem.engine.reset_solvers()
    batch = sampler.sample(32, np.random.default_rng(2))
    assert len(sampler.solve_log) == sampler.stats.calls
    problem.engine.reset_solvers()
    saved = problem.engine.v_init
    replayed = []
    for v_init, inputs in sampler.solve_log:
        problem.engine.v_init = v_init
        replayed.append(problem.solve(inputs))
    problem.engine.v_init = saved
    assert np.array_equal(replayed[0].bus_vm_pu, batch.pre.bus_vm_pu)


def test_cached_splits_follow_their_sampling_settings(grid, tmp_path):
    """A run's cached split is reused only when made under the grid's sampling settings, and a grid with other
    settings names its own (``_scenario_tag``), so that runs of both keep their splits apart."""
    from gridrl.training.splits import _scenario_tag, cached_split

    other = dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, hvdc_scale=0.7))
    assert _scenario_tag(grid) == "" and _scenario_tag(other).startswith("_sc")
    config = DatasetConfig(n_snapshots=9, test_size=8, seed=2, oracle=False)
    out = tmp_path / "split"
    cached_split(grid, out, config, None)
    made = (out / "meta.json").stat().st_mtime_ns
    assert cached_split(grid, out, config, None)[2]["scenario"]["hvdc_scale"] == 1.0
    assert (out / "meta.json").stat().st_mtime_ns == made  # reused
    assert cached_split(other, out, config, None)[2]["scenario"]["hvdc_scale"] == 0.7  # made again


def _make_shared_split(args):
    from gridrl.grid import load_grid as load
    from gridrl.training.splits import cached_split

    out, seed = args
    _, test, _ = cached_split(load("ieee39"), out, DatasetConfig(n_snapshots=65, test_size=64, seed=seed), None)
    return test["load_p_mw"].numpy()


def test_runs_started_together_share_a_cached_split(tmp_path):
    """Two processes asking for the same cached split at once: one makes it, the other waits and reads it (before
    the lock, the second died when the first removed the work folder they shared)."""
    import multiprocessing as mp

    out = tmp_path / "shared"
    with mp.get_context("spawn").Pool(2) as pool:
        first, second = pool.map(_make_shared_split, [(out, 3), (out, 3)])
    np.testing.assert_array_equal(first, second)
    assert (out / "meta.json").is_file() and not work_dir_of(out).exists()
