"""Tests of gridrl.objectives: SACLagrangianLoss and the Lagrange multiplier updaters."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from gridrl.objectives import (
    GradientLagrangeMultiplier,
    PIDLagrangeMultiplier,
    SACLagrangianLoss,
    discounted_cost_limit,
)
from gridrl.training.greedy import greedy_objective

OBS_DIM, ACTION_DIM, BATCH = 6, 3, 32
SHARED_LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    # Tiny networks: extra intra-op threads only add contention on a loaded CPU.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class StateActionMLP(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = MLP(in_features=OBS_DIM + ACTION_DIM, out_features=1, num_cells=[16])

    def forward(self, observation, action):
        return self.net(torch.cat([observation, action], -1))


def make_actor():
    spec = Bounded(-torch.ones(ACTION_DIM), torch.ones(ACTION_DIM), (ACTION_DIM,))
    net = nn.Sequential(
        MLP(in_features=OBS_DIM, out_features=2 * ACTION_DIM, num_cells=[16]),
        NormalParamExtractor(),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
    )


def make_qvalue(out_key="state_action_value"):
    return ValueOperator(StateActionMLP(), in_keys=["observation", "action"], out_keys=[out_key])


def make_value():
    return ValueOperator(MLP(in_features=OBS_DIM, out_features=1, num_cells=[16]), in_keys=["observation"])


def make_batch(cost=None, *, seed=0, reward="reward", done="done", terminated="terminated", cost_key="cost"):
    generator = torch.Generator().manual_seed(seed)
    if cost is None:
        cost = torch.rand(BATCH, 1, generator=generator)
    elif not isinstance(cost, torch.Tensor):
        cost = torch.full((BATCH, 1), float(cost))
    terminal = torch.zeros(BATCH, 1, dtype=torch.bool)
    terminal[::5] = True
    return TensorDict(
        {
            "observation": torch.randn(BATCH, OBS_DIM, generator=generator),
            "action": torch.rand(BATCH, ACTION_DIM, generator=generator) * 2 - 1,
            ("next", "observation"): torch.randn(BATCH, OBS_DIM, generator=generator),
            ("next", reward): torch.randn(BATCH, 1, generator=generator),
            ("next", cost_key): cost,
            ("next", done): terminal.clone(),
            ("next", terminated): terminal.clone(),
        },
        [BATCH],
    )


def make_loss(version=2, *, gamma=0.99, updater=True, **kwargs):
    torch.manual_seed(0)
    kwargs.setdefault("cost_limit", 0.1)
    kwargs.setdefault("cost_horizon", 100)
    value = make_value() if version == 1 else None
    loss = SACLagrangianLoss(make_actor(), make_qvalue(), value, **kwargs)
    loss.make_value_estimator(gamma=gamma)
    if updater:
        loss.target_updater = SoftUpdate(loss, tau=0.1)
    return loss


def matching_sac_loss(ssac: SACLagrangianLoss, version: int) -> SACLoss:
    """A plain SACLoss over the same networks, with every parameter copied from ``ssac``."""
    sac = SACLoss(
        ssac.actor_network,
        ssac.qvalue_network,
        ssac.value_network if version == 1 else None,
    )
    sac.make_value_estimator(gamma=float(ssac.discount))
    SoftUpdate(sac, tau=0.1)  # silences the "no target updater" warning
    names = ["actor_network_params", "qvalue_network_params", "target_qvalue_network_params"]
    if version == 1:
        names += ["value_network_params", "target_value_network_params"]
    with torch.no_grad():
        for name in names:
            getattr(sac, name).data.copy_(getattr(ssac, name).data)
        sac.log_alpha.copy_(ssac.log_alpha)
    return sac


def named_grads(loss, prefix):
    return {name: param.grad for name, param in loss.named_parameters() if name.startswith(prefix)}


def flat(params):
    return torch.cat([leaf.flatten() for leaf in params.values(True, True)])


def has_grad(grads):
    return any(g is not None and g.abs().sum() > 0 for g in grads.values())


def summed_losses(td_out):
    return sum(value for key, value in td_out.items() if key.startswith("loss_"))


def max_cost_qvalue(loss, td, action, params=None):
    """max_j Q_c^j(s, action), computed module by module (no vmap)."""
    params = loss.cost_qvalue_network_params if params is None else params
    values = []
    for j in range(loss.num_cost_qvalue_nets):
        td_j = td.select("observation").set("action", action)
        with params[j].to_module(loss.cost_qvalue_network):
            values.append(loss.cost_qvalue_network(td_j)["state_action_cost_value"])
    return torch.stack(values).max(0)[0].squeeze(-1)


# --------------------------------------------------------------------------- multipliers


def test_gradient_multiplier_descent_raises_and_projects():
    multiplier = GradientLagrangeMultiplier(init=0.0, lr=0.1, max_value=0.5)
    optim = torch.optim.SGD([multiplier.param_group()], lr=123.0)  # group lr wins
    assert multiplier.value.item() == 0.0
    multiplier.loss(torch.tensor(2.0, requires_grad=True)).backward()
    assert multiplier.raw_value.grad.item() == -2.0
    optim.step()
    assert multiplier.value.item() == pytest.approx(0.2)
    for _ in range(5):  # would reach 1.2 without the upper bound
        optim.zero_grad()
        multiplier.loss(torch.tensor(2.0)).backward()
        optim.step()
    assert multiplier.value.item() == pytest.approx(0.5)
    optim.zero_grad()
    multiplier.loss(torch.tensor(-100.0)).backward()
    optim.step()
    assert multiplier.raw_value.item() < 0  # before projection
    assert multiplier.value.item() == 0.0
    multiplier.project_()
    assert multiplier.raw_value.item() == 0.0


def test_pid_multiplier_update_rule():
    multiplier = PIDLagrangeMultiplier(kp=0.5, ki=0.1, kd=2.0, init=0.3)
    assert multiplier.value.item() == pytest.approx(0.3)
    loss = multiplier.loss(torch.tensor(5.0))
    assert loss.item() == 0.0 and not loss.requires_grad
    multiplier.step(torch.tensor(1.0))  # I = 0.3 + 0.1, D = 0 on the first step
    assert multiplier.value.item() == pytest.approx(0.5 * 1.0 + 0.4)
    multiplier.step(torch.tensor(3.0))  # I = 0.7, D = 2
    assert multiplier.value.item() == pytest.approx(0.5 * 3.0 + 0.7 + 2.0 * 2.0)
    multiplier.step(torch.tensor(2.0))  # I = 0.9, falling violation: D = 0
    assert multiplier.value.item() == pytest.approx(0.5 * 2.0 + 0.9)
    multiplier.step(torch.tensor(-20.0))  # I clamped at 0, lambda clamped at 0
    assert multiplier.integral.item() == 0.0
    assert multiplier.value.item() == 0.0
    multiplier.step(torch.tensor(-1.0))  # D = 19 but kp * e + I + kd * D = 37.5
    assert multiplier.value.item() == pytest.approx(-0.5 + 0.0 + 2.0 * 19.0)


def test_multiplier_state_dict_round_trip():
    pid = PIDLagrangeMultiplier(kp=0.5, ki=0.1, kd=2.0)
    for violation in (1.0, 3.0):
        pid.step(torch.tensor(violation))
    restored = PIDLagrangeMultiplier(kp=0.5, ki=0.1, kd=2.0)
    restored.load_state_dict(pid.state_dict())
    assert restored.value.item() == pytest.approx(pid.value.item())
    pid.step(torch.tensor(4.0))
    restored.step(torch.tensor(4.0))  # derivative state restored too
    assert restored.value.item() == pytest.approx(pid.value.item())

    gradient = GradientLagrangeMultiplier(init=1.25)
    restored = GradientLagrangeMultiplier()
    restored.load_state_dict(gradient.state_dict())
    assert restored.value.item() == 1.25


# --------------------------------------------------------------------------- SAC equivalence


@pytest.mark.parametrize("version", [1, 2])
def test_lambda_zero_matches_sac_loss(version):
    ssac = make_loss(version, lagrange_init=0.0)
    sac = matching_sac_loss(ssac, version)
    batch = make_batch()
    keys = SHARED_LOSS_KEYS + (("loss_value",) if version == 1 else ())

    torch.manual_seed(7)
    out_ssac = ssac(batch.clone())
    torch.manual_seed(7)
    out_sac = sac(batch.clone())
    assert set(keys) <= set(out_sac.keys())
    for key in keys:
        torch.testing.assert_close(out_ssac[key], out_sac[key], rtol=0, atol=0, msg=key)
    assert out_ssac["lagrange"].item() == 0.0
    assert ("loss_value" in out_ssac.keys()) == (version == 1)

    # The comparison is not vacuous: another seed changes the sampled terms.
    torch.manual_seed(8)
    other = sac(batch.clone())
    assert (other["loss_actor"] - out_sac["loss_actor"]).abs() > 1e-6


@pytest.mark.parametrize("normalize", [False, True])
def test_actor_loss_adds_lambda_times_cost_value(normalize):
    lagrange = 0.7
    ssac = make_loss(2, lagrange_init=lagrange, normalize_actor_loss=normalize)
    sac = matching_sac_loss(ssac, 2)
    batch = make_batch()

    torch.manual_seed(3)
    loss_ssac, metadata = ssac.actor_loss(batch)
    torch.manual_seed(3)
    loss_sac, _ = sac.actor_loss(batch)
    torch.manual_seed(3)
    with set_exploration_type(ExplorationType.RANDOM):
        action = ssac.actor_network.get_dist(batch).rsample()
    mean_cost_value = max_cost_qvalue(ssac, batch, action).mean()

    assert mean_cost_value.abs() > 1e-3
    torch.testing.assert_close(metadata["cost_qvalue"].mean(), mean_cost_value)
    expected = loss_sac + lagrange * mean_cost_value
    if normalize:
        expected = expected / (1 + lagrange)
    torch.testing.assert_close(loss_ssac, expected)


# --------------------------------------------------------------------------- cost critic


@pytest.mark.parametrize("version", [1, 2])
def test_cost_critic_td_target(version):
    ssac = make_loss(version, gamma=0.9, loss_function="l2", cost_horizon=20)
    batch = make_batch()
    with torch.no_grad():  # make target and online cost critics differ
        ssac.cost_qvalue_network_params.apply_(lambda p: p.add_(0.05))

    torch.manual_seed(11)
    loss, _ = ssac.cost_qvalue_loss(batch)
    torch.manual_seed(11)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        next_action = ssac.actor_network.get_dist(batch["next"]).rsample()
        next_value = max_cost_qvalue(ssac, batch["next"], next_action, ssac.target_cost_qvalue_network_params)
    not_terminated = (~batch["next", "terminated"]).float().squeeze(-1)
    target = batch["next", "cost"].squeeze(-1) + 0.9 * not_terminated * next_value
    expected = 0.0
    for j in range(2):
        with ssac.cost_qvalue_network_params[j].to_module(ssac.cost_qvalue_network):
            prediction = ssac.cost_qvalue_network(batch.select("observation", "action").clone())
        expected = expected + (prediction["state_action_cost_value"].squeeze(-1) - target).pow(2).mean()
    torch.testing.assert_close(loss, expected)
    torch.testing.assert_close(
        ssac(batch)["cost_budget"],
        torch.tensor((1 - 0.9**20) / (1 - 0.9) * 0.1),
    )


def test_all_terminal_batches_take_rewards_and_costs_as_targets_as_the_general_path_does(monkeypatch):
    """One-step episodes: every transition is terminal, so the targets skip the next-state actor and target
    critics; the reward and cost critics' losses are those of the general (bootstrapping, masked) path."""
    batch = make_batch(seed=4)
    batch["next", "terminated"] = torch.ones(BATCH, 1, dtype=torch.bool)
    batch["next", "done"] = torch.ones(BATCH, 1, dtype=torch.bool)
    ssac = make_loss(gamma=0.9)
    with torch.no_grad():  # target critics apart from the online ones: the general path's value is not 0
        ssac.target_qvalue_network_params.apply_(lambda p: p.add_(0.3))
        ssac.target_cost_qvalue_network_params.apply_(lambda p: p.add_(0.3))
    short = ssac.qvalue_v2_loss(batch)[0], ssac.cost_qvalue_loss(batch)[0]
    monkeypatch.setattr(ssac, "_bootstraps_nothing", lambda td: False)
    general = ssac.qvalue_v2_loss(batch)[0], ssac.cost_qvalue_loss(batch)[0]
    for got, expected in zip(short, general):
        torch.testing.assert_close(got, expected)
    mixed = make_batch(seed=4)  # a non-terminal transition: the general path, whatever the batch
    monkeypatch.undo()
    assert not ssac._bootstraps_nothing(mixed) and ssac._bootstraps_nothing(batch)


