"""Checkpoints: a killed run resumes to the same numbers as an uninterrupted one, bit for bit; files
that are not plain tensors and data, or are truncated, are refused by path before any work."""

import csv
import json

import pytest
import torch

from gridrl.deploy import load_policy
from gridrl.training import loop
from gridrl.training.checkpoint import CheckpointError, CheckpointMismatchError, read_checkpoint
from tests.conftest import train_cfg

RUN = (
    "seed=5",
    "collector.total_frames=1536",
    "eval.every_frames=512",
    "collector.init_random_frames=128",
    "eval.n_snapshots=40",
    "dataset.n_test=40",
)


class Killed(Exception):
    pass


def _rows(run_dir):
    with open(run_dir / "progress.csv") as f:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(f)]


@pytest.mark.parametrize("critic_features", ["none", "dc"])
def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch, critic_features):
    cfg = train_cfg(tmp_path, *RUN, f"algo.critic_features={critic_features}")
    whole = loop.train(cfg, tmp_path / "whole")

    real_save, calls = loop.save_checkpoint, []

    def save_then_die(path, state):
        real_save(path, state)
        calls.append(state["progress"]["frames"])
        if len(calls) == 1:
            raise Killed  # the process dies right after its first checkpoint (512 env steps)

    monkeypatch.setattr(loop, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        loop.train(cfg, tmp_path / "killed")
    resumed = loop.train(cfg, tmp_path / "killed")
    assert calls[0] == 512 and calls[1:] == [1024, 1536]

    timing = {"train_seconds", "mean_decision_ms", "hardware", "peak_rss_mb"}
    assert {k: v for k, v in resumed.items() if k not in timing} == {k: v for k, v in whole.items() if k not in timing}
    a = read_checkpoint(tmp_path / "whole" / "policy.pt")["actor"]
    b = read_checkpoint(tmp_path / "killed" / "policy.pt")["actor"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "whole") and len(_rows(tmp_path / "whole")) == 3
    state = read_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert state["progress"]["frames"] == 1536 and json.dumps(state["meta"])  # plain data throughout

    # a checkpoint whose networks are laid out otherwise (another version or config) is refused in one line
    loss_state = state["learner"]["loss"]
    weight = next(k for k in loss_state if k.startswith("qvalue_network_params") and k.endswith("weight"))
    loss_state[weight] = torch.zeros(2, 3)
    (tmp_path / "other").mkdir()
    torch.save(state, tmp_path / "other" / "checkpoint.pt")
    with pytest.raises(CheckpointMismatchError, match="do not fit this run's") as refused:
        loop.train(cfg, tmp_path / "other")
    assert "\n" not in str(refused.value)


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated zip", b"not a checkpoint at all"])
def test_corrupt_checkpoint_is_refused_before_any_setup(tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(content)
    cache = tmp_path / "cache"
    cfg = train_cfg(cache, *RUN)
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt: unreadable, truncated or corrupt") as err:
        loop.train(cfg, run)
    assert "\n" not in str(err.value) and str(run / "checkpoint.pt") in str(err.value)
    assert not cache.exists()  # no dataset generated, no statistics drawn


def test_truncated_real_checkpoint_is_refused(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"learner": {"w": torch.zeros(10_000)}}, path)
    path.write_bytes(path.read_bytes()[:4000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        read_checkpoint(path)


class _Payload:
    """Pickles to a call that writes a marker file when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("name", ["policy.pt", "checkpoint.pt"])
def test_pickle_payload_is_refused_and_never_runs(tmp_path, name, problem):
    marker = tmp_path / "payload_ran"
    path = tmp_path / name
    torch.save({"actor": {}, "meta": {"grid": "ieee39"}, "config": {}, "evil": _Payload(marker)}, path)
    with pytest.raises(CheckpointError, match="refused: it holds objects other than tensors and plain data"):
        if name == "policy.pt":
            load_policy(path, problem)
        else:
            loop.read_resume_state(path)
    assert not marker.exists()
