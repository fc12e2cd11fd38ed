"""Checkpoints and policy files: tensors plus plain metadata, written atomically, read with
``torch.load(weights_only=True)`` so that no code runs from a file someone hands over."""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import torch

from gridrl.errors import InputError

CHECKPOINT = "checkpoint.pt"
POLICY_FILE = "policy.pt"
#: the policy as trained, kept beside ``POLICY_FILE`` when the final greedy step (conf/greedy/) changes it
POLICY_BEFORE_GREEDY_FILE = "policy_before_greedy.pt"


class CheckpointError(InputError):
    """A checkpoint or policy file that cannot be trusted or read (not tensors and plain data, truncated)."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint or policy made for another grid, monitored set or observation layout."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (tensors, numbers, strings, lists, dicts) to a temporary file, then rename it over ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | Path) -> dict:
    """The content of a checkpoint or policy file, refusing anything but tensors and plain data.

    Raises ``CheckpointError`` naming ``path`` for a file holding other objects (a pickle payload
    that would run code), a truncated or corrupt file, or one that is not a mapping.
    """
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # the unpickler's refusal, zip reader errors, EOFError, OSError
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        if isinstance(err, pickle.UnpicklingError) and found:
            raise CheckpointError(
                f"{path}: refused: it holds objects other than tensors and plain data ({found.group(1)}), "
                "which could run code when loaded"
            ) from None
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        detail = (
            lines[-2] if isinstance(err, pickle.UnpicklingError) and len(lines) > 1 else (lines or ["end of file"])[0]
        )
        raise CheckpointError(
            f"{path}: unreadable, truncated or corrupt ({type(err).__name__}: {detail[:120]}); "
            "delete it to start afresh"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a gridrl checkpoint (holds a {type(state).__name__}, not a mapping)")
    return state


def check_layout(path: Path, meta: dict, fingerprint: str, obs_size: int, n_actions: int, target: str) -> None:
    """Refuse a checkpoint or policy whose ``meta`` was made for another grid or observation layout."""
    if meta.get("fingerprint") != fingerprint or meta.get("obs_size") != obs_size or meta.get("n_actions") != n_actions:
        raise CheckpointMismatchError(
            f"{path}: made for grid {meta.get('grid')!r} (fingerprint {meta.get('fingerprint')}, observation size "
            f"{meta.get('obs_size')}, {meta.get('n_actions')} actions), not for {target} (fingerprint {fingerprint}, "
            f"observation size {obs_size}, {n_actions} actions)"
        )


def save_policy(path: Path, actor, meta: dict, config: dict) -> None:
    """The trained actor with its grid/layout ``meta`` and run ``config`` (what ``gridrl.deploy.load_policy`` reads)."""
    save_checkpoint(Path(path), {"actor": actor.state_dict(), "meta": meta, "config": config})