def test_default_cost_critic_is_a_fresh_copy_and_custom_one_is_used():
    ssac = make_loss(2)
    assert ssac.cost_qvalue_network.out_keys == ["state_action_cost_value"]
    assert ssac.qvalue_network.out_keys == ["state_action_value"]
    reward_weight = ssac.qvalue_network_params["module", "net", "0", "weight"]
    cost_weight = ssac.cost_qvalue_network_params["module", "net", "0", "weight"]
    assert cost_weight.shape == reward_weight.shape == (2, 16, OBS_DIM + ACTION_DIM)
    assert not torch.allclose(cost_weight, reward_weight)
    assert cost_weight.data_ptr() != reward_weight.data_ptr()

    custom = make_qvalue(out_key="my_cost_value")
    ssac = SACLagrangianLoss(
        make_actor(),
        make_qvalue(),
        cost_qvalue_network=custom,
        num_cost_qvalue_nets=3,
        cost_limit=0.1,
        cost_horizon=10,
    )
    ssac.set_keys(state_action_cost_value="my_cost_value")
    assert ssac.cost_qvalue_network is custom
    assert ssac.cost_qvalue_network_params["module", "net", "0", "weight"].shape[0] == 3
    SoftUpdate(ssac, tau=0.1)
    out = ssac(make_batch())
    assert torch.isfinite(out["loss_cost_qvalue"])


