"""Operational safety of decisions: what the decider accepts, what it may execute, and that a decision
marked feasible is feasible (converged, frequency recovered, no overflow, every unit within its limits)."""

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from gridrl.deploy import EnsembleDecider, Snapshot, SnapshotError, deterministic_policy, quantize_policy
from gridrl.deploy.policy import CheckpointMismatchError, policy_from_state
from gridrl.envs import apply_redispatch, observation_size, observation_vector
from gridrl.grid.matpower import GEN_STATUS, PMAX, PMIN
from gridrl.scenarios.dataset import DatasetConfig, grid_fingerprint, make_dataset
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.training.builders import make_actor, normalizers

HIDDEN = [32, 32]
FIELDS = ("gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw", "branch_outage")


def _actor(grid, seed: int, obs_size: int | None = None, n_actions: int | None = None):
    torch.manual_seed(seed)
    n_obs = observation_size(grid) if obs_size is None else obs_size
    actor = make_actor(n_obs, grid.n_plant if n_actions is None else n_actions, HIDDEN)
    for norm in normalizers(actor):
        norm.set_statistics(torch.randn(n_obs), torch.rand(n_obs) + 0.5)
    return actor


def _policy(grid, seed: int, obs_size: int | None = None, n_actions: int | None = None):
    return deterministic_policy(
        _actor(grid, seed, obs_size, n_actions), grid.n_plant if n_actions is None else n_actions
    )


class Constant(nn.Module):
    """The same action whatever the observation."""

    def __init__(self, action):
        super().__init__()
        self.register_buffer("action", torch.as_tensor(np.asarray(action), dtype=torch.float32))

    def forward(self, observation):
        return self.action.expand(observation.shape[0], -1)


class NonFiniteOnRealStates(nn.Module):
    """``base``'s action with ``value`` at ``rows``, except on an all-zeros observation (the construction
    probe): a policy that breaks on states it was not trained for."""

    def __init__(self, base, rows, value=float("nan")):
        super().__init__()
        self.base, self.rows, self.value = base, list(rows), value

    def forward(self, observation):
        out = self.base(observation).clone()
        if bool((observation != 0).any()):
            out[:, self.rows] = self.value
        return out


@pytest.fixture(scope="module")
def data(grid):
    _, test, _ = make_dataset(grid, DatasetConfig(n_snapshots=51, test_size=50, seed=11, chunk_size=51), progress=False)
    return test


def _row(data, i: int) -> dict:
    return {k: data[i][k].numpy().copy() for k in FIELDS}


def _big_unit(grid) -> int:
    return int(np.argmax(np.where(grid.gen_in_service, grid.gen_p_max_mw, -np.inf)))


def _within_limits(grid, setpoint) -> bool:
    """Independent of ``ControlProblem.units_within_limits``."""
    on = grid.gen_in_service
    sp = np.asarray(setpoint, dtype=np.float64)
    return bool(np.all(sp[on] >= grid.case.gen[on, PMIN] - 1e-6) and np.all(sp[on] <= grid.case.gen[on, PMAX] + 1e-6))


def test_snapshot_with_setpoints_outside_unit_limits_is_refused(grid, data):
    u = _big_unit(grid)
    p_max = grid.gen_p_max_mw[u]
    for value in (1.03 * p_max, 2.0 * p_max, -10.0):
        row = _row(data, 0)
        row["gen_setpoint_mw"][u] = value
        with pytest.raises(
            SnapshotError,
            match=rf"gen_setpoint_mw is outside \[Pmin, Pmax\].* at rows \[{u}\] "
            rf"\(values \[{value:.6g}",
        ) as err:
            Snapshot.from_mapping(row).validate(grid)
        assert "\n" not in str(err.value) and f"{p_max:g}" in str(err.value)
    row = _row(data, 0)
    row["gen_setpoint_mw"][[1, u]] = [-1.0, 1.5 * p_max]
    with pytest.raises(SnapshotError, match=rf"at rows \[1, {u}\]"):
        Snapshot.from_mapping(row).validate(grid)
    row["gen_setpoint_mw"][[1, u]] = [grid.gen_p_min_mw[1], p_max + 1e-7]  # on the limits, float round-off: fine
    Snapshot.from_mapping(row).validate(grid)
    # an out-of-service unit must be at 0
    gen = grid.case.gen.copy()
    gen[u, GEN_STATUS] = 0
    view = dataclasses.replace(grid, case=dataclasses.replace(grid.case, gen=gen))
    assert not view.gen_in_service[u] and view.gen_in_service.sum() == grid.gen_in_service.sum() - 1
    row = _row(data, 0)
    with pytest.raises(SnapshotError, match=rf"nonzero for out-of-service units.* rows \[{u}\]"):
        Snapshot.from_mapping(row).validate(view)
    row["gen_setpoint_mw"][u] = 0.0
    Snapshot.from_mapping(row).validate(view)


