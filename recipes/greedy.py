"""Take a finished run's greedy step again with other settings, into a new run folder, without collecting again:
``python recipes/greedy.py run=runs/c4661/ssac/seed18 out=runs/c4661/ssac_greedy/seed18 greedy=case4661``."""

import sys
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from gridrl.errors import exit_on_input_error
from gridrl.report import table_ii
from gridrl.training.greedy_again import greedy_again


@hydra.main(version_base=None, config_path="../conf", config_name="greedy_again")
@exit_on_input_error
def main(cfg: DictConfig) -> float:
    out = Path(to_absolute_path(str(cfg.out)))
    command = "python recipes/greedy.py " + " ".join(sys.argv[1:])
    result = greedy_again(to_absolute_path(str(cfg.run)), out, cfg.greedy, command)
    print(f"\nEvaluation on {result['total_cases']} held-out snapshots ({result['hardware']}):")
    print(table_ii([result]))
    print(
        f"greedy step: {result['greedy']['updates_kept']} of {result['greedy']['updates']} updates kept in "
        f"{result['greedy']['seconds']:.0f} s; written: {out}"
    )
    return result["success_rate"]


if __name__ == "__main__":
    main()