def test_soft_update_moves_cost_target():
    ssac = make_loss(2, updater=False)
    updater = SoftUpdate(ssac, tau=0.25)
    assert "target_cost_qvalue_network_params" in updater._target_names
    source = ssac.cost_qvalue_network_params
    target = ssac.target_cost_qvalue_network_params
    torch.testing.assert_close(target.data, source.data)  # targets start as copies
    optim = torch.optim.Adam(ssac.parameters(), lr=0.05)
    ssac(make_batch(cost=1.0))["loss_cost_qvalue"].backward()
    optim.step()
    before = target.data.clone()
    assert (flat(source.data) - flat(before)).abs().max() > 1e-3
    updater.step()
    torch.testing.assert_close(target.data, before + 0.25 * (source.data - before))


# --------------------------------------------------------------------------- gradient routing


NO_ACTOR_GRAD_PREFIXES = (
    "qvalue_network_params",
    "value_network_params",
    "cost_qvalue_network_params",
    "lagrange_multiplier",
    "log_alpha",
)


@pytest.mark.parametrize("version", [1, 2])
def test_actor_loss_gradient_routing(version):
    lagrange = 0.5
    ssac = make_loss(version, lagrange_init=lagrange)
    batch = make_batch()

    torch.manual_seed(5)
    ssac(batch.clone())["loss_actor"].backward()
    actor_grads = {k: g.clone() for k, g in named_grads(ssac, "actor_network_params").items()}
    assert has_grad(actor_grads)
    for prefix in NO_ACTOR_GRAD_PREFIXES:
        assert not has_grad(named_grads(ssac, prefix)), prefix

    # The lambda term's contribution to the actor gradient is lambda * d mean(Q_c) / d theta.
    ssac.zero_grad()
    with torch.no_grad():
        ssac.lagrange_multiplier.raw_value.zero_()
    torch.manual_seed(5)
    ssac(batch.clone())["loss_actor"].backward()
    actor_grads_no_cost = {k: g.clone() for k, g in named_grads(ssac, "actor_network_params").items()}

    ssac.zero_grad()
    torch.manual_seed(5)
    # Consume the random numbers that forward draws before the actor loss.
    if version == 1:
        ssac.qvalue_v1_loss(batch.clone())
        ssac.value_loss(batch.clone())
    else:
        ssac.qvalue_v2_loss(batch.clone())
    ssac.zero_grad()
    with set_exploration_type(ExplorationType.RANDOM):
        action = ssac.actor_network.get_dist(batch).rsample()
    max_cost_qvalue(ssac, batch, action, ssac.cost_qvalue_network_params.detach()).mean().backward()
    cost_term_grads = named_grads(ssac, "actor_network_params")
    assert has_grad(cost_term_grads)
    for name, grad in actor_grads.items():
        torch.testing.assert_close(grad - actor_grads_no_cost[name], lagrange * cost_term_grads[name], msg=name)


