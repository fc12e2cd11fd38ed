"""A short SSAC run learns (beats the random policy) and checkpoints are checked against the grid."""

import pytest
import torch
from tensordict.nn import TensorDictModule

from gridrl.training.checkpoint import CheckpointMismatchError, check_layout, read_checkpoint
from gridrl.training.evaluation import evaluate_policy
from gridrl.training.loop import train
from tests.conftest import train_cfg as _cfg


class _RandomPolicy(TensorDictModule):
    def __init__(self, n_actions):
        super().__init__(
            lambda obs: torch.rand(obs.shape[:-1] + (n_actions,)) * 2 - 1, in_keys=["observation"], out_keys=["action"]
        )


def test_short_training_beats_random_policy(tmp_path):
    cfg = _cfg(tmp_path, "seed=3")
    result = train(cfg, tmp_path / "run")
    from gridrl.grid import load_grid
    from gridrl.scenarios.dataset import load_dataset
    from gridrl.scenarios.problem import ControlProblem

    grid = load_grid("ieee39")
    problem = ControlProblem(grid)
    test = load_dataset(next(p for p in tmp_path.iterdir() if p.name.startswith("ieee39_test")))[1]
    n_actions = grid.n_plant
    random_eval = evaluate_policy(_RandomPolicy(n_actions), grid, problem, test, cfg.env)
    assert result["mean_return"] > random_eval["mean_return"] + 1.0
    assert result["unsolved_flows"] < random_eval["unsolved_flows"]
    assert (tmp_path / "run" / "progress.csv").is_file() and (tmp_path / "run" / "policy.pt").is_file()
    assert result["dropped_nonfinite_transitions"] == 0

    # a checkpoint from another grid layout is refused with a clear error
    ckpt = tmp_path / "run" / "checkpoint.pt"
    with pytest.raises(CheckpointMismatchError, match="fingerprint"):
        check_layout(
            ckpt,
            read_checkpoint(ckpt)["meta"],
            fingerprint="other",
            obs_size=160,
            n_actions=n_actions,
            target="this run",
        )

    # a killed run resumes where it stopped: more frames continue from the checkpoint
    cfg2 = _cfg(tmp_path, "seed=3", "collector.total_frames=2560")
    resumed = train(cfg2, tmp_path / "run")
    assert resumed["train_frames"] >= 2560
    state = read_checkpoint(ckpt)
    assert state["progress"]["frames"] >= 2560 and state["progress"]["history"][0]["frames"] == 1024


