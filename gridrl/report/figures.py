"""The report's figures (PNG, matplotlib's Agg backend): the paper's Fig. 4 (return during training), Fig. 5
(return during testing) and Fig. 6 (eq. 23's loss difference), and beyond the paper the Lagrange multiplier
and the cumulative training cost of every seed."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from gridrl.report.runs import TrainingCurve

TRAINING_RETURN_FIGURE = "fig4_training_return.png"
TESTING_RETURN_FIGURE = "fig5_testing_return.png"
LOSS_DIFFERENCE_FIGURE = "fig6_loss_difference.png"
LAMBDA_COST_FIGURE = "fig7_lambda_and_training_cost.png"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def lambda_cost_figure(training_curves: Path, out_path: Path) -> bool:
    """Beyond the paper: the multiplier and the cumulative training cost (eq. 13) of every seed against
    env steps, SSAC and SAC side by side, from a report's ``training_curves.csv``. False without data."""
    with open(training_curves) as f:
        rows = [r for r in csv.DictReader(f) if r.get("lagrange") not in (None, "")]
    if not rows:
        return False
    plt = _pyplot()
    fig, (ax_lambda, ax_cost) = plt.subplots(1, 2, figsize=(10, 3.5))
    colors = {"ssac": "tab:blue", "sac": "tab:orange"}
    for key in sorted({(r["algo"], r["seed"]) for r in rows}):
        mine = [r for r in rows if (r["algo"], r["seed"]) == key]
        frames = [int(r["frames"]) for r in mine]
        style = {"color": colors.get(key[0], "tab:gray"), "lw": 1.0, "alpha": 0.8}
        label = key[0] if key[1] == min(r["seed"] for r in rows if r["algo"] == key[0]) else None
        ax_lambda.plot(frames, [float(r["lagrange"]) for r in mine], label=label, **style)
        ax_cost.plot(frames, [float(r["train_cost_cumulative"]) for r in mine], label=label, **style)
    ax_lambda.set_xlabel("env steps"), ax_lambda.set_ylabel("lambda"), ax_lambda.set_title("Lagrange multiplier")
    ax_cost.set_xlabel("env steps"), ax_cost.set_ylabel("overflows met (eq. 13, cumulative)")
    ax_cost.set_title("training cost per seed")
    ax_lambda.legend(fontsize=8), ax_cost.legend(fontsize=8)
    fig.tight_layout(), fig.savefig(out_path, dpi=120), plt.close(fig)
    return True


def training_return_figure(curves: dict[str, TrainingCurve], out_path: Path) -> None:
    """Fig. 4: per algo, the mean evaluation return over seeds during training with a 3-sigma band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for algo, curve in curves.items():
        mean, std = curve.returns.mean(0), curve.returns.std(0)
        ax.plot(curve.frames, mean, label=f"{algo} (mean of {curve.returns.shape[0]} seeds)")
        ax.fill_between(curve.frames, mean - 3 * std, mean + 3 * std, alpha=0.25)
    (
        ax.set_xlabel("env steps"),
        ax.set_ylabel("evaluation return"),
        ax.set_title("Fig. 4: return during training (mean, 3 sigma)"),
    )
    ax.axhline(0.0, color="k", lw=0.5), ax.legend(fontsize=8)
    fig.tight_layout(), fig.savefig(out_path, dpi=120), plt.close(fig)


def testing_return_figure(agents: list[dict], per: dict, out_path: Path) -> None:
    """Fig. 5: every agent's average return over the test snapshots so far (``per``: label -> per-snapshot)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(agents), 1)))
    for agent, color in zip(agents, colors):
        ret = per[agent["label"]]["episode_reward"]
        ax.plot(np.cumsum(ret) / np.arange(1, len(ret) + 1), label=agent["label"], color=color)
    (
        ax.set_xlabel("test snapshot"),
        ax.set_ylabel("average return so far"),
        ax.set_title("Fig. 5: return during testing"),
    )
    ax.legend(fontsize=7)
    fig.tight_layout(), fig.savefig(out_path, dpi=120), plt.close(fig)


def loss_difference_figure(
    agents: list[dict], per: dict, oracle_diff: np.ndarray, optimum_diff: np.ndarray | None, out_path: Path
) -> None:
    """Fig. 6: histograms of eq. 23's loss difference per test snapshot, every agent against the oracle's and,
    when stored, the AC-OPF optimum's (``*_diff``: (N,) %, NaN where infeasible)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    series = {a["label"]: per[a["label"]]["loss_diff_pct"] for a in agents}
    series["oracle"] = oracle_diff
    if optimum_diff is not None:
        series["AC-OPF optimum"] = optimum_diff
    lo = min(np.nanmin(v) for v in series.values())
    hi = max(np.nanmax(v) for v in series.values())
    bins = np.linspace(lo, hi, 40)
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(series) - 1, 1)))
    reference_style = {"oracle": {"color": "k", "lw": 2.0}, "AC-OPF optimum": {"color": "k", "lw": 2.0, "ls": "--"}}
    for i, (label, values) in enumerate(series.items()):
        style = reference_style.get(label, {"color": colors[i % len(colors)]})
        ax.hist(values[np.isfinite(values)], bins=bins, histtype="step", label=label, **style)
    ax.set_xlabel("loss difference vs benchmark, eq. 23 (%)"), ax.set_ylabel("test snapshots")
    ax.set_title("Fig. 6: difference in system loss"), ax.legend(fontsize=7)
    fig.tight_layout(), fig.savefig(out_path, dpi=120), plt.close(fig)


def paper_figures(
    out_dir: Path,
    agents: list[dict],
    curves: dict[str, TrainingCurve],
    per: dict,
    oracle_diff: np.ndarray,
    optimum_diff: np.ndarray | None,
) -> list[str]:
    """Figs. 4-6 into ``out_dir``; their file names. Fig. 4 is left out without training curves (saved policies)."""
    names = []
    if curves:
        training_return_figure(curves, out_dir / TRAINING_RETURN_FIGURE)
        names.append(TRAINING_RETURN_FIGURE)
    testing_return_figure(agents, per, out_dir / TESTING_RETURN_FIGURE)
    names.append(TESTING_RETURN_FIGURE)
    loss_difference_figure(agents, per, oracle_diff, optimum_diff, out_dir / LOSS_DIFFERENCE_FIGURE)
    names.append(LOSS_DIFFERENCE_FIGURE)
    return names