@pytest.mark.parametrize("version", [1, 2])
def test_cost_critic_loss_gradient_routing(version):
    ssac = make_loss(version, lagrange_init=0.5)
    ssac(make_batch())["loss_cost_qvalue"].backward()
    assert has_grad(named_grads(ssac, "cost_qvalue_network_params"))
    for prefix in (
        "qvalue_network_params",
        "value_network_params",
        "actor_network_params",
        "lagrange_multiplier",
        "log_alpha",
    ):
        assert not has_grad(named_grads(ssac, prefix)), prefix


@pytest.mark.parametrize("cost_estimate", ["critic", "episodes"])
def test_summed_backward_moves_lambda_by_violation_only(cost_estimate):
    ssac = make_loss(2, cost_estimate=cost_estimate, cost_limit=0.05, cost_horizon=10)
    if cost_estimate == "critic":
        with torch.no_grad():  # make the critic estimate exceed the limit
            last_bias = ssac.cost_qvalue_network_params["module", "net", "2", "bias"]
            last_bias.fill_(3.0)
    else:
        ssac.record_episode_costs(torch.tensor([2.0, 4.0]))
    optim = torch.optim.Adam(ssac.parameters(), lr=0.01)
    raw_value = ssac.lagrange_multiplier.raw_value
    lambdas = [ssac.lagrange.item()]
    for _ in range(3):
        out = ssac(make_batch())
        violation = out["cost_estimate"] - out["cost_budget"]
        assert violation > 0.5
        optim.zero_grad()
        summed_losses(out).backward()
        # loss_lagrange is the only term with a gradient w.r.t. lambda.
        torch.testing.assert_close(raw_value.grad, -violation)
        optim.step()
        lambdas.append(ssac.lagrange.item())
    assert lambdas[0] == 0.0
    assert all(b > a for a, b in zip(lambdas, lambdas[1:])), lambdas

    if cost_estimate == "critic":
        with torch.no_grad():
            last_bias.fill_(-3.0)
    else:
        ssac.record_episode_costs(torch.zeros(10))
    for _ in range(30):
        out = ssac(make_batch())
        assert out["cost_estimate"] < out["cost_budget"]
        assert out["lagrange"] >= 0
        optim.zero_grad()
        summed_losses(out).backward()
        optim.step()
        assert ssac.lagrange >= 0
        ssac.project_lagrange_()
        assert raw_value.item() >= 0
    assert ssac.lagrange.item() == 0.0


