"""How far the DC model can take a decision: ``python benchmarks/dc_model_headroom.py --grid activsg2000
--dataset data/datasets/activsg2000_test2000_opt [--snapshots 128] [--policy runs/.../policy.pt]``.

On the first ``--snapshots`` of a test split that carries the AC-OPF optimum, each decision is executed in the
AC env (eq. 18 in the grid preset's action mode) and scored as in the reports: success, mean losses, the share of
the optimum's loss reduction and the mean total-loss gap to it. Rows: the benchmark (action 0), a trained policy
(``--policy``, optional), and for each ``--margins`` pair (loading margin : frequency margin, as
``greedy.dc_margin`` : ``greedy.dc_freq_margin``) the per-snapshot minimum of the greedy step's DC objective
(``DCObjective``, the preset's E2 and ``greedy.dc_penalty``), found by Adam on each snapshot's own action
(``--steps``): what an actor trained on that objective could reach at best, so that the gap between the policy
and these rows is the actor's, and the gap between these rows and the optimum the DC model's.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from gridrl.deploy import load_policy  # noqa: E402
from gridrl.envs.features import ActionConsequences, DCObjective  # noqa: E402
from gridrl.envs.frequency_env import FrequencyControlEnv  # noqa: E402
from gridrl.grid import load_grid  # noqa: E402
from gridrl.scenarios.dataset_store import load_dataset  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.training.evaluation import References  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def parse_margins(text: str) -> list[tuple[float, float]]:
    pairs = []
    for item in text.split(","):
        loading, _, freq = item.partition(":")
        pairs.append((float(loading), float(freq)))
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", default="activsg2000")
    parser.add_argument("--dataset", required=True, help="a make_dataset folder whose test split has optimum labels")
    parser.add_argument("--snapshots", type=int, default=128)
    parser.add_argument("--policy", default=None, help="a policy.pt to score beside the DC minima")
    parser.add_argument("--margins", default="0.95:0.8,0.98:0.9,0.98:0.95,1.0:0.95")
    parser.add_argument("--steps", type=int, default=2500, help="Adam steps per snapshot's action")
    parser.add_argument("--lr", type=float, default=0.05)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("train", overrides=[f"grid={args.grid}"])
    grid = load_grid(args.grid)
    problem = ControlProblem(grid, freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    _, test, _ = load_dataset(args.dataset)
    n = min(args.snapshots, test.batch_size[0])
    test = test[:n]
    refs = References.of(test)
    if refs is None or not refs.has_optimum:
        raise SystemExit(f"{args.dataset}: its test split has no optimum labels (make_dataset optimum=true)")
    mode = str(cfg.env.action_mode)

    def env() -> FrequencyControlEnv:
        return FrequencyControlEnv(
            grid, dataset=test, batch_size=(n,), sequential=True, problem=problem, action_mode=mode
        )

    def outcome(action: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        e = env()
        td = e.reset()
        td["action"] = action.detach()
        after = e.step(td)["next"]
        return after["solved"].reshape(-1).numpy(), after["loss_mw"].reshape(-1).double().numpy()

    def row(name: str, action: torch.Tensor, seconds: float | None = None) -> None:
        solved, loss = outcome(action)
        shares = refs.shares(loss, solved)
        took = f", {seconds:.0f} s" if seconds is not None else ""
        print(
            f"{name:<42} solved {solved.mean():.4f}  losses {loss.mean():8.2f} MW  share of optimum "
            f"{shares['optimum_share']:.3f}  gap {shares['optimum_gap_pct']:.2f} %{took}",
            flush=True,
        )

    observation = env().reset()["observation"]
    print(
        f"{args.grid}: {n} snapshots of {args.dataset}, action mode {mode}, optimum losses "
        f"{refs.optimum_loss.mean():.2f} MW, benchmark {refs.bench_loss.mean():.2f} MW"
    )
    row("benchmark (action 0)", torch.zeros(n, grid.n_plant))
    if args.policy:
        policy, _ = load_policy(args.policy, problem)
        with torch.no_grad():
            row(f"policy {args.policy}", policy(observation))
    consequences = ActionConsequences(problem, mode)
    state = consequences.state(observation)
    for margin, freq_margin in parse_margins(args.margins):
        objective = DCObjective(
            consequences,
            e2=float(cfg.env.reward.e2),
            margin=margin,
            penalty=float(cfg.greedy.dc_penalty),
            freq_tolerance_hz=problem.freq_tolerance_hz,
            freq_margin=freq_margin,
        )
        z = torch.zeros(n, grid.n_plant, requires_grad=True)
        optim = torch.optim.Adam([z], lr=args.lr)
        start = time.perf_counter()
        for _ in range(args.steps):
            optim.zero_grad()
            objective(state, torch.tanh(z)).sum().backward()
            optim.step()
        row(f"DC minimum, margins {margin:g} / {freq_margin:g}", torch.tanh(z), time.perf_counter() - start)
    print(f"1-minute load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