def test_greedy_improvement_kept_when_validated_undone_when_not_and_never_repeated(tmp_path):
    import shutil

    def policy_weights(run):
        return torch.load(run / "policy.pt", weights_only=True)["actor"]

    # the paper's exploration: the run these rounds were laid out on (the greedy step does not depend on it)
    small = ("seed=3", "collector.total_frames=1024", "exploration=none")
    rounds = ("greedy.validation=100", "greedy.checks=2")
    run = tmp_path / "run"
    trained = train(_cfg(tmp_path, *small), run)
    assert trained["greedy"] is None
    before = policy_weights(run)
    wrecked, on_dc = tmp_path / "wrecked", tmp_path / "dc"
    shutil.copytree(run, wrecked)
    shutil.copytree(run, on_dc)

    # a finished run launched again with greedy updates: no more env steps, the improvement only
    cfg = _cfg(tmp_path, *small, "greedy=critics", *rounds, "greedy.updates=40", "greedy.lr=1e-4")
    result = train(cfg, run)
    greedy = result["greedy"]
    assert result["train_frames"] == 1024 and greedy["updates"] == 40 and greedy["cost_weight"] == 1.0
    assert greedy["updates_kept"] in (20, 40)  # this seed's first round validates
    assert greedy["objective_after"] > greedy["objective_before"]
    assert greedy["validation_loss_mw_after"] < greedy["validation_loss_mw_before"]
    improved = policy_weights(run)
    assert any(not torch.equal(before[k], improved[k]) for k in before)
    kept = torch.load(run / "policy_before_greedy.pt", weights_only=True)["actor"]  # the policy as trained
    assert kept.keys() == before.keys() and all(torch.equal(before[k], kept[k]) for k in before)
    state = read_checkpoint(run / "checkpoint.pt")
    assert state["progress"]["greedy"] == greedy and state["progress"]["frames"] == 1024

    # launched once more, it neither collects nor improves again
    again = train(cfg, run)
    assert again["train_frames"] == 1024 and again["greedy"] == greedy
    assert read_checkpoint(run / "checkpoint.pt")["progress"]["history"] == state["progress"]["history"]
    assert all(torch.equal(improved[k], v) for k, v in policy_weights(run).items())

    # steps far too large fail the validation from the first round, taken four times with the cost weight
    # 1, 4, 16, 64: the policy is left as it was
    result = train(_cfg(tmp_path, *small, "greedy=critics", *rounds, "greedy.updates=20", "greedy.lr=10"), wrecked)
    greedy = result["greedy"]
    assert greedy["updates_kept"] == 0 and greedy["updates"] == 40 and greedy["cost_weight_final"] == 64.0
    assert all(torch.equal(before[k], v) for k, v in policy_weights(wrecked).items())

    # the DC model in place of the reward critics: its objective rises, the validation losses fall
    result = train(_cfg(tmp_path, *small, "greedy=dc", *rounds, "greedy.updates=40"), on_dc)
    greedy = result["greedy"]
    assert greedy["objective"] == "dc" and greedy["updates"] >= 40 and greedy["updates_kept"] > 0
    assert greedy["objective_after"] > greedy["objective_before"]
    assert greedy["validation_loss_mw_after"] < greedy["validation_loss_mw_before"]


def test_an_evaluation_leaves_no_env_behind(grid, problem):
    """TorchRL's done specs close over their env, so an evaluation's env (its split rows, its last rollout) is in
    reference cycles: ``evaluate_policy`` frees them before it returns, so that a process evaluating many times
    (the greedy step: 70 evaluations) does not pile up garbage between the cyclic collector's rare full runs."""
    import gc

    from omegaconf import OmegaConf

    from gridrl.envs import FrequencyControlEnv
    from gridrl.scenarios.dataset import generate_snapshots
    from gridrl.scenarios.dataset_config import DatasetConfig

    _, test = generate_snapshots(grid, DatasetConfig(n_snapshots=6, test_size=5, seed=5, oracle=False), False)
    env_cfg = OmegaConf.create({"max_steps": 1, "freq_tolerance_hz": 0.02, "reward": {"e1": 1.0, "e2": 100.0}})

    def envs() -> int:
        return sum(isinstance(o, FrequencyControlEnv) for o in gc.get_objects())

    gc.collect()
    before = envs()
    gc.disable()  # only what evaluate_policy collects itself is collected
    try:
        evaluate_policy(_RandomPolicy(grid.n_plant), grid, problem, test, env_cfg)
        after = envs()
    finally:
        gc.enable()
    assert after == before


