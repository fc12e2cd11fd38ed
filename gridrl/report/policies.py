"""The policies a report ships (``<out_dir>/policies``): each safe agent's policy file as evaluated, a shared
observation projection stored once beside them. No exported copies: ``gridrl.deploy.export_policy`` makes the ONNX
or ``torch.export`` file of any of them in a second."""

from __future__ import annotations

from pathlib import Path

from gridrl.deploy import share_projection
from gridrl.deploy.policy import SHARED_DIR
from gridrl.training.checkpoint import read_checkpoint, save_checkpoint


def save_policies(folder: Path, agents_files: list) -> None:
    """Each agent's policy file as evaluated (weights, layout meta, config), named ``<algo>_seed<k>.pt``; then
    every shared projection no policy file in ``folder`` names any longer (an earlier report's) is removed.
    ``agents_files``: (agent row, (policy file path, its state)) pairs."""
    folder.mkdir(parents=True, exist_ok=True)
    for agent, (_, state) in agents_files:
        name = f"{agent['algo']}_seed{agent['seed']}"
        plain = {"actor": state["actor"], "meta": state["meta"], "config": state["config"]}
        save_checkpoint(folder / f"{name}.pt", share_projection(plain, folder))
    named = {(read_checkpoint(f).get("shared") or {}).get("file") for f in folder.glob("*.pt")}
    for shared in (folder / SHARED_DIR).glob("projection_*.pt"):
        if f"{SHARED_DIR}/{shared.name}" not in named:
            shared.unlink()
