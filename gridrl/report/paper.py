"""The paper's evaluation for trained agents: Tables II and III, eq. 23, Figs. 4-6, plus the
redispatch oracle, the validated ensemble and each agent's optimality gap.

``make_report(run_dirs, out_dir)`` writes ``report.md``, ``agents.csv``, ``report.json`` (with a
list ``agents``) and three PNG figures. This module gathers the pieces and writes the files: the runs
(``report.runs``), their evaluation (``report.evaluation``), the figures (``report.figures``), the markdown
tables (``report.tables``) and the shipped policies (``report.policies``)."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from gridrl.deploy import is_safe_agent
from gridrl.deploy.decider import FALLBACKS, VALIDATION_MODES
from gridrl.deploy.environment import policy_grid
from gridrl.errors import InputError
from gridrl.grid import Grid
from gridrl.report.evaluation import (
    References,
    adopt_report_figures,
    baseline_rows,
    evaluate_agent,
    evaluate_ensemble,
    policy_decision_ms,
    snapshot_observations,
)
from gridrl.report.figures import LAMBDA_COST_FIGURE, lambda_cost_figure, paper_figures
from gridrl.report.policies import save_policies as _save_policies
from gridrl.report.runs import find_runs, read_runs, training_curves, write_training_log
from gridrl.report.tables import report_markdown, table_ii
from gridrl.scenarios.dataset import labelled_overflow_counts, split_fingerprint
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.evaluation import hardware
from gridrl.training.loop import eval_dataset

__all__ = [
    "AGENT_FIELDS",
    "LAMBDA_COST_FIGURE",
    "find_runs",
    "lambda_cost_figure",
    "make_report",
    "policy_decision_ms",
    "table_ii",
]

#: the columns of ``agents.csv``: one line per agent, then per baseline
AGENT_FIELDS = (
    "label",
    "algo",
    "seed",
    "total_cases",
    "unsolved_frequency",
    "unsolved_flows",
    "success_rate",
    "mean_decision_ms",
    "mean_loss_diff_pct",
    "optimum_share",
    "optimum_gap_pct",
    "oracle_share",
    "mean_return",
    "train_cost_cumulative",
    "train_frames",
    "train_seconds",
)


def _test_split(cfg: DictConfig, grid, problem: ControlProblem, dataset_path, max_snapshots: int | None):
    """The first ``max_snapshots`` of the runs' test split (or of ``dataset_path``'s), refused without oracle
    labels, and the sampling settings its meta records (None for a split made before they were recorded)."""
    if dataset_path is not None:  # another labelled test split of the same grid layout (fingerprint-checked)
        cfg.dataset.path = str(dataset_path)
    test, meta = eval_dataset(cfg, grid, problem)
    if "oracle" not in test.keys():
        raise InputError(
            f"{cfg.dataset.path or 'the cached test split'}: the test split has no oracle labels; "
            "generate it with oracle=true (make_dataset) or dataset.oracle=true (train)"
        )
    n = test.batch_size[0] if max_snapshots is None else min(int(max_snapshots), test.batch_size[0])
    return test[:n], meta.get("scenario")


def _relative_to_cwd(path: str) -> str:
    """``path`` relative to the working folder when it lies under it, else as given."""
    return os.path.relpath(path) if Path(path).resolve().is_relative_to(Path.cwd()) else path


def make_report(
    run_paths: list[str | Path],
    out_dir: str | Path,
    ensemble: bool = True,
    max_snapshots: int | None = None,
    command: str = "",
    save_policies: bool = True,
    dataset_path: str | Path | None = None,
    policy_dtype: str = "float32",
    ensemble_validation: str = "all",
    figures: bool = True,
    ensemble_fallback: str = "oracle",
    grid: Grid | None = None,
    pf_threads: int = 1,
) -> dict:
    """Evaluate every run under ``run_paths`` (``find_runs``: training runs or saved policies) on its test split
    and write the report into ``out_dir``.

    All runs must share one grid and one test split (the first run's config defines it, or
    ``dataset_path``: a dataset from ``make_dataset`` whose test split is used instead). With
    ``save_policies``, every safe agent's policy goes to ``out_dir/policies/<algo>_seed<k>.pt`` (loads
    with ``weights_only=True``; ``EnsembleDecider.from_report(problem, out_dir)`` builds the ensemble
    from them; ``export_policy`` makes their ONNX files). ``policy_dtype="float16"`` saves
    float16 weights (``half_weights``; for activsg2000's 9,634 x 512 projection) and evaluates those
    policies throughout; each agent row then says how its decisions differ from the float32 policy's.
    ``ensemble_validation``: the validated ensemble's ``EnsembleDecider(validation=)`` (``"all"`` or ``"ranked"``).
    ``ensemble_fallback``: its ``EnsembleDecider(fallback=)`` (``"oracle"``, ``"oracle_optimum"``, ``"benchmark"``).
    ``figures=False``: the tables alone, without Figs. 4-7 and the training curves (a second split's report,
    whose training records are the first report's).
    ``grid``: evaluate on this grid instead of the one the agents were trained on: a changed grid of their layout
    (a unit or branch permanently out, ``out_of_service`` with ``keep_plants``), whose test split ``dataset_path``
    holds; the agents must fit its observation and actions and carry their own grid's fingerprint, and the report
    names both grids (``trained_on``).
    ``pf_threads``: the OS threads of the batched power flows that evaluate the agents (not the validated
    ensemble's, whose decisions are timed as deployed).
    """
    if int(pf_threads) < 1:
        raise InputError(f"pf_threads: expected a positive number of threads, got {pf_threads!r}")
    if policy_dtype not in ("float32", "float16"):
        raise InputError(f"policy_dtype: expected 'float32' or 'float16', got {policy_dtype!r}")
    if ensemble_fallback not in FALLBACKS:
        raise InputError(f"ensemble_fallback: expected one of {list(FALLBACKS)}, got {ensemble_fallback!r}")
    if ensemble_validation not in VALIDATION_MODES:
        raise InputError(f"ensemble_validation: expected one of {list(VALIDATION_MODES)}, got {ensemble_validation!r}")
    half = policy_dtype == "float16"
    out_dir = Path(out_dir)
    runs = read_runs(run_paths)
    cfg: DictConfig = OmegaConf.create(runs[0].state["config"])
    # the recorded case file, or the bundled grid of that name where it has moved (another clone of the
    # repository), checked against the policy file's grid fingerprint
    trained = policy_grid(runs[0].state, runs[0].path)
    made_for = None  # the agents' grid fingerprint where they decide on a changed grid
    if grid is not None:
        if dataset_path is None:
            raise InputError(f"grid {grid.name!r}: a changed grid needs its own test split (dataset=)")
        made_for = str(runs[0].state["meta"]["fingerprint"])
    grid = trained if grid is None else grid
    problem = ControlProblem(grid, n_threads=int(pf_threads), freq_tolerance_hz=float(cfg.env.freq_tolerance_hz))
    test, scenario = _test_split(cfg, grid, problem, dataset_path, max_snapshots)
    n = test.batch_size[0]
    ref = References.of(test)
    if ref is None:
        raise InputError(
            f"dataset {dataset_path or cfg.dataset.path or 'of the runs'}: its test split has no oracle labels, "
            "which the report measures against (make it with recipes/make_dataset.py, oracle on)"
        )

    observations = snapshot_observations(problem, test[: min(n, 64)]) if half else None
    split_id = split_fingerprint(test)  # what the figures kept in the policy files were measured on
    evaluations = [evaluate_agent(run, problem, test, ref, observations, half, split_id, made_for) for run in runs]
    agents = [e.row for e in evaluations]
    per = {e.row["label"]: e.per_snapshot for e in evaluations}
    safe = [e for e in evaluations if is_safe_agent(e.state["meta"])]

    baselines = baseline_rows(problem, test, ref)
    adopt_report_figures(evaluations, baselines, split_id)
    oracle_diff = ref.loss_diff_pct(ref.oracle_loss, ref.oracle_ok)
    optimum_diff = ref.loss_diff_pct(ref.optimum_loss, ref.optimum_ok) if ref.has_optimum else None
    counts = {"Benchmark": test["benchmark", "overflow_count"].numpy()}
    counts.update({a["label"]: per[a["label"]]["overflow_count"] for a in agents})
    oracle_label, oracle_counts = labelled_overflow_counts(test)
    counts[oracle_label] = oracle_counts
    if ensemble and safe:
        problem.engine.n_threads = 1  # the ensemble decides one snapshot at a time, validating on its own threads
        validated = evaluate_ensemble(
            problem, [e.policy for e in safe], test, ref, ensemble_validation, ensemble_fallback, made_for
        )
        counts["Validated ensemble"] = validated.overflow_counts
        baselines.append(validated.row)

    records = [e.record for e in evaluations]
    curves = training_curves(agents, records)
    out_dir.mkdir(parents=True, exist_ok=True)  # only now: refused input leaves no folder behind
    names = paper_figures(out_dir, agents, curves, per, oracle_diff, optimum_diff) if figures else []
    if save_policies:
        _save_policies(out_dir / "policies", evaluations)
    if figures:
        write_training_log(out_dir / "training_curves.csv", agents, records)
        if lambda_cost_figure(out_dir / "training_curves.csv", out_dir / LAMBDA_COST_FIGURE):
            names.append(LAMBDA_COST_FIGURE)
    for agent in agents:
        agent["path"] = _relative_to_cwd(agent["path"])
    report = {
        "grid": grid.name,
        **({"trained_on": {"grid": trained.name, "fingerprint": made_for}} if made_for else {}),
        "test_snapshots": n,
        "scenario": scenario,
        "freq_tolerance_hz": problem.freq_tolerance_hz,
        "hardware": hardware(),
        "powerflow_algorithm": problem.engine.algorithm,
        "command": command,
        "reference": "AC-OPF optimum" if ref.has_optimum else "oracle",
        "policy_dtype": policy_dtype,
        "agents": agents,
        "baselines": baselines,
        "figures": names,
    }
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=float))
    with open(out_dir / "agents.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=AGENT_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(agents + baselines)
    (out_dir / "report.md").write_text(report_markdown(report, counts))
    return report
