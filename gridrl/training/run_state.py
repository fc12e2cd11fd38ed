"""How far a run is (``Progress``) and what a killed run continues from (``ResumePoint``, the checkpoint's content).

A resumed run continues its own course, bit for bit, because each part of its state is put back at the point
where the uninterrupted run had it:

1. before any setup work, the checkpoint is read and checked (``ResumePoint.read``: a bad file is refused first);
2. after setup, before the collector exists: the learner, the replay buffer (TorchRL's own ``state_dict``: storage,
   writer position) and the progress (``ResumePoint.restore``);
3. the env's snapshot stream goes to the collector, which restores it before its first reset
   (``ResumePoint.env``; a multi-process collector's workers draw new streams instead);
4. after the collector's first reset: the torch RNG (``ResumePoint.restore_rng``), as the uninterrupted run's RNG
   stood there at the checkpoint;
5. after every checkpoint, resumed or not, the power-flow solvers are reset, so that what follows depends on the
   checkpoint alone (``gridrl.training.loop.checkpoint``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from gridrl.envs.action_modes import action_mode_of
from gridrl.training.builders import DC_STATE_KEYS, TRANSITION_KEYS
from gridrl.training.checkpoint import CheckpointError, CheckpointMismatchError, check_layout, read_checkpoint


@dataclass
class Progress:
    """How far the run is: env steps, evaluation history, cumulative training cost, dropped rows."""

    frames: int = 0
    history: list = field(default_factory=list)
    train_cost: float = 0.0
    dropped: int = 0
    rejected: int = 0  # transitions of draws the DC screen rejected, stored unexecuted (exploration.teach_loading)
    bc: dict | None = None  # the behaviour-cloning warm start's figures (``bc.dataset``), None without one
    init: dict | None = None  # the agent the actor started from (``init_from``), None without one
    greedy: dict | None = None  # the final greedy improvement's figures (``greedy``), once done
    # the actors kept for the greedy step to start from (``greedy.starts_every``)
    starts: list = field(default_factory=list)

    def state_dict(self) -> dict:
        return dataclasses.asdict(self)

    def complete(self, cfg: DictConfig) -> bool:
        """The run has collected what its config allows (frames, or the time budget at an evaluation)."""
        budget = float(cfg.time_budget_s)
        over_time = budget > 0 and bool(self.history) and self.history[-1]["seconds"] > budget
        return self.frames >= int(cfg.collector.total_frames) or over_time

    def collect(self, batch: TensorDict, buffer, loss, cost_estimate: str, projection=None, consequences=None) -> int:
        """Put the finite transitions of ``batch`` into ``buffer`` (with both observations' DC states
        ``consequences.state`` when given, then both observations through ``projection`` when given); returns the
        batch's env steps."""
        batch = batch.reshape(-1)
        transitions = batch.select(*TRANSITION_KEYS)
        if "rejected" in batch.keys():  # the screen's rejected draws: transitions never executed
            rejected = batch["rejected"].reshape(-1)
            taught = transitions[rejected].clone()
            taught.set("action", batch["rejected_action"][rejected])
            taught.set(("next", "reward"), batch["rejected_reward"][rejected])
            taught.set(("next", "cost"), batch["rejected_cost"][rejected])
            transitions = torch.cat([transitions, taught])
            self.rejected += int(rejected.sum())
        with torch.no_grad():
            for key, state_key in zip(("observation", ("next", "observation")), DC_STATE_KEYS):
                if consequences is not None:
                    transitions.set(state_key, consequences.state(transitions.get(key)))
                if projection is not None:
                    transitions.set(key, projection(transitions.get(key)))
        finite = torch.ones(transitions.batch_size[0], dtype=torch.bool)
        for value in transitions.values(True, True):
            if value.is_floating_point():
                finite &= torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)
        self.dropped += int((~finite).sum())
        buffer.extend(transitions[finite])
        self.frames += batch.numel()
        self.train_cost += float(batch["next", "cost"][batch["next", "done"]].sum())
        finished = batch["next", "done"].squeeze(-1)
        if cost_estimate == "episodes" and finished.any():
            loss.record_episode_costs(batch["next", "episode_cost"][finished])
        return batch.numel()


_CHECKPOINT_KEYS = ("learner", "buffer", "progress", "torch_rng", "env", "meta", "config")