# --------------------------------------------------------------------------- multiplier dynamics


def test_gradient_lambda_tracks_episode_costs_exactly():
    ssac = make_loss(2, cost_estimate="episodes", lagrange_lr=0.01, episode_cost_window=4)
    limit = 0.1 * 100  # undiscounted episode costs are held to T * c_bar
    optim = torch.optim.SGD(ssac.optimizer_param_groups(), lr=0.0)
    batch = make_batch()

    out = ssac(batch)  # nothing recorded yet: no estimate, no update
    assert math.isnan(out["cost_estimate"].item())
    assert out["loss_lagrange"].item() == 0.0

    ssac.record_episode_costs(torch.tensor([9.0, 7.0, 5.0, 60.0, 70.0, 50.0]))  # keeps the last 4
    for step in range(1, 4):
        out = ssac(batch)
        torch.testing.assert_close(out["cost_estimate"], torch.tensor(46.25))
        optim.zero_grad()
        summed_losses(out).backward()
        optim.step()
        assert ssac.lagrange.item() == pytest.approx(step * 0.01 * (46.25 - limit), rel=1e-5)

    ssac.record_episode_costs(torch.zeros(4))
    for _ in range(20):
        optim.zero_grad()
        summed_losses(ssac(batch)).backward()
        optim.step()
    assert ssac.lagrange.item() == 0.0


