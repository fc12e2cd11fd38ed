"""The train recipe's config: validation before any work, the grid it names, the learning-rate schedule."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from gridrl.envs.action_modes import ACTION_MODES
from gridrl.envs.features import CRITIC_FEATURES, GREEDY_OBJECTIVES
from gridrl.envs.transforms import (
    C_SYS_KEYS,
    C_SYS_MARGIN,
    REWARD_VARIANTS,
    SHED_WEIGHT,
    max_shed_mw,
    nominal_c_sys,
    safe_reward_floor,
)
from gridrl.errors import InputError
from gridrl.grid import Grid, build_grid
from gridrl.grid.overlay import bundled_overlay
from gridrl.objectives.sac_lagrangian import COST_ESTIMATES, LAGRANGE_UPDATERS
from gridrl.training.builders import ACTIVATIONS, COLLECTOR_BACKENDS
from gridrl.training.checkpoint import POLICY_FILE
from gridrl.training.exploration import SAFE_EXPLORATION


class ConfigError(InputError):
    """A config value that would fail later in a run; the message names the key."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_integer(cfg, key: str, low: int | None = None) -> None:
    value = OmegaConf.select(cfg, key)
    if not isinstance(value, int) or isinstance(value, bool) or (low is not None and value < low):
        raise ConfigError(f"config {key}={value!r}: must be an integer" + (f" >= {low}" if low is not None else ""))


def check_number(
    cfg,
    key: str,
    low: float | None = None,
    high: float | None = None,
    *,
    open_low: bool = False,
    open_high: bool = False,
    optional: bool = False,
) -> None:
    """``key`` holds a finite number in [low, high] (``open_*``: the bound excluded); None allowed if ``optional``."""
    value = OmegaConf.select(cfg, key)
    if value is None and optional:
        return
    bad = not _is_number(value)
    if not bad and low is not None:
        bad = value <= low if open_low else value < low
    if not bad and high is not None:
        bad = value >= high if open_high else value > high
    if bad:
        lo = "" if low is None else f"{'>' if open_low else '>='} {low}"
        hi = "" if high is None else f"{'<' if open_high else '<='} {high}"
        rule = " and ".join(r for r in (lo, hi) if r)
        raise ConfigError(
            f"config {key}={value!r}: must be a finite number{' ' + rule if rule else ''}"
            + (" or null" if optional else "")
        )


def check_choice(cfg, key: str, allowed) -> None:
    if OmegaConf.select(cfg, key) not in allowed:
        raise ConfigError(f"config {key}={OmegaConf.select(cfg, key)!r}: must be one of {list(allowed)}")


def complete_config(cfg: DictConfig) -> None:
    """Give a config composed without an ``exploration`` or ``greedy`` choice (an algo or grid with no file of its
    own in conf/exploration/ or conf/greedy/) the plain ones: the paper's exploration, no greedy step."""
    with open_dict(cfg):
        if OmegaConf.select(cfg, "exploration") is None:
            cfg.exploration = {"name": "none"}
        if OmegaConf.select(cfg, "greedy") is None:
            cfg.greedy = {"objective": "none"}


def exploration_name(cfg: DictConfig) -> str:
    """The run's exploration (``SAFE_EXPLORATION``: none, or dc for the DC screen); runs made before the exploration
    group recorded it as ``algo.safe_exploration``."""
    legacy = OmegaConf.select(cfg, "algo.safe_exploration")
    return str(OmegaConf.select(cfg, "exploration.name") or legacy or "none")


def validate_exploration(cfg: DictConfig) -> None:
    """The ``exploration`` group's keys (conf/exploration/)."""
    check_choice(cfg, "exploration.name", SAFE_EXPLORATION)
    if cfg.exploration.name != "dc":
        return
    check_integer(cfg, "exploration.candidates", low=1)
    check_integer(cfg, "exploration.uniform", low=0)
    check_number(cfg, "exploration.margin", low=0, high=1, open_low=True)
    check_number(cfg, "exploration.teach_loading", low=1, optional=True)
    if cfg.exploration.teach_loading is not None and cfg.env.max_steps > 1:
        raise ConfigError(
            f"config exploration.teach_loading={cfg.exploration.teach_loading}: the rejected draws' transitions "
            f"need one-step episodes (env.max_steps={cfg.env.max_steps}); set it to null"
        )


