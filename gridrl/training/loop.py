"""The SSAC training loop: collector -> replay buffer -> SACLagrangianLoss, with periodic deterministic
evaluation on held-out snapshots, CSV + TensorBoard logs, and atomic checkpoints from which a killed
run continues (not replays) its own course."""

from __future__ import annotations

import copy
import csv
import json
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from gridrl.envs.features import ActionConsequences, DCObjective
from gridrl.scenarios.dataset import DATASET_VERSION, DatasetConfig, grid_fingerprint, load_dataset, make_dataset
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.builders import (
    TRANSITION_KEYS,
    PolicyAverage,
    WorkerEnvFactory,
    after_projection,
    make_collector,
    make_loss,
    make_replay_buffer,
    make_train_env,
    observation_statistics,
)
from gridrl.training.checkpoint import (
    CHECKPOINT,
    POLICY_BEFORE_GREEDY_FILE,
    POLICY_FILE,
    CheckpointError,
    CheckpointMismatchError,
    check_layout,
    read_checkpoint,
    save_checkpoint,
    save_policy,
)
from gridrl.training.config import ConfigError, annealed_lr, check_reward_offset, grid_from_cfg, validate_config
from gridrl.training.evaluation import decision_time_ms, evaluate_policy, hardware
from gridrl.training.exploration import ScreenedExploration
from gridrl.training.imitation import labelled_rows, oracle_demonstrations, pretrain_actor
from gridrl.training.projection import ObservationProjection, fit_projection

LOG_FIELDS = (
    "frames",
    "eval_success_rate",
    "eval_return",
    "eval_cost",
    "eval_unsolved_frequency",
    "eval_unsolved_flows",
    "train_cost_cumulative",
    "lagrange",
    "lr",
    "loss_actor",
    "loss_qvalue",
    "loss_cost_qvalue",
    "alpha",
    "seconds",
)


def eval_dataset(cfg: DictConfig, grid, problem: ControlProblem | None = None):
    """The held-out snapshots: a saved dataset (``dataset.path``), or generated with the run's settings
    and cached (regenerated when the cached one was made by another dataset version, grid layout or
    settings). With ``problem``, a split made for another grid layout is refused."""
    fingerprint = grid_fingerprint(problem) if problem is not None else None
    config = None
    if cfg.dataset.path:
        out = Path(cfg.dataset.path)
    else:
        out = Path(cfg.dataset.cache_dir) / f"{grid.name}_test{cfg.dataset.n_test}_s{cfg.dataset.seed}"
        config = DatasetConfig(
            n_snapshots=int(cfg.dataset.n_test) + 1,
            test_size=int(cfg.dataset.n_test),
            seed=int(cfg.dataset.seed),
            oracle=bool(cfg.dataset.oracle),
            oracle_preset=str(cfg.dataset.get("oracle_preset", "near_optimal")),
            optimum=bool(cfg.dataset.get("optimum", False)),
            n_workers=int(cfg.dataset.n_workers),
            freq_tolerance_hz=float(cfg.env.freq_tolerance_hz),
        )
    _, test, meta = cached_split(grid, out, config, fingerprint)
    if fingerprint is not None and meta.get("fingerprint") != fingerprint:
        raise CheckpointMismatchError(
            f"dataset {out}: made for fingerprint {meta.get('fingerprint')}, grid {grid.name} has {fingerprint}"
        )
    return test, meta


def cached_split(grid, out: Path, config: DatasetConfig | None, fingerprint: str | None):
    """``load_dataset(out)``, made first with ``config`` (None: a saved dataset, used as it is) where the
    cached one is missing or was made by another dataset version, grid layout or settings."""
    if config is not None and not _cache_is_current(out, config, fingerprint):
        make_dataset(grid, config, out_dir=out, progress=False, restart=True)
    return load_dataset(out)


