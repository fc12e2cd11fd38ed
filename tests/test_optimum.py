"""The AC optimum (gridrl.scenarios.optimum): converged, feasible in the project's own engine, never beaten
by the benchmark or the oracle, locally optimal, and cross-checked against PYPOWER's AC OPF."""

import dataclasses
import warnings

import numpy as np
import pytest

pytest.importorskip("casadi")

from gridrl.grid import load_grid  # noqa: E402
from gridrl.grid.matpower import BR_STATUS, PD, PG, QD, QMAX, QMIN, RATE_A, VG, VMAX, VMIN  # noqa: E402
from gridrl.scenarios.optimum import ACOptimum  # noqa: E402
from gridrl.scenarios.oracle import RedispatchOracle  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.scenarios.sampler import SnapshotSampler  # noqa: E402

N_SNAPSHOTS = 10
OUTAGE_ROWS = (1, 4, 7)  # rows given a branch outage (ieee39 draws none by itself)


def _snapshots(problem: ControlProblem, n: int, seed: int, outage_rows=()):
    """n snapshots; the rows in ``outage_rows`` with one outage candidate out of service."""
    sampler = SnapshotSampler(problem)
    rng = np.random.default_rng(seed)
    d = sampler.draw_inputs(n, rng)
    candidates = problem.grid.outage_candidate_rows()
    for k, row in enumerate(outage_rows):
        d["branch_outage"][row] = candidates[(7 * k + 3) % len(candidates)]
    return sampler.solve_inputs(d)


def _row(x, i):
    return x.rows(slice(i, i + 1))


@pytest.fixture(scope="module")
def case39():
    problem = ControlProblem(load_grid("ieee39"))
    batch = _snapshots(problem, N_SNAPSHOTS, seed=0, outage_rows=OUTAGE_ROWS)
    optimum = ACOptimum(problem)
    inputs = batch.post_inputs()
    opt = [optimum.solve(_row(inputs, i), _row(batch.post, i)) for i in range(N_SNAPSHOTS)]
    oracle = RedispatchOracle(problem)
    orc = [oracle.solve(_row(inputs, i), _row(batch.post, i)) for i in range(N_SNAPSHOTS)]
    return problem, batch, optimum, opt, orc


def test_converged_feasible_and_engine_agrees(case39):
    problem, batch, optimum, opt, _ = case39
    assert optimum.exact_for_plants  # per-bus plants: the agents can reach this optimum
    for i, r in enumerate(opt):
        assert r.converged and r.status == "Solve_Succeeded", (i, r.status)
        assert r.feasible, i
        assert abs(r.loss_mw - r.opf_loss_mw) <= 0.01, (i, r.loss_mw, r.opf_loss_mw)
        # the NLP's monitored flows are the project's measure of the engine's state
        np.testing.assert_allclose(r.opf_monitored_flow_mw, problem.monitored_flow_mw(r.result)[0], atol=1e-3)
        # the engine's frequency is the NLP's imbalance, inside the band with the stated margin
        np.testing.assert_allclose(-r.imbalance_mw / problem.engine.beta_mw_per_hz, r.result.freq_dev_hz[0], atol=1e-7)
        assert abs(r.result.freq_dev_hz[0]) <= problem.freq_tolerance_hz
        assert (problem.monitored_flow_mw(r.result)[0] <= problem.limit_mw).all()
        on = problem.grid.gen_in_service
        assert (r.gen_setpoint_mw[on] >= problem.grid.gen_p_min_mw[on]).all()
        assert (r.gen_setpoint_mw[on] <= problem.grid.gen_p_max_mw[on]).all()
        assert r.iterations > 0 and r.solve_ms > 0
    # the snapshots exercise the margins: some monitored limit binds at the optimum
    assert any((problem.limit_mw - r.opf_monitored_flow_mw).min() < 2 * optimum.limit_margin_mw for r in opt)


