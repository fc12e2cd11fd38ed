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
