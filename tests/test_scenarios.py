"""Checks of the snapshot layer (``gridrl.scenarios``) on ieee39.

* Datasets are reproducible bit for bit (same seed, any number of workers) and survive a save/load
  round trip; the saved folder appears whole; a bad folder or config fails with a clear message.
  (Resuming, labels per split, threads and warm starts: ``tests/test_dataset_pipeline.py``.)
* The sampler obeys its physics: load factors, lost MW, primary response, balanced pre-disturbance
  state, benchmark shares proportional to up-reserves within generator limits.
* The paper's premise holds on the default overlay: the benchmark leaves overflows, the oracle
  removes them with lower losses.
* The oracle's final state is truly feasible when re-solved independently, and its loss
  sensitivities match finite differences.
* A diverged power flow is recorded with its flag, not dropped.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gridrl.powerflow import PowerFlowEngine, PowerFlowInputs
from gridrl.scenarios.dataset import (
    TIMING_LEAVES,
    Chunk,
    DatasetConfig,
    batch_to_tensordict,
    generate_snapshots,
    load_dataset,
    make_dataset,
    overflow_table,
    save_dataset,
)
from gridrl.scenarios.oracle import RedispatchOracle, admittance_matrix, loss_sensitivities
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(n_snapshots=64, test_size=16, seed=3, chunk_size=16, oracle=True)


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def sampler(problem):
    return SnapshotSampler(problem)


@pytest.fixture(scope="module")
def oracle(problem):
    return RedispatchOracle(problem)


@pytest.fixture(scope="module")
def batch(sampler):
    return sampler.sample(200, np.random.default_rng(7))


@pytest.fixture(scope="module")
def small_dataset(grid):
    return make_dataset(grid, DatasetConfig(**SMALL), progress=False)


@pytest.fixture(scope="module")
def premise_data(grid):
    """The issue's acceptance sample: N=300, seed=0, default overlay and config otherwise (all of it
    oracle-labelled: the train split gets the oracle only on request)."""
    train, _ = generate_snapshots(
        grid, DatasetConfig(n_snapshots=300, test_size=0, seed=0, oracle_train=True), progress=False
    )
    return train


def _leaves(td) -> list:
    return sorted(td.keys(include_nested=True, leaves_only=True), key=str)


def _differing_leaves(a, b) -> set:
    assert _leaves(a) == _leaves(b), "the two datasets have different fields"
    assert a.batch_size == b.batch_size
    return {k if isinstance(k, tuple) else (k,) for k in _leaves(a) if not torch.equal(a[k], b[k])}


# ---------------------------------------------------------------------------------------------- reproducibility
def test_same_seed_gives_identical_dataset(grid, small_dataset):
    train, test, _ = small_dataset
    train2, test2, _ = make_dataset(grid, DatasetConfig(**SMALL), progress=False)
    assert train.batch_size[0] == 48 and test.batch_size[0] == 16
    for a, b in ((train, train2), (test, test2)):
        differing = _differing_leaves(a, b)
        # every leaf but the oracle's wall-clock timing is bit for bit equal
        assert differing <= set(TIMING_LEAVES), f"non-reproducible leaves: {sorted(differing - set(TIMING_LEAVES))}"
        for key in TIMING_LEAVES:
            if key in a.keys(include_nested=True):
                assert torch.isfinite(a[key]).all() and (a[key] > 0).all()
    assert ("oracle", "solve_ms") in test.keys(include_nested=True)


def test_workers_do_not_change_dataset(grid, small_dataset):
    train, test, _ = small_dataset
    train2, test2, _ = make_dataset(grid, DatasetConfig(**SMALL, n_workers=2), progress=False)
    for a, b in ((train, train2), (test, test2)):
        differing = _differing_leaves(a, b)
        assert differing <= set(TIMING_LEAVES), (
            f"n_workers=2 differs from 1 in {sorted(differing - set(TIMING_LEAVES))}"
        )


def test_chunk_does_not_depend_on_history(grid):
    """Which worker gets which chunk depends on timing; a chunk's result must not depend on the
    chunks its worker solved before (a reused power-flow sweep once leaked ~1e-12 MW between them)."""
    from gridrl.scenarios import dataset as ds

    config = DatasetConfig(**SMALL)
    seeds = np.random.SeedSequence(config.seed).spawn(3)
    chunks = [Chunk(i, 8 * i, 8, 4) for i in range(3)]  # half of each chunk oracle-labelled
    solver = ds.ChunkSolver(grid, config)
    forward = [solver.run((c, s))[1] for c, s in zip(chunks, seeds)]
    solver = ds.ChunkSolver(grid, config)
    backward = [solver.run((c, s))[1] for c, s in reversed(list(zip(chunks, seeds)))][::-1]
    for a, b in zip(forward, backward):
        assert sorted(a) == sorted(b) == ["oracle", "samples"]
        for name in a:
            assert sorted(a[name]) == sorted(b[name])
            differing = {(name,) + k for k in a[name] if not np.array_equal(a[name][k], b[name][k])}
            assert differing <= set(TIMING_LEAVES), f"chunk depends on solve history: {sorted(differing)}"


def test_different_seed_differs(grid, small_dataset):
    train, _, _ = small_dataset
    other, _, _ = make_dataset(grid, DatasetConfig(**{**SMALL, "seed": 4}), progress=False)
    assert not torch.equal(train["load_p_mw"], other["load_p_mw"])
    assert not torch.equal(train["post", "loss_mw"], other["post", "loss_mw"])


# ---------------------------------------------------------------------------------------------- save / load
def test_save_load_round_trip(tmp_path, small_dataset):
    train, test, meta = small_dataset
    out = tmp_path / "ds"
    save_dataset(out, train, test, meta)
    save_dataset(out, train, test, meta)  # overwriting an existing dataset also leaves it whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"], "leftover temporary folder next to the dataset"
    assert not any(".tmp" in p.name for p in tmp_path.rglob("*"))
    assert {"train", "test", "meta.json"} <= {p.name for p in out.iterdir()}
    train2, test2, meta2 = load_dataset(out)
    for a, b in ((train, train2), (test, test2)):
        assert _leaves(a) == _leaves(b)
        for key in _leaves(a):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
    assert meta2 == json.loads(json.dumps(meta))


def test_load_without_meta_is_clear(tmp_path):
    (tmp_path / "not_a_dataset" / "train").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="meta.json"):
        load_dataset(tmp_path / "not_a_dataset")


# ---------------------------------------------------------------------------------------------- sampler physics
def test_load_factors_within_scenario_range(grid, problem, batch):
    nominal_p, nominal_q = problem.nominal.load_p_mw, problem.nominal.load_q_mvar
    np.testing.assert_array_equal(nominal_p, grid.load_p_mw)
    assert (grid.scenario.load_scale_low, grid.scenario.load_scale_high) == (0.9, 1.1)
    nz_p, nz_q = nominal_p != 0, nominal_q != 0
    factor_p = batch.load_p_mw[:, nz_p] / nominal_p[nz_p]
    factor_q = batch.load_q_mvar[:, nz_q] / nominal_q[nz_q]
    assert factor_p.min() >= 0.9 and factor_p.max() <= 1.1
    assert factor_q.min() >= 0.9 and factor_q.max() <= 1.1
    both = nz_p & nz_q  # P and Q of one load share one factor
    np.testing.assert_allclose(
        batch.load_p_mw[:, both] / nominal_p[both], batch.load_q_mvar[:, both] / nominal_q[both], rtol=1e-12
    )
    assert factor_p.max() - factor_p.min() > 0.15  # the range is used, not a constant


def test_lost_mw_per_pole(grid, batch):
    hvdc = grid.hvdc[0]
    assert len(grid.hvdc) == 1 and hvdc.poles == 2
    mono = batch.blocked_poles == 1
    bi = batch.blocked_poles == hvdc.poles
    assert mono.any() and bi.any() and (mono | bi).all()
    np.testing.assert_allclose(batch.lost_mw[mono], hvdc.p_mw / hvdc.poles)
    np.testing.assert_allclose(batch.lost_mw[bi], hvdc.p_mw)
    np.testing.assert_allclose(batch.pre_hvdc_p_mw[:, 0] - batch.hvdc_p_mw[:, 0], batch.lost_mw)


@pytest.mark.parametrize("hvdc_scale", [0.7, 1.2])
def test_hvdc_schedule_scales_infeed_and_loss(grid, hvdc_scale):
    """``scenario.hvdc_scale``: the infeed runs at that share of its overlay p_mw before the block, a block loses
    that share of its poles' power, and the plants cover the schedule's change (the pre-disturbance state is
    balanced, its generation moved by the schedule's change from the same loads at scale 1)."""
    hvdc = grid.hvdc[0]
    scaled = dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, hvdc_scale=hvdc_scale))
    base = SnapshotSampler(ControlProblem(grid)).sample(64, np.random.default_rng(3))
    batch = SnapshotSampler(ControlProblem(scaled)).sample(64, np.random.default_rng(3))
    np.testing.assert_array_equal(batch.load_p_mw, base.load_p_mw)  # the same draws
    np.testing.assert_allclose(batch.pre_hvdc_p_mw[:, 0], hvdc_scale * hvdc.p_mw)
    np.testing.assert_allclose(batch.lost_mw, hvdc_scale * base.lost_mw)
    assert batch.pre.converged.all() and np.abs(batch.pre.freq_dev_hz).max() < 0.01
    moved = batch.pre.gen_p_mw.sum(axis=1) - base.pre.gen_p_mw.sum(axis=1)
    np.testing.assert_allclose(moved, (1.0 - hvdc_scale) * hvdc.p_mw, rtol=0.05)