def test_never_beaten_by_benchmark_or_oracle(case39):
    problem, batch, _, opt, orc = case39
    bench_ok = problem.solved(batch.benchmark, batch.benchmark_setpoint_mw)
    assert bench_ok.any() and any(o.feasible for o in orc), "the comparison would be vacuous"
    for i, r in enumerate(opt):
        if bench_ok[i]:
            assert r.loss_mw <= batch.benchmark.loss_mw[i] + 1e-6, (i, r.loss_mw, batch.benchmark.loss_mw[i])
        if orc[i].feasible:
            assert r.loss_mw <= orc[i].loss_mw + 1e-6, (i, r.loss_mw, orc[i].loss_mw)


def test_restarts_reach_the_same_optimum(case39):
    """Local optimality: IPOPT started from the oracle's or the benchmark's state ends at the same losses."""
    problem, batch, optimum, opt, orc = case39
    inputs = batch.post_inputs()
    for i in range(N_SNAPSHOTS):
        from_oracle = optimum.solve(_row(inputs, i), orc[i].result, orc[i].gen_setpoint_mw)
        from_bench = optimum.solve(_row(inputs, i), _row(batch.benchmark, i), batch.benchmark_setpoint_mw[i])
        for again in (from_oracle, from_bench):
            assert again.converged and again.feasible, i
            assert abs(again.loss_mw - opt[i].loss_mw) <= 1e-3, (i, again.loss_mw, opt[i].loss_mw)


def test_solve_batch(case39):
    problem, batch, optimum, opt, _ = case39
    rows = slice(0, 3)
    out = optimum.solve_batch(batch.post_inputs().rows(rows), batch.post.rows(rows))
    assert out["gen_setpoint_mw"].shape == (3, problem.grid.n_gen)
    for key in ("feasible", "loss_mw", "imbalance_mw", "solve_ms"):
        assert out[key].shape == (3,), key
    assert out["feasible"].all()
    np.testing.assert_allclose(out["loss_mw"], [r.loss_mw for r in opt[:3]], atol=1e-6)
    with pytest.raises(ValueError, match="one row"):
        optimum.solve(batch.post_inputs().rows(rows))


def test_default_start_and_failed_start(case39):
    """Without a start the engine solves the snapshot; an unconverged start falls back to the nominal state."""
    _, batch, optimum, opt, _ = case39
    row = _row(batch.post_inputs(), 0)
    assert abs(optimum.solve(row).loss_mw - opt[0].loss_mw) <= 1e-3
    bad = _row(batch.post, 0)
    bad = dataclasses.replace(bad, converged=np.array([False]), bus_vm_pu=np.zeros_like(bad.bus_vm_pu))
    again = optimum.solve(row, bad)
    assert again.feasible and abs(again.loss_mw - opt[0].loss_mw) <= 1e-3


def test_sheds_only_what_the_limits_need():
    """With every load controllable: on ordinary snapshots the optimum sheds nothing and equals the optimum
    without controllable loads; in an emergency (100 MW of up-reserve per unit against a 940 MW bipole block)
    re-dispatch alone is infeasible, the optimum sheds, its state is feasible in the engine, and 1 % less
    shed with the same setpoints is not: the shed is the least the frequency band and the limits need."""
    from gridrl.grid.matpower import PMAX as PMAX_COL
    from gridrl.powerflow import PowerFlowInputs

    grid = load_grid("ieee39")
    every = np.arange(grid.n_load)
    plain = ControlProblem(grid)
    batch = _snapshots(plain, 3, seed=4)
    sheddable = ACOptimum(ControlProblem(dataclasses.replace(grid, controllable_loads=every)))
    reference = ACOptimum(plain)
    for i in range(3):
        row = _row(batch.post_inputs(), i)
        with_shed, without = sheddable.solve(row), reference.solve(row)
        assert with_shed.feasible and without.feasible
        assert with_shed.shed_mw.sum() < 1e-3 and abs(with_shed.loss_mw - without.loss_mw) < 1e-3

    gen = grid.case.gen.copy()
    gen[:, PMAX_COL] = np.where(grid.gen_in_service, plain.nominal.gen_p_mw + 100.0, gen[:, PMAX_COL])
    tight = dataclasses.replace(
        grid,
        case=dataclasses.replace(grid.case, gen=gen),
        controllable_loads=every,
        max_shed_fraction=0.3,
        scenario=dataclasses.replace(grid.scenario, load_scale_low=1.0, load_scale_high=1.0, monopole_probability=0.0),
    )
    problem = ControlProblem(tight)
    snapshot = SnapshotSampler(problem).sample(1, np.random.default_rng(1))
    row = snapshot.post_inputs()
    assert snapshot.lost_mw[0] == 940.0
    no_shed = ACOptimum(ControlProblem(dataclasses.replace(tight, controllable_loads=np.array([], dtype=np.int64))))
    assert not no_shed.solve(row).feasible
    best = ACOptimum(problem).solve(row)
    assert best.feasible and best.shed_mw.sum() > 100.0
    assert np.all(best.shed_mw <= 0.3 * row.load_p_mw[0] + 1e-9) and np.all(best.shed_mw >= 0.0)
    for scale, solved in ((1.0, True), (0.99, False)):
        check = PowerFlowInputs(
            load_p_mw=row.load_p_mw - scale * best.shed_mw[None],
            load_q_mvar=row.load_q_mvar,
            gen_p_mw=best.gen_setpoint_mw[None],
            hvdc_p_mw=row.hvdc_p_mw,
            branch_outage=row.branch_outage,
        )
        assert problem.solved(problem.solve(check), best.gen_setpoint_mw[None])[0] == solved