def test_evaluation_in_smaller_batches_gives_the_same_snapshots(grid, problem, monkeypatch):
    """A large grid's evaluation runs in fewer rows per batch (``EVAL_BATCH_NUMBERS``): every snapshot's verdict
    is the one of the 500-row batch, the last, shorter batch included, and its figures agree within float32
    rounding (the power flows start from another row's history)."""
    import numpy as np
    from omegaconf import OmegaConf

    from gridrl.envs.frequency_env import observation_size
    from gridrl.scenarios.dataset import generate_snapshots
    from gridrl.scenarios.dataset_config import DatasetConfig
    from gridrl.training import evaluation

    _, test = generate_snapshots(grid, DatasetConfig(n_snapshots=41, test_size=40, seed=5, oracle=False), False)
    env_cfg = OmegaConf.create({"max_steps": 1, "freq_tolerance_hz": 0.02, "reward": {"e1": 1.0, "e2": 100.0}})
    weights = torch.randn(observation_size(grid), grid.n_plant, generator=torch.Generator().manual_seed(0))
    policy = TensorDictModule(
        lambda obs: 0.1 * torch.tanh(obs @ weights * 0.01), in_keys=["observation"], out_keys=["action"]
    )
    whole = evaluate_policy(policy, grid, problem, test, env_cfg)["per_snapshot"]
    monkeypatch.setattr(evaluation, "EVAL_BATCH_NUMBERS", 7 * observation_size(grid))  # 7 rows: 5 x 7 + 5
    pieces = evaluate_policy(policy, grid, problem, test, env_cfg)["per_snapshot"]
    assert np.array_equal(pieces["snapshot_index"], np.arange(40))
    assert 0 < whole["solved"].sum() < 40  # the policy's actions matter: some snapshots solved, some not
    for key, value in whole.items():
        if value.dtype.kind == "f":
            np.testing.assert_allclose(pieces[key], value, rtol=1e-6, atol=1e-6, err_msg=key)
        else:
            np.testing.assert_array_equal(pieces[key], value, err_msg=key)


def _course(success_before: float, loss_before_mw: float, patience: int = 0):
    from gridrl.training.greedy import GreedyCourse

    return GreedyCourse(10, 5, 0, 0.0, success_before, loss_before_mw, {"weight": torch.zeros(1, 1)}, patience)


def _judge_rounds(courses, policy, rounds):
    """Each course that is still running judges each (success, MW) round, with the policy's weight at the MW."""
    for success, loss_mw in rounds:
        for c in courses:
            if c.running():
                with torch.no_grad():
                    policy.weight.fill_(loss_mw)
                assert c.judge(2, success, loss_mw, policy) is False  # nothing is undone without retries


def test_greedy_course_with_patience_goes_on_through_a_failing_round_and_keeps_only_passing_ones():
    """Without retries, a round that solves fewer validation snapshots ends the course, unless ``patience`` is
    left: the course then goes on from it, never keeps it, and a passing round gives the patience back."""
    policy = torch.nn.Linear(1, 1, bias=False)
    strict, patient = _course(1.0, 100.0), _course(1.0, 100.0, patience=1)
    # rounds: pass at 90 MW, fail at 70, pass at 80, fail, fail
    _judge_rounds((strict, patient), policy, [(1.0, 90.0), (0.99, 70.0), (1.0, 80.0), (0.98, 60.0), (0.97, 50.0)])
    assert strict.stopped and patient.stopped and patient.done == 10
    assert strict.keep(policy) == {"updates_kept": 2, "success": 1.0, "loss_mw": 90.0}
    assert policy.weight.item() == 90.0
    assert patient.keep(policy) == {"updates_kept": 6, "success": 1.0, "loss_mw": 80.0}
    assert policy.weight.item() == 80.0


def test_greedy_course_prefers_the_round_that_solves_more():
    """From a policy that solves few validation snapshots (a diverged one's mean losses are low: its rows carry
    none), the best round is the one that solves the most, not the one with the lowest mean losses."""
    c, policy = _course(0.01, 0.0), torch.nn.Linear(1, 1, bias=False)
    _judge_rounds([c], policy, [(0.85, 965.8), (0.995, 856.2), (0.995, 870.0)])
    assert c.keep(policy) == {"updates_kept": 4, "success": 0.995, "loss_mw": 856.2}