def test_primary_response_covers_lost_power(batch):
    assert batch.pre.converged.all() and batch.post.converged.all() and batch.benchmark.converged.all()
    rel = batch.post.primary_response_mw / batch.lost_mw - 1.0
    assert np.abs(rel).max() < 0.05, f"primary response differs from lost MW by up to {np.abs(rel).max():.1%}"
    assert (batch.post.freq_dev_hz < 0).all()  # the grid is short of power after the block


def test_pre_disturbance_is_balanced(batch):
    assert np.abs(batch.pre.freq_dev_hz).max() < 0.01


def test_benchmark_setpoints(grid, problem, batch):
    p_min, p_max = grid.gen_p_min_mw, grid.gen_p_max_mw
    setpoint, bench = batch.gen_setpoint_mw, batch.benchmark_setpoint_mw
    assert (bench >= p_min - 1e-9).all() and (bench <= p_max + 1e-9).all()
    imbalance = batch.post.primary_response_mw
    increase = bench - setpoint
    np.testing.assert_allclose(increase.sum(axis=1), imbalance, rtol=1e-10, atol=1e-9)
    # each unit covers the imbalance in proportion to its up-reserve
    up = problem.up_reserve_mw(setpoint)
    expected = up * (imbalance / up.sum(axis=1))[:, None]
    np.testing.assert_allclose(increase, expected, rtol=1e-9, atol=1e-9)
    # and the benchmark recovers frequency (up to the loss change it does not foresee)
    assert np.abs(batch.benchmark.freq_dev_hz).max() < 0.02


