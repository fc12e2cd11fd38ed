"""The TorchRL env, its reward/cost transforms and the gymnasium registration."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import check_env_specs

import gridrl  # noqa: F401  (registers the gymnasium env)
from gridrl.envs import FrequencyControlEnv, FrequencyControlReward, make_env
from gridrl.grid import GridConfigError, load_grid
from gridrl.scenarios.dataset import DatasetConfig, make_dataset


@pytest.fixture(scope="module")
def dataset(grid):
    train, test, _ = make_dataset(
        grid, DatasetConfig(n_snapshots=96, test_size=32, seed=5, oracle=False), progress=False
    )
    return train, test


@pytest.mark.parametrize("batch_size", [(), (4,)])
def test_torchrl_specs(grid, problem, batch_size):
    env = make_env(FrequencyControlEnv(grid, batch_size=batch_size, seed=0, problem=problem))
    check_env_specs(env)


def test_gymnasium_env_checker_and_info():
    env = gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39")
    check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    for key in (
        "cost",
        "solved",
        "converged",
        "freq_dev_hz",
        "imbalance_mw",
        "loss_mw",
        "overflow_count",
        "monitored_loading_frac",
        "bus_vm_pu",
        "bus_va_deg",
        "bus_p_inj_mw",
        "bus_q_inj_mvar",
        "branch_p_from_mw",
        "branch_p_to_mw",
        "gen_p_mw",
        "gen_q_mvar",
    ):
        assert key in info
    assert (
        info["bus_vm_pu"].shape == (39,) and info["branch_p_from_mw"].shape == (46,) and info["gen_p_mw"].shape == (10,)
    )
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated and not truncated  # one-shot decision by default
    assert info["cost"] == info["overflow_count"]


def test_random_steps_never_nan(grid, problem):
    env = make_env(FrequencyControlEnv(grid, batch_size=(64,), seed=1, problem=problem))
    td = env.reset()
    for _ in range(40):  # 2,560 random-action steps
        td["action"] = torch.rand(64, env.base_env.n_actions) * 2 - 1
        out, td = env.step_and_maybe_reset(td)
        for key, value in out["next"].items(True, True):
            if value.is_floating_point():
                assert torch.isfinite(value).all(), key


def test_reward_and_cost_recomputed_from_info():
    env = gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39", reward={"variant": "strict"})
    base = env.unwrapped._base
    rng = np.random.default_rng(0)
    env.reset(seed=11)
    for _ in range(30):
        _, reward, _, _, info = env.step(rng.uniform(-0.2, 1.0, size=env.action_space.shape).astype(np.float32))
        limit = base.problem.limit_mw
        flow = info["monitored_loading_frac"] * limit
        d_overflow = float((np.clip(flow - limit, 0, None) ** 2).sum())
        freq_ok = abs(info["freq_dev_hz"]) <= 0.02
        if d_overflow == 0 and freq_ok:
            expected = 1.0 - info["loss_mw"] / 100.0
        else:
            expected = -d_overflow / 1e4 - abs(info["imbalance_mw"]) / 100.0
        assert reward == pytest.approx(expected, rel=1e-4, abs=1e-4)
        assert (
            info["cost"] == float((flow > limit + 1e-6 * np.abs(limit)).sum()) or info["cost"] == info["overflow_count"]
        )
        assert info["solved"] == (info["overflow_count"] == 0 and freq_ok)
        env.reset()


def test_paper_variant_ignores_imbalance_when_nothing_overflows(grid, problem):
    base = FrequencyControlEnv(grid, seed=2, problem=problem)
    env = make_env(base, reward={"variant": "paper"})
    td = env.reset()
    td["action"] = torch.zeros(base.n_actions)  # do nothing: frequency stays off, flows may be fine
    nxt = env.step(td)["next"]
    if nxt["overflow_count"].item() == 0:
        assert nxt["reward"].item() == pytest.approx(1.0 - nxt["loss_mw"].item() / 100.0, rel=1e-5)
    strict = FrequencyControlReward(variant="strict").compute(nxt)
    assert strict.item() < 0  # frequency is not recovered without action


@pytest.mark.parametrize("action_mode", ["reserve_share", "benchmark_residual"])
def test_benchmark_action_reproduces_dataset_benchmark(grid, problem, dataset, action_mode):
    _, test = dataset
    base = FrequencyControlEnv(
        grid, dataset=test, batch_size=(32,), sequential=True, problem=problem, action_mode=action_mode
    )
    env = make_env(base)
    td = env.reset()
    td["action"] = base.benchmark_action()
    nxt = env.step(td)["next"]
    np.testing.assert_allclose(nxt["loss_mw"][:, 0].numpy(), test["benchmark", "loss_mw"].numpy(), rtol=1e-5)
    np.testing.assert_array_equal(nxt["overflow_count"][:, 0].numpy(), test["benchmark", "overflow_count"].numpy())


def test_diverged_power_flow_ends_episode_with_penalty(grid, problem, dataset):
    _, test = dataset
    broken = test[:4].clone()
    broken["load_p_mw"] *= 8.0
    del broken["post"]  # force the env to solve the (diverging) post-disturbance state itself
    base = FrequencyControlEnv(grid, dataset=broken, batch_size=(4,), sequential=True, problem=problem, max_steps=3)
    env = make_env(base, reward={"diverged_reward": -7.0})
    td = env.reset()
    assert not td["converged"].any()
    td["action"] = torch.zeros(4, base.n_actions)
    out = env.step(td)
    nxt = out["next"]
    assert not nxt["converged"].any() and nxt["done"].all() and nxt["terminated"].all()
    assert torch.all(nxt["reward"] == -7.0)
    assert torch.all(nxt["cost"] == grid.n_monitored)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    buffer.extend(out)
    for key, value in buffer[:].items(True, True):
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key


def test_bad_actions_are_refused(grid, problem):
    env = FrequencyControlEnv(grid, batch_size=(2,), seed=0, problem=problem)
    td = env.reset()
    td["action"] = torch.zeros(2, env.n_actions + 1)
    with pytest.raises(ValueError, match="shape"):
        env.step(td)
    bad = torch.zeros(2, env.n_actions)
    bad[0, 0] = float("nan")
    td["action"] = bad
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_unknown_grid_lists_available():
    with pytest.raises(GridConfigError, match="ieee39"):
        FrequencyControlEnv("no_such_grid")


def test_benchmark_residual_actions_cover_the_imbalance(grid, problem, dataset):
    """In ``benchmark_residual`` mode any action is followed by the benchmark on what it left: the
    frequency is recovered up to the change in losses (and reserves), unlike the same actions under eq. 18."""
    _, test = dataset
    action = torch.rand(32, grid.n_plant, generator=torch.Generator().manual_seed(0)) * 2 - 1
    residual = {}
    for mode in ("reserve_share", "benchmark_residual"):
        base = FrequencyControlEnv(
            grid, dataset=test, batch_size=(32,), sequential=True, problem=problem, action_mode=mode
        )
        td = base.reset()
        td["action"] = action
        residual[mode] = base.step(td)["next", "imbalance_mw"][:, 0].abs().numpy()
    beta = problem.engine.beta_mw_per_hz
    assert np.median(residual["reserve_share"]) > 100.0  # random eq. 18 actions leave hundreds of MW
    assert np.all(residual["benchmark_residual"] / beta < problem.freq_tolerance_hz)


@pytest.mark.parametrize("name", ["ieee39", "ieee118", "activsg2000"])
def test_grid_presets_pay_every_safe_decision_more_than_an_overflow(name):
    """Eq. 22 with each grid's training preset: E1 - C_sys/E2 > 0 (the most an overflow earns) for the
    benchmark's dispatch on sampled snapshots, and the config check passes; with the default E1 = 1,
    E2 = 100 the two larger grids would pay overflows more (their presets exist for that)."""
    from hydra import compose, initialize_config_dir

    from gridrl.envs.transforms import safe_reward_floor
    from gridrl.scenarios.problem import ControlProblem
    from gridrl.training.config import ConfigError, check_reward_offset
    from tests.conftest import CONF

    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=[f"grid={name}"])
    grid = load_grid(name)
    problem = ControlProblem(grid)
    check_reward_offset(cfg, problem)
    reward = cfg.env.reward
    env = FrequencyControlEnv(grid, batch_size=(16,), seed=3, problem=problem, action_mode="benchmark_residual")
    td = env.reset()
    td["action"] = env.benchmark_action()
    loss_mw = env.step(td)["next", "loss_mw"].double()
    assert (reward.e1 - loss_mw / reward.e2 > 0).all()
    assert safe_reward_floor(problem, reward.e1, reward.e2) > 0
    if name != "ieee39":
        assert safe_reward_floor(problem, 1.0, 100.0) <= 0
        cfg.env.reward.e1, cfg.env.reward.e2 = 1.0, 100.0
        with pytest.raises(ConfigError, match=rf"env.reward.e1=1.0: on {name} a safe decision would earn"):
            check_reward_offset(cfg, problem)


def test_shedding_costs_its_weight_in_the_safe_branch(grid):
    """On a grid with controllable loads the env reports the demand shed (``shed_mw``) and the reward charges
    ``shed_weight`` MW of losses per MW shed in eq. 22's safe branch, leaving the unsafe branch as printed; without
    shedding the reward is eq. 22's. The reward offset check counts the most that can be shed."""
    import dataclasses

    from hydra import compose, initialize_config_dir

    from gridrl.envs.transforms import FrequencyControlReward, max_shed_mw
    from gridrl.scenarios.problem import ControlProblem
    from gridrl.training.config import ConfigError, check_reward_offset
    from tests.conftest import CONF

    sheddable = dataclasses.replace(grid, controllable_loads=np.arange(5))
    problem = ControlProblem(sheddable)
    env = FrequencyControlEnv(sheddable, batch_size=(16,), seed=4, problem=problem)
    td = env.reset()
    assert (td["shed_mw"] == 0).all()
    action = torch.zeros(16, env.n_actions)
    action[:8, grid.n_plant :] = 1.0  # the first eight shed their most at the five loads
    td["action"] = action
    out = env.step(td)["next"]
    shed = out["shed_mw"][:, 0].double()
    expected = (0.1 * np.clip(env._load_p[:8, :5], 0.0, None)).sum(axis=1)
    np.testing.assert_allclose(shed[:8].numpy(), expected, rtol=1e-6)
    assert (shed[8:] == 0).all()
    weighted, free = FrequencyControlReward(shed_weight=10.0), FrequencyControlReward(shed_weight=0.0)
    out = out.clone()
    out["overflow_mw"][:4], out["freq_dev_hz"][:4] = 0.0, 0.0  # the first four made safe: shedding in either branch
    difference = (free.compute(out).double() - weighted.compute(out).double())[:, 0]
    safe = ((out["overflow_mw"] == 0).all(-1) & (out["freq_dev_hz"].abs() <= 0.02)[:, 0]).numpy()
    assert safe[:8].any() and (~safe[:8]).any()
    np.testing.assert_allclose(
        difference.numpy(), np.where(safe, 10.0 * shed.numpy() / 100.0, 0.0), rtol=1e-5, atol=1e-6
    )
    assert max_shed_mw(problem) == pytest.approx(0.1 * 1.1 * np.clip(problem.nominal.load_p_mw[:5], 0, None).sum())
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=["env.reward.e1=2.0"])
    check_reward_offset(cfg, ControlProblem(grid))  # no controllable loads: E1 = 2 pays a safe decision enough
    with pytest.raises(ConfigError, match=r"\+ 10 x \d+ MW sheddable\)/100.0 <= 0"):
        check_reward_offset(cfg, problem)