def _cache_is_current(out: Path, config: DatasetConfig, fingerprint: str | None) -> bool:
    meta_file = out / "meta.json"
    if not meta_file.is_file():
        return False
    meta = json.loads(meta_file.read_text())
    wanted = config.identity()  # every key that makes a dataset (not the worker or thread counts)
    made = {k: meta.get("config", {}).get(k) for k in wanted}
    return (
        meta.get("version") == DATASET_VERSION
        and made == wanted
        and (fingerprint is None or meta.get("fingerprint") == fingerprint)
    )


def initial_observations(env, n: int, seed: int) -> torch.Tensor:
    """(>= n, obs_size) observations right after reset (the states every episode starts from),
    drawn by ``env`` with its own ``seed``."""
    env.set_seed(seed)
    rows = []
    while sum(r.shape[0] for r in rows) < n:
        rows.append(env.reset()["observation"].reshape(-1, env.base_env.observation_size()))
    return torch.cat(rows)


@dataclass
class Learner:
    """The networks, their optimiser and the two averages (target critics, Polyak-averaged actor)."""

    actor: torch.nn.Module
    loss: torch.nn.Module
    target_updater: object
    optim: torch.optim.Optimizer
    average: PolicyAverage | None
    projection: ObservationProjection | None = None  # applied to transitions entering the replay buffer
    actor_delay: int = 0  # the first this many updates train the critics only (after a warm start)
    updates: int = 0
    demonstrations: tuple[torch.Tensor, torch.Tensor] | None = None  # (observations, actions) to stay close to
    bc_weight: float = 0.0  # weight of the actor's squared distance to them in every update (TD3+BC's term)
    bc_batch_size: int = 256

    @property
    def policy(self) -> torch.nn.Module:
        """What is evaluated and saved: the averaged actor when there is one."""
        return self.average.actor if self.average is not None else self.actor

    def update(self, sample: TensorDict) -> TensorDict:
        """One gradient step on every loss term, then the multiplier projection and both averages."""
        out = self.loss(sample)
        frozen = ("loss_actor",) if self.updates < self.actor_delay else ()
        total = sum(value for key, value in out.items() if key.startswith("loss_") and key not in frozen)
        if self.demonstrations is not None and self.bc_weight > 0 and not frozen:
            out.set("loss_bc", self.bc_weight * self._imitation_loss())
            total = total + out["loss_bc"]
        self.optim.zero_grad()
        total.backward()
        self.optim.step()
        self.loss.project_lagrange_()
        self.target_updater.step()
        if self.average is not None:
            self.average.update()
        self.updates += 1
        return out.detach()

    def _imitation_loss(self) -> torch.Tensor:
        obs, actions = self.demonstrations
        rows = torch.randint(obs.shape[0], (min(self.bc_batch_size, obs.shape[0]),))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            taken = self.actor(TensorDict({"observation": obs[rows]}, [len(rows)]))["action"]
        return torch.nn.functional.mse_loss(taken, actions[rows])

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "policy_average": self.average.actor.state_dict() if self.average is not None else None,
            "projection": self.projection.state_dict() if self.projection is not None else None,
            "updates": self.updates,
            "actor_delay": self.actor_delay,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.target_updater.init_ = True
        if self.average is not None and state.get("policy_average") is not None:
            self.average.actor.load_state_dict(state["policy_average"])
        if self.projection is not None and state.get("projection") is not None:
            self.projection.load_state_dict(state["projection"])
        self.updates, self.actor_delay = int(state.get("updates", 0)), int(state.get("actor_delay", 0))