# ---------------------------------------------------------------------------------------------- the paper's premise
def test_paper_premise_default_overlay(premise_data):
    n = premise_data.batch_size[0]
    bench_broken = int((premise_data["benchmark", "overflow_count"] > 0).sum())
    pre_broken = int((premise_data["pre", "overflow_count"] > 0).sum())
    feasible = int(premise_data["oracle", "feasible"].sum())
    oracle_loss = float(premise_data["oracle", "loss_mw"].mean())
    bench_loss = float(premise_data["benchmark", "loss_mw"].mean())
    figures = (
        f"benchmark broken {bench_broken}/{n}, pre broken {pre_broken}/{n}, oracle feasible {feasible}/{n}, "
        f"mean losses oracle {oracle_loss:.2f} MW vs benchmark {bench_loss:.2f} MW"
    )
    assert bench_broken >= 0.90 * n, figures
    assert pre_broken <= 0.01 * n, figures
    assert feasible >= 0.95 * n, figures
    assert oracle_loss < bench_loss, figures


# ---------------------------------------------------------------------------------------------- oracle
def test_oracle_state_is_truly_feasible(problem, oracle, batch):
    inputs = batch.post_inputs()
    checked = 0
    for i in range(6):
        result = oracle.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1)))
        if not result.feasible:
            continue
        checked += 1
        again = problem.solve(
            PowerFlowInputs(
                load_p_mw=(batch.load_p_mw[i] - result.shed_mw)[None],
                load_q_mvar=batch.load_q_mvar[i : i + 1],
                gen_p_mw=result.gen_setpoint_mw[None],
                hvdc_p_mw=batch.hvdc_p_mw[i : i + 1],
                branch_outage=batch.branch_outage[i : i + 1],
            )
        )
        assert again.converged[0]
        assert problem.overflow_count(again)[0] == 0
        assert abs(again.freq_dev_hz[0]) <= problem.freq_tolerance_hz
        assert again.loss_mw[0] == pytest.approx(result.loss_mw, abs=1e-6)
        g = problem.grid
        assert (result.gen_setpoint_mw >= g.gen_p_min_mw - 1e-6).all()
        assert (result.gen_setpoint_mw <= g.gen_p_max_mw + 1e-6).all()
    assert checked >= 5