def test_pid_lambda_follows_episode_costs_and_only_in_training():
    ssac = make_loss(2, cost_estimate="episodes", lagrange_updater="pid", pid_kp=0.1, pid_ki=0.05, pid_kd=0.0)
    limit = 0.1 * 100  # undiscounted episode costs are held to T * c_bar
    batch = make_batch()
    assert not list(ssac.lagrange_multiplier.parameters())

    ssac.record_episode_costs(torch.tensor([20.0]))
    violation = 20.0 - limit
    for step in range(1, 4):
        out = ssac(batch)
        assert out["loss_lagrange"].item() == 0.0 and not out["loss_lagrange"].requires_grad
        summed_losses(out).backward()
        assert ssac.lagrange.item() == pytest.approx(0.1 * violation + step * 0.05 * violation, rel=1e-5)

    ssac.eval()
    frozen = ssac.lagrange.item()
    ssac(batch)
    assert ssac.lagrange.item() == frozen
    ssac.train()

    ssac.record_episode_costs(torch.zeros(10))
    lambdas = []
    for _ in range(8):
        ssac(batch)
        lambdas.append(ssac.lagrange.item())
    assert lambdas[0] < frozen
    assert lambdas[-1] == 0.0
    assert ssac.lagrange_multiplier.integral.item() == 0.0


@pytest.mark.parametrize(
    "updater_kwargs",
    [
        {"lagrange_updater": "gradient", "lagrange_lr": 0.05},
        {"lagrange_updater": "pid", "pid_kp": 1.0, "pid_ki": 0.0, "pid_kd": 0.0},
    ],
    ids=["gradient", "pid"],
)
def test_lambda_follows_learnt_cost_critic(updater_kwargs):
    # gamma = 0.5: Q_c -> 2 under cost 1 and -> 0 under cost 0, C_bar = 0.3 * (1 - 0.5**10) / 0.5
    ssac = make_loss(2, gamma=0.5, cost_limit=0.3, cost_horizon=10, **updater_kwargs)
    limit = discounted_cost_limit(0.3, 10, 0.5)
    optim = torch.optim.Adam(ssac.optimizer_param_groups(), lr=0.02)

    def train(cost, steps):
        batch = make_batch(cost=cost)
        for _ in range(steps):
            out = ssac(batch)
            optim.zero_grad()
            summed_losses(out).backward()
            optim.step()
            ssac.target_updater.step()
            assert ssac.lagrange >= 0
        return out

    out = train(1.0, 30)
    assert out["cost_estimate"] > limit + 0.2
    assert ssac.lagrange.item() > 0.2
    if updater_kwargs["lagrange_updater"] == "pid":  # lambda = max(0, J_c - C_bar) with these gains
        violation = out["cost_estimate"] - out["cost_budget"]
        assert ssac.lagrange.item() == pytest.approx(violation.item(), rel=1e-5)
    out = train(0.0, 100)
    assert out["cost_estimate"] < limit - 0.2
    assert ssac.lagrange.item() == 0.0


# --------------------------------------------------------------------------- keys, outputs, state


def test_set_keys_renamed_cost_reward_done():
    default = make_loss(2)
    renamed = make_loss(2)
    renamed.set_keys(cost="my_cost", reward="my_reward", done="my_done", terminated="my_terminated")
    assert ("next", "my_cost") in renamed.in_keys and ("next", "cost") not in renamed.in_keys
    renamed_batch = make_batch(reward="my_reward", done="my_done", terminated="my_terminated", cost_key="my_cost")
    assert ("next", "cost") not in renamed_batch.keys(True)

    torch.manual_seed(2)
    out_default = default(make_batch())
    torch.manual_seed(2)
    out_renamed = renamed(renamed_batch)
    for key in ("loss_qvalue", "loss_cost_qvalue", "loss_actor", "cost_estimate"):
        torch.testing.assert_close(out_renamed[key], out_default[key], rtol=0, atol=0, msg=key)

    torch.manual_seed(2)
    shifted = renamed_batch.clone()
    shifted["next", "my_cost"] += 1.0  # the renamed entry is really what is read
    assert renamed(shifted)["loss_cost_qvalue"] > out_renamed["loss_cost_qvalue"] + 0.1
    missing_cost = renamed_batch.clone()
    missing_cost["next", "cost"] = missing_cost["next"].pop("my_cost")
    with pytest.raises(KeyError, match="my_cost"):
        renamed(missing_cost)


def test_set_keys_renames_owned_cost_critic_output():
    ssac = make_loss(2)
    ssac.set_keys(state_action_cost_value="q_cost")
    assert ssac.cost_qvalue_network.out_keys == ["q_cost"]
    assert torch.isfinite(ssac(make_batch())["loss_cost_qvalue"])