def validate_greedy(cfg: DictConfig) -> None:
    """The ``greedy`` group's keys (conf/greedy/)."""
    check_choice(cfg, "greedy.objective", ("none", *GREEDY_OBJECTIVES))
    if cfg.greedy.objective == "none":
        return
    check_integer(cfg, "greedy.updates", low=1)
    check_number(cfg, "greedy.lr", low=0, open_low=True)
    check_integer(cfg, "greedy.checks", low=1)
    check_integer(cfg, "greedy.retries", low=0)
    check_integer(cfg, "greedy.patience", low=0)
    check_integer(cfg, "greedy.starts_every", low=0)
    check_integer(cfg, "greedy.validation", low=1)
    check_integer(cfg, "greedy.confirm", low=0)
    check_integer(cfg, "greedy.confirm_checks", low=0)
    check_number(cfg, "greedy.cost_weight", low=0)
    check_number(cfg, "greedy.dc_margin", low=0, open_low=True)
    check_number(cfg, "greedy.dc_freq_margin", low=0, open_low=True, optional=True)
    check_number(cfg, "greedy.dc_penalty", low=0)


def validate_config(cfg: DictConfig) -> None:
    """Refuse values that would only fail later in a run, naming the key (Hydra already refuses
    unknown keys and groups). Raises ``ConfigError``."""
    for key in ("seed", "dataset.seed"):
        check_integer(cfg, key, low=0)
    for key in (
        "collector.frames_per_batch",
        "collector.total_frames",
        "optim.batch_size",
        "buffer.size",
        "eval.every_frames",
        "eval.n_snapshots",
        "env.batch_size",
        "env.max_steps",
        "dataset.n_test",
        "dataset.n_workers",
        "torch_threads",
        "collector.num_workers",
    ):
        check_integer(cfg, key, low=1)
    check_integer(cfg, "collector.init_random_frames", low=0)
    validate_collector(cfg)
    check_integer(cfg, "algo.normalize_observation", low=0)
    if OmegaConf.select(cfg, "algo.observation_projection") is not None:
        check_integer(cfg, "algo.observation_projection", low=0)
    if OmegaConf.select(cfg, "algo.critic_features") is not None:
        check_choice(cfg, "algo.critic_features", CRITIC_FEATURES)
    validate_exploration(cfg)
    if cfg.buffer.size < cfg.optim.batch_size:
        raise ConfigError(
            f"config buffer.size={cfg.buffer.size}: smaller than optim.batch_size={cfg.optim.batch_size}, "
            "so no batch could ever be sampled"
        )
    for key in (
        "optim.lr",
        "optim.utd_ratio",
        "env.freq_tolerance_hz",
        "algo.alpha",
        "env.reward.e1",
        "env.reward.e2",
        "env.reward.e3",
        "env.reward.e4",
    ):
        check_number(cfg, key, low=0, open_low=True)
    check_number(cfg, "optim.lr_end", low=0, open_low=True, optional=True)
    check_number(cfg, "algo.lagrange_lr", low=0, open_low=True, optional=True)
    validate_greedy(cfg)
    check_number(cfg, "algo.gamma", low=0, high=1, open_low=True)
    check_number(cfg, "algo.tau", low=0, high=1, open_low=True)
    check_number(cfg, "algo.policy_average_decay", low=0, high=1, open_high=True)
    check_number(cfg, "algo.cost_limit", low=0)
    check_number(cfg, "algo.lagrange_init", low=0)
    check_number(cfg, "algo.lagrange_max", low=0, open_low=True, optional=True)
    check_integer(cfg, "algo.episode_cost_window", low=1)
    check_number(cfg, "env.reward.diverged_reward")
    check_number(cfg, "env.reward.shed_weight", low=0, optional=True)
    check_number(cfg, "time_budget_s", low=0)
    if cfg.algo.target_entropy != "auto":
        check_number(cfg, "algo.target_entropy")
    hidden = OmegaConf.select(cfg, "algo.hidden")
    if not hidden or any(not isinstance(h, int) or isinstance(h, bool) or h < 1 for h in hidden):
        raise ConfigError(f"config algo.hidden={hidden!r}: must be a non-empty list of positive layer widths")
    for key, allowed in {
        "env.reward.variant": REWARD_VARIANTS,
        "env.reward.c_sys": C_SYS_KEYS,
        "algo.lagrange_updater": LAGRANGE_UPDATERS,
        "algo.cost_estimate": COST_ESTIMATES,
        "algo.activation": tuple(ACTIVATIONS),
        "algo.safe": (True, False),
        "algo.value_network": (True, False),
        "algo.fixed_alpha": (True, False),
        "env.action_mode": ACTION_MODES,
        "dataset.oracle": (True, False),
        "dataset.oracle_preset": ("fast", "near_optimal"),
        "dataset.optimum": (True, False),
    }.items():
        check_choice(cfg, key, allowed)
    if cfg.dataset.path and not Path(cfg.dataset.path).exists():
        raise ConfigError(f"config dataset.path={cfg.dataset.path!r}: no such dataset")
    if OmegaConf.select(cfg, "init_from") is not None:
        check_integer(cfg, "init_critic_warmup_updates", low=0)
        init_policy_path(cfg)
    bc_dataset = OmegaConf.select(cfg, "bc.dataset")
    if bc_dataset is not None:
        if not Path(bc_dataset).exists():
            raise ConfigError(f"config bc.dataset={bc_dataset!r}: no such dataset")
        check_integer(cfg, "bc.epochs", low=1)
        check_integer(cfg, "bc.batch_size", low=1)
        check_integer(cfg, "bc.critic_warmup_updates", low=0)
        check_number(cfg, "bc.weight", low=0)
        check_number(cfg, "bc.lr", low=0, open_low=True)