def test_greedy_confirmation_keeps_the_first_ranked_round_that_solves_its_validation_share():
    """``greedy.confirm``: the ranked rounds are checked in order and the first that solves as large a share of the
    confirmation snapshots as of the validation ones (and as the start) is kept; a round that only beats the
    start is refused while a later one may still be confirmed."""
    policy = torch.nn.Linear(1, 1, bias=False)
    confirmation = {0.0: 0.999, 90.0: 1.0, 85.0: 0.9995, 80.0: 0.997}  # weight (start 0) -> confirmation solved
    c = _course(0.9, 100.0, patience=1)
    _judge_rounds([c], policy, [(1.0, 90.0), (1.0, 80.0), (0.9, 70.0), (1.0, 85.0)])
    assert [r.loss_mw for r in c.ranked()] == [80.0, 85.0, 90.0, 70.0]
    kept = c.keep(policy, lambda: confirmation[policy.weight.item()])
    assert kept == {
        "updates_kept": 2,
        "success": 1.0,
        "loss_mw": 90.0,
        "confirm_success_rate_before": 0.999,
        "confirm_success_rate": 1.0,
        "confirm_refused": 2,  # 80 MW: fewer than the start; 85 MW: more than the start, less than all
        "confirm_checked": 3,
        "confirm_passed": True,
    }
    assert policy.weight.item() == 90.0


def test_greedy_confirmation_without_a_confirmed_round_keeps_the_best_checked_one_only_if_it_beats_the_start():
    """When no checked round is confirmed, the one that solves the most confirmation snapshots is kept if it solves
    more than the start (a collapsed start), else the start; ``max_checks`` bounds how many rounds are checked."""
    policy = torch.nn.Linear(1, 1, bias=False)
    confirmation = {0.0: 0.815, 90.0: 0.9985, 80.0: 0.997, 85.0: 0.999}
    c = _course(0.8, 1300.0)
    _judge_rounds([c], policy, [(1.0, 90.0), (1.0, 80.0), (1.0, 85.0)])
    kept = c.keep(policy, lambda: confirmation[policy.weight.item()], max_checks=2)  # 80 and 85 MW checked
    assert (kept["updates_kept"], kept["confirm_success_rate"], kept["confirm_passed"]) == (6, 0.999, False)
    assert (kept["confirm_checked"], kept["confirm_refused"]) == (2, 2) and policy.weight.item() == 85.0
    confirmation[0.0] = 0.9995  # a start that solves more than every checked round is kept
    kept = c.keep(policy, lambda: confirmation[policy.weight.item()])
    assert (kept["updates_kept"], kept["confirm_success_rate"], kept["confirm_checked"]) == (0, 0.9995, 3)
    assert policy.weight.item() == 0.0


def test_greedy_start_is_the_kept_actor_that_solves_most_then_at_the_lowest_losses():
    """``choose_start`` judges every kept actor and the final one on the validation check and leaves the policy
    at the best: the most snapshots solved, then the lowest losses (a late collapse is not where the step starts)."""
    from omegaconf import OmegaConf

    from gridrl.training.greedy import choose_start, keep_start
    from gridrl.training.run_state import Progress

    policy = torch.nn.Linear(1, 1)
    figures = {1.0: (0.9, 800.0), 2.0: (1.0, 790.0), 3.0: (1.0, 780.0), 4.0: (0.0, 0.0)}  # weight -> (solved, MW)
    cfg = OmegaConf.create({"greedy": {"objective": "dc", "starts_every": 2}})
    progress = Progress()
    for frames, weight in ((100, 1.0), (200, 2.0), (300, 3.0), (400, 9.0), (500, 4.0)):
        with torch.no_grad():
            policy.weight.fill_(weight)
        progress.frames = frames
        progress.history.append({"frames": frames})
        keep_start(cfg, policy, progress)  # kept at the 2nd and 4th evaluation
    assert [kept["frames"] for kept in progress.starts] == [200, 400]
    with torch.no_grad():
        policy.weight.fill_(3.0)  # the final actor
    figures[9.0] = (1.0, 785.0)
    start = choose_start(policy, progress.starts, 500, lambda: figures[policy.weight.item()])
    assert [c["frames"] for c in start["candidates"]] == [200, 400, 500]
    assert start["frames"] == 500 and start["validation_loss_mw"] == 780.0 and policy.weight.item() == 3.0
    with torch.no_grad():
        policy.weight.fill_(4.0)  # a collapsed final actor: the step starts from the one kept at 400 env steps
    start = choose_start(policy, progress.starts, 500, lambda: figures[policy.weight.item()])
    assert start["frames"] == 400 and policy.weight.item() == 9.0