def test_output_keys_and_reduction_none():
    ssac = make_loss(1)
    out = ssac(make_batch())
    expected = {
        "loss_actor",
        "loss_qvalue",
        "loss_value",
        "loss_alpha",
        "alpha",
        "entropy",
        "loss_cost_qvalue",
        "loss_lagrange",
        "lagrange",
        "cost_estimate",
        "cost_budget",
    }
    assert set(out.keys()) == expected == set(ssac.out_keys)
    assert all(out[key].shape == () for key in expected)

    per_sample = make_loss(2, reduction="none", scalar_output_mode="non_tensor")
    out = per_sample(make_batch())
    for key in ("loss_actor", "loss_qvalue", "loss_cost_qvalue", "loss_lagrange"):
        assert out[key].shape == (BATCH,), key
    assert float(out["cost_budget"]) == pytest.approx(discounted_cost_limit(0.1, 100, 0.99))


def test_optimizer_param_groups_cover_parameters_once():
    ssac = make_loss(2, lagrange_lr=0.123)
    groups = ssac.optimizer_param_groups()
    grouped = [p for group in groups for p in group["params"]]
    assert len(grouped) == len(list(ssac.parameters()))
    assert {id(p) for p in grouped} == {id(p) for p in ssac.parameters()}
    assert groups[1] == {"params": [ssac.lagrange_multiplier.raw_value], "lr": 0.123}


def test_loss_state_dict_restores_lagrange_and_episode_costs():
    ssac = make_loss(2, cost_estimate="episodes", lagrange_updater="pid", pid_ki=0.5)
    ssac.record_episode_costs(torch.tensor([30.0, 40.0]))
    ssac(make_batch())
    restored = make_loss(2, cost_estimate="episodes", lagrange_updater="pid", pid_ki=0.5)
    restored.load_state_dict(ssac.state_dict())
    assert restored.lagrange.item() == pytest.approx(ssac.lagrange.item())
    assert restored.lagrange.item() > 0
    assert restored.episode_cost_mean.item() == pytest.approx(35.0)
    assert restored.lagrange_multiplier.integral.item() == pytest.approx(ssac.lagrange_multiplier.integral.item())


def test_invalid_arguments():
    with pytest.raises(ValueError):
        make_loss(2, updater=False, cost_estimate="mean")
    with pytest.raises(ValueError):
        make_loss(2, updater=False, lagrange_updater="adam")
    with pytest.raises(ValueError):
        make_loss(2, updater=False, lagrange_init=-1.0)
    with pytest.raises(ValueError):
        make_loss(2, updater=False, cost_horizon=0)


def test_cost_limit_can_be_rescheduled():
    ssac = make_loss(2, gamma=0.9, cost_limit=0.1, cost_horizon=20)
    before = ssac.cost_limit_discounted
    ssac.cost_limit = 0.3
    assert isinstance(ssac.cost_limit, torch.Tensor)
    torch.testing.assert_close(ssac.cost_limit_discounted, 3 * before)
    torch.testing.assert_close(ssac(make_batch())["cost_budget"], 3 * before)


def test_set_keys_none_restores_the_defaults():
    loss = make_loss(2)
    loss.set_keys(cost="my_cost", reward="my_reward")
    loss.set_keys(cost=None, reward=None)
    assert loss.tensor_keys.cost == "cost" and loss.tensor_keys.reward == "reward"
    assert ("next", "cost") in loss.in_keys and ("next", "my_cost") not in loss.in_keys


@pytest.mark.parametrize("updater", ["gradient", "pid"])
def test_plain_sac_never_moves_lambda_whatever_the_updater(updater):
    """algo=sac (safe: false) freezes lambda at 0 even where the cost is far above its limit."""
    from omegaconf import OmegaConf

    from gridrl.training.builders import make_loss as make_training_loss

    algo = OmegaConf.create(
        {
            "hidden": [16],
            "activation": "relu",
            "cost_limit": 0.0,
            "alpha": 0.1,
            "fixed_alpha": True,
            "target_entropy": "auto",
            "lagrange_init": 1.0,
            "lagrange_updater": updater,
            "lagrange_lr": 0.5,
            "cost_estimate": "critic",
            "value_network": False,
            "gamma": 0.99,
            "tau": 0.1,
            "safe": False,
        }
    )

    def lambdas_while_training() -> list[float]:
        _, loss, _ = make_training_loss(algo, OBS_DIM, ACTION_DIM, horizon=1)
        optim = torch.optim.Adam(loss.optimizer_param_groups(), lr=0.1)
        seen = []
        for step in range(20):
            out = loss(make_batch(cost=5.0, seed=step))
            optim.zero_grad()
            sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            optim.step()
            seen.append(float(out["lagrange"]))
        return seen + [float(loss.lagrange)]

    assert set(lambdas_while_training()) == {0.0}
    algo.safe = True  # the same settings with the constraint on do move it
    assert lambdas_while_training()[-1] > 1.0


