"""DC-screened exploration: fewer overflows in the AC power flow, the actor's draws where they are safe."""

import numpy as np
import torch

from gridrl.envs.features import ActionConsequences
from gridrl.envs.frequency_env import FrequencyControlEnv
from gridrl.training.builders import make_actor
from gridrl.training.exploration import ScreenedExploration
from gridrl.training.loop import train
from tests.conftest import train_cfg


def _step(grid, problem, policy, n=256, seed=3):
    """AC overflow counts (n,) and the predicted loadings (n, n_monitored) of ``policy``'s actions on n resets."""
    env = FrequencyControlEnv(grid, batch_size=(n,), seed=seed, problem=problem, action_mode="benchmark_residual")
    td = policy(env.reset())
    consequences = ActionConsequences(problem)
    predicted = consequences.loading_frac(consequences.state(td["observation"]), td["action"])
    return env.step(td)["next", "overflow_count"].reshape(-1).float(), predicted


def test_screened_random_actions_overflow_far_less_in_the_ac_power_flow(grid, problem):
    """The warm-up's uniform draws on ieee39 (its benchmark overflows on most snapshots): with one candidate
    the screen executes the plain draw; with 64 the AC power flow finds a fraction of the overflows."""
    n = 256

    def screen(candidates):
        torch.manual_seed(0)
        return ScreenedExploration(
            None, ActionConsequences(problem), grid.n_plant, candidates=candidates, random_rows=n
        )

    plain = screen(1)
    raw, raw_predicted = _step(grid, problem, plain)
    screened, predicted = _step(grid, problem, screen(64))
    assert raw.mean() > 0.5  # random re-dispatch overflows often here
    assert screened.mean() < 0.25 * raw.mean()
    assert (predicted > 0.93).sum(-1).float().mean() < (raw_predicted > 0.93).sum(-1).float().mean()
    assert plain.rows == n and plain.random_rows == 0


def test_after_the_warm_up_the_first_of_the_actor_draws_with_the_fewest_predicted_overflows_is_executed(grid, problem):
    """The actor's draws (the same RNG stream drawn again by hand): the executed action is the first draw
    where that one is predicted within the margin, else the first of those predicted to overflow least."""
    obs_size = FrequencyControlEnv(grid, batch_size=(1,), problem=problem).observation_spec["observation"].shape[-1]
    actor = make_actor(obs_size, grid.n_plant, [16])
    consequences = ActionConsequences(problem)
    screen = ScreenedExploration(actor, consequences, grid.n_plant, candidates=8, margin=0.95)
    td = FrequencyControlEnv(grid, batch_size=(64,), seed=5, problem=problem).reset()
    torch.manual_seed(1)
    action = screen(td.clone())["action"]
    torch.manual_seed(1)
    draws = actor.get_dist(td.select("observation")).sample((8,))
    state = consequences.state(td["observation"]).expand(8, 64, -1)
    count = (consequences.loading_frac(state, draws) > 0.95).sum(-1)  # (8, 64)
    first_fewest = torch.tensor([int(np.flatnonzero(c == c.min())[0]) for c in count.T.numpy()])
    assert torch.equal(action, draws[first_fewest, torch.arange(64)])
    assert (first_fewest[count[0] == 0] == 0).all() and (count[0] == 0).any() and (count[0] > 0).any()
    assert screen.rows == 64 and screen.rows_unsafe == int((count.min(0).values > 0).sum())


def test_uniform_draws_behind_the_actor_s_cover_rows_where_it_has_no_safe_draw(grid, problem):
    """A narrow actor at the zero action (the benchmark, which overflows on most ieee39 snapshots): alone the
    screen finds no predicted-safe draw on most rows; 64 uniform draws behind it find one on nearly all."""
    env = FrequencyControlEnv(grid, batch_size=(64,), seed=5, problem=problem, action_mode="benchmark_residual")
    td = env.reset()
    actor = make_actor(td["observation"].shape[-1], grid.n_plant, [16])
    last = actor.module[0].module[0].mlp[-1]
    with torch.no_grad():  # loc 0, scale at its floor
        last.weight.zero_()
        last.bias.copy_(torch.cat([torch.zeros(grid.n_plant), torch.full((grid.n_plant,), -20.0)]))
    unsafe = {}
    for uniform in (0, 64):
        torch.manual_seed(0)
        screen = ScreenedExploration(actor, ActionConsequences(problem), grid.n_plant, candidates=8, uniform=uniform)
        screen(td.clone())
        unsafe[uniform] = screen.rows_unsafe
    assert unsafe[0] > 32 and unsafe[64] < 0.25 * unsafe[0]


def test_rejected_draws_carry_the_dc_predicted_overflow_reward_and_cost(grid, problem):
    n = 128
    torch.manual_seed(2)
    screen = ScreenedExploration(
        None, ActionConsequences(problem), grid.n_plant, candidates=16, random_rows=n, teach_loading=1.03, e3=1.0e4
    )
    td = screen(FrequencyControlEnv(grid, batch_size=(n,), seed=7, problem=problem).reset())
    rejected = td["rejected"].squeeze(-1)
    assert rejected.dtype == torch.bool and 0 < int(rejected.sum()) <= n
    consequences = ActionConsequences(problem)
    loading = consequences.loading_frac(consequences.state(td["observation"]), td["rejected_action"])[rejected]
    assert (loading.amax(-1) >= 1.03).all()
    over_mw = ((loading - 1.0) * torch.as_tensor(problem.limit_mw, dtype=torch.float32)).clamp_min(0.0)
    assert torch.allclose(td["rejected_reward"][rejected].squeeze(-1), -over_mw.pow(2).sum(-1) / 1.0e4)
    assert torch.equal(td["rejected_cost"][rejected].squeeze(-1), (loading > 1.0).sum(-1).float())
    assert (td["rejected_cost"][rejected] >= 1).all()


def test_the_rejected_draws_overflow_in_the_ac_power_flow_as_predicted(grid, problem):
    """What the critics are taught without executing it is what the AC power flow would have found."""
    n = 256
    torch.manual_seed(3)
    screen = ScreenedExploration(
        None, ActionConsequences(problem), grid.n_plant, candidates=64, random_rows=n, teach_loading=1.03
    )
    env = FrequencyControlEnv(grid, batch_size=(n,), seed=9, problem=problem, action_mode="benchmark_residual")
    td = screen(env.reset())
    rejected = td["rejected"].squeeze(-1)
    td["action"] = td["rejected_action"]
    count = env.step(td)["next", "overflow_count"].squeeze(-1).float()[rejected]
    assert rejected.float().mean() > 0.5
    assert (count > 0).float().mean() >= 0.95
    assert (count == td["rejected_cost"].squeeze(-1)[rejected]).float().mean() >= 0.9


def test_a_screened_run_meets_fewer_overflows_and_stores_what_it_rejected(tmp_path):
    """The same short ieee39 run (256 warm-up steps of 1024) with and without the screen."""
    result = {}
    for mode in ("none", "dc"):
        cfg = train_cfg(tmp_path, "seed=4", "collector.total_frames=1024", f"exploration={mode}")
        result[mode] = train(cfg, tmp_path / mode)
    assert result["dc"]["train_cost_cumulative"] < 0.25 * result["none"]["train_cost_cumulative"]
    assert result["none"]["rejected_transitions"] == 0 and result["dc"]["rejected_transitions"] > 256