def init_policy_path(cfg: DictConfig) -> Path | None:
    """The policy file ``init_from`` names (None without one); refused in one line where there is none."""
    value = OmegaConf.select(cfg, "init_from")
    if value is None:
        return None
    path = Path(str(value))
    candidates = [path] if path.suffix == ".pt" else [path / POLICY_FILE]
    candidates.append(path / "policies" / f"{cfg.algo.name}_seed{cfg.seed}.pt")
    found = next((p for p in candidates if p.is_file()), None)
    if found is None:
        raise ConfigError(
            f"config init_from={str(value)!r}: no policy file there ({' or '.join(str(p) for p in candidates)})"
        )
    return found


def check_reward_offset(cfg: DictConfig, problem) -> None:
    """Eq. 22's safe branch stays above its unsafe one on ``problem``'s grid (``safe_reward_floor``)."""
    reward = cfg.env.reward
    shed_weight = float(reward.get("shed_weight", SHED_WEIGHT))
    floor = safe_reward_floor(problem, float(reward.e1), float(reward.e2), str(reward.c_sys), shed_weight)
    if floor <= 0:
        c_nominal = nominal_c_sys(problem, str(reward.c_sys))
        shed = max_shed_mw(problem)
        need = float(reward.e1) - floor
        shedding = f" + {shed_weight:g} x {shed:.0f} MW sheddable" if shed else ""
        raise ConfigError(
            f"config env.reward.e1={reward.e1}: on {problem.grid.name} a safe decision would earn "
            f"E1 - C_sys/E2 <= {reward.e1} - ({C_SYS_MARGIN} x {c_nominal:.0f}{shedding})/{reward.e2} <= 0, no more "
            f"than an overflow (eq. 22), so agents would learn to overflow; set env.reward.e1 > {need:.2f} "
            "(or a larger env.reward.e2)"
        )


def validate_collector(cfg: DictConfig) -> None:
    """``collector.backend`` and what it needs: workers that split a batch evenly; for "ray", an
    installed ``ray`` and a reachable ``collector.ray_address`` (else ``RAY_ADDRESS``). Raises ``ConfigError``."""
    backend = OmegaConf.select(cfg, "collector.backend", default="single")
    if backend not in COLLECTOR_BACKENDS:
        raise ConfigError(
            f"config collector.backend={backend!r}: must be one of {list(COLLECTOR_BACKENDS)} "
            "(collector=multisync, collector=ray)"
        )
    workers = int(cfg.collector.num_workers)
    if backend == "single":
        if workers != 1:
            raise ConfigError(
                f"config collector.num_workers={workers}: the single collector steps one env in this process; "
                "collector=multisync or collector=ray run workers"
            )
        return
    per_batch = workers * int(cfg.env.batch_size)
    if int(cfg.collector.frames_per_batch) % per_batch:
        raise ConfigError(
            f"config collector.frames_per_batch={cfg.collector.frames_per_batch}: must be a multiple of "
            f"collector.num_workers x env.batch_size = {per_batch}"
        )
    if backend == "ray":
        from gridrl.scenarios.executors import check_ray

        check_integer(cfg, "collector.cpus_per_worker", low=1)
        address = OmegaConf.select(cfg, "collector.ray_address")
        check_ray(address, "config collector.ray_address", ConfigError, "config collector.backend='ray'")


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


def hydra_overlay_path(group: str = "grid") -> Path | None:
    """The file Hydra composed the ``group`` config from (a user's ``--config-dir`` or the bundled
    overlays), so that an overlay's relative ``case:`` resolves against its own folder; None outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    runtime = HydraConfig.get().runtime
    choice = runtime.choices.get(group)
    if not choice:
        return None
    for source in runtime.config_sources:
        if source.schema == "file":
            candidate = Path(source.path) / group / f"{choice}.yaml"
            if candidate.is_file():
                return candidate
    return bundled_overlay(str(choice))


def grid_from_cfg(grid_cfg: DictConfig | Mapping, overlay_path: Path | None = None) -> Grid:
    """The ``Grid`` a (composed) grid config describes; a relative ``case`` resolves against
    ``overlay_path``'s folder (default: the file Hydra read it from, else the bundled overlay of that name)."""
    data = OmegaConf.to_container(grid_cfg, resolve=True) if isinstance(grid_cfg, DictConfig) else dict(grid_cfg)
    if overlay_path is None:
        overlay_path = hydra_overlay_path() or bundled_overlay(str(data.get("name", "")))
    return build_grid(data, overlay_path=overlay_path)
