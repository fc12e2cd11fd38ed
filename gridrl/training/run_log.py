"""A run's log: one ``progress.csv`` row and TensorBoard scalars per periodic evaluation."""

from __future__ import annotations

import csv
from pathlib import Path

from omegaconf import DictConfig

from gridrl.training.evaluation import evaluate_policy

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


def evaluation_row(cfg: DictConfig, setup, frames: int, train_cost: float, last: dict, elapsed_s: float) -> dict:
    """One periodic evaluation of ``setup``'s policy on ``eval.n_snapshots`` held-out snapshots, as a
    ``progress.csv`` row; ``last``: the last update's loss terms."""
    learner = setup.learner
    ev = evaluate_policy(
        learner.policy, setup.grid, setup.problem, setup.test, cfg.env, max_snapshots=int(cfg.eval.n_snapshots)
    )
    return {
        "frames": frames,
        "eval_success_rate": ev["success_rate"],
        "eval_return": ev["mean_return"],
        "eval_cost": ev["mean_cost"],
        "eval_unsolved_frequency": ev["unsolved_frequency"],
        "eval_unsolved_flows": ev["unsolved_flows"],
        "train_cost_cumulative": train_cost,
        "lagrange": last.get("lagrange", float(learner.loss.lagrange)),
        "lr": learner.optim.param_groups[0]["lr"],
        "loss_actor": last.get("loss_actor"),
        "loss_qvalue": last.get("loss_qvalue"),
        "loss_cost_qvalue": last.get("loss_cost_qvalue"),
        "alpha": last.get("alpha"),
        "seconds": elapsed_s,
    }
