"""Deployment: exported policies match the PyTorch policy, and validated ensemble decisions are safe."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gridrl.deploy import (
    EnsembleDecider,
    Snapshot,
    SnapshotError,
    StackedPolicies,
    deterministic_policy,
    export_policy,
    load_policy,
    quantize_policy,
)
from gridrl.envs import observation_size
from gridrl.scenarios.dataset import DatasetConfig, grid_fingerprint, make_dataset
from gridrl.training.builders import make_actor, normalizers
from gridrl.training.checkpoint import CheckpointMismatchError, save_policy

HIDDEN = [32, 32]


def _actor(grid, seed: int):
    torch.manual_seed(seed)
    n_obs = observation_size(grid)
    actor = make_actor(n_obs, grid.n_plant, HIDDEN)
    for norm in normalizers(actor):
        norm.set_statistics(torch.randn(n_obs), torch.rand(n_obs) + 0.5)
    return actor


def _save(tmp_path, problem, seed: int, **meta_overrides):
    grid = problem.grid
    meta = {
        "grid": grid.name,
        "fingerprint": grid_fingerprint(problem),
        "obs_size": observation_size(grid),
        "n_actions": grid.n_plant,
        "algo": "ssac",
        "seed": seed,
        **meta_overrides,
    }
    path = tmp_path / f"run{seed}"
    path.mkdir()
    save_policy(path / "policy.pt", _actor(grid, seed), meta, {"algo": {"hidden": HIDDEN, "activation": "relu"}})
    return path


@pytest.fixture(scope="module")
def test_split(grid, tmp_path_factory):
    _, test, _ = make_dataset(grid, DatasetConfig(n_snapshots=41, test_size=40, seed=5, chunk_size=41), progress=False)
    return test


def test_plain_and_exported_policies_match_the_torchrl_actor(grid, tmp_path):
    actor = _actor(grid, 0)
    policy = deterministic_policy(actor, grid.n_plant)
    obs = torch.randn(7, observation_size(grid))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        reference = actor(TensorDict({"observation": obs}, [7]))["action"]
        plain = policy(obs)
    assert torch.allclose(plain, reference, atol=1e-6)
    exported = torch.export.load(export_policy(policy, tmp_path / "policy.pt2", observation_size(grid))).module()
    scripted = torch.jit.load(
        str(export_policy(policy, tmp_path / "policy.ts", observation_size(grid), fmt="torchscript"))
    )
    for served in (exported, scripted):
        assert torch.allclose(served(obs), reference, atol=1e-6)
        assert torch.allclose(served(obs[:1]), reference[:1], atol=1e-6)  # batch size is dynamic
    with pytest.raises(ValueError, match="'onnx'"):
        export_policy(policy, tmp_path / "x", observation_size(grid), fmt="tflite")


def test_onnx_export_matches_the_policy_in_onnxruntime(grid, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    policy = deterministic_policy(_actor(grid, 3), grid.n_plant)
    path = export_policy(policy, tmp_path / "policy.onnx", observation_size(grid), fmt="onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["observation"]
    for batch in (1, 13):  # the batch dimension is dynamic
        obs = torch.randn(batch, observation_size(grid))
        served = session.run(None, {"observation": obs.numpy()})[0]
        with torch.no_grad():
            np.testing.assert_allclose(served, policy(obs).numpy(), atol=1e-5, rtol=0)


def test_int8_policy_stays_close_and_is_validated_like_any_other(problem, test_split):
    grid = problem.grid
    policy = deterministic_policy(_actor(grid, 7), grid.n_plant)
    quantized = quantize_policy(policy)
    obs = torch.randn(64, observation_size(grid))
    with torch.no_grad():
        gap = (quantized(obs) - policy(obs)).abs().max().item()
    assert 0.0 < gap < 0.05  # int8 weights really are used, and the actions barely move
    assert quantized.obs_size == policy.obs_size == observation_size(grid) and quantized.n_actions == grid.n_plant
    decision = EnsembleDecider(problem, [quantized]).decide(test_split[0])
    assert decision.candidates[0]["agent"] == 0 and (decision.feasible or decision.source != "agent 0")


def test_policy_from_another_layout_is_refused(problem, tmp_path):
    good = _save(tmp_path, problem, 1)
    policy, meta = load_policy(good, problem)
    assert meta["seed"] == 1 and isinstance(policy, torch.nn.Module)
    assert policy.obs_size == observation_size(problem.grid) and policy.meta == meta
    assert policy.meta["fingerprint"] == grid_fingerprint(problem)
    bad = _save(tmp_path, problem, 2, fingerprint="0123abcd", grid="ieee118")
    with pytest.raises(CheckpointMismatchError, match="ieee118.*0123abcd"):
        load_policy(bad, problem)
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        load_policy(tmp_path / "nowhere", problem)


def test_validated_ensemble_never_executes_an_overflow_where_the_oracle_is_feasible(problem, tmp_path, test_split):
    decider = EnsembleDecider.from_runs(problem, [_save(tmp_path, problem, s) for s in (3, 4, 5)])
    oracle_feasible = test_split["oracle", "feasible"].numpy()
    sources = []
    for i in range(test_split.batch_size[0]):
        decision = decider.decide(test_split[i])
        sources.append(decision.source)
        assert len(decision.candidates) == 3
        # independent re-check of what would be executed
        snap = Snapshot.from_mapping(test_split[i])
        check = problem.solve(snap.inputs(decision.gen_setpoint_mw[None], decision.shed_mw[None]))
        executed_ok = bool(
            check.converged[0]
            and problem.overflow_count(check)[0] == 0
            and problem.frequency_ok(check)[0]
            and problem.units_within_limits(decision.gen_setpoint_mw[None])[0]
        )
        assert executed_ok == decision.feasible
        if oracle_feasible[i]:
            assert decision.feasible and decision.overflow_count == 0
        if decision.source.startswith("agent"):
            assert decision.reason == "" and decision.action.shape == (problem.grid.n_plant,)
        else:
            assert decision.action is None and "no agent action passed validation" in decision.reason
    assert oracle_feasible.mean() > 0.9
    assert any(not s.startswith("agent") for s in sources)  # untrained agents do need the fallback


def test_validation_threads_change_no_decision(problem, tmp_path, test_split):
    paths = [_save(tmp_path, problem, s) for s in (3, 4, 5)]
    one, two = (EnsembleDecider.from_runs(problem, paths, validation_threads=t) for t in (1, 2))
    assert EnsembleDecider.from_runs(problem, paths).validation_threads >= 1
    for i in range(8):
        a, b = one.decide(test_split[i]), two.decide(test_split[i])
        assert (a.source, a.feasible) == (b.source, b.feasible)
        assert np.array_equal(a.gen_setpoint_mw, b.gen_setpoint_mw) and a.loss_mw == b.loss_mw


def test_stacked_ensemble_forward_matches_each_policy(problem, tmp_path, test_split):
    """Agents of one architecture run as one batched forward pass (StackedPolicies): the same actions as
    their own forward passes, hence the same decisions; other ensembles are evaluated one by one."""
    grid = problem.grid
    policies = [deterministic_policy(_actor(grid, s), grid.n_plant) for s in (3, 4, 5)]
    stack = StackedPolicies.of(policies)
    obs = torch.randn(16, observation_size(grid))
    with torch.no_grad():
        together = stack(obs)
        assert together.shape == (3, 16, grid.n_plant) and together.dtype == np.float32
        for k, policy in enumerate(policies):
            np.testing.assert_allclose(together[k], policy(obs).numpy(), atol=1e-6, rtol=0)
            np.testing.assert_allclose(stack(obs[:1].numpy())[k], policy(obs[:1]).numpy(), atol=1e-6, rtol=0)
        stack.blas_threads = 1  # as EnsembleDecider sets it beside a threaded validation: the same numbers
        np.testing.assert_allclose(stack(obs), together, atol=1e-6, rtol=0)
    # behind a projection they share (large-grid presets), one observation or a batch, with an ELU network
    n_obs, width = observation_size(grid), 12
    basis = torch.linalg.qr(torch.randn(n_obs, width, generator=torch.Generator().manual_seed(1)))[0]
    basis[::7] = 0.0  # features of no principal direction: left out of the stack's product
    projected = []
    for seed in (6, 7):
        torch.manual_seed(seed)
        policy = deterministic_policy(make_actor(n_obs, grid.n_plant, [24, 16], "elu", projection=width), grid.n_plant)
        policy.projection.basis.copy_(basis)
        policy.projection.obs_mean.copy_(obs.mean(0))
        policy.projection.obs_std.copy_(obs.std(0))
        for norm in normalizers(policy):
            norm.set_statistics(torch.randn(width), torch.rand(width) + 0.5)
        projected.append(policy)
    stack = StackedPolicies.of(projected, projected[0].projection)
    assert stack.projection[2].shape[1] == n_obs - len(range(0, n_obs, 7))  # the unused features left out
    with torch.no_grad():
        one = stack(obs[:1])
        for batch in (obs[:1], obs):
            for k, policy in enumerate(projected):
                np.testing.assert_allclose(stack(batch)[k], policy(batch).numpy(), atol=1e-6, rtol=0)
        stack.projection_threads = 3  # one observation's projection on three threads: the same actions
        np.testing.assert_allclose(stack(obs[:1]), one, atol=1e-6, rtol=0)
    torch.manual_seed(0)
    wider = deterministic_policy(make_actor(observation_size(grid), grid.n_plant, [48, 32]), grid.n_plant)
    assert StackedPolicies.of([*policies, wider]) is None
    assert StackedPolicies.of([*policies, quantize_policy(policies[0])]) is None
    paths = [_save(tmp_path, problem, s) for s in (3, 4, 5)]
    stacked, one_by_one = (EnsembleDecider.from_runs(problem, paths) for _ in range(2))
    one_by_one._stack = None
    assert stacked._stack is not None
    for i in range(8):
        a, b = stacked.decide(test_split[i]), one_by_one.decide(test_split[i])
        assert a.source == b.source and np.allclose(a.gen_setpoint_mw, b.gen_setpoint_mw, atol=1e-3)


def test_ranked_validation_executes_only_validated_actions_and_finds_what_all_finds(problem, tmp_path, test_split):
    """validation="ranked" validates the proposal with the best estimated loss first and the others only when
    it fails: it executes only AC-feasible agent actions, uses the fallback exactly where validating all five
    does, and validates one power flow where the first is feasible."""
    paths = [_save(tmp_path, problem, s) for s in (3, 4, 5)]
    every, ranked = (EnsembleDecider.from_runs(problem, paths, validation=v) for v in ("all", "ranked"))
    for i in range(test_split.batch_size[0]):
        a, b = every.decide(test_split[i]), ranked.decide(test_split[i])
        assert a.source.startswith("agent") == b.source.startswith("agent")
        assert a.feasible == b.feasible
        validated = [c for c in b.candidates if c["validated"]]
        assert all(c["loss_estimate_mw"] is not None for c in b.candidates)
        if b.source.startswith("agent"):
            chosen = b.candidates[int(b.source.split()[1])]
            assert chosen["validated"] and chosen["feasible"] and chosen["loss_mw"] == b.loss_mw
            assert b.loss_mw >= a.loss_mw - 1e-9  # all five validated never picks worse
        else:
            assert len(validated) == 3  # every proposal was validated before falling back
    # agents that all propose the benchmark (a zero action in benchmark_residual mode): ranked validates one
    # power flow where the benchmark is feasible, all three where it is not
    grid = problem.grid
    zero = deterministic_policy(_actor(grid, 9), grid.n_plant)
    last = [m for m in zero.modules() if isinstance(m, torch.nn.Linear)][-1]
    torch.nn.init.zeros_(last.weight), torch.nn.init.zeros_(last.bias)
    zero.meta = {"action_mode": "benchmark_residual"}
    benchmarks = EnsembleDecider(problem, [zero, zero, zero], validation="ranked")
    counts = set()
    for i in range(test_split.batch_size[0]):
        d = benchmarks.decide(test_split[i])
        validated = sum(c["validated"] for c in d.candidates)
        assert validated == (1 if d.source.startswith("agent") else 3)
        counts.add(validated)
    assert 1 in counts
    with pytest.raises(ValueError, match="validation must be one of"):
        EnsembleDecider.from_runs(problem, paths, validation="some")


def test_bad_snapshots_are_refused(problem, tmp_path, test_split):
    decider = EnsembleDecider.from_runs(problem, [_save(tmp_path, problem, 6)], fallback="benchmark")
    row = {k: test_split[0][k].numpy().copy() for k in ("gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw")}
    row["load_p_mw"][4] = np.nan
    with pytest.raises(SnapshotError, match=r"load_p_mw is not finite at rows \[4\]"):
        decider.decide(row)
    row["load_p_mw"] = row["load_p_mw"][:-1]
    with pytest.raises(SnapshotError, match="load_p_mw has shape"):
        decider.decide(row)
    with pytest.raises(SnapshotError, match="missing"):
        decider.decide({"load_p_mw": row["load_p_mw"]})
    ok = {k: test_split[0][k].numpy() for k in ("gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw")}
    decision = decider.decide(ok)
    assert decision.source in ("agent 0", "benchmark") and set(decision.timings_ms) >= {
        "observation",
        "policies",
        "total",
    }


def test_optimum_fallback_where_the_oracle_fails(problem, tmp_path, test_split):
    """``fallback="oracle_optimum"``: where no agent passes and the oracle fails (here an oracle that always
    fails), the AC optimum's re-dispatch is executed wherever it is feasible, and only then the benchmark."""
    from types import SimpleNamespace

    from gridrl.scenarios.optimum import ACOptimum

    class FailingOracle:
        def solve(self, inputs, post):
            return SimpleNamespace(feasible=False, reason="stub oracle fails")

    paths = [_save(tmp_path, problem, s) for s in (7, 8)]
    decider = EnsembleDecider.from_runs(problem, paths, fallback="oracle_optimum", oracle=FailingOracle())
    optimum = ACOptimum(problem)
    sources = set()
    for i in range(12):
        decision = decider.decide(test_split[i])
        sources.add(decision.source)
        if decision.source.startswith("agent"):
            continue
        snap = Snapshot.from_mapping(test_split[i])
        reference = optimum.solve(snap.inputs())
        assert "oracle: stub oracle fails" in decision.reason
        assert decision.source == ("optimum" if reference.feasible else "benchmark")
        if reference.feasible:
            check = problem.solve(snap.inputs(decision.gen_setpoint_mw[None]))
            assert problem.solved(check, decision.gen_setpoint_mw[None])[0] and decision.feasible
            np.testing.assert_allclose(decision.gen_setpoint_mw, reference.gen_setpoint_mw)
    assert "optimum" in sources
    with pytest.raises(ValueError, match="fallback must be one of"):
        EnsembleDecider.from_runs(problem, paths, fallback="optimum")