def test_snapshot_types_and_outage_rows_are_checked_not_coerced(problem, data):
    grid = problem.grid
    row = _row(data, 0)
    with pytest.raises(SnapshotError, match=r"branch_outage=2\.7 is not an integer"):
        Snapshot.from_mapping({**row, "branch_outage": 2.7})
    for lossless in (2.0, np.float64(2.0), torch.tensor([2]), np.array([2], dtype=np.int32)):
        snap = Snapshot.from_mapping({**row, "branch_outage": lossless})
        snap.validate(grid)
        assert snap.branch_outage == 2 and type(snap.branch_outage) is int
    for bad, message in (
        (True, "is a bool"),
        (np.bool_(False), "is a bool"),
        (float("nan"), "not an integer"),
        ("3", "dtype"),
        ([1, 2], "one branch row"),
    ):
        with pytest.raises(SnapshotError, match=message):
            Snapshot.from_mapping({**row, "branch_outage": bad})
    with pytest.raises(SnapshotError, match=r"branch_outage=1000000 is not a branch row"):
        Snapshot.from_mapping({**row, "branch_outage": 10**6}).validate(grid)
    with pytest.raises(SnapshotError, match="dtype"):
        Snapshot.from_mapping({**row, "gen_setpoint_mw": [str(x) for x in row["gen_setpoint_mw"]]})
    demand = row["load_p_mw"].copy()
    demand[2] = -5.0  # MATPOWER loads can be negative
    Snapshot.from_mapping({**row, "load_p_mw": demand}).validate(grid)
    demand[2] = np.inf
    with pytest.raises(SnapshotError, match=r"load_p_mw is not finite at rows \[2\]"):
        Snapshot.from_mapping({**row, "load_p_mw": demand}).validate(grid)
    # lists are accepted (converted losslessly) and decided on like arrays
    as_lists = {k: (v.tolist() if k != "branch_outage" else int(v)) for k, v in row.items()}
    snap = Snapshot.from_mapping(as_lists)
    assert all(
        isinstance(getattr(snap, k), np.ndarray) and getattr(snap, k).dtype == np.float64
        for k in ("gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw")
    )
    assert np.array_equal(snap.gen_setpoint_mw, row["gen_setpoint_mw"])
    decider = EnsembleDecider(problem, [_policy(grid, 0)], fallback="benchmark")
    a, b = decider.decide(as_lists), decider.decide(row)
    assert a.source == b.source and np.array_equal(a.gen_setpoint_mw, b.gen_setpoint_mw)


def test_oracle_brings_a_unit_above_pmax_into_its_limits(problem, data):
    grid = problem.grid
    u = _big_unit(grid)
    oracle = RedispatchOracle(problem)
    for i in range(3):
        snap = Snapshot.from_mapping(_row(data, i))
        snap.gen_setpoint_mw[u] = 1.03 * grid.gen_p_max_mw[u]
        inputs = snap.inputs()
        out = oracle.solve(inputs, problem.solve(inputs))
        assert out.feasible, out.reason  # 3 % of one unit is easily re-dispatched on ieee39
        assert out.gen_setpoint_mw[u] <= grid.gen_p_max_mw[u] + 1e-6 and _within_limits(grid, out.gen_setpoint_mw)
        check = problem.solve(snap.inputs(out.gen_setpoint_mw[None], out.shed_mw[None]))
        assert check.converged[0] and abs(check.freq_dev_hz[0]) <= problem.freq_tolerance_hz