def test_projected_lambda_follows_eq16_and_unwinds_within_bounded_updates():
    """Eq. 16 as a projected step on synthetic one-step episode costs: lambda rises under sustained
    violation by sigma x violation per update, never goes negative, and returns to 0 within
    ceil(lambda / (sigma c_bar)) updates once the observed cost is 0."""
    sigma, c_bar = 0.5, 0.02
    ssac = make_loss(
        2,
        cost_estimate="episodes",
        lagrange_updater="projected",
        lagrange_lr=sigma,
        cost_limit=c_bar,
        cost_horizon=1,
        episode_cost_window=64,
    )
    batch = make_batch()
    assert not list(ssac.lagrange_multiplier.parameters())
    generator = torch.Generator().manual_seed(0)
    lambdas = []
    for _ in range(50):  # 10 % of the one-step episodes overflow once
        ssac.record_episode_costs((torch.rand(64, generator=generator) < 0.1).float())
        out = ssac(batch)
        assert out["loss_lagrange"].item() == 0.0
        lambdas.append(ssac.lagrange.item())
        torch.testing.assert_close(out["lagrange"] + sigma * (out["cost_estimate"] - c_bar), ssac.lagrange)
    assert lambdas[-1] > 1.0 and all(b >= a for a, b in zip(lambdas[:10], lambdas[1:11]))
    peak = lambdas[-1]
    bound = math.ceil(peak / (sigma * c_bar))
    ssac.record_episode_costs(torch.zeros(64))
    unwind = []
    for _ in range(bound + 5):
        ssac(batch)
        unwind.append(ssac.lagrange.item())
    assert min(unwind) >= 0.0
    assert unwind[bound - 1] == 0.0 and unwind[bound - 2] > 0.0  # N = ceil(peak / (sigma c_bar)), not sooner


# --------------------------------------------------------------------------- greedy improvement


def min_qvalue(loss, td, action):
    """min_i Q_i(s, action), computed module by module (no vmap)."""
    values = []
    for i in range(loss.num_qvalue_nets):
        with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
            values.append(loss.qvalue_network(td.select("observation").set("action", action))["state_action_value"])
    return torch.stack(values).min(0)[0].squeeze(-1)


def deterministic_action(actor, td):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(td.select("observation").copy())["action"]


@pytest.mark.parametrize("cost_weight", [0.0, 2.0])
def test_greedy_objective_is_the_critics_value_at_the_deterministic_action(cost_weight):
    loss, td = make_loss(), make_batch()
    actor = make_actor()
    actor(td.select("observation").copy())  # materialise
    action = deterministic_action(actor, td)
    expected = (-min_qvalue(loss, td, action) + cost_weight * max_cost_qvalue(loss, td, action)).mean()
    got = greedy_objective(loss, actor, td, cost_weight)
    torch.testing.assert_close(got, expected)
    got.backward()  # the actor's parameters get the gradient, the critics none
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))


def test_greedy_steps_raise_the_critics_value_and_the_cost_weight_lowers_the_cost():
    loss, td = make_loss(), make_batch()
    results = {}
    for weight in (0.0, 5.0):
        torch.manual_seed(1)
        actor = make_actor()
        actor(td.select("observation").copy())
        start = deterministic_action(actor, td).detach()
        optim = torch.optim.Adam(actor.parameters(), lr=1e-2)
        for _ in range(200):
            optim.zero_grad()
            greedy_objective(loss, actor, td, weight).backward()
            optim.step()
        action = deterministic_action(actor, td).detach()
        with torch.no_grad():
            results[weight] = (
                min_qvalue(loss, td, start).mean(),
                min_qvalue(loss, td, action).mean(),
                max_cost_qvalue(loss, td, action).mean(),
            )
    q_start, q_plain, cost_plain = results[0.0]
    _, _, cost_weighted = results[5.0]
    assert q_plain > q_start + 0.05  # the critics' value of the deterministic action rose
    assert cost_weighted < cost_plain - 0.05  # weighing the cost critic in trades value for cost
