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

``--ac-first-order K`` asks whether the DC model's first-order term is what limits it: on the first K snapshots,
every plant's action moved by +-``--fd-share`` alone is run through the AC power flow and through the DC model
(2 x plants AC power flows per snapshot); printed are the two loss changes' correlation and fitted slope, and the
DC minimum at the first margins pair again, with the DC model's linear term per plant replaced by the AC finite
differences (up and down).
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
    parser.add_argument("--ac-first-order", type=int, default=0, help="snapshots for the AC first-order probe")
    parser.add_argument("--fd-share", type=float, default=0.02, help="the probe's move, a share of each reserve")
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

    def env(rows=test) -> FrequencyControlEnv:
        return FrequencyControlEnv(
            grid, dataset=rows, batch_size=rows.batch_size, sequential=True, problem=problem, action_mode=mode
        )

    def outcome(action: torch.Tensor, rows=test) -> tuple[np.ndarray, np.ndarray]:
        e = env(rows)
        td = e.reset()
        td["action"] = action.detach()
        after = e.step(td)["next"]
        return after["solved"].reshape(-1).numpy(), after["loss_mw"].reshape(-1).double().numpy()

    def row(name: str, action: torch.Tensor, seconds: float | None = None, rows=test, references=refs) -> None:
        solved, loss = outcome(action, rows)
        shares = references.shares(loss, solved)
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
    e2 = float(cfg.env.reward.e2)

    def dc_minimum(margin: float, freq_margin: float, state, extra=None) -> tuple[torch.Tensor, float]:
        """Each row's action minimising the DC objective (plus ``extra(action)``, (B,) MW), and the seconds."""
        objective = DCObjective(
            consequences,
            e2=e2,
            margin=margin,
            penalty=float(cfg.greedy.dc_penalty),
            freq_tolerance_hz=problem.freq_tolerance_hz,
            freq_margin=freq_margin,
        )
        z = torch.zeros(state.shape[0], grid.n_plant, requires_grad=True)
        optim = torch.optim.Adam([z], lr=args.lr)
        start = time.perf_counter()
        for _ in range(args.steps):
            optim.zero_grad()
            action = torch.tanh(z)
            value = objective(state, action)
            if extra is not None:
                value = value + extra(action) / e2
            value.sum().backward()
            optim.step()
        return torch.tanh(z).detach(), time.perf_counter() - start

    margins = parse_margins(args.margins)
    for margin, freq_margin in margins:
        action, seconds = dc_minimum(margin, freq_margin, state)
        row(f"DC minimum, margins {margin:g} / {freq_margin:g}", action, seconds)
    if args.ac_first_order:
        ac_first_order(args, grid, test[: args.ac_first_order], consequences, env, outcome, row, dc_minimum, margins[0])
    print(f"1-minute load average {os.getloadavg()[0]:.2f}")


def ac_first_order(args, grid, rows, consequences, env, outcome, row, dc_minimum, margins) -> None:
    """``--ac-first-order``: each plant's loss change for a move of +-``fd_share`` alone, AC against DC, and the
    DC minimum with the AC finite differences as its linear term."""
    k, p, eps = rows.batch_size[0], grid.n_plant, float(args.fd_share)
    _, base_loss = outcome(torch.zeros(k, p), rows)
    state = consequences.state(env(rows).reset()["observation"])
    dc_base = consequences.predict(state, torch.zeros(k, p))[1].double().numpy()
    ac_slope = np.zeros((k, 2, p))  # MW of losses per unit of share, moves up / down
    dc_slope = np.zeros((k, 2, p))
    start = time.perf_counter()
    for s in range(k):
        for d, sign in enumerate((1.0, -1.0)):
            moves = torch.eye(p) * sign * eps
            ac_slope[s, d] = (outcome(moves, rows[[s] * p])[1] - base_loss[s]) / eps
            dc = consequences.predict(state[[s] * p], moves)[1].double().numpy()
            dc_slope[s, d] = (dc - dc_base[s]) / eps
    up = [np.corrcoef(ac_slope[s, 0], dc_slope[s, 0])[0, 1] for s in range(k)]
    down = [np.corrcoef(ac_slope[s, 1], dc_slope[s, 1])[0, 1] for s in range(k)]
    fit = [np.polyfit(dc_slope[s].ravel(), ac_slope[s].ravel(), 1)[0] for s in range(k)]
    print(
        f"AC against DC first-order loss change, {k} snapshots x {p} plants x 2 moves of {eps:g} "
        f"({time.perf_counter() - start:.0f} s): correlation up {min(up):.3f}-{max(up):.3f}, down "
        f"{min(down):.3f}-{max(down):.3f}; AC / DC slope {min(fit):.3f}-{max(fit):.3f}"
    )
    up_diff = torch.tensor(ac_slope[:, 0] - dc_slope[:, 0], dtype=torch.float32)
    down_diff = torch.tensor(ac_slope[:, 1] - dc_slope[:, 1], dtype=torch.float32)

    def correction(action: torch.Tensor) -> torch.Tensor:  # (B,) MW: AC minus DC linear term
        return (action.clamp_min(0.0) * up_diff - action.clamp_max(0.0) * down_diff).sum(-1)

    references = References.of(rows)
    for name, extra in (("", None), (" with the AC first-order term", correction)):
        action, seconds = dc_minimum(*margins, state, extra)
        row(f"{k} snapshots: DC minimum{name}", action, seconds, rows=rows, references=references)


if __name__ == "__main__":
    main()