@dataclass
class ResumePoint:
    """The content of a run's ``checkpoint.pt``: everything a killed run continues from (see the module's
    docstring for the order in which it is put back)."""

    learner: dict
    buffer: dict | None  # the replay buffer's TorchRL state_dict; None with checkpoint.save_buffer=false
    progress: dict
    torch_rng: torch.Tensor
    env: dict | None  # the training env's snapshot stream (single collector); None otherwise
    meta: dict
    config: dict

    @classmethod
    def of(cls, setup, progress: Progress, collector) -> ResumePoint:
        """The state of a running ``setup`` at this point of its course."""
        keep_buffer = bool(setup.config["checkpoint"]["save_buffer"])
        return cls(
            learner=setup.learner.state_dict(),
            buffer=setup.buffer.state_dict() if keep_buffer else None,
            progress=progress.state_dict(),
            torch_rng=torch.get_rng_state(),
            env=collector_snapshot_state(collector),
            meta=setup.meta,
            config=setup.config,
        )

    def state_dict(self) -> dict:
        return {key: getattr(self, key) for key in _CHECKPOINT_KEYS}

    @classmethod
    def read(cls, path: Path) -> ResumePoint | None:
        """The checkpoint a killed run left (None where there is none), read before any setup work
        (``CheckpointError`` names a bad one)."""
        if not path.is_file():
            return None
        state = read_checkpoint(path)
        missing = set(_CHECKPOINT_KEYS) - set(state)
        buffer = state.get("buffer")
        if not missing and buffer is not None and not (isinstance(buffer, dict) and "_storage" in buffer):
            missing = {"buffer (a TorchRL replay-buffer state_dict)"}
        if missing:
            raise CheckpointError(
                f"{path}: not a training checkpoint of this gridrl version (missing {sorted(missing)}); "
                "delete it to start afresh"
            )
        return cls(**{key: state[key] for key in _CHECKPOINT_KEYS})

    def restore(self, setup, path: Path) -> Progress:
        """Put the learner, the replay buffer and the progress back into ``setup`` (layout-checked), before the
        collector is made."""
        meta = setup.meta
        check_layout(path, self.meta, meta["fingerprint"], meta["obs_size"], meta["n_actions"], target="this run")
        made_with = action_mode_of(self.meta)
        if made_with != meta["action_mode"]:
            raise CheckpointMismatchError(
                f"{path}: made with env.action_mode={made_with!r}, this run has {meta['action_mode']!r}"
            )
        try:
            setup.learner.load_state_dict(self.learner)
        except (RuntimeError, ValueError, KeyError) as exc:  # torch's or TensorDict's: the networks laid out otherwise
            reason = str(exc).strip().splitlines()[0][:160]
            raise CheckpointMismatchError(
                f"{path}: its networks do not fit this run's ({reason}); made by another gridrl version or config, "
                "delete it to start afresh"
            ) from None
        if self.buffer is not None:
            setup.buffer.load_state_dict(self.buffer)
            if setup.learner.consequences is not None:
                add_dc_states(setup.buffer, setup.learner, path)
        print(f"resumed from {path} at {self.progress['frames']} env steps")
        return Progress(**self.progress)

    def restore_rng(self) -> None:
        """The torch RNG as the uninterrupted run had it here: call after the collector's first reset."""
        torch.set_rng_state(self.torch_rng)


def add_dc_states(buffer, learner, path: Path) -> None:
    """Give the transitions of a replay buffer saved without DC states (by a run whose config read no DC model:
    a finished run launched again with a DC greedy step) their DC states, from the raw observations it holds;
    the buffer is refilled in its storage's order. Projected observations cannot give them back: refused."""
    n = len(buffer)
    stored = buffer[:n].clone() if n else None
    if stored is None or DC_STATE_KEYS[0] in stored.keys():
        return
    if learner.projection is not None:
        raise CheckpointMismatchError(
            f"{path}: its replay buffer holds projected observations without their DC states (saved by a run "
            "without algo.critic_features=dc or a DC greedy step), which this config reads"
        )
    with torch.no_grad():
        for key, state_key in zip(("observation", ("next", "observation")), DC_STATE_KEYS):
            stored.set(state_key, learner.consequences.state(stored.get(key)))
    buffer.empty()
    buffer.extend(stored)


def collector_snapshot_state(collector) -> dict | None:
    """The training env's snapshot stream (see ``FrequencyControlEnv.snapshot_state``); None for
    multi-process collectors, whose envs live in other processes (their resume redraws snapshots)."""
    env = getattr(collector, "env", None)
    base = getattr(env, "base_env", None)
    return base.snapshot_state() if base is not None and hasattr(base, "snapshot_state") else None
