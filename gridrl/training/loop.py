"""The SSAC training loop: collector -> replay buffer -> ``Learner.update()`` (``SACLagrangianLoss``), with periodic
deterministic evaluation on held-out snapshots, CSV + TensorBoard logs, and atomic checkpoints from which a killed
run continues (not replays) its own course (``gridrl.training.run_state``)."""

from __future__ import annotations

import json
import resource
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from gridrl.envs.features import ActionConsequences
from gridrl.scenarios.dataset import split_fingerprint
from gridrl.training.builders import WorkerEnvFactory, make_collector
from gridrl.training.checkpoint import (
    CHECKPOINT,
    POLICY_BEFORE_GREEDY_FILE,
    POLICY_FILE,
    read_checkpoint,  # noqa: F401  (re-exported: tests and users read run folders through the loop module)
    save_checkpoint,
    save_policy,
)
from gridrl.training.config import annealed_lr, complete_config, exploration_name, validate_config
from gridrl.training.evaluation import References, decision_time_ms, evaluate_policy, hardware
from gridrl.training.exploration import ScreenedExploration
from gridrl.training.greedy import greedy_enabled, greedy_improvement, greedy_model, keep_start
from gridrl.training.imitation import attach_demonstrations, warm_start
from gridrl.training.init_from import start_from_policy
from gridrl.training.learner import Learner, make_learner  # noqa: F401  (re-exported)
from gridrl.training.run_log import RunLog, evaluation_row
from gridrl.training.run_state import Progress, ResumePoint
from gridrl.training.setup import Setup, make_setup
from gridrl.training.splits import eval_dataset  # noqa: F401  (re-exported)


def read_resume_state(path: Path) -> ResumePoint | None:
    """The checkpoint a killed run left (``ResumePoint.read``)."""
    return ResumePoint.read(Path(path))