def test_a_run_keeps_its_greedy_starts_in_the_checkpoint_and_starts_from_the_best(tmp_path):
    """``greedy.starts_every=1``: the evaluated actor is kept at every periodic evaluation (in the checkpoint, for a
    resumed run), and the greedy step says which of them and the final actor it started from."""
    overrides = ("seed=3", "collector.total_frames=512", "eval.every_frames=256", "exploration=none", "greedy=dc")
    rounds = ("greedy.validation=50", "greedy.checks=2", "greedy.updates=20", "greedy.starts_every=1")
    result = train(_cfg(tmp_path, *overrides, *rounds, "greedy.confirm=30"), tmp_path / "run")
    greedy = result["greedy"]
    assert greedy["confirm_snapshots"] == 30 and 0 <= greedy["confirm_refused"] <= greedy["updates"]
    assert greedy["confirm_success_rate"] >= greedy["confirm_success_rate_before"]
    start = result["greedy"]["start"]
    assert [c["frames"] for c in start["candidates"]] == [256, 512]  # the actor kept at 512 is the final one
    best = max(start["candidates"], key=lambda c: (c["validation_success_rate"], -c["validation_loss_mw"]))
    assert (
        start["validation_success_rate"]
        == best["validation_success_rate"]
        == result["greedy"]["validation_success_rate"]
    )
    assert start["validation_loss_mw"] == best["validation_loss_mw"] == result["greedy"]["validation_loss_mw_before"]
    kept = read_checkpoint(tmp_path / "run" / "checkpoint.pt")["progress"]["starts"]
    assert [k["frames"] for k in kept] == [256, 512] and not any(k.endswith(".basis") for k in kept[0]["actor"])


def test_a_finished_runs_greedy_step_taken_again_goes_into_a_new_folder(tmp_path):
    """``greedy_again`` (recipes/greedy.py): the greedy step of a finished run taken again with other settings from
    its checkpoint and its policy before the step, into a new run folder (the run left as it was); bad folders are
    refused before any work."""
    from omegaconf import OmegaConf

    from gridrl.training.config import ConfigError
    from gridrl.training.greedy_again import greedy_again

    overrides = ("seed=3", "collector.total_frames=512", "eval.every_frames=256", "exploration=none", "greedy=dc")
    rounds = ("greedy.validation=50", "greedy.checks=2", "greedy.updates=20", "greedy.starts_every=1")
    cfg = _cfg(tmp_path, *overrides, *rounds)
    run = tmp_path / "run"
    first = train(cfg, run)
    policy_before = (run / "policy.pt").read_bytes()
    greedy = OmegaConf.merge(cfg.greedy, {"updates": 30, "checks": 3, "confirm": 30})
    again = greedy_again(run, tmp_path / "again", greedy, command="python recipes/greedy.py ...")
    assert again["greedy"]["updates"] == 30 and again["greedy"]["confirm_snapshots"] == 30
    assert again["greedy"]["start"]["candidates"] == first["greedy"]["start"]["candidates"]  # the same kept actors
    assert again["greedy_from"] == {"run": str(run), "command": "python recipes/greedy.py ..."}
    assert again["train_frames"] == first["train_frames"] and again["test_split"] == first["test_split"]
    out = tmp_path / "again"
    assert all((out / name).exists() for name in ("policy.pt", "result.json", "progress.csv", "eval_per_snapshot.npz"))
    assert not (out / "checkpoint.pt").exists() and (run / "policy.pt").read_bytes() == policy_before
    with pytest.raises(ConfigError, match="holds a run already"):
        greedy_again(run, out, greedy)
    with pytest.raises(FileNotFoundError, match="checkpoint.pt"):  # the new folder keeps none
        greedy_again(out, tmp_path / "third", greedy)
