"""How often sampled states exceed a branch's thermal rating (rateA), which the problem does not limit:
``python benchmarks/thermal_ratings.py --grids ieee39,ieee118 --n 1000``.

Prints, per grid and state (pre-disturbance, after the block, after the proportional benchmark), the
share of snapshots with max(|S_from|, |S_to|) > rateA on a rated in-service branch, how many branches
ever exceed it and the largest loading."""

import argparse

import numpy as np

from gridrl.grid import load_grid
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grids", default="ieee39,ieee118")
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| grid | state | snapshots above a rating | branches ever above | max loading (x rateA) |")
    print("|---|---|---|---|---|")
    for name in args.grids.split(","):
        grid = load_grid(name)
        batch = SnapshotSampler(ControlProblem(grid)).sample(args.n, np.random.default_rng(args.seed))
        rate = grid.branch_rate_a_mva
        rated = (rate > 0) & grid.branch_in_service
        for label, res in (("pre", batch.pre), ("post", batch.post), ("benchmark", batch.benchmark)):
            s_mva = np.maximum(
                np.hypot(res.branch_p_from_mw, res.branch_q_from_mvar),
                np.hypot(res.branch_p_to_mw, res.branch_q_to_mvar),
            )[:, rated]
            over = s_mva > rate[rated]
            print(
                f"| {name} | {label} | {over.any(1).mean():.1%} | {over.any(0).sum()} of {rated.sum()} | "
                f"{(s_mva / rate[rated]).max():.2f} |"
            )


if __name__ == "__main__":
    main()