def make_learner(
    cfg: DictConfig,
    obs_size: int,
    n_actions: int,
    obs_stats,
    projection: ObservationProjection | None = None,
    problem: ControlProblem | None = None,
) -> Learner:
    features = None
    if cfg.algo.get("critic_features", "none") == "dc":
        features = ActionConsequences(problem, cfg.env.action_mode)
    actor, loss, target_updater = make_loss(
        cfg.algo,
        obs_size,
        n_actions,
        horizon=int(cfg.env.max_steps),
        obs_stats=obs_stats,
        projection=projection,
        critic_features=features,
    )
    decay = float(cfg.algo.get("policy_average_decay") or 0.0)
    return Learner(
        actor,
        loss,
        target_updater,
        torch.optim.Adam(loss.optimizer_param_groups(), lr=float(cfg.optim.lr)),
        PolicyAverage(actor, decay) if decay > 0 else None,
        projection,
    )


def buffer_state(buffer, keep_data: bool = True) -> dict:
    """The replay buffer's transitions (storage order, plain nested dict of tensors; None without
    ``keep_data``) and its write position."""
    if not keep_data:
        return {"data": None, "cursor": 0, "write_count": 0}
    return {
        "data": buffer[:].to_dict() if len(buffer) else None,
        "cursor": int(buffer._writer._cursor),
        "write_count": int(buffer._writer._write_count),
    }


def load_buffer_state(buffer, state: dict) -> None:
    if state["data"] is not None:
        buffer.extend(TensorDict(state["data"]).auto_batch_size_(1))
    buffer._writer._cursor = state["cursor"]
    buffer._writer._write_count = state["write_count"]


@dataclass
class Progress:
    """How far the run is: env steps, evaluation history, cumulative training cost, dropped rows."""

    frames: int = 0
    history: list = field(default_factory=list)
    train_cost: float = 0.0
    dropped: int = 0
    rejected: int = 0  # transitions of draws the DC screen rejected, stored unexecuted (algo.screen_teach_loading)
    bc: dict | None = None  # the behaviour-cloning warm start's figures (``bc.dataset``), None without one
    greedy: dict | None = None  # the final greedy improvement's figures (``algo.greedy_updates``), once done

    def complete(self, cfg: DictConfig) -> bool:
        """The run has collected what its config allows (frames, or the time budget at an evaluation)."""
        budget = float(cfg.time_budget_s)
        over_time = budget > 0 and bool(self.history) and self.history[-1]["seconds"] > budget
        return self.frames >= int(cfg.collector.total_frames) or over_time

    def collect(self, batch: TensorDict, buffer, loss, cost_estimate: str, projection=None) -> int:
        """Put the finite transitions of ``batch`` into ``buffer`` (both observations through ``projection``
        when given); returns the batch's env steps."""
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
        if projection is not None:
            with torch.no_grad():
                for key in ("observation", ("next", "observation")):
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


class RunLog:
    """``progress.csv`` and TensorBoard in the run folder; on resume both start again at the checkpoint
    (rows a killed run wrote after its last checkpoint are dropped, as that stretch is run again)."""

    def __init__(self, run_dir: Path, history: list[dict], frames: int):
        from torch.utils.tensorboard import SummaryWriter

        self._file = open(run_dir / "progress.csv", "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=LOG_FIELDS)
        self._writer.writeheader()
        for row in history:
            self._writer.writerow(row)
        self._tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=frames + 1 if history else None)

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        self._file.flush()
        for key, value in row.items():
            if key != "frames" and value is not None:
                self._tb.add_scalar(key, value, row["frames"])

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def read_resume_state(path: Path) -> dict | None:
    """The checkpoint a killed run left, read before any setup work (``CheckpointError`` names a bad one)."""
    if not path.is_file():
        return None
    state = read_checkpoint(path)
    missing = {"learner", "buffer", "progress", "torch_rng", "meta"} - set(state)
    if missing:
        raise CheckpointError(
            f"{path}: not a training checkpoint of this gridrl version (missing {sorted(missing)}); "
            "delete it to start afresh"
        )
    return state