def seed_process(cfg: DictConfig) -> None:
    """Seed torch's and NumPy's global streams with ``cfg.seed`` and set torch's threads (``cfg.torch_threads``)."""
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))
    torch.set_num_threads(int(cfg.torch_threads))


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """Train one agent; returns the final evaluation (Table II row) and writes logs/checkpoints in run_dir."""
    complete_config(cfg)
    validate_config(cfg)
    run_dir = Path(run_dir)
    resume = read_resume_state(run_dir / CHECKPOINT)
    seed_process(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    setup = make_setup(cfg)
    learner, buffer = setup.learner, setup.buffer
    progress = resume.restore(setup, run_dir / CHECKPOINT) if resume is not None else Progress()
    if setup.bc_data is not None:
        demos = attach_demonstrations(cfg, setup)
        if resume is None:
            progress.bc = warm_start(cfg, setup, demos)
    init_from = cfg.get("init_from") is not None
    if init_from and resume is None:
        progress.init = start_from_policy(cfg, setup)
    total = int(cfg.collector.total_frames)
    # random actions would only add overflows to a cloned or trained policy's first experience
    started = setup.bc_data is not None or init_from
    warmup_frames = 0 if started else int(cfg.collector.init_random_frames)
    random_frames = max(warmup_frames - progress.frames, 0)
    model = greedy_model(cfg, learner.consequences)
    policy = learner.actor
    if exploration_name(cfg) == "dc":  # the screen draws the warm-up's random actions too
        policy = exploration_policy(cfg, setup, random_frames)
        random_frames = 0
    collector = make_collector(
        setup.env_fn,
        policy,
        cfg.collector,
        total_frames=max(total - progress.frames, 0),
        init_random_frames=random_frames,
        snapshot_state=resume.env if resume is not None else None,
        worker_env=partial(WorkerEnvFactory, setup.grid, cfg.env, setup.train_data),
        seed=int(cfg.seed),
        start_frame=progress.frames,
    )
    if resume is not None:
        resume.restore_rng()  # after the collector's first reset, as in the uninterrupted run
    log = RunLog(run_dir, progress.history, progress.frames)
    every = int(cfg.eval.every_frames)
    next_eval = (progress.frames // every + 1) * every
    start = time.perf_counter() - (progress.history[-1]["seconds"] if progress.history else 0.0)
    bar = tqdm(
        total=total,
        initial=progress.frames,
        desc=f"{cfg.algo.name} seed {cfg.seed}",
        unit="step",
        disable=not cfg.progress,
    )
    last: dict = {}
    for batch in () if progress.complete(cfg) else collector:  # a finished run resumed collects nothing more
        bar.update(
            progress.collect(
                batch, buffer, learner.loss, cfg.algo.cost_estimate, learner.projection, learner.consequences
            )
        )
        if len(buffer) >= int(cfg.optim.batch_size) and progress.frames >= warmup_frames:
            learner.optim.param_groups[0]["lr"] = annealed_lr(cfg, progress.frames, time.perf_counter() - start)
            for _ in range(max(1, int(round(float(cfg.optim.utd_ratio) * batch.numel())))):
                out = learner.update(buffer.sample())
            last = {k: float(out[k]) for k in ("loss_actor", "loss_qvalue", "loss_cost_qvalue", "alpha", "lagrange")}
        collector.update_policy_weights_()
        if progress.frames >= next_eval or progress.frames >= total:
            next_eval += every
            row = evaluation_row(cfg, setup, progress.frames, progress.train_cost, last, time.perf_counter() - start)
            progress.history.append(row)
            keep_start(cfg, setup.learner.policy, progress)
            log.write(row)
            bar.set_postfix(success=f"{row['eval_success_rate']:.3f}", lam=f"{row['lagrange']:.3f}")
            checkpoint(run_dir, setup, progress, collector)
            setup.problem.engine.reset_solvers()  # what follows depends on the checkpoint only, resumed or not
            if progress.complete(cfg):
                break
    bar.close()
    if greedy_enabled(cfg) and progress.greedy is None:
        save_policy(run_dir / POLICY_BEFORE_GREEDY_FILE, setup.learner.policy, setup.meta, setup.config)
        progress.greedy = greedy_improvement(cfg, setup, model, progress.starts, progress.frames)
        checkpoint(run_dir, setup, progress, collector)
    collector.shutdown()
    log.close()
    return finish(cfg, run_dir, setup, progress, start)


def exploration_policy(cfg: DictConfig, setup: Setup, random_frames: int) -> ScreenedExploration:
    """``exploration=dc``: the live actor behind the DC screen (on the learner's DC model where it has one);
    each collector worker draws its share of the ``random_frames`` warm-up rows uniformly."""
    workers = 1 if cfg.collector.get("backend", "single") == "single" else int(cfg.collector.num_workers)
    screen = cfg.exploration
    consequences = setup.learner.consequences
    if consequences is None:
        consequences = ActionConsequences(setup.problem, cfg.env.action_mode)
    return ScreenedExploration(
        setup.learner.actor,
        consequences,
        setup.meta["n_actions"],
        candidates=int(screen.candidates),
        margin=float(screen.margin),
        random_rows=-(-random_frames // workers),
        uniform=int(screen.uniform),
        teach_loading=screen.teach_loading,
        e3=float(cfg.env.reward.e3),
    )


def checkpoint(run_dir: Path, setup: Setup, progress: Progress, collector) -> None:
    """Everything a killed run continues from (``ResumePoint``), written atomically."""
    save_checkpoint(run_dir / CHECKPOINT, ResumePoint.of(setup, progress, collector).state_dict())


def finish(cfg, run_dir: Path, setup: Setup, progress: Progress, start: float, greedy_from: dict | None = None) -> dict:
    """The final evaluation on the whole test split, written with the policy into the run folder (``greedy_from``:
    where the greedy step was taken again, ``greedy_again``)."""
    policy = setup.learner.policy
    final = evaluate_policy(policy, setup.grid, setup.problem, setup.test, cfg.env)
    references = References.of(setup.test)  # the share of the oracle's (and the optimum's) loss reduction
    if references is not None:
        final.update(references.shares(final["per_snapshot"]["loss_mw"], final["per_snapshot"]["solved"]))
    final.update(
        mean_decision_ms=decision_time_ms(policy, torch.zeros(1, setup.meta["obs_size"])),
        hardware=hardware(),
        seed=int(cfg.seed),
        algo=setup.meta["algo"],
        train_cost_cumulative=progress.train_cost,
        train_frames=progress.frames,
        dropped_nonfinite_transitions=progress.dropped,
        rejected_transitions=progress.rejected,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # Linux reports KiB
        bc=progress.bc,
        init_from=progress.init,
        greedy=progress.greedy,
        train_seconds=progress.history[-1]["seconds"] if progress.history else time.perf_counter() - start,
        test_split=split_fingerprint(setup.test),  # the split eval_per_snapshot.npz was measured on
        **({"greedy_from": greedy_from} if greedy_from is not None else {}),
    )
    np.savez(run_dir / "eval_per_snapshot.npz", **final.pop("per_snapshot"))
    save_policy(run_dir / POLICY_FILE, policy, setup.meta, setup.config)
    (run_dir / "result.json").write_text(json.dumps(final, indent=2))
    return final
