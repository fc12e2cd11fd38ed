"""Time-domain verification of a report's decisions (ANDES, extra ``verify``):
``python recipes/verify.py report=docs/results/ieee39 dataset=data/datasets/ieee39_test2000_opt``."""

import sys
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from gridrl.errors import exit_on_input_error
from gridrl.verify.campaign import run_campaign


@hydra.main(version_base=None, config_path="../conf", config_name="verify")
@exit_on_input_error
def main(cfg: DictConfig) -> None:
    out = Path(to_absolute_path(str(cfg.out)))
    summary = run_campaign(
        to_absolute_path(str(cfg.report)),
        to_absolute_path(str(cfg.dataset)),
        out,
        n_snapshots=int(cfg.n_snapshots),
        n_workers=int(cfg.n_workers),
        step_check=bool(cfg.step_check),
        options=OmegaConf.to_container(cfg.replay, resolve=True) or {},
        command="python recipes/verify.py " + " ".join(sys.argv[1:]),
    )
    print((out / "report.md").read_text())
    print(f"written: {out}/report.md, report.json, replays.csv, {', '.join(summary['figures'])}")


if __name__ == "__main__":
    main()
