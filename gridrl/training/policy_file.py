"""The policy file (``policy.pt``, what the training loop writes and ``gridrl.deploy.load_policy`` reads) with the
parts several files share (a report's observation projection, stored once beside them): written by
``share_projection``, put back by ``read_policy_file``."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import torch

from gridrl.training.checkpoint import POLICY_FILE, CheckpointError, read_checkpoint, save_checkpoint

#: where a report's policies keep what several of them share, beside them (content-addressed file names)
SHARED_DIR = "shared"
_SHARED_NAME = re.compile(rf"^{SHARED_DIR}/projection_[0-9a-f]{{16}}\.pt$")


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    sha = hashlib.sha256()
    for key in sorted(tensors):
        value = tensors[key].detach().contiguous()
        sha.update(f"{key}:{value.dtype}:{tuple(value.shape)};".encode())
        sha.update(value.view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return sha.hexdigest()


def projection_prefix(actor_state: dict) -> str | None:
    """The key prefix of an actor state dict's ``ObservationProjection`` entries (its ``*.basis`` module), None
    where it has none."""
    return next((k[: -len("basis")] for k in actor_state if k.endswith(".basis")), None)


def share_projection(state: dict, folder: Path) -> dict:
    """A policy-file content whose observation projection (the actor's ``*.basis`` module: 9,634 x 512 on
    activsg2000, the same for every seed of a preset) is moved to ``folder/shared/projection_<sha>.pt``, written
    once for all the policies that have the same one; the content then names it under ``shared`` with its
    sha256, which ``read_policy_file`` checks. A content without a projection comes back unchanged."""
    actor = state["actor"]
    prefix = projection_prefix(actor)
    if prefix is None:
        return state
    part = {k[len(prefix) :]: v for k, v in actor.items() if k.startswith(prefix)}
    digest = _digest(part)
    name = f"{SHARED_DIR}/projection_{digest[:16]}.pt"
    if not (folder / name).is_file():
        (folder / SHARED_DIR).mkdir(parents=True, exist_ok=True)
        save_checkpoint(folder / name, {"tensors": part, "sha256": digest})
    rest = {k: v for k, v in actor.items() if not k.startswith(prefix)}
    return {**state, "actor": rest, "shared": {"file": name, "sha256": digest, "prefix": prefix}}


def _with_shared(path: Path, state: dict) -> dict:
    shared = state.get("shared")
    if shared is None:
        return state
    name = shared.get("file") if isinstance(shared, dict) else None
    if not isinstance(name, str) or not _SHARED_NAME.match(name):
        raise CheckpointError(f"{path}: names a shared part {name!r} outside {SHARED_DIR}/projection_<sha>.pt")
    file = path.parent / name
    if not file.is_file():
        raise CheckpointError(f"{path}: its shared observation projection {file} is missing")
    part = read_checkpoint(file)
    tensors = part.get("tensors")
    if not isinstance(tensors, dict) or _digest(tensors) != shared.get("sha256"):
        raise CheckpointError(f"{file}: does not match the sha256 that {path} expects ({shared.get('sha256')})")
    return {**state, "actor": {**state["actor"], **{shared["prefix"] + k: v for k, v in tensors.items()}}}


def read_policy_file(path: str | Path) -> tuple[Path, dict]:
    """The ``policy.pt`` that the training loop writes (a run folder or the file itself) and its content,
    with a shared observation projection (``share_projection``) put back in."""
    path = Path(path)
    if path.is_dir():
        path = path / POLICY_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no trained policy here (expected the {POLICY_FILE} that recipes/train.py writes)"
        )
    return path, _with_shared(path, read_checkpoint(path))