def evaluation_row(cfg: DictConfig, setup, progress: Progress, last: dict, elapsed_s: float) -> dict:
    """One periodic evaluation on ``eval.n_snapshots`` held-out snapshots, as a ``progress.csv`` row."""
    learner = setup.learner
    ev = evaluate_policy(
        learner.policy, setup.grid, setup.problem, setup.test, cfg.env, max_snapshots=int(cfg.eval.n_snapshots)
    )
    return {
        "frames": progress.frames,
        "eval_success_rate": ev["success_rate"],
        "eval_return": ev["mean_return"],
        "eval_cost": ev["mean_cost"],
        "eval_unsolved_frequency": ev["unsolved_frequency"],
        "eval_unsolved_flows": ev["unsolved_flows"],
        "train_cost_cumulative": progress.train_cost,
        "lagrange": last.get("lagrange", float(learner.loss.lagrange)),
        "lr": learner.optim.param_groups[0]["lr"],
        "loss_actor": last.get("loss_actor"),
        "loss_qvalue": last.get("loss_qvalue"),
        "loss_cost_qvalue": last.get("loss_cost_qvalue"),
        "alpha": last.get("alpha"),
        "seconds": elapsed_s,
    }


@dataclass
class Setup:
    """What a run is built from: grid, problem, held-out split, env factory, learner and buffer."""

    grid: object
    problem: ControlProblem
    test: TensorDict
    env_fn: partial
    learner: Learner
    buffer: object
    meta: dict
    config: dict
    bc_data: TensorDict | None = None  # the train split of ``bc.dataset`` (oracle labels)