def test_the_ensemble_prefers_the_least_shedding_then_the_least_losses(grid, problem, test_split):
    """On a grid with controllable loads, of two feasible proposals (the oracle's re-dispatch, one of them also
    shedding 2 % at every load) the one that sheds nothing is executed, although the other has the lower losses
    (less demand to carry): shed MW rank above loss MW, as in the AC optimum's objective."""
    import dataclasses

    from gridrl.envs.frequency_env import redispatch_action
    from gridrl.scenarios.oracle import RedispatchOracle
    from gridrl.scenarios.problem import ControlProblem

    sheddable = dataclasses.replace(grid, controllable_loads=np.arange(grid.n_load))
    shed_problem, oracle = ControlProblem(sheddable), RedispatchOracle(problem)

    class Proposal:  # the action set for the snapshot at hand
        def __init__(self, shed_share: float):
            self.shed_share, self.action = shed_share, torch.zeros(1, sheddable.n_plant + sheddable.n_load)

        def __call__(self, obs):
            return self.action.expand(obs.shape[0], -1)

    proposals = [Proposal(0.02), Proposal(0.0)]
    decider = EnsembleDecider(shed_problem, proposals, fallback="benchmark")
    compared = 0
    for i in range(8):
        snap = Snapshot.from_mapping(test_split[i])
        out = oracle.solve(snap.inputs(), problem.solve(snap.inputs()))
        no_shed = np.zeros((1, sheddable.n_load))
        action = redispatch_action(
            shed_problem, snap.gen_setpoint_mw[None], out.gen_setpoint_mw[None], snap.load_p_mw[None], no_shed
        )
        for p in proposals:
            p.action = torch.as_tensor(action, dtype=torch.float32)
            p.action[0, sheddable.n_plant :] = p.shed_share
        decision = decider.decide(test_split[i])
        shedding, plain = decision.candidates
        if not (shedding.feasible and plain.feasible):
            continue
        compared += 1
        assert shedding.loss_mw < plain.loss_mw  # shedding lowers the losses ...
        assert decision.source == "agent 1" and not decision.shed_mw.any()  # ... and is not chosen
    assert compared >= 4
