"""Behaviour cloning from oracle labels: the inverse of eq. 18, the fit, and the train recipe's warm start."""

import numpy as np
import pytest
import torch

from gridrl.envs import FrequencyControlEnv, make_env
from gridrl.envs.frequency_env import apply_redispatch, redispatch_action
from gridrl.errors import InputError
from gridrl.scenarios.dataset import DatasetConfig, load_dataset, make_dataset, save_dataset
from gridrl.training.builders import make_actor
from gridrl.training.imitation import oracle_demonstrations, pretrain_actor
from gridrl.training.loop import train
from tests.conftest import train_cfg


@pytest.fixture(scope="module")
def labelled(grid, tmp_path_factory):
    """A small ieee39 dataset whose train split carries oracle labels, saved to disk."""
    out = tmp_path_factory.mktemp("bc") / "ieee39_bc"
    train_split, test, meta = make_dataset(
        grid, DatasetConfig(n_snapshots=160, test_size=16, seed=21, oracle_train=True), progress=False
    )
    save_dataset(out, train_split, test, meta)
    return out, train_split


@pytest.mark.parametrize("action_mode", ["reserve_share", "benchmark_residual"])
def test_actions_from_oracle_labels_reproduce_its_decisions(problem, labelled, action_mode):
    """Eq. 18 applied to ``redispatch_action`` of the oracle's labels gives back its setpoints (ieee39:
    one unit per plant), and the env stepped with those actions solves exactly the snapshots it solves."""
    split = labelled[1]
    feasible = split.get(("oracle", "feasible")).numpy()
    assert feasible.mean() > 0.9
    setpoint, load = split.get("gen_setpoint_mw").numpy(), split.get("load_p_mw").numpy()
    target, shed = split.get(("oracle", "gen_setpoint_mw")).numpy(), split.get(("oracle", "shed_mw")).numpy()
    action = redispatch_action(problem, setpoint, target, load, shed)
    assert action.shape == (len(setpoint), problem.grid.n_plant) and np.abs(action).max() <= 1.0
    moved, _ = apply_redispatch(problem, action, setpoint, load, np.zeros_like(load), mode="reserve_share")
    assert np.abs(moved - target)[feasible].max() < 1e-6
    env = make_env(
        FrequencyControlEnv(
            problem.grid,
            dataset=split,
            batch_size=(len(setpoint),),
            sequential=True,
            problem=problem,
            action_mode=action_mode,
        )
    )
    td = env.reset()
    td["action"] = torch.as_tensor(action, dtype=torch.float32)
    solved = env.step(td)["next", "solved"].reshape(-1).numpy()
    assert np.array_equal(solved, feasible)


def test_pretraining_fits_the_demonstrations(problem, labelled):
    obs, actions = oracle_demonstrations(problem, labelled[1], "benchmark_residual", batch_size=64)
    n_feasible = int(labelled[1].get(("oracle", "feasible")).sum())
    assert obs.shape == (n_feasible, 160) and actions.shape == (n_feasible, problem.grid.n_plant)
    actor = make_actor(obs.shape[1], actions.shape[1], [64, 64])
    stats = pretrain_actor(actor, obs, actions, epochs=60, batch_size=32, lr=3e-3)
    assert stats["rows"] == n_feasible
    assert stats["mse_after"] < 0.25 * stats["mse_before"]


def test_unlabelled_or_missing_bc_dataset_is_refused(tmp_path, grid, problem):
    train_split, test, meta = make_dataset(grid, DatasetConfig(n_snapshots=40, test_size=8, seed=2), progress=False)
    with pytest.raises(InputError, match=r"^plain: its train split has no oracle labels \(oracle/feasible missing\)"):
        oracle_demonstrations(problem, train_split, "benchmark_residual", name="plain")
    save_dataset(tmp_path / "plain", train_split, test, meta)
    from gridrl.training.config import ConfigError, validate_config

    with pytest.raises(ConfigError, match=r"config bc.dataset='/nonexistent': no such dataset"):
        validate_config(train_cfg(tmp_path, "bc.dataset=/nonexistent"))
    with pytest.raises(InputError, match=rf"config bc.dataset='{tmp_path}/plain': its train split has no oracle"):
        train(train_cfg(tmp_path, f"bc.dataset={tmp_path}/plain"), tmp_path / "run")
    assert not (tmp_path / "run" / "progress.csv").exists()


def test_train_with_a_warm_start_names_the_run_and_resumes_without_cloning_again(tmp_path, labelled):
    cfg = train_cfg(tmp_path, "seed=4", f"bc.dataset={labelled[0]}", "bc.epochs=5", "collector.total_frames=1024")
    result = train(cfg, tmp_path / "run")
    assert result["algo"] == "ssac_bc"
    assert result["bc"]["rows"] > 100 and result["bc"]["mse_after"] < result["bc"]["mse_before"]
    cfg2 = train_cfg(tmp_path, "seed=4", f"bc.dataset={labelled[0]}", "bc.epochs=5", "collector.total_frames=1536")
    resumed = train(cfg2, tmp_path / "run")
    assert resumed["train_frames"] >= 1536 and resumed["bc"] == result["bc"]  # carried, not cloned again
    assert load_dataset(labelled[0])[0].batch_size[0] == 144


def test_critic_warmup_updates_leave_the_actor_alone(tmp_path, grid, problem):
    """With ``actor_delay`` N, the first N updates move the critics only; update N + 1 moves the actor, with the
    imitation term when there are demonstrations."""
    from gridrl.training.builders import TRANSITION_KEYS
    from gridrl.training.loop import make_learner

    cfg = train_cfg(tmp_path)
    env = make_env(FrequencyControlEnv(grid, batch_size=(64,), seed=1, problem=problem))
    td = env.reset()
    td["action"] = env.action_spec.rand()
    sample = env.step(td).select(*TRANSITION_KEYS)
    learner = make_learner(cfg, env.base_env.observation_size(), env.base_env.n_actions, None)
    learner.actor_delay = 3
    actor0 = [p.detach().clone() for p in learner.actor.parameters()]
    critic0 = [p.detach().clone() for p in learner.loss.qvalue_network_params.values(True, True)]
    for _ in range(3):
        learner.update(sample)
    assert all(torch.equal(a, b) for a, b in zip(actor0, learner.actor.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(critic0, learner.loss.qvalue_network_params.values(True, True)))
    learner.demonstrations = (sample["observation"], torch.zeros_like(sample["action"]))
    learner.bc_weight = 1.0
    out = learner.update(sample)
    assert not all(torch.equal(a, b) for a, b in zip(actor0, learner.actor.parameters()))
    assert learner.state_dict()["updates"] == 4
    assert float(out["loss_bc"]) > 0  # the distance to the demonstrations enters the actor's update