def make_setup(cfg: DictConfig) -> Setup:
    grid = grid_from_cfg(cfg.grid)
    problem = ControlProblem(grid, freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    check_reward_offset(cfg, problem)
    bc_data = bc_split(cfg, problem)
    test, _ = eval_dataset(cfg, grid, problem)
    train_data = load_dataset(cfg.dataset.path)[0] if cfg.dataset.path and cfg.dataset.train_from_dataset else None
    env_fn = partial(make_train_env, grid, problem, cfg.env, dataset=train_data, seed=int(cfg.seed))
    probe_env = env_fn()
    obs_size, n_actions = probe_env.base_env.observation_size(), probe_env.base_env.n_actions
    n_stats, n_components = int(cfg.algo.normalize_observation), int(cfg.algo.get("observation_projection") or 0)
    sample = max(n_stats, 2 * n_components)
    # with a projection, every seed fits it on the same reset states: an ensemble of the seeds' policies then
    # shares one projection, computed once per decision (gridrl.deploy.EnsembleDecider)
    sample_seed = 1_000_003 + (0 if n_components else int(cfg.seed))
    reset_obs = initial_observations(probe_env, sample, seed=sample_seed) if sample else None
    projection = None
    if n_components:
        projection, explained = fit_projection(reset_obs, n_components)
        print(f"observation projection: {obs_size} -> {n_components} features, {100 * explained:.3f} % of the variance")
        with torch.no_grad():
            reset_obs = projection(reset_obs)
    obs_stats = observation_statistics(reset_obs) if n_stats else None
    config = OmegaConf.to_container(cfg, resolve=True)
    config["grid"]["case"] = str(grid.case_path)  # absolute: the run can be re-read from any folder
    meta = {
        "grid": grid.name,
        "fingerprint": grid_fingerprint(problem),
        "obs_size": obs_size,
        "n_actions": n_actions,
        "algo": cfg.algo.name + ("_bc" if bc_data is not None else ""),
        "seed": int(cfg.seed),
        "action_mode": cfg.env.action_mode,
    }
    return Setup(
        grid,
        problem,
        test,
        env_fn,
        make_learner(cfg, obs_size, n_actions, obs_stats, projection, problem),
        make_replay_buffer(cfg.buffer, cfg.optim.batch_size),
        meta,
        config,
        bc_data,
    )


def bc_split(cfg: DictConfig, problem: ControlProblem) -> TensorDict | None:
    """The train split of ``bc.dataset`` (None without one), checked for this grid and for oracle labels."""
    path = OmegaConf.select(cfg, "bc.dataset")
    if not path:
        return None
    train_split, _, meta = load_dataset(path)
    if meta.get("fingerprint") != grid_fingerprint(problem):
        raise CheckpointMismatchError(
            f"config bc.dataset={path!r}: made for fingerprint {meta.get('fingerprint')}, "
            f"grid {problem.grid.name} has {grid_fingerprint(problem)}"
        )
    labelled_rows(train_split, f"config bc.dataset={path!r}")
    return train_split


def attach_demonstrations(cfg: DictConfig, setup: Setup) -> tuple[torch.Tensor, torch.Tensor]:
    """The oracle's labels of ``bc.dataset`` as (observations, actions), handed to the learner's ``bc.weight``
    term (again on resume)."""
    demos = oracle_demonstrations(
        setup.problem, setup.bc_data, cfg.env.action_mode, name=f"config bc.dataset={cfg.bc.dataset!r}"
    )
    learner = setup.learner
    learner.demonstrations, learner.bc_weight = demos, float(cfg.bc.weight)
    learner.bc_batch_size = int(cfg.bc.batch_size)
    return demos


def warm_start(cfg: DictConfig, setup: Setup, demos: tuple[torch.Tensor, torch.Tensor]) -> dict:
    """Fit the actor to the demonstrations and restart the actor's average from it."""
    obs, actions = demos
    stats = pretrain_actor(
        setup.learner.actor,
        obs,
        actions,
        epochs=int(cfg.bc.epochs),
        batch_size=int(cfg.bc.batch_size),
        lr=float(cfg.bc.lr),
        seed=int(cfg.seed),
    )
    if setup.learner.average is not None:
        setup.learner.average.reset()
    setup.learner.actor_delay = int(cfg.bc.critic_warmup_updates)
    print(
        f"behaviour cloning on {stats['rows']} oracle labels: action MSE {stats['mse_before']:.4f} -> "
        f"{stats['mse_after']:.4f} in {stats['seconds']:.0f} s"
    )
    return {"dataset": str(cfg.bc.dataset), **stats}


def restore(setup: Setup, resume: dict, path: Path) -> Progress:
    """Load a checkpoint's learner, buffer and progress into ``setup`` (layout-checked)."""
    meta = setup.meta
    check_layout(path, resume["meta"], meta["fingerprint"], meta["obs_size"], meta["n_actions"], target="this run")
    if resume["meta"].get("action_mode", "reserve_share") != meta["action_mode"]:
        raise CheckpointMismatchError(
            f"{path}: made with env.action_mode={resume['meta'].get('action_mode', 'reserve_share')!r}, "
            f"this run has {meta['action_mode']!r}"
        )
    setup.learner.load_state_dict(resume["learner"])
    load_buffer_state(setup.buffer, resume["buffer"])
    print(f"resumed from {path} at {resume['progress']['frames']} env steps")
    return Progress(**resume["progress"])


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """Train one agent; returns the final evaluation (Table II row) and writes logs/checkpoints in run_dir."""
    validate_config(cfg)
    run_dir = Path(run_dir)
    resume = read_resume_state(run_dir / CHECKPOINT)
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))
    torch.set_num_threads(int(cfg.torch_threads))
    run_dir.mkdir(parents=True, exist_ok=True)
    setup = make_setup(cfg)
    learner, buffer = setup.learner, setup.buffer
    progress = restore(setup, resume, run_dir / CHECKPOINT) if resume is not None else Progress()
    if setup.bc_data is not None:
        demos = attach_demonstrations(cfg, setup)
        if resume is None:
            progress.bc = warm_start(cfg, setup, demos)
    total = int(cfg.collector.total_frames)
    # random actions would only add overflows to a cloned policy's first experience
    warmup_frames = 0 if setup.bc_data is not None else int(cfg.collector.init_random_frames)
    random_frames = max(warmup_frames - progress.frames, 0)
    model = greedy_model(cfg, setup)  # built before any env step: a grid it cannot serve is refused now
    policy = learner.actor
    if cfg.algo.get("safe_exploration", "none") == "dc":  # the screen draws the warm-up's random actions too
        policy = exploration_policy(cfg, setup, random_frames)
        random_frames = 0
    collector = make_collector(
        setup.env_fn,
        policy,
        cfg.collector,
        total_frames=max(total - progress.frames, 0),
        init_random_frames=random_frames,
        snapshot_state=resume.get("env") if resume else None,
        worker_env=partial(WorkerEnvFactory, setup.grid, cfg.env, setup.env_fn.keywords.get("dataset")),
        seed=int(cfg.seed),
        start_frame=progress.frames,
    )
    if resume is not None:  # after the collector's first reset, as in the uninterrupted run
        torch.set_rng_state(resume["torch_rng"])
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
        bar.update(progress.collect(batch, buffer, learner.loss, cfg.algo.cost_estimate, learner.projection))
        if len(buffer) >= int(cfg.optim.batch_size) and progress.frames >= warmup_frames:
            learner.optim.param_groups[0]["lr"] = annealed_lr(cfg, progress.frames, time.perf_counter() - start)
            for _ in range(max(1, int(round(float(cfg.optim.utd_ratio) * batch.numel())))):
                out = learner.update(buffer.sample())
            last = {k: float(out[k]) for k in ("loss_actor", "loss_qvalue", "loss_cost_qvalue", "alpha", "lagrange")}
        collector.update_policy_weights_()
        if progress.frames >= next_eval or progress.frames >= total:
            next_eval += every
            row = evaluation_row(cfg, setup, progress, last, time.perf_counter() - start)
            progress.history.append(row)
            log.write(row)
            bar.set_postfix(success=f"{row['eval_success_rate']:.3f}", lam=f"{row['lagrange']:.3f}")
            checkpoint(run_dir, setup, progress, collector)
            setup.problem.engine.reset_solvers()  # what follows depends on the checkpoint only, resumed or not
            if progress.complete(cfg):
                break
    bar.close()
    if int(cfg.algo.get("greedy_updates") or 0) > 0 and progress.greedy is None:
        save_policy(run_dir / POLICY_BEFORE_GREEDY_FILE, setup.learner.policy, setup.meta, setup.config)
        progress.greedy = greedy_improvement(cfg, setup, model)
        checkpoint(run_dir, setup, progress, collector)
    collector.shutdown()
    log.close()
    return finish(cfg, run_dir, setup, progress, start)


