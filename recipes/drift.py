"""The drift study: ``python recipes/drift.py grid=ieee39`` evaluates a report's agents, unchanged, on test splits
sampled away from their training distribution (``gridrl.report.drift``) and writes the table and figure."""

from pathlib import Path

import hydra
import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from gridrl.errors import exit_on_input_error
from gridrl.report.drift import drift_splits, drift_study
from gridrl.scenarios.dataset import DatasetConfig
from gridrl.training.config import grid_from_cfg


@hydra.main(version_base=None, config_path="../conf", config_name="drift")
@exit_on_input_error
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    config = DatasetConfig(
        n_snapshots=int(cfg.n_snapshots) + 1,
        test_size=int(cfg.n_snapshots),
        seed=int(cfg.seed),
        chunk_size=int(cfg.chunk_size),
        n_workers=int(cfg.n_workers),
        oracle_preset="near_optimal",
        optimum=True,
    )
    out = Path(to_absolute_path(str(cfg.out)))
    drift_study(
        grid_from_cfg(cfg.grid),
        to_absolute_path(str(cfg.report)),
        drift_splits(OmegaConf.to_container(cfg.splits, resolve=True)),
        config,
        to_absolute_path(str(cfg.data_dir)),
        out,
        ensemble_validation=str(cfg.ensemble_validation),
        ensemble_fallback=str(cfg.ensemble_fallback),
        grid_config=OmegaConf.to_container(cfg.grid, resolve=True),
    )
    print((out / "README.md").read_text())


if __name__ == "__main__":
    main()
