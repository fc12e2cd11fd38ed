"""The near-optimal oracle against the AC-OPF optimum: >= 95 % of its loss reduction on average, and
never infeasible where the optimum is feasible (fast: stored optimum values; slow: the optimum solved)."""

import numpy as np
import pytest

from gridrl.grid import load_grid
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler

SEED, N = 777, 12
# ACOptimum(problem).solve_batch on these snapshots (IPOPT, engine-checked; every one feasible), losses in MW.
# The slow test below solves the optimum again and compares; regenerate these if the sampler's draws change.
STORED_OPTIMUM_MW = [25.269807, 24.650211, 33.218018, 25.829294, 24.038162, 33.881281, 24.891672, 25.988239,
                     31.251684, 28.520162, 26.574151, 32.126244]  # fmt: skip


@pytest.fixture(scope="module")
def snapshots():
    problem = ControlProblem(load_grid("ieee39"))
    return problem, SnapshotSampler(problem).sample(N, np.random.default_rng(SEED))


def _near_optimal(problem, batch):
    oracle = RedispatchOracle.near_optimal(problem)
    inputs = batch.post_inputs()
    results = [oracle.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))) for i in range(N)]
    return np.array([r.loss_mw for r in results]), np.array([r.feasible for r in results])


def _check(batch, optimum_mw, optimum_ok, oracle_mw, oracle_ok):
    assert oracle_ok[optimum_ok].all(), "the oracle fails where the optimum is feasible"
    bench = batch.benchmark.loss_mw
    share = (bench - oracle_mw)[optimum_ok] / (bench - optimum_mw)[optimum_ok]
    assert share.mean() >= 0.95, f"mean share of the optimum's loss reduction {share.mean():.3f} < 0.95"
    assert np.all(oracle_mw >= optimum_mw - 1e-3), "the oracle beats the optimum: the two solve different problems"


def test_near_optimal_oracle_against_stored_optimum(snapshots):
    problem, batch = snapshots
    oracle_mw, oracle_ok = _near_optimal(problem, batch)
    _check(batch, np.array(STORED_OPTIMUM_MW), np.ones(N, dtype=bool), oracle_mw, oracle_ok)


@pytest.mark.slow
def test_near_optimal_oracle_against_the_solved_optimum(snapshots):
    from gridrl.scenarios.optimum import ACOptimum

    problem, batch = snapshots
    optimum = ACOptimum(problem).solve_batch(batch.post_inputs(), batch.post)
    np.testing.assert_allclose(optimum["loss_mw"], STORED_OPTIMUM_MW, atol=1e-4)  # the stored values still hold
    _check(batch, optimum["loss_mw"], optimum["feasible"], *_near_optimal(problem, batch))