def test_solved_requires_the_units_within_their_limits(problem):
    grid, res = problem.grid, problem.nominal.result
    setpoint = problem.nominal.gen_p_mw[None].copy()
    assert res.converged[0] and problem.frequency_ok(res)[0] and problem.overflow_count(res)[0] == 0
    assert problem.solved(res, setpoint)[0]
    u = _big_unit(grid)
    for value, ok in (
        (1.03 * grid.gen_p_max_mw[u], False),
        (grid.gen_p_max_mw[u] + 1e-5, False),
        (grid.gen_p_max_mw[u] + 1e-7, True),
        (grid.gen_p_min_mw[u] - 1e-5, False),
    ):
        changed = setpoint.copy()
        changed[0, u] = value
        assert problem.solved(res, changed)[0] == ok and problem.units_within_limits(changed)[0] == ok
    with pytest.raises(TypeError):
        problem.solved(res)  # the setpoints cannot be forgotten
    with pytest.raises(ValueError, match="gen_setpoint_mw has shape"):
        problem.solved(res, problem.overflow_count(res))  # nor an old call's overflow count taken for them


def test_non_finite_action_is_refused_and_never_executed(problem, data, monkeypatch):
    grid = problem.grid
    ok = (data["benchmark", "overflow_count"].numpy() == 0) & (
        np.abs(data["benchmark", "freq_dev_hz"].numpy()) <= problem.freq_tolerance_hz
    )
    i = int(np.flatnonzero(ok)[0])
    snap = Snapshot.from_mapping(_row(data, i))
    post = problem.solve(snap.inputs())
    # the benchmark as an agent: every plant moves the same share of its up-reserve
    share = post.primary_response_mw[0] / problem.up_reserve_mw(snap.gen_setpoint_mw[None]).sum()
    benchmark_agent = Constant(np.full(grid.n_plant, share))
    broken = NonFiniteOnRealStates(_policy(grid, 1), rows=[1, 3])
    obs = torch.as_tensor(observation_vector(problem, post), dtype=torch.float32)
    with torch.no_grad():
        zeroed = np.nan_to_num(broken(obs).numpy().astype(np.float64), nan=0.0)
    what_zeroing_would_run, _ = apply_redispatch(
        problem, np.clip(zeroed, -1, 1), snap.gen_setpoint_mw[None], snap.load_p_mw[None], np.zeros((1, grid.n_load))
    )
    solved_setpoints = []
    solve = problem.solve
    monkeypatch.setattr(
        problem, "solve", lambda inputs, **kw: solved_setpoints.append(inputs.gen_p_mw.copy()) or solve(inputs, **kw)
    )

    decision = EnsembleDecider(problem, [broken, benchmark_agent], fallback="benchmark").decide(snap)
    assert decision.source == "agent 1" and decision.feasible
    assert np.allclose(decision.action, share)
    assert "agent 0 proposed a non-finite action (NaN at action rows [1, 3])" in decision.reason
    assert decision.candidates[0]["refused"] and not decision.candidates[0]["feasible"]
    assert decision.candidates[0]["overflow_count"] is None and not decision.candidates[1]["refused"]

    alone = EnsembleDecider(
        problem, [NonFiniteOnRealStates(_policy(grid, 1), rows=[2], value=float("inf"))], fallback="benchmark"
    ).decide(snap)
    assert alone.source == "benchmark" and alone.action is None
    assert "no agent action passed validation" in alone.reason
    assert "agent 0 proposed a non-finite action (inf at action rows [2])" in alone.reason
    assert np.allclose(
        alone.gen_setpoint_mw, problem.benchmark_setpoints(snap.gen_setpoint_mw[None], post.primary_response_mw)[0]
    )
    # the zeroed proposal was never even validated, let alone returned
    assert solved_setpoints and not any(
        np.allclose(s, what_zeroing_would_run[0]) for rows in solved_setpoints for s in rows
    )
    assert not np.allclose(decision.gen_setpoint_mw, what_zeroing_would_run[0])


