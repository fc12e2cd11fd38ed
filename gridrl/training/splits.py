"""The snapshot splits a run reads besides its training stream: the held-out test split (a saved dataset or one
generated with the run's settings and cached) and the greedy step's validation split."""

from __future__ import annotations

import hashlib
import json
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig
from tensordict import TensorDict

from gridrl.grid import ScenarioConfig
from gridrl.scenarios.dataset import (
    DATASET_VERSION,
    DatasetConfig,
    grid_fingerprint,
    load_dataset,
    make_dataset,
    scenario_identity,
)
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.checkpoint import CheckpointMismatchError


def eval_dataset(cfg: DictConfig, grid, problem: ControlProblem | None = None):
    """The held-out snapshots: a saved dataset (``dataset.path``), or generated with the run's settings
    and cached (regenerated when the cached one was made by another dataset version, grid layout or
    settings). With ``problem``, a split made for another grid layout is refused."""
    fingerprint = grid_fingerprint(problem) if problem is not None else None
    config = None
    if cfg.dataset.path:
        out = Path(cfg.dataset.path)
    else:
        out = (
            Path(cfg.dataset.cache_dir)
            / f"{grid.name}_test{cfg.dataset.n_test}_s{cfg.dataset.seed}{_scenario_tag(grid)}"
        )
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


def validation_split(cfg: DictConfig, problem: ControlProblem) -> TensorDict:
    """``greedy.validation`` snapshots of the training distribution drawn with their own seed (neither the
    test split's nor the run's), cached beside the test split: what the greedy improvement is checked on."""
    return _own_split(cfg, problem, "val", int(cfg.greedy.validation), 1_000_000 + int(cfg.seed))


def confirmation_split(cfg: DictConfig, problem: ControlProblem) -> TensorDict:
    """``greedy.confirm`` snapshots of the training distribution drawn with a seed of their own (neither the
    validation split's, the test split's nor the run's), cached beside the test split: what the greedy step's kept
    round is checked on once more."""
    return _own_split(cfg, problem, "confirm", int(cfg.greedy.confirm), 2_000_000 + int(cfg.seed))


def _own_split(cfg: DictConfig, problem: ControlProblem, name: str, n: int, seed: int) -> TensorDict:
    """``n`` snapshots drawn with ``seed``, without oracle labels, cached in ``dataset.cache_dir``."""
    out = Path(cfg.dataset.cache_dir) / f"{problem.grid.name}_{name}{n}_s{seed}{_scenario_tag(problem.grid)}"
    config = DatasetConfig(
        n_snapshots=n + 1,
        test_size=n,
        seed=seed,
        oracle=False,
        n_workers=1,
        freq_tolerance_hz=float(cfg.env.freq_tolerance_hz),
    )
    return cached_split(problem.grid, out, config, grid_fingerprint(problem))[1]


def _scenario_tag(grid) -> str:
    """A cached split's name suffix: empty for the default sampling settings (``ScenarioConfig()``), else a
    hash of the grid's (runs with outages or another load range keep their own splits)."""
    scenario = scenario_identity(grid.scenario)
    if scenario == scenario_identity(ScenarioConfig()):
        return ""
    return "_sc" + hashlib.sha256(json.dumps(scenario).encode()).hexdigest()[:8]


def cached_split(grid, out: Path, config: DatasetConfig | None, fingerprint: str | None):
    """``load_dataset(out)``, made first with ``config`` (None: a saved dataset, used as it is) where the
    cached one is missing or was made by another dataset version, grid layout or settings. Runs started
    together (a sweep) make a shared split one at a time: the others wait, then read it."""
    if config is not None:
        with _making(out):
            if not _cache_is_current(grid, out, config, fingerprint):
                make_dataset(grid, config, out_dir=out, progress=False, restart=True)
    return load_dataset(out)


@contextmanager
def _making(out: Path):
    """An exclusive lock on ``<out>.lock`` while a cached split is checked and made (POSIX advisory locks;
    without them, where ``fcntl`` is missing, no lock)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_name(out.name + ".lock"), "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _cache_is_current(grid, out: Path, config: DatasetConfig, fingerprint: str | None) -> bool:
    meta_file = out / "meta.json"
    if not meta_file.is_file():
        return False
    meta = json.loads(meta_file.read_text())
    wanted = config.identity()  # every key that makes a dataset (not the worker or thread counts)
    made = {k: meta.get("config", {}).get(k) for k in wanted}
    return (
        meta.get("version") == DATASET_VERSION
        and made == wanted
        and meta.get("scenario") == scenario_identity(grid.scenario)
        and (fingerprint is None or meta.get("fingerprint") == fingerprint)
    )
