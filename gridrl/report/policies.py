"""The policies a report ships (``<out_dir>/policies``): every agent's policy file as evaluated, with its training
record, a shared observation projection stored once beside them. The safe agents' build the ensemble
(``EnsembleDecider.from_report``); with plain SAC's beside them the report can be made again from the folder alone
(``make_report([<out_dir>], ...)``). No exported copies: ``gridrl.deploy.export_policy`` makes the ONNX or
``torch.export`` file of any of them in a second."""

from __future__ import annotations

from pathlib import Path

from gridrl.deploy import share_projection
from gridrl.deploy.policy import SHARED_DIR
from gridrl.training.checkpoint import read_checkpoint, save_checkpoint


def save_policies(folder: Path, evaluations: list) -> None:
    """Each agent's policy file as evaluated (weights, layout meta, config) with its training record
    (``training``: ``gridrl.report.runs.training_record``, plain data), named ``<algo>_seed<k>.pt``; then every
    shared projection no policy file in ``folder`` names any longer (an earlier report's) is removed.
    ``evaluations``: the agents' ``AgentEvaluation``s."""
    folder.mkdir(parents=True, exist_ok=True)
    for e in evaluations:
        name = f"{e.row['algo']}_seed{e.row['seed']}"
        plain = {"actor": e.state["actor"], "meta": e.state["meta"], "config": e.state["config"], "training": e.record}
        save_checkpoint(folder / f"{name}.pt", share_projection(plain, folder))
    named = {(read_checkpoint(f).get("shared") or {}).get("file") for f in folder.glob("*.pt")}
    for shared in (folder / SHARED_DIR).glob("projection_*.pt"):
        if f"{SHARED_DIR}/{shared.name}" not in named:
            shared.unlink()
