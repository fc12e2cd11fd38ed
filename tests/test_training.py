"""A short SSAC run learns (beats the random policy) and checkpoints are checked against the grid."""
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from gridrl.training.evaluation import evaluate_policy
from gridrl.training.loop import CheckpointMismatchError, load_checkpoint, train
from tests.conftest import train_cfg as _cfg

ROOT = Path(__file__).resolve().parents[1]


class _RandomPolicy(TensorDictModule):
    def __init__(self, n_actions):
        super().__init__(lambda obs: torch.rand(obs.shape[:-1] + (n_actions,)) * 2 - 1,
                         in_keys=["observation"], out_keys=["action"])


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
        load_checkpoint(ckpt, fingerprint="other", obs_size=160, n_actions=n_actions)

    # a killed run resumes where it stopped: more frames continue from the checkpoint
    cfg2 = _cfg(tmp_path, "seed=3", "collector.total_frames=2560")
    resumed = train(cfg2, tmp_path / "run")
    assert resumed["train_frames"] >= 2560
    state = torch.load(ckpt, weights_only=False)
    assert state["frames"] >= 2560 and state["history"][0]["frames"] == 1024


@pytest.mark.parametrize("override, message", [
    ("algo=nope", "Could not find 'algo/nope'"),
    ("optim.learning_rate=0.1", "Could not override 'optim.learning_rate'"),
    ("env.reward.variant=bogus", r"env.reward.variant='bogus': must be one of \['strict', 'paper'\]"),
    ("collector.total_frames=0", "collector.total_frames=0: must be a positive number"),
])
def test_bad_config_fails_before_any_work(tmp_path, override, message):
    run = subprocess.run([sys.executable, str(ROOT / "recipes" / "train.py"), override, f"hydra.run.dir={tmp_path}/run",
                          f"dataset.cache_dir={tmp_path}/cache"], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    assert re.search(message, run.stderr + run.stdout), run.stderr[-2000:]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run" / "progress.csv").exists()