# ---------------------------------------------------------------- cross-check against PYPOWER
def _pypower_losses(problem: ControlProblem, inputs, tie_limit_mw: np.ndarray):
    """PYPOWER's AC OPF (PIPS) of the snapshot with frequency exactly recovered (S = 0, so no primary
    response or load damping): loads and HVDC fixed, Pg in [Pmin, Pmax], Vm of the voltage-controlled
    buses pinned to VG (PQ buses free in [0.5, 1.5]), Q free, ties limited on |P| at both ends
    (OPF_FLOW_LIM = 1), cost 1 per MW on every unit: minimum total generation = minimum losses.
    Returns (losses, branch rows whose limit binds)."""
    from pypower.api import ppoption, runopf
    from pypower.idx_brch import ANGMAX, ANGMIN, MU_SF, MU_ST, PF, PT

    g, c = problem.grid, problem.grid.case
    bus = c.bus[:, :13].copy()
    gen = np.zeros((g.n_gen, 21))
    gen[:, :10] = c.gen[:, :10]
    branch = np.zeros((g.n_branch, 21))
    branch[:, :11] = c.branch[:, :11]
    branch[:, ANGMIN], branch[:, ANGMAX] = -360.0, 360.0
    bus[:, PD] = bus[:, QD] = 0.0
    np.add.at(bus[:, PD], g.load_bus, inputs.load_p_mw[0])
    np.add.at(bus[:, QD], g.load_bus, inputs.load_q_mvar[0])
    np.add.at(bus[:, PD], [h.bus for h in g.hvdc], -inputs.hvdc_p_mw[0])  # HVDC: a fixed injection
    on = g.gen_in_service
    bus[:, VMIN], bus[:, VMAX] = 0.5, 1.5
    bus[g.gen_bus[on], VMIN] = bus[g.gen_bus[on], VMAX] = c.gen[on, VG]
    gen[:, QMAX], gen[:, QMIN] = 1e5, -1e5
    gen[:, PG] = inputs.gen_p_mw[0]
    branch[:, RATE_A] = 0.0  # no limit
    tie = problem.tie_branch[problem.is_tie]
    branch[tie, RATE_A] = tie_limit_mw
    if inputs.branch_outage[0] >= 0:
        branch[inputs.branch_outage[0], BR_STATUS] = 0
    gencost = np.tile([2.0, 0.0, 0.0, 2.0, 1.0, 0.0], (g.n_gen, 1))
    ppc = dict(version="2", baseMVA=g.base_mva, bus=bus, gen=gen, branch=branch, gencost=gencost)
    tight = dict(PDIPM_GRADTOL=1e-10, PDIPM_COMPTOL=1e-10, PDIPM_COSTTOL=1e-12, PDIPM_FEASTOL=1e-10)
    opt = ppoption(VERBOSE=0, OUT_ALL=0, OPF_FLOW_LIM=1, **tight)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = runopf(ppc, opt)
    assert res["success"]
    loss_branches = (res["branch"][:, PF] + res["branch"][:, PT]).sum()
    loss_balance = res["gen"][on, PG].sum() + inputs.hvdc_p_mw[0].sum() - inputs.load_p_mw[0].sum()
    assert abs(loss_branches - loss_balance) < 1e-6
    binding = tie[np.abs(res["branch"][tie, MU_SF]) + np.abs(res["branch"][tie, MU_ST]) > 1e-6]
    return loss_balance, binding