def exploration_policy(cfg: DictConfig, setup: Setup, random_frames: int) -> ScreenedExploration:
    """``algo.safe_exploration=dc``: the live actor behind the DC screen; each collector worker draws its share
    of the ``random_frames`` warm-up rows uniformly."""
    workers = 1 if cfg.collector.get("backend", "single") == "single" else int(cfg.collector.num_workers)
    return ScreenedExploration(
        setup.learner.actor,
        ActionConsequences(setup.problem, cfg.env.action_mode),
        setup.meta["n_actions"],
        candidates=int(cfg.algo.screen_candidates),
        margin=float(cfg.algo.screen_margin),
        random_rows=-(-random_frames // workers),
        uniform=int(cfg.algo.screen_uniform),
        teach_loading=cfg.algo.screen_teach_loading,
        e3=float(cfg.env.reward.e3),
    )


def checkpoint(run_dir: Path, setup: Setup, progress: Progress, collector) -> None:
    """Everything a killed run continues from, written atomically."""
    save_checkpoint(
        run_dir / CHECKPOINT,
        {
            "learner": setup.learner.state_dict(),
            "progress": vars(progress),
            "torch_rng": torch.get_rng_state(),
            "env": collector_snapshot_state(collector),
            "meta": setup.meta,
            "config": setup.config,
            "buffer": buffer_state(setup.buffer, keep_data=bool(setup.config["checkpoint"]["save_buffer"])),
        },
    )


def validation_split(cfg: DictConfig, setup: Setup) -> TensorDict:
    """``algo.greedy_validation`` snapshots of the training distribution drawn with their own seed (neither the
    test split's nor the run's), cached beside the test split: what the greedy improvement is checked on."""
    n, seed = int(cfg.algo.greedy_validation), 1_000_000 + int(cfg.seed)
    out = Path(cfg.dataset.cache_dir) / f"{setup.grid.name}_val{n}_s{seed}"
    config = DatasetConfig(
        n_snapshots=n + 1,
        test_size=n,
        seed=seed,
        oracle=False,
        n_workers=1,
        freq_tolerance_hz=float(cfg.env.freq_tolerance_hz),
    )
    return cached_split(setup.grid, out, config, grid_fingerprint(setup.problem))[1]


def greedy_model(cfg: DictConfig, setup: Setup) -> Callable[[TensorDict, torch.Tensor], torch.Tensor] | None:
    """``algo.greedy_objective`` dc / critics_dc: the DC model's term of the greedy objective (``DCObjective`` of
    the replay batch's raw observations and the actor's action); None with ``critics`` or no greedy step."""
    if int(cfg.algo.greedy_updates) == 0 or cfg.algo.greedy_objective == "critics":
        return None
    dc = DCObjective(
        ActionConsequences(setup.problem, cfg.env.action_mode),
        e2=float(cfg.env.reward.e2),
        margin=float(cfg.algo.greedy_dc_margin),
        penalty=float(cfg.algo.greedy_dc_penalty),
        freq_tolerance_hz=setup.problem.freq_tolerance_hz,
        freq_margin=None if cfg.algo.greedy_dc_freq_margin is None else float(cfg.algo.greedy_dc_freq_margin),
    )
    return lambda batch, action: dc(batch.get("observation"), action)


def greedy_improvement(cfg: DictConfig, setup: Setup, model=None) -> dict:
    """Deterministic improvement of the evaluated policy on the final critics (beyond the paper): Adam steps
    on ``SACLagrangianLoss.greedy_actor_loss`` over replay batches, ``algo.greedy_updates`` in all, in
    ``algo.greedy_checks`` rounds, each checked on a validation split (``validation_split``). A round is kept
    while the policy solves at least as many validation snapshots as before the first and at lower losses;
    the first round that solves fewer ends it, and the policy returns to the last kept round. SSAC weighs its
    cost critic in by ``algo.greedy_cost_weight`` and, up to ``algo.greedy_retries`` times, takes a round that
    solves fewer again from its start with four times the weight; plain SAC keeps its own objective (weight 0).
    ``model`` (``greedy_model``) adds the DC model's term; with ``algo.greedy_objective=dc`` it stands in for the
    reward critics. ``updates`` counts every step taken, undone ones included; ``updates_kept`` those in the
    returned policy."""
    learner, n, rounds = setup.learner, int(cfg.algo.greedy_updates), int(cfg.algo.greedy_checks)
    if len(setup.buffer) < int(cfg.optim.batch_size):
        raise ConfigError(
            f"config algo.greedy_updates={n}: the replay buffer holds {len(setup.buffer)} transitions, fewer than "
            f"a batch (a run resumed from a checkpoint saved with checkpoint.save_buffer=false)"
        )
    weight = float(cfg.algo.greedy_cost_weight) if cfg.algo.safe else 0.0
    reward_critic = cfg.algo.greedy_objective != "dc"
    policy, validation = learner.policy, validation_split(cfg, setup)
    # the replay buffer holds projected observations where there is a projection: train the layers after it
    actor = after_projection(policy) if learner.projection is not None else policy

    def check() -> tuple[float, float]:
        result = evaluate_policy(policy, setup.grid, setup.problem, validation, cfg.env)
        return result["success_rate"], result["mean_loss_mw"]

    params = list(policy.parameters())
    grad_before = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    optim = torch.optim.Adam(params, lr=float(cfg.algo.greedy_lr))
    probe = setup.buffer.sample()
    with torch.no_grad():
        objective_before = -float(learner.loss.greedy_actor_loss(actor, probe, weight, model, reward_critic))
    success_before, loss_before = check()
    kept, best_loss, best_state, done, applied = 0, loss_before, copy.deepcopy(policy.state_dict()), 0, 0
    retries, cost_weight, r = (int(cfg.algo.greedy_retries) if weight > 0 else 0), weight, 0
    while r < rounds:
        start = copy.deepcopy(policy.state_dict()), copy.deepcopy(optim.state_dict())
        steps = n // rounds + (1 if r < n % rounds else 0)
        for _ in range(steps):
            loss = learner.loss.greedy_actor_loss(actor, setup.buffer.sample(), cost_weight, model, reward_critic)
            optim.zero_grad()
            loss.backward()
            optim.step()
        done, applied = done + steps, applied + steps
        success, mean_loss = check()
        print(f"greedy round {r + 1}: cost weight {cost_weight:g}, validation {success:.4f} solved, {mean_loss:.2f} MW")
        if success < success_before:
            if retries == 0:
                break
            # SSAC: undo the round and take it again with its cost critic weighing four times as much
            retries, cost_weight, applied = retries - 1, 4.0 * cost_weight, applied - steps
            policy.load_state_dict(start[0])
            optim.load_state_dict(start[1])
            continue
        if mean_loss < best_loss:
            kept, best_loss, best_state = applied, mean_loss, copy.deepcopy(policy.state_dict())
        r += 1
    policy.load_state_dict(best_state)
    for p, flag in zip(params, grad_before):
        p.requires_grad_(flag)
    with torch.no_grad():
        objective_after = -float(learner.loss.greedy_actor_loss(actor, probe, weight, model, reward_critic))
    print(
        f"greedy improvement: {kept} of {done} updates kept, objective {objective_before:.4f} -> "
        f"{objective_after:.4f}, validation losses {loss_before:.2f} -> {best_loss:.2f} MW"
    )
    return {
        "updates": done,
        "updates_kept": kept,
        "objective": str(cfg.algo.greedy_objective),
        "cost_weight": weight,
        "cost_weight_final": cost_weight,
        "objective_before": objective_before,
        "objective_after": objective_after,
        "validation_snapshots": int(validation.batch_size[0]),
        "validation_success_rate": success_before,
        "validation_loss_mw_before": loss_before,
        "validation_loss_mw_after": best_loss,
    }


def collector_snapshot_state(collector) -> dict | None:
    """The training env's snapshot stream (see ``FrequencyControlEnv.snapshot_state``); None for
    multi-process collectors, whose envs live in other processes (their resume redraws snapshots)."""
    env = getattr(collector, "env", None)
    base = getattr(env, "base_env", None)
    return base.snapshot_state() if base is not None and hasattr(base, "snapshot_state") else None


def finish(cfg, run_dir: Path, setup: Setup, progress: Progress, start: float) -> dict:
    """The final evaluation on the whole test split, written with the policy into the run folder."""
    policy = setup.learner.policy
    final = evaluate_policy(policy, setup.grid, setup.problem, setup.test, cfg.env)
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
        greedy=progress.greedy,
        train_seconds=progress.history[-1]["seconds"] if progress.history else time.perf_counter() - start,
    )
    np.savez(run_dir / "eval_per_snapshot.npz", **final.pop("per_snapshot"))
    save_policy(run_dir / POLICY_FILE, policy, setup.meta, setup.config)
    (run_dir / "result.json").write_text(json.dumps(final, indent=2))
    return final
