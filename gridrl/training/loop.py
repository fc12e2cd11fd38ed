"""The SSAC training loop: collector -> replay buffer -> SACLagrangianLoss, with periodic deterministic
evaluation on held-out snapshots, CSV + TensorBoard logs, and atomic checkpoints that a killed run
resumes from."""
from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from gridrl.grid import build_grid
from gridrl.grid.overlay import REPO_CONF
from gridrl.scenarios.dataset import DatasetConfig, grid_fingerprint, load_dataset, make_dataset
from gridrl.scenarios.problem import ControlProblem
from gridrl.envs.transforms import C_SYS_KEYS, REWARD_VARIANTS
from gridrl.objectives.sac_lagrangian import COST_ESTIMATES, LAGRANGE_UPDATERS
from gridrl.training.builders import (ACTIVATIONS, TRANSITION_KEYS, PolicyAverage, make_collector, make_loss, make_replay_buffer, make_train_env,
                                     observation_statistics)
from gridrl.training.evaluation import decision_time_ms, evaluate_policy, hardware

CHECKPOINT = "checkpoint.pt"


class CheckpointMismatchError(ValueError):
    """A checkpoint made for another grid, monitored set or observation layout."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` with torch.save to a temporary file, then rename it over ``path`` (atomic)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def save_policy(path: Path, actor, meta: dict, config: dict) -> None:
    """The trained actor with its grid/layout ``meta`` and run ``config`` (what ``gridrl.deploy.load_policy`` reads)."""
    save_checkpoint(Path(path), {"actor": actor.state_dict(), "meta": meta, "config": config})


def check_layout(path: Path, meta: dict, fingerprint: str, obs_size: int, n_actions: int, target: str) -> None:
    """Refuse a checkpoint or policy whose ``meta`` was made for another grid or observation layout."""
    if meta.get("fingerprint") != fingerprint or meta.get("obs_size") != obs_size or meta.get("n_actions") != n_actions:
        raise CheckpointMismatchError(
            f"{path}: made for grid {meta.get('grid')!r} (fingerprint {meta.get('fingerprint')}, observation size "
            f"{meta.get('obs_size')}, {meta.get('n_actions')} actions), not for {target} (fingerprint {fingerprint}, "
            f"observation size {obs_size}, {n_actions} actions)")


def load_checkpoint(path: Path, fingerprint: str, obs_size: int, n_actions: int) -> dict:
    state = torch.load(path, map_location="cpu", weights_only=False)
    check_layout(path, state.get("meta", {}), fingerprint, obs_size, n_actions, target="this run")
    return state


def grid_from_cfg(grid_cfg: DictConfig):
    return build_grid(OmegaConf.to_container(grid_cfg, resolve=True), overlay_path=REPO_CONF / f"{grid_cfg.name}.yaml")


def eval_dataset(cfg: DictConfig, grid):
    """The held-out snapshots: a saved dataset, or generated (with oracle labels) and cached."""
    if cfg.dataset.path:
        _, test, meta = load_dataset(cfg.dataset.path)
        return test, meta
    out = Path(cfg.dataset.cache_dir) / f"{grid.name}_test{cfg.dataset.n_test}_s{cfg.dataset.seed}"
    if (out / "meta.json").is_file():
        _, test, meta = load_dataset(out)
        return test, meta
    config = DatasetConfig(n_snapshots=int(cfg.dataset.n_test) + 1, test_size=int(cfg.dataset.n_test),
                           seed=int(cfg.dataset.seed), oracle=bool(cfg.dataset.oracle), n_workers=int(cfg.dataset.n_workers),
                           freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    _, test, meta = make_dataset(grid, config, out_dir=out, progress=False)
    return load_dataset(out)[1], meta


def initial_observations(env, n: int, seed: int) -> torch.Tensor:
    """(>= n, obs_size) observations right after reset (the states every episode starts from),
    drawn by ``env`` with its own ``seed``."""
    env.set_seed(seed)
    rows = []
    while sum(r.shape[0] for r in rows) < n:
        rows.append(env.reset()["observation"].reshape(-1, env.base_env.observation_size()))
    return torch.cat(rows)


def annealed_lr(cfg: DictConfig, frames: int, seconds: float) -> float:
    """Network learning rate: linear from ``optim.lr`` to ``optim.lr_end`` (None: constant) over the
    run, whose progress is the larger of frames / total_frames and seconds / time_budget_s."""
    lr, lr_end = float(cfg.optim.lr), cfg.optim.get("lr_end")
    if lr_end is None:
        return lr
    progress = frames / max(int(cfg.collector.total_frames), 1)
    if float(cfg.time_budget_s) > 0:
        progress = max(progress, seconds / float(cfg.time_budget_s))
    return lr + (float(lr_end) - lr) * min(progress, 1.0)


def validate_config(cfg: DictConfig) -> None:
    """Refuse values that would only fail later in a run, naming the key (Hydra already refuses
    unknown keys and groups)."""
    positive = ["collector.frames_per_batch", "collector.total_frames", "optim.batch_size", "optim.lr",
                "buffer.size", "eval.every_frames", "eval.n_snapshots", "env.batch_size", "env.max_steps",
                "env.freq_tolerance_hz", "dataset.n_test"]
    for key in positive:
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"config {key}={value!r}: must be a positive number")
    if float(cfg.optim.utd_ratio) <= 0:
        raise ValueError(f"config optim.utd_ratio={cfg.optim.utd_ratio!r}: must be positive")
    choices = {"env.reward.variant": REWARD_VARIANTS, "env.reward.c_sys": C_SYS_KEYS,
               "algo.lagrange_updater": LAGRANGE_UPDATERS, "algo.cost_estimate": COST_ESTIMATES,
               "algo.activation": tuple(ACTIVATIONS)}
    for key, allowed in choices.items():
        if OmegaConf.select(cfg, key) not in allowed:
            raise ValueError(f"config {key}={OmegaConf.select(cfg, key)!r}: must be one of {list(allowed)}")
    if cfg.dataset.path and not Path(cfg.dataset.path).exists():
        raise FileNotFoundError(f"config dataset.path={cfg.dataset.path!r}: no such dataset")


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """Train one agent; returns the final evaluation (Table II row) and writes logs/checkpoints in run_dir."""
    validate_config(cfg)
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))
    torch.set_num_threads(int(cfg.torch_threads))
    run_dir.mkdir(parents=True, exist_ok=True)
    grid = grid_from_cfg(cfg.grid)
    problem = ControlProblem(grid, freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    test, test_meta = eval_dataset(cfg, grid)
    fingerprint = grid_fingerprint(problem)
    if test_meta.get("fingerprint") != fingerprint:
        raise CheckpointMismatchError(f"dataset {cfg.dataset.path}: made for fingerprint {test_meta.get('fingerprint')}, "
                                      f"grid {grid.name} has {fingerprint}")
    train_data = None
    if cfg.dataset.path and cfg.dataset.train_from_dataset:
        train_data = load_dataset(cfg.dataset.path)[0]

    def env_fn():
        return make_train_env(grid, problem, cfg.env, dataset=train_data, seed=int(cfg.seed))

    probe_env = env_fn()
    obs_size = probe_env.base_env.observation_size()
    n_actions = probe_env.base_env.n_actions
    obs_stats = None
    if cfg.algo.normalize_observation:
        obs_stats = observation_statistics(initial_observations(probe_env, int(cfg.algo.normalize_observation),
                                                                  seed=int(cfg.seed) + 1_000_003))
    actor, loss, target_updater = make_loss(cfg.algo, obs_size, n_actions, horizon=int(cfg.env.max_steps),
                                            obs_stats=obs_stats)
    decay = float(cfg.algo.get("policy_average_decay") or 0.0)
    average = PolicyAverage(actor, decay) if decay > 0 else None
    policy = average.actor if average is not None else actor  # what is evaluated and saved
    optim = torch.optim.Adam(loss.optimizer_param_groups(), lr=float(cfg.optim.lr))
    buffer = make_replay_buffer(cfg.buffer, cfg.optim.batch_size)
    meta = {"grid": grid.name, "fingerprint": fingerprint, "obs_size": obs_size, "n_actions": n_actions,
            "algo": cfg.algo.name, "seed": int(cfg.seed)}

    ckpt_path = run_dir / CHECKPOINT
    frames, history = 0, []
    if ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, fingerprint, obs_size, n_actions)
        loss.load_state_dict(state["loss"])
        optim.load_state_dict(state["optim"])
        target_updater.init_ = True
        if average is not None and state.get("policy_average") is not None:
            average.actor.load_state_dict(state["policy_average"])
        if state.get("buffer") is not None:
            buffer.extend(state["buffer"])
        frames, history = state["frames"], state["history"]
        torch.set_rng_state(state["torch_rng"])
        print(f"resumed from {ckpt_path} at {frames} env steps")

    total = int(cfg.collector.total_frames)
    remaining = max(total - frames, 0)
    collector = make_collector(env_fn, actor, cfg.collector, total_frames=remaining,
                               init_random_frames=max(int(cfg.collector.init_random_frames) - frames, 0))
    log_fields = ["frames", "eval_success_rate", "eval_return", "eval_cost", "eval_unsolved_frequency",
                  "eval_unsolved_flows", "train_cost_cumulative", "lagrange", "lr", "loss_actor", "loss_qvalue",
                  "loss_cost_qvalue", "alpha", "seconds"]
    csv_path = run_dir / "progress.csv"
    new_csv = not csv_path.is_file()
    csv_file = open(csv_path, "a", newline="")
    writer = csv.DictWriter(csv_file, fieldnames=log_fields)
    if new_csv:
        writer.writeheader()
    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run_dir / "tensorboard"))
    train_cost = history[-1]["train_cost_cumulative"] if history else 0.0
    dropped = 0
    start = time.perf_counter() - (history[-1]["seconds"] if history else 0.0)
    next_eval = (frames // int(cfg.eval.every_frames) + 1) * int(cfg.eval.every_frames)
    bar = tqdm(total=total, initial=frames, desc=f"{cfg.algo.name} seed {cfg.seed}", unit="step", disable=not cfg.progress)
    last_losses: dict = {}
    utd = float(cfg.optim.utd_ratio)
    for batch in collector:
        batch = batch.reshape(-1)
        frames += batch.numel()
        bar.update(batch.numel())
        transitions = batch.select(*TRANSITION_KEYS)
        finite = torch.ones(transitions.batch_size[0], dtype=torch.bool)
        for value in transitions.values(True, True):
            if value.is_floating_point():
                finite &= torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)
        dropped += int((~finite).sum())
        buffer.extend(transitions[finite])
        train_cost += float(batch["next", "cost"][batch["next", "done"]].sum())
        finished = batch["next", "done"].squeeze(-1)
        if cfg.algo.cost_estimate == "episodes" and finished.any():
            loss.record_episode_costs(batch["next", "episode_cost"][finished])
        if len(buffer) >= int(cfg.optim.batch_size) and frames >= int(cfg.collector.init_random_frames):
            optim.param_groups[0]["lr"] = annealed_lr(cfg, frames, time.perf_counter() - start)
            for _ in range(max(1, int(round(utd * batch.numel())))):
                sample = buffer.sample()
                out = loss(sample)
                total_loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                optim.zero_grad()
                total_loss.backward()
                optim.step()
                loss.project_lagrange_()
                target_updater.step()
                if average is not None:
                    average.update()
            last_losses = {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_cost_qvalue", "alpha", "lagrange")}
        collector.update_policy_weights_()
        if frames >= next_eval or frames >= total:
            next_eval += int(cfg.eval.every_frames)
            ev = evaluate_policy(policy, grid, problem, test, cfg.env, max_snapshots=int(cfg.eval.n_snapshots))
            row = {"frames": frames, "eval_success_rate": ev["success_rate"], "eval_return": ev["mean_return"],
                   "eval_cost": ev["mean_cost"], "eval_unsolved_frequency": ev["unsolved_frequency"],
                   "eval_unsolved_flows": ev["unsolved_flows"], "train_cost_cumulative": train_cost,
                   "lagrange": last_losses.get("lagrange", float(loss.lagrange)), "lr": optim.param_groups[0]["lr"],
                   "loss_actor": last_losses.get("loss_actor"),
                   "loss_qvalue": last_losses.get("loss_qvalue"), "loss_cost_qvalue": last_losses.get("loss_cost_qvalue"),
                   "alpha": last_losses.get("alpha"), "seconds": time.perf_counter() - start}
            history.append(row)
            writer.writerow(row)
            csv_file.flush()
            for key, value in row.items():
                if key != "frames" and value is not None:
                    tb.add_scalar(key, value, frames)
            bar.set_postfix(success=f"{ev['success_rate']:.3f}", ret=f"{ev['mean_return']:.2f}", lam=f"{row['lagrange']:.3f}")
            save_checkpoint(ckpt_path, {"loss": loss.state_dict(), "optim": optim.state_dict(), "frames": frames,
                                        "history": history, "torch_rng": torch.get_rng_state(), "meta": meta,
                                        "policy_average": average.actor.state_dict() if average is not None else None,
                                        "config": OmegaConf.to_container(cfg, resolve=True),
                                        "buffer": buffer[:] if cfg.checkpoint.save_buffer and len(buffer) else None})
            if float(cfg.time_budget_s) > 0 and row["seconds"] > float(cfg.time_budget_s):
                break
    bar.close()
    collector.shutdown()
    csv_file.close()
    tb.close()
    final = evaluate_policy(policy, grid, problem, test, cfg.env)
    final["mean_decision_ms"] = decision_time_ms(policy, torch.as_tensor(np.zeros((1, obs_size), np.float32)))
    final["hardware"] = hardware()
    final["seed"] = int(cfg.seed)
    final["algo"] = cfg.algo.name
    final["train_cost_cumulative"] = train_cost
    final["train_frames"] = frames
    final["train_seconds"] = history[-1]["seconds"] if history else time.perf_counter() - start
    final["dropped_nonfinite_transitions"] = dropped
    per = final.pop("per_snapshot")
    np.savez(run_dir / "eval_per_snapshot.npz", **per)
    save_policy(run_dir / "policy.pt", policy, meta, OmegaConf.to_container(cfg, resolve=True))
    (run_dir / "result.json").write_text(json.dumps(final, indent=2))
    return final


def table_ii(rows: list[dict]) -> str:
    """Markdown table in the form of the paper's Table II."""
    lines = ["| Agent | Algo | Seed | Total cases | Unsolved w.r.t. freq. | Unsolved w.r.t. flows | Success rate (%) | Avg. decision time (ms) |",
             "|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        lines.append(f"| {i} | {r['algo']} | {r['seed']} | {r['total_cases']} | {r['unsolved_frequency']} | "
                     f"{r['unsolved_flows']} | {100 * r['success_rate']:.2f} | {r['mean_decision_ms']:.3f} |")
    return "\n".join(lines)
