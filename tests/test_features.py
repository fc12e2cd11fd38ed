"""The critics' DC-predicted action consequences against the AC power flow, and their wiring into the loss."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from gridrl.envs.features import ActionConsequences, DCObjective
from gridrl.envs.frequency_env import FrequencyControlEnv, apply_redispatch
from gridrl.grid import load_grid
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.builders import make_qvalue
from gridrl.training.config import ConfigError, validate_config
from tests.conftest import train_cfg


@pytest.fixture(scope="module")
def ieee118():
    grid = load_grid("ieee118")
    return grid, ControlProblem(grid)


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_predicted_consequences_match_the_ac_power_flow(ieee118, scale):
    """Random re-dispatches of 200 sampled ieee118 snapshots: the predicted setpoints are eq. 18's (the
    pre-response setpoints recovered from the observation), the loadings and the loss change the AC power
    flow's up to the DC model's error, and the overflow verdict mostly the same."""
    grid, problem = ieee118
    n = 200
    env = FrequencyControlEnv(grid, batch_size=(n,), seed=3, problem=problem, action_mode="benchmark_residual")
    features = ActionConsequences(problem, "benchmark_residual")
    td = env.reset()
    action = scale * np.random.default_rng(0).uniform(-1.0, 1.0, (n, grid.n_plant))
    imbalance = td["imbalance_mw"].reshape(-1).double().numpy()
    setpoint, _ = apply_redispatch(
        problem, action, env._setpoint.copy(), np.zeros((n, 1)), np.zeros((n, 1)), imbalance, "benchmark_residual"
    )
    act = torch.as_tensor(action, dtype=torch.float32)
    _, predicted_setpoint = features.setpoints_mw(features.state(td["observation"]), act)
    moving = features.moving.numpy()
    assert np.abs(predicted_setpoint.double().numpy() - setpoint[:, moving]).max() < 10.0  # MW, of moves up to 1,000s
    out = features(features.state(td["observation"]), act).double().numpy()
    assert out.shape == (n, grid.n_monitored + 1) and features.n_features == grid.n_monitored + 1
    td["action"] = act
    after = env.step(td)["next"]
    loading = after["monitored_loading_frac"].double().numpy()
    loss_change = (after["loss_mw"] - td["loss_mw"]).reshape(-1).double().numpy()
    assert np.abs(out[:, :-1] + 1.0 - loading).mean() < 0.05
    assert np.corrcoef(out[:, :-1].ravel(), loading.ravel())[0, 1] > 0.99
    assert ((out[:, :-1] > 0).any(1) == (loading > 1.0).any(1)).mean() >= 0.95
    assert np.corrcoef(100.0 * out[:, -1], loss_change)[0, 1] > 0.99
    # the frequency after the action: what is left of the imbalance plus the loss change, over droop and damping
    freq = features.predict(features.state(td["observation"]), act)[2].double().numpy()
    freq_ac = after["freq_dev_hz"].reshape(-1).double().numpy()
    assert np.abs(freq - freq_ac).mean() < 0.1 * 0.02 and np.corrcoef(freq, freq_ac)[0, 1] > 0.99  # Hz


@pytest.mark.parametrize("mode", ["benchmark_residual", "reserve_share"])
def test_the_dc_model_leaves_out_only_units_that_eq18_never_moves(mode):
    """activsg2000 has 112 units outside any plant with no range and no droop share: the DC model drops them
    (``moving``), and eq. 18 with random actions of either mode leaves their setpoints where they were."""
    grid = load_grid("activsg2000")
    problem = ControlProblem(grid)
    features = ActionConsequences(problem, mode)
    still = np.setdiff1d(np.arange(grid.n_gen), features.moving.numpy())
    assert len(still) == 112
    n = 64
    env = FrequencyControlEnv(grid, batch_size=(n,), seed=4, problem=problem, action_mode=mode)
    td = env.reset()
    imbalance = td["imbalance_mw"].reshape(-1).double().numpy()
    before = env._setpoint.copy()
    action = np.random.default_rng(2).uniform(-1.0, 1.0, (n, grid.n_plant))
    setpoint, _ = apply_redispatch(problem, action, before.copy(), np.zeros((n, 1)), np.zeros((n, 1)), imbalance, mode)
    assert not np.allclose(setpoint, before)  # the others moved
    np.testing.assert_array_equal(setpoint[:, still], before[:, still])


def test_critic_with_features_passes_gradients_to_the_action(ieee118):
    grid, problem = ieee118
    env = FrequencyControlEnv(grid, batch_size=(8,), seed=1, problem=problem, action_mode="benchmark_residual")
    obs = env.reset()["observation"]
    features = ActionConsequences(problem, "benchmark_residual")
    q = make_qvalue(obs.shape[-1], grid.n_plant, [32], features=features)
    action = torch.zeros(8, grid.n_plant, requires_grad=True)
    state = features.state(obs)
    value = q(TensorDict({"observation": obs, "action": action, "dc_state": state}, [8]))["state_action_value"]
    value.sum().backward()
    assert value.shape == (8, 1) and torch.isfinite(action.grad).all() and action.grad.abs().sum() > 0
    # the features change with the action: moving every plant up shifts the predicted flows
    up = features(state, torch.ones(8, grid.n_plant)) - features(state, torch.zeros(8, grid.n_plant))
    assert up.abs().max() > 0.01


def test_dc_objective_is_the_loss_change_and_the_loading_penalty_and_steers_the_ac_outcome(ieee118):
    """DCObjective by hand from ActionConsequences; Adam steps on it from the proportional benchmark (which
    overflows on every ieee118 snapshot) lower both the overflows and the losses of the AC power flow."""
    grid, problem = ieee118
    n = 64
    env = FrequencyControlEnv(grid, batch_size=(n,), seed=5, problem=problem, action_mode="benchmark_residual")
    td = env.reset()
    obs = td["observation"]
    features = ActionConsequences(problem, "benchmark_residual")
    objective = DCObjective(features, e2=100.0, margin=0.95, penalty=100.0, freq_tolerance_hz=0.02, freq_margin=0.8)
    action = torch.rand(n, grid.n_plant) * 2.0 - 1.0
    state = features.state(obs)
    out, freq = features(state, action), features.predict(state, action)[2]
    excess = torch.cat([out[:, :-1] + 1.0 - 0.95, freq.abs().unsqueeze(-1) / 0.02 - 0.8], -1)
    by_hand = out[:, -1] + 100.0 * (excess.clamp_min(0.0) ** 2).sum(-1)  # 100 MW / E2 = 1
    assert torch.allclose(objective(state, action), by_hand)

    def ac_outcome(action):
        step = FrequencyControlEnv(grid, batch_size=(n,), seed=5, problem=problem, action_mode="benchmark_residual")
        start = step.reset()
        start["action"] = action.detach()
        after = step.step(start)["next"]
        freq_ok = after["freq_dev_hz"].reshape(-1).abs().numpy() <= 0.02
        return after["overflow_count"].reshape(-1).numpy(), after["loss_mw"].reshape(-1).double().numpy(), freq_ok

    z = torch.zeros(n, grid.n_plant, requires_grad=True)
    optim = torch.optim.Adam([z], lr=0.02)
    for _ in range(150):
        optim.zero_grad()
        objective(state, torch.tanh(z)).sum().backward()
        optim.step()
    overflows_before, losses_before, _ = ac_outcome(torch.zeros(n, grid.n_plant))
    overflows_after, losses_after, freq_ok = ac_outcome(torch.tanh(z))
    assert (overflows_before > 0).all() and (overflows_after > 0).mean() <= 0.1 and freq_ok.all()
    assert losses_after.mean() < losses_before.mean() - 5.0  # MW


def test_critic_features_config_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"algo.critic_features='exact': must be one of \['none', 'dc'\]"):
        validate_config(train_cfg(tmp_path, "algo.critic_features=exact"))
    validate_config(train_cfg(tmp_path, "algo.critic_features=dc"))


def test_short_training_with_critic_features(tmp_path):
    """The train recipe runs with critic_features=dc (ieee39, seconds)."""
    from gridrl.training.loop import train

    cfg = train_cfg(tmp_path, "algo.critic_features=dc", "collector.total_frames=512", "eval.every_frames=512")
    result = train(cfg, tmp_path / "run")
    assert np.isfinite(result["mean_return"]) and result["dropped_nonfinite_transitions"] == 0


def test_dc_state_survives_the_observation_projection(tmp_path, ieee118):
    """With a projection the replay buffer keeps each observation's DC state beside the projected one, so the
    critics' DC features and the DC greedy step work on it: the state's predictions are the raw observation's,
    and a short ieee39 run with both and a 16-component projection trains and takes greedy rounds."""
    from gridrl.training.loop import train

    grid, problem = ieee118
    env = FrequencyControlEnv(grid, batch_size=(32,), seed=2, problem=problem, action_mode="benchmark_residual")
    obs = env.reset()["observation"]
    features = ActionConsequences(problem, "benchmark_residual")
    state = features.state(obs)
    assert state.shape == (32, features.state_size) and features.state_size < obs.shape[-1]
    # the losses' quadratic form equals the sum over branches of r ((p + shift)^2 - p^2) / base
    action = torch.rand(32, grid.n_plant, dtype=torch.float32) * 2.0 - 1.0
    gen_p, after = features.setpoints_mw(state, action)
    move = (after - gen_p).double()
    shift = move @ features.branch_ptdf[:, features.moving].double().T
    branch_p = obs[:, features.slices["branch_p_from_pu"]].double() * features.base_mva
    direct = (features.branch_r_pu.double() * shift * (2.0 * branch_p + shift)).sum(-1) / features.base_mva
    assert torch.allclose(features.predict(state, action)[1].double(), direct, rtol=1e-4, atol=1e-3)

    cfg = train_cfg(
        tmp_path,
        "algo.critic_features=dc",
        "algo.observation_projection=16",
        "greedy=dc",
        "greedy.updates=8",
        "greedy.checks=2",
        "greedy.validation=32",
        "collector.total_frames=512",
        "eval.every_frames=512",
    )
    result = train(cfg, tmp_path / "run")
    assert np.isfinite(result["mean_return"]) and result["dropped_nonfinite_transitions"] == 0
    assert result["greedy"]["updates"] >= 8


def test_outage_factors_give_the_outage_networks_ptdf_and_predict_the_ac_flows(ieee118):
    """With a branch out, the monitored PTDF corrected by its outage distribution factors is the outaged network's
    (to round-off); on 200 sampled snapshots each with an outage, the predicted loadings after random re-dispatches
    follow the AC power flow closer than the intact network's PTDF does (about half the error where the outage
    moves flow onto a monitored element), and the state names the outaged branch."""
    import dataclasses

    from gridrl.envs.features import outage_factors
    from gridrl.scenarios.oracle import monitored_ptdf

    grid, problem = ieee118
    rows = grid.outage_candidate_rows()
    factors = outage_factors(problem, rows[:12])
    intact = monitored_ptdf(problem)[:, grid.gen_bus]
    for i, k in enumerate(rows[:12], start=1):
        assert factors["outage_index"][k + 1] == i
        outaged = monitored_ptdf(problem, outage=int(k))[:, grid.gen_bus]
        corrected = intact + np.outer(factors["outage_lodf"][i], factors["outage_ptdf"][i])
        np.testing.assert_allclose(corrected, outaged, atol=1e-9)
    assert factors["outage_index"][0] == 0 and not factors["outage_lodf"][0].any()

    n = 200
    scenario = dataclasses.replace(grid.scenario, line_outage_probability=1.0)
    with_outages = ControlProblem(dataclasses.replace(grid, scenario=scenario))
    env = FrequencyControlEnv(with_outages.grid, batch_size=(n,), seed=5, problem=with_outages)
    td = env.reset()
    assert (env._outage >= 0).all()
    aware, blind = ActionConsequences(with_outages), ActionConsequences(problem)
    state = aware.state(td["observation"])
    np.testing.assert_array_equal(state[:, -1].numpy(), env._outage)
    act = torch.as_tensor(np.random.default_rng(1).uniform(-1.0, 1.0, (n, grid.n_plant)), dtype=torch.float32)
    td["action"] = act
    loading = env.step(td)["next", "monitored_loading_frac"].double().numpy()
    aware_error = np.abs(aware.loading_frac(state, act).double().numpy() - loading)
    blind_error = np.abs(blind.loading_frac(state, act).double().numpy() - loading)
    # where the outage moves flow onto a monitored element (|LODF| > 0.1) the outage's PTDF is much the better
    affected = aware.outage_lodf[aware.outage_index[env._outage + 1]].abs().numpy() > 0.1
    assert affected.sum() >= 50
    assert aware_error[affected].mean() < 0.75 * blind_error[affected].mean()
    assert aware_error.mean() < blind_error.mean() and aware_error.mean() < 0.05
