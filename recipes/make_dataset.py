"""Generate a labelled snapshot dataset: ``python recipes/make_dataset.py grid=ieee39 n_snapshots=... seed=...``.

Resumable: a killed run started again with the same settings continues at the next chunk. ``executor=ray``
solves the chunks on Ray actors (the cluster at ``ray_address``, else ``$RAY_ADDRESS``, else a local one).
"""

import dataclasses
import json

import hydra
from omegaconf import DictConfig

from gridrl.errors import exit_on_input_error
from gridrl.scenarios.dataset import (
    DatasetConfig,
    dataset_summary,
    labelled_overflow_counts,
    make_dataset,
    overflow_table,
)
from gridrl.training.config import grid_from_cfg


@hydra.main(version_base=None, config_path="../conf", config_name="make_dataset")
@exit_on_input_error
def main(cfg: DictConfig) -> None:
    config = DatasetConfig(**{f.name: cfg[f.name] for f in dataclasses.fields(DatasetConfig)})
    grid = grid_from_cfg(cfg.grid)
    print(grid.summary())
    train, test, meta = make_dataset(
        grid,
        config,
        out_dir=cfg.out_dir,
        restart=bool(cfg.restart),
        executor=cfg.executor,
        ray_address=cfg.ray_address,
    )
    timing = meta["timing"]
    print(
        f"wrote {cfg.out_dir}: {meta['n_train']} train / {meta['n_test']} test snapshots "
        f"in {meta['seconds']:.1f} s ({meta['snapshots_per_s']:.0f} snapshots/s"
        + (f"; {meta['resumed_chunks']} of {meta['chunks']} chunks resumed" if meta["resumed_chunks"] else "")
        + f"); labels: train {', '.join(meta['labels']['train'])}, test {', '.join(meta['labels']['test'])}; "
        f"{timing['power_flows_per_snapshot']:.0f} power flows per snapshot"
    )
    for name, split in (("train", train), ("test", test)):
        if split.batch_size[0] == 0:
            continue
        print(f"\n{name} split, Table III form (snapshots by number of overflowing monitored elements):")
        rows = {"Benchmark": split["benchmark", "overflow_count"].numpy()}
        if "oracle" in split.keys():
            oracle_label, oracle_counts = labelled_overflow_counts(split)
            rows[oracle_label] = oracle_counts
        print(overflow_table(rows))
        print(
            json.dumps(
                {k: round(v, 4) if isinstance(v, float) else v for k, v in dataset_summary(split).items()}, indent=1
            )
        )


if __name__ == "__main__":
    main()
