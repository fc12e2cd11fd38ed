"""``init_from``: a run's actor started from a trained agent (fine-tuning), layout-checked before any work."""

import pytest
import torch

from gridrl.training.checkpoint import read_checkpoint
from gridrl.training.config import ConfigError, validate_config
from gridrl.training.loop import train
from tests.conftest import train_cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("first")
    train(train_cfg(tmp, "collector.total_frames=512"), tmp / "run")
    return tmp / "run"


def test_a_run_started_from_an_agent_begins_with_its_actor(trained, tmp_path):
    """With the actor held through every update, the run's policy is the agent's to the last bit, collected from
    the first step with it (no uniform warm-up), and the run records where it started from."""
    cfg = train_cfg(tmp_path, f"init_from={trained}", "collector.total_frames=256", "init_critic_warmup_updates=100000")
    result = train(cfg, tmp_path / "tuned")
    first = read_checkpoint(trained / "policy.pt")["actor"]
    tuned = read_checkpoint(tmp_path / "tuned" / "policy.pt")["actor"]
    assert first.keys() == tuned.keys() and all(torch.equal(first[k], tuned[k]) for k in first)
    assert result["init_from"]["from"] == str(trained / "policy.pt") and result["init_from"]["grid"] == "ieee39"
    # the same agent, moved on by a short training of its own
    moved = train(
        train_cfg(tmp_path, f"init_from={trained}", "collector.total_frames=256", "init_critic_warmup_updates=0"),
        tmp_path / "moved",
    )
    after = read_checkpoint(tmp_path / "moved" / "policy.pt")["actor"]
    assert any(not torch.equal(first[k], after[k]) for k in first if first[k].is_floating_point())
    assert moved["train_frames"] == 256


def test_init_from_is_refused_before_any_work(trained, tmp_path):
    with pytest.raises(ConfigError, match="init_from='/nowhere': no policy file there"):
        validate_config(train_cfg(tmp_path, "init_from=/nowhere"))
    with pytest.raises(ConfigError, match="init_critic_warmup_updates"):
        validate_config(train_cfg(tmp_path, f"init_from={trained}", "init_critic_warmup_updates=-1"))
    # another layout: the agent's networks are not this run's
    cfg = train_cfg(tmp_path, f"init_from={trained}", "algo.hidden=[32,32]", "collector.total_frames=128")
    with pytest.raises(ConfigError, match="its actor's networks differ"):
        train(cfg, tmp_path / "other")


def test_a_report_folder_gives_the_runs_own_algo_and_seed(tmp_path):
    """``init_from=docs/results/ieee39`` with seed 8: the report's SSAC seed 8, fine-tuned from."""
    from pathlib import Path

    report = Path(__file__).resolve().parents[1] / "docs" / "results" / "ieee39"
    overrides = (f"init_from={report}", "algo.hidden=[128,128]", "init_critic_warmup_updates=100000")
    result = train(train_cfg(tmp_path, *overrides, "collector.total_frames=128"), tmp_path / "run")
    assert result["init_from"]["from"] == str(report / "policies" / "ssac_seed8.pt")
    shipped = read_checkpoint(report / "policies" / "ssac_seed8.pt")["actor"]
    tuned = read_checkpoint(tmp_path / "run" / "policy.pt")["actor"]
    assert all(torch.equal(shipped[k], tuned[k]) for k in shipped)
