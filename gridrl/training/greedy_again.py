"""The greedy step of a finished run taken again with other greedy settings, into a new run folder: its final
checkpoint (replay buffer, critics, the actors kept for the step's start) and its policy from before the greedy
step, so that the step's settings can be tried without collecting again (``recipes/greedy.py``)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from gridrl.training.checkpoint import CHECKPOINT, POLICY_BEFORE_GREEDY_FILE, POLICY_FILE
from gridrl.training.config import ConfigError, complete_config, validate_config
from gridrl.training.greedy import greedy_enabled, greedy_improvement, greedy_model
from gridrl.training.loop import finish, seed_process
from gridrl.training.policy_file import read_policy_file
from gridrl.training.run_state import ResumePoint
from gridrl.training.setup import make_setup

#: what the new run folder takes over from the finished run, as it is (its collection's record)
COPIED = ("progress.csv", POLICY_BEFORE_GREEDY_FILE, ".hydra")


def greedy_again(run_dir: str | Path, out_dir: str | Path, greedy: DictConfig, command: str | None = None) -> dict:
    """Take the greedy step of the finished run ``run_dir`` again with the ``greedy`` settings (a conf/greedy/
    group) into ``out_dir``: ``policy.pt``, ``result.json`` (its ``greedy_from``: the run and ``command``) and
    ``eval_per_snapshot.npz`` on the run's test split, beside the run's ``COPIED`` files. ``run_dir`` is left as it
    is; ``out_dir`` keeps no checkpoint (take the step again from ``run_dir``). Returns the final evaluation."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    for name in (CHECKPOINT, POLICY_BEFORE_GREEDY_FILE):
        if not (run_dir / name).is_file():
            raise FileNotFoundError(f"{run_dir / name}: not found (a finished run that took a greedy step holds it)")
    if out_dir.resolve() == run_dir.resolve() or (out_dir / POLICY_FILE).exists():
        raise ConfigError(f"out={out_dir}: holds a run already (the step goes into a new folder)")
    point = ResumePoint.read(run_dir / CHECKPOINT)
    cfg = OmegaConf.create(point.config)
    cfg.greedy = greedy
    complete_config(cfg)
    validate_config(cfg)
    if not greedy_enabled(cfg):
        raise ConfigError("config greedy.objective=none: it takes no greedy step")
    seed_process(cfg)
    start = time.perf_counter()
    setup = make_setup(cfg)
    progress = point.restore(setup, run_dir / CHECKPOINT)
    if not progress.complete(cfg):
        raise ConfigError(f"{run_dir}: its collection has not finished (resume it with recipes/train.py first)")
    _, before = read_policy_file(run_dir / POLICY_BEFORE_GREEDY_FILE)
    setup.learner.policy.load_state_dict(before["actor"])
    model = greedy_model(cfg, setup.learner.consequences)
    progress.greedy = greedy_improvement(cfg, setup, model, progress.starts, progress.frames)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in COPIED:
        source = run_dir / name
        if source.is_dir():
            shutil.copytree(source, out_dir / name, dirs_exist_ok=True)
        elif source.is_file():
            shutil.copy2(source, out_dir / name)
    return finish(cfg, out_dir, setup, progress, start, greedy_from={"run": str(run_dir), "command": command})