def test_policy_of_another_layout_is_refused_when_the_decider_is_built(problem, tmp_path):
    grid = problem.grid
    n_obs, n_act = observation_size(grid), grid.n_plant
    good = _policy(grid, 0)
    assert good.obs_size == n_obs and good.meta == {}
    with pytest.raises(
        CheckpointMismatchError, match=rf"agent 1\b.*observation size {n_obs + 5}.*observation size {n_obs}"
    ):
        EnsembleDecider(problem, [good, _policy(grid, 1, obs_size=n_obs + 5)])
    # no attributes to compare: the probe finds it
    bare = _policy(grid, 1, obs_size=n_obs + 5)
    del bare.obs_size
    with pytest.raises(CheckpointMismatchError, match=rf"agent 2\b.*fails on a \(1, {n_obs}\) observation"):
        EnsembleDecider(problem, [good, good, bare])
    with pytest.raises(CheckpointMismatchError, match=rf"agent 0\b.*shape \(1, {n_act + 2}\)"):
        EnsembleDecider(problem, [Constant(np.zeros(n_act + 2))])
    with pytest.raises(CheckpointMismatchError, match=r"agent 0\b.*non-finite"):
        EnsembleDecider(problem, [Constant(np.full(n_act, np.nan))])
    # a loaded policy carries its file's meta and observation size, a quantised copy too, and both are checked
    meta = {
        "grid": grid.name,
        "fingerprint": grid_fingerprint(problem),
        "obs_size": n_obs,
        "n_actions": n_act,
        "algo": "ssac",
        "seed": 3,
    }
    state = {
        "meta": meta,
        "config": {"algo": {"hidden": HIDDEN, "activation": "relu"}},
        "actor": _actor(grid, 3).state_dict(),
    }
    loaded, _ = policy_from_state(state, tmp_path / "policy.pt", problem)
    quantized = quantize_policy(loaded)
    for policy in (loaded, quantized):
        assert policy.obs_size == n_obs and policy.meta["fingerprint"] == meta["fingerprint"]
        assert policy.meta["path"] == str(tmp_path / "policy.pt")
    EnsembleDecider(problem, [loaded, quantized], fallback="benchmark")
    quantized.meta = {**quantized.meta, "fingerprint": "0123abcd", "grid": "ieee118"}
    with pytest.raises(CheckpointMismatchError, match=r"agent 1 .*ieee118.*0123abcd"):
        EnsembleDecider(problem, [loaded, quantized])


def test_every_feasible_decision_is_feasible_on_an_independent_power_flow(problem, data):
    grid = problem.grid
    policies = [_policy(grid, s) for s in (3, 4, 5)]
    u = _big_unit(grid)
    n_data = data.batch_size[0]
    rows = [_row(data, i) for i in range(n_data)]
    for i in range(10):  # and snapshots with a setpoint the unit cannot hold: refused, not decided on
        bad = _row(data, i)
        bad["gen_setpoint_mw"][u] = 1.03 * grid.gen_p_max_mw[u]
        rows.append(bad)
    for fallback in ("oracle", "benchmark"):
        decider = EnsembleDecider(problem, policies, fallback=fallback)
        feasible = refused = 0
        for k, row in enumerate(rows):
            snap = Snapshot.from_mapping(row)
            try:
                decision = decider.decide(row)
            except SnapshotError:
                refused += 1
                # the fallback on its own (what validation keeps from it) still tells a unit it cannot hold
                decision = decider._fallback(snap, problem.solve(snap.inputs()), "")
                assert decision.source == fallback or decision.source == "benchmark"
            check = problem.solve(snap.inputs(decision.gen_setpoint_mw[None], decision.shed_mw[None]))
            executed_ok = bool(
                check.converged[0]
                and abs(check.freq_dev_hz[0]) <= problem.freq_tolerance_hz
                and problem.overflow_count(check)[0] == 0
                and _within_limits(grid, decision.gen_setpoint_mw)
            )
            assert executed_ok == decision.feasible, (fallback, decision.source, decision.reason)
            if decision.feasible:
                feasible += k < n_data
                assert decision.overflow_count == 0 and abs(decision.freq_dev_hz) <= problem.freq_tolerance_hz
                assert np.all(decision.shed_mw >= 0)
        assert refused == 10
        if fallback == "oracle":  # not vacuous: the oracle solves nearly every ieee39 snapshot
            assert feasible >= 45, feasible