def _cross_check(grid_name: str, rows, outage_rows, atol=1e-3):
    """With the frequency band closed (``freq_margin=1``: S = 0) and the flowgates lifted (PYPOWER has no
    multi-branch limits), the optimum is a plain AC OPF that PYPOWER solves independently. Each snapshot is
    checked twice: tie limits as they are, then with the most loaded tie's limit cut to 90 % of its flow
    at the first optimum, so that a tie limit binds in both solvers."""
    problem = ControlProblem(load_grid(grid_name))
    problem.limit_mw = np.where(problem.is_tie, problem.limit_mw, 1e7)
    batch = _snapshots(problem, max(rows) + 1, seed=5, outage_rows=outage_rows)
    inputs = batch.post_inputs()
    closed = ACOptimum(problem, freq_margin=1.0)
    margin = closed.limit_margin_mw
    base_limit = problem.limit_mw.copy()
    checked_binding = 0
    for i in rows:
        problem.limit_mw = base_limit
        r = closed.solve(_row(inputs, i), _row(batch.post, i))
        assert r.converged and r.feasible and r.imbalance_mw == 0.0
        pp, _ = _pypower_losses(problem, _row(inputs, i), base_limit[problem.is_tie] - margin)
        assert abs(r.opf_loss_mw - pp) <= atol, (i, r.opf_loss_mw, pp)
        assert abs(r.loss_mw - pp) <= atol, (i, r.loss_mw, pp)
        # cut the most loaded tie's limit below its flow
        flows = r.opf_monitored_flow_mw
        k = int(np.argmax(np.where(problem.is_tie, flows / base_limit, -np.inf)))
        cut = base_limit.copy()
        cut[k] = 0.9 * flows[k]
        problem.limit_mw = cut
        tight = ACOptimum(problem, freq_margin=1.0)
        rt = tight.solve(_row(inputs, i), _row(batch.post, i))
        assert rt.converged and rt.feasible
        assert rt.opf_monitored_flow_mw[k] == pytest.approx(cut[k] - margin, abs=1e-3)
        assert rt.loss_mw > r.loss_mw + 1e-3  # the cut costs losses
        pp_t, binding = _pypower_losses(problem, _row(inputs, i), cut[problem.is_tie] - margin)
        assert problem.tie_branch[k] in binding
        assert abs(rt.opf_loss_mw - pp_t) <= atol, (i, rt.opf_loss_mw, pp_t)
        checked_binding += 1
    problem.limit_mw = base_limit
    assert checked_binding == len(rows)


def test_cross_check_pypower_ieee39():
    pytest.importorskip("pypower")
    _cross_check("ieee39", rows=(0, 1), outage_rows=(1,))


@pytest.mark.slow
def test_cross_check_pypower_ieee118():
    pytest.importorskip("pypower")
    _cross_check("ieee118", rows=(0, 1, 2), outage_rows=(2,))


@pytest.mark.slow
def test_activsg2000_feasible_and_beats_oracle():
    problem = ControlProblem(load_grid("activsg2000"))
    batch = SnapshotSampler(problem).sample(2, np.random.default_rng(0))
    optimum = ACOptimum(problem)
    oracle = RedispatchOracle(problem)
    inputs = batch.post_inputs()
    for i in range(2):
        r = optimum.solve(_row(inputs, i), _row(batch.post, i))
        assert r.converged and r.feasible
        assert abs(r.loss_mw - r.opf_loss_mw) <= 0.01
        o = oracle.solve(_row(inputs, i), _row(batch.post, i))
        if o.feasible:
            assert r.loss_mw <= o.loss_mw + 1e-6
