"""Checks of the re-dispatch oracle (``gridrl.scenarios.oracle``) on ieee39 and ieee118.

* The monitored PTDF rows from the sparse LU equal the dense ``dc_ptdf`` rows, with and without an
  outage; the loss sensitivities by refinement equal a fresh factorisation's.
* Lazy rows: every LP solution satisfies every monitored row's linearised limit, rows left out of
  the LP included.
* Today's algorithm (restoration only, ``refine_rounds=0``) is reproduced; ``fast`` (the default)
  and ``near_optimal`` are feasible wherever it was, ``fast`` within 1 % of its mean losses or better,
  ``near_optimal`` never worse than ``fast``.
* A snapshot's result does not depend on what the oracle solved before.
"""

from __future__ import annotations

import numpy as np
import pytest

from gridrl.grid import load_grid
from gridrl.powerflow import PowerFlowInputs
from gridrl.scenarios import oracle as oracle_module
from gridrl.scenarios.oracle import (
    FAST,
    RedispatchOracle,
    admittance_matrix,
    dc_ptdf,
    loss_sensitivities,
    monitored_ptdf,
)
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler

# today's oracle (the iterated LP before this module's rewrite: scipy linprog, dense PTDF, stop at the
# first AC-feasible round) on ieee39, SnapshotSampler(problem).sample(20, np.random.default_rng(2024)):
# every snapshot feasible, these losses (MW)
TODAY_SEED = 2024
TODAY_LOSS_MW = np.array(
    [35.258114, 34.173689, 32.041457, 34.381603, 33.838323, 35.141868, 29.307795, 33.449620, 34.518288, 35.167429]
    + [35.098772, 34.586741, 32.824942, 35.264414, 33.791772, 36.936718, 34.564311, 33.100122, 33.089264, 34.928941]
)


@pytest.fixture(scope="module")
def problems():
    return {name: ControlProblem(load_grid(name)) for name in ("ieee39", "ieee118")}


@pytest.fixture(scope="module")
def today_batch(problems):
    return SnapshotSampler(problems["ieee39"]).sample(len(TODAY_LOSS_MW), np.random.default_rng(TODAY_SEED))


def _solve_all(oracle, batch, n=None):
    inputs = batch.post_inputs()
    n = batch.post.batch_size if n is None else n
    return [oracle.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))) for i in range(n)]


def _dense_rows(problem, outage):
    dense = dc_ptdf(problem, outage)
    return np.array([(m.signs[:, None] * dense[m.branches]).sum(axis=0) for m in problem.grid.monitored])