def test_loss_sensitivities_match_finite_differences(grid, problem):
    engine = PowerFlowEngine(grid, primary_response=False)
    base_in = engine.case_inputs(1)
    base_in.gen_p_mw = problem.nominal.gen_p_mw[None].copy()
    base_in.hvdc_p_mw = problem.nominal.hvdc_p_mw[None].copy()
    base = engine.solve(base_in)
    assert base.converged[0]
    lf = loss_sensitivities(problem, base, admittance_matrix(problem))
    n = grid.n_gen
    rep = lambda a: np.repeat(a, n, axis=0)
    bumped = engine.solve(
        PowerFlowInputs(
            load_p_mw=rep(base_in.load_p_mw),
            load_q_mvar=rep(base_in.load_q_mvar),
            gen_p_mw=rep(base_in.gen_p_mw) + np.eye(n),
            hvdc_p_mw=rep(base_in.hvdc_p_mw),
            branch_outage=np.full(n, -1, dtype=np.int64),
        )
    )
    assert bumped.converged.all()
    fd = bumped.loss_mw - base.loss_mw[0]  # MW of losses per +1 MW at each generator bus
    np.testing.assert_allclose(lf[grid.gen_bus], fd, atol=5e-4)
    assert np.abs(fd).max() > 5e-3  # non-trivial sensitivities


# ---------------------------------------------------------------------------------------------- table, config
def test_overflow_table(small_dataset):
    _, test, _ = small_dataset
    n = test.batch_size[0]
    rows = {
        "Benchmark": test["benchmark", "overflow_count"].numpy(),
        "Oracle": test["oracle", "overflow_count"].numpy(),
    }
    table = overflow_table(rows)
    lines = table.splitlines()
    assert "overflow" in lines[0].lower()
    assert len(lines) == 2 + len(rows)
    for label, line in zip(rows, lines[2:]):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        assert cells[0] == label
        counts = [0 if c == "-" else int(c) for c in cells[1:]]
        assert sum(counts) == n
        np.testing.assert_array_equal(counts, np.bincount(rows[label], minlength=len(counts)))


def test_bad_config_fails_before_work():
    with pytest.raises(ValueError, match="test_size"):
        DatasetConfig(n_snapshots=10, test_size=10)


def test_recipe_rejects_unknown_key(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "recipes" / "make_dataset.py"), "not_a_key=1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    message = proc.stdout + proc.stderr
    assert "Could not override 'not_a_key'" in message, message[-2000:]
    assert not (tmp_path / "data").exists()  # nothing was generated


# ---------------------------------------------------------------------------------------------- divergence
def test_diverged_power_flow_is_recorded(problem, sampler, oracle):
    d = sampler.draw_inputs(4, np.random.default_rng(11))
    d["load_p_mw"][0] *= 10.0
    d["load_q_mvar"][0] *= 10.0
    batch = sampler.solve_inputs(d)
    td = batch_to_tensordict(problem, batch, oracle, store_states=True)
    assert td.batch_size[0] == 4
    for name in ("pre", "post", "benchmark"):
        assert not bool(td[name, "converged"][0]), name
        assert td[name, "converged"][1:].all(), name
    assert not bool(td["oracle", "feasible"][0])
    for key in _leaves(td):
        value = td[key]
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
