"""Evaluation report for trained agents (Tables II and III, eq. 23, Figs. 4-6, oracle, ensemble):
``python recipes/evaluate.py runs=[multirun/train/ieee39/ssac] out=docs/results/ieee39``."""

import sys
from pathlib import Path

import hydra
import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from gridrl.errors import exit_on_input_error
from gridrl.report import make_report
from gridrl.training.config import grid_from_cfg


@hydra.main(version_base=None, config_path="../conf", config_name="evaluate")
@exit_on_input_error
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(int(cfg.torch_threads))
    runs = [to_absolute_path(str(r)) for r in (cfg.runs if not isinstance(cfg.runs, str) else [cfg.runs])]
    out = Path(to_absolute_path(str(cfg.out)))
    report = make_report(
        runs,
        out,
        ensemble=bool(cfg.ensemble),
        ensemble_validation=str(cfg.ensemble_validation),
        ensemble_fallback=str(cfg.ensemble_fallback),
        max_snapshots=cfg.max_snapshots,
        dataset_path=to_absolute_path(str(cfg.dataset)) if cfg.dataset else None,
        policy_dtype=str(cfg.policy_dtype),
        save_policies=bool(cfg.save_policies),
        figures=bool(cfg.figures),
        grid=grid_from_cfg(cfg.grid) if cfg.get("grid") else None,
        pf_threads=int(cfg.pf_threads),
        command="python recipes/evaluate.py " + " ".join(sys.argv[1:]),
    )
    print((out / "report.md").read_text())
    print(f"written: {out}/report.md, report.json, agents.csv" + "".join(f", {f}" for f in report["figures"]))


if __name__ == "__main__":
    main()
