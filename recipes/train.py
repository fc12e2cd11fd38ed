"""Train an SSAC (or SAC) agent and print its evaluation: ``python recipes/train.py [key=value ...]``."""

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from gridrl.errors import exit_on_input_error
from gridrl.report import table_ii
from gridrl.training.loop import train


@hydra.main(version_base=None, config_path="../conf", config_name="train")
@exit_on_input_error
def main(cfg: DictConfig) -> float:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    result = train(cfg, run_dir)
    print(f"\nEvaluation on {result['total_cases']} held-out snapshots ({result['hardware']}):")
    print(table_ii([result]))
    print(
        f"overflows met while training: {result['train_cost_cumulative']:.0f}; "
        f"{result['train_frames']} env steps in {result['train_seconds']:.0f} s; "
        f"peak memory {result['peak_rss_mb']:.0f} MB"
    )
    print(
        f"full report (Tables II-III, figures, oracle, validated ensemble): "
        f"python recipes/evaluate.py runs=[{run_dir}] out={run_dir}/report"
    )
    return result["success_rate"]


if __name__ == "__main__":
    main()