# ---------------------------------------------------------------------------------------------- sensitivities
@pytest.mark.parametrize("name", ["ieee39", "ieee118"])
def test_sparse_ptdf_rows_equal_the_dense_rows(problems, name):
    problem = problems[name]
    oracle = RedispatchOracle(problem)
    candidates = problem.grid.outage_candidate_rows()
    for outage in (-1, int(candidates[0]), int(candidates[len(candidates) // 2])):
        np.testing.assert_allclose(oracle.ptdf(outage), _dense_rows(problem, outage), rtol=0, atol=1e-9)
    # any branch weights: the identity gives the whole PTDF
    from scipy.sparse import identity

    n_br = problem.grid.n_branch
    np.testing.assert_allclose(
        monitored_ptdf(problem, int(candidates[0]), identity(n_br, format="csr")),
        dc_ptdf(problem, int(candidates[0])),
        rtol=0,
        atol=1e-9,
    )


def test_refined_loss_sensitivities_equal_a_fresh_factorisation(problems, today_batch):
    problem = problems["ieee39"]
    evaluator = RedispatchOracle(problem).topology(-1).loss
    states = [today_batch.post.rows(slice(i, i + 1)) for i in range(3)]
    states += [today_batch.benchmark.rows(slice(i, i + 1)) for i in range(3)]
    evaluator.start(evaluator.factorise(problem.nominal.result))
    for state in states:
        exact = loss_sensitivities(problem, state, admittance_matrix(problem))
        np.testing.assert_allclose(evaluator.evaluate(state), exact, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------- lazy rows
@pytest.mark.parametrize("name", ["ieee39", "ieee118"])
def test_lp_solutions_satisfy_every_monitored_row(problems, name, monkeypatch):
    problem = problems[name]
    batch = SnapshotSampler(problem).sample(8, np.random.default_rng(5))
    seen = {"steps": 0, "rows_out": 0}
    original = oracle_module._Run.lp_step

    def checked(run, *args, **kwargs):
        x, why = original(run, *args, **kwargs)
        if x is not None:
            lo, hi = run.row_bounds
            flow = run.a_flow @ x
            tol = 1e-6 * (1.0 + np.abs(hi))
            assert (flow <= hi + tol).all() and (flow >= lo - tol).all()
            seen["steps"] += 1
            seen["rows_out"] += problem.grid.n_monitored - len(run.lp.rows_in)
        return x, why

    today = [r.feasible for r in _solve_all(RedispatchOracle(problem, refine_rounds=0), batch)]
    monkeypatch.setattr(oracle_module._Run, "lp_step", checked)
    results = _solve_all(RedispatchOracle.near_optimal(problem), batch)
    assert [r.feasible for r in results] == today and sum(today) >= 6
    assert seen["steps"] >= 2 * len(results)
    assert seen["rows_out"] > 0  # the check covers rows the LP never held


# ---------------------------------------------------------------------------------------------- presets
def test_restoration_only_reproduces_todays_oracle(problems, today_batch):
    results = _solve_all(RedispatchOracle(problems["ieee39"], refine_rounds=0), today_batch)
    assert all(r.feasible for r in results)
    np.testing.assert_allclose([r.loss_mw for r in results], TODAY_LOSS_MW, rtol=0, atol=1e-4)


def test_fast_is_the_default_and_near_optimal_is_never_worse(problems, today_batch):
    problem = problems["ieee39"]
    default, fast = RedispatchOracle(problem), RedispatchOracle.fast(problem)
    for key, value in FAST.items():
        assert getattr(default, key) == getattr(fast, key) == value, key
    fast_results = _solve_all(fast, today_batch)
    near_results = _solve_all(RedispatchOracle.near_optimal(problem), today_batch)
    fast_loss = np.array([r.loss_mw for r in fast_results])
    near_loss = np.array([r.loss_mw for r in near_results])
    assert all(r.feasible for r in fast_results) and all(r.feasible for r in near_results)  # today: all 20
    assert fast_loss.mean() <= 1.01 * TODAY_LOSS_MW.mean(), (fast_loss.mean(), TODAY_LOSS_MW.mean())
    assert (near_loss <= fast_loss + 1e-9).all(), near_loss - fast_loss
    # the improvement phase only keeps better states: never worse than today, snapshot by snapshot
    assert (fast_loss <= TODAY_LOSS_MW + 1e-4).all()
    # and the returned state is what the setpoints give on an independent power flow
    for i, r in enumerate(near_results[:5]):
        again = problem.solve(
            PowerFlowInputs(
                load_p_mw=(today_batch.load_p_mw[i] - r.shed_mw)[None],
                load_q_mvar=today_batch.load_q_mvar[i : i + 1],
                gen_p_mw=r.gen_setpoint_mw[None],
                hvdc_p_mw=today_batch.hvdc_p_mw[i : i + 1],
                branch_outage=today_batch.branch_outage[i : i + 1],
            )
        )
        assert problem.solved(again, r.gen_setpoint_mw[None])[0]
        assert again.loss_mw[0] == pytest.approx(r.loss_mw, abs=1e-6)


def test_result_does_not_depend_on_solve_history(problems):
    problem = problems["ieee118"]
    batch = SnapshotSampler(problem).sample(6, np.random.default_rng(9))
    inputs = batch.post_inputs()
    row = lambda i: (inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1)))
    for make in (RedispatchOracle, RedispatchOracle.near_optimal):
        warm = make(problem)
        for i in range(5):
            warm.solve(*row(i))
        a, b = warm.solve(*row(5)), make(problem).solve(*row(5))
        assert np.array_equal(a.gen_setpoint_mw, b.gen_setpoint_mw) and a.loss_mw == b.loss_mw
        assert a.iterations == b.iterations


def test_emergency_is_solved_by_shedding_and_nothing_else_sheds():
    """ieee39 at 115-120 % load, bipole blocks, the receiving area's loads controllable (10 %): re-dispatch
    alone is not enough (the AC optimum without shedding is infeasible), the oracle solves by shedding no less
    than the optimum's minimum; at nominal-range loads it sheds nothing."""
    import dataclasses

    from gridrl.scenarios.optimum import ACOptimum

    grid = load_grid("ieee39")
    receiving = np.flatnonzero(grid.bus_area[grid.load_bus] == grid.bus_area[grid.hvdc[0].bus])
    scenario = dataclasses.replace(grid.scenario, load_scale_low=1.15, load_scale_high=1.2, monopole_probability=0.0)
    emergency = dataclasses.replace(grid, controllable_loads=receiving, max_shed_fraction=0.1, scenario=scenario)
    problem = ControlProblem(emergency)
    plain = ACOptimum(ControlProblem(grid))
    optimum = ACOptimum(problem)
    oracle = RedispatchOracle(problem)
    batch = SnapshotSampler(problem).sample(4, np.random.default_rng(5))
    for i in range(4):
        inputs, post = batch.post_inputs().rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))
        assert not plain.solve(inputs, post).feasible
        best, out = optimum.solve(inputs, post), oracle.solve(inputs, post)
        assert best.feasible and out.feasible and best.shed_mw.sum() > 50.0
        assert out.shed_mw.sum() >= best.shed_mw.sum() - 1e-3
        assert np.all(out.shed_mw[np.setdiff1d(np.arange(grid.n_load), receiving)] == 0.0)
    ordinary = dataclasses.replace(emergency, scenario=grid.scenario)
    calm = ControlProblem(ordinary)
    batch = SnapshotSampler(calm).sample(4, np.random.default_rng(6))
    for i in range(4):
        out = RedispatchOracle(calm).solve(batch.post_inputs().rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1)))
        assert out.feasible and out.shed_mw.sum() == 0.0
