"""The runs a report evaluates and what their training left behind: the policy files found under the given
paths and each run's training record (``training_record``: its final figures, its periodic evaluations and the
train command of a Hydra run), read from the run folder or, for a policy file a report saved, from the record the
report kept in it."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from gridrl.deploy import read_policy_file

#: the columns of a report's ``training_curves.csv``: every run's periodic evaluations, tagged with algo and seed
TRAINING_LOG_FIELDS = (
    "algo",
    "seed",
    "frames",
    "eval_success_rate",
    "eval_return",
    "eval_unsolved_frequency",
    "eval_unsolved_flows",
    "train_cost_cumulative",
    "lagrange",
    "seconds",
)


def find_runs(paths: list[str | Path]) -> list[Path]:
    """What ``make_report`` evaluates under each path: a training run folder (holding ``policy.pt``), a Hydra
    multirun folder of them, or saved policies (a ``.pt`` file, a folder of them, or a report folder with its
    ``policies/``: the agents a report saved, with the training records it kept in their files)."""
    runs: list[Path] = []
    for path in map(Path, paths):
        if (path / "policy.pt").is_file() or (path.is_file() and path.suffix == ".pt"):
            runs.append(path)
        elif path.is_dir():
            found = sorted(p.parent for p in path.rglob("policy.pt")) or sorted(path.glob("*.pt"))
            found = found or sorted((path / "policies").glob("*.pt"))
            if not found:
                raise FileNotFoundError(
                    f"{path}: no policy.pt in it or below it and no saved policies (*.pt, policies/*.pt) in it"
                )
            runs.extend(found)
        else:
            raise FileNotFoundError(f"{path}: not a run folder, a multirun folder or a saved policy (.pt)")
    return runs


@dataclass(frozen=True)
class RunFile:
    """One run a report evaluates: its folder or ``.pt`` file (``run``), the policy file read from it
    (``path``) and that file's state (``actor`` weights, layout ``meta``, training ``config``)."""

    run: Path
    path: Path
    state: dict


def read_runs(paths: list[str | Path]) -> list[RunFile]:
    """The runs under ``paths`` (``find_runs``) with their policy files, ordered by algo, then seed."""
    runs = []
    for run in find_runs(paths):
        path, state = read_policy_file(run)
        runs.append(RunFile(run, path, state))
    return sorted(runs, key=lambda r: (str(r.state["meta"].get("algo")), int(r.state["meta"].get("seed", 0))))


def train_command(run: Path) -> str | None:
    """The train recipe's command line of a Hydra run (its ``.hydra/overrides.yaml``), paths under the
    working folder written relative to it; None for a run made otherwise."""
    overrides = run / ".hydra" / "overrides.yaml"
    if not overrides.is_file():
        return None
    line = "python recipes/train.py " + " ".join(str(o) for o in OmegaConf.load(overrides))
    return line.replace(f"{Path.cwd()}/", "")


#: the final figures of a run (its ``result.json``) that a report shows and keeps in the policy files it saves
RESULT_KEYS = (
    "train_cost_cumulative",
    "train_frames",
    "train_seconds",
    "peak_rss_mb",
    "greedy",
    "rejected_transitions",
    "test_split",  # the split the run's own final evaluation (eval_per_snapshot.npz) was measured on
    "greedy_from",  # a greedy step taken again (recipes/greedy.py): the run it was taken from and the command
)
#: the columns of a run's periodic evaluations (``progress.csv``) a report keeps
PROGRESS_KEYS = TRAINING_LOG_FIELDS[2:]


def _number(text: str | None) -> int | float | None:
    """A progress.csv cell as a number (an integer where written as one), None where empty."""
    if text in ("", None):
        return None
    return int(text) if text.lstrip("-").isdigit() else float(text)


def _progress_rows(path: Path, keep=lambda row: True) -> list[dict]:
    """The rows ``keep`` selects of a progress.csv or training_curves.csv, ``PROGRESS_KEYS`` as numbers ([] without
    the file)."""
    if not path.is_file():
        return []
    with open(path) as f:
        return [{k: _number(r.get(k)) for k in PROGRESS_KEYS} for r in csv.DictReader(f) if keep(r)]


def training_record(run: RunFile) -> dict:
    """What ``run``'s training left behind: ``result`` (``RESULT_KEYS`` of its ``result.json``), ``progress``
    (its periodic evaluations, ``PROGRESS_KEYS`` as numbers) and ``train_command``; read from a run folder, or
    for a policy file from the ``training`` record a report saved in it, or from the report it lies in
    (``_report_record``); empty where there is none of these."""
    if run.run.is_file():
        saved = run.state.get("training") or _report_record(run)
        return {"result": {}, "progress": [], "train_command": None, **saved}
    result_path = run.run / "result.json"
    result = json.loads(result_path.read_text()) if result_path.is_file() else {}
    return {
        "result": {k: result[k] for k in RESULT_KEYS if k in result},
        "progress": _progress_rows(run.run / "progress.csv"),
        "train_command": train_command(run.run),
    }


def baseline_identity(baselines: list[dict]) -> list[list]:
    """What identifies the split a report's figures were measured on, in its baseline rows (the benchmark's, the
    oracle's and the optimum's counts and mean loss differences: sums over every snapshot and its labels)."""
    keys = ("label", "total_cases", "success_rate", "unsolved_frequency", "unsolved_flows", "mean_loss_diff_pct")
    return [[row.get(k) for k in keys] for row in baselines if not row["label"].startswith("validated ensemble")]


def _report_record(run: RunFile) -> dict:
    """The training record of a policy file saved by a report before its files kept one: the agent's row in that
    report's ``report.json`` and its rows of ``training_curves.csv`` (algo and seed matched), its figures before the
    greedy step with the report's ``baseline_identity``; {} for a file outside a report or without a row there."""
    report_dir = run.run.parent.parent
    if run.run.parent.name != "policies" or not (report_dir / "report.json").is_file():
        return {}
    report = json.loads((report_dir / "report.json").read_text())
    meta = run.state["meta"]
    row = next((a for a in report["agents"] if (a["algo"], a["seed"]) == (meta["algo"], meta["seed"])), None)
    if row is None:
        return {}
    mine = (str(meta["algo"]), str(meta["seed"]))
    record = {
        "result": {k: row[k] for k in RESULT_KEYS if row.get(k) is not None},
        "progress": _progress_rows(report_dir / "training_curves.csv", lambda r: (r["algo"], r["seed"]) == mine),
        "train_command": row.get("train_command"),
    }
    if "before_greedy" in row:
        record["before_greedy"] = {"baselines": baseline_identity(report["baselines"]), "row": row["before_greedy"]}
    return record


def lagrange_trace(progress: list[dict]) -> dict:
    """The multiplier over a run's periodic evaluations (``training_record``'s ``progress``): ``lagrange_max``
    and ``lagrange_final``, and ``lagrange_left_zero`` (whether it ever rose above 0); {} without any."""
    values = [r["lagrange"] for r in progress if r.get("lagrange") is not None]
    if not values:
        return {}
    return {"lagrange_max": max(values), "lagrange_final": values[-1], "lagrange_left_zero": max(values) > 0.0}


@dataclass
class TrainingCurve:
    """One algo's evaluation return during training: ``frames`` (F,) env steps and ``returns`` (seeds, F),
    every seed cut to the frames they all reached."""

    frames: np.ndarray
    returns: np.ndarray


def training_curves(agents: list[dict], records: list[dict]) -> dict[str, TrainingCurve]:
    """Per algo: frames and the eval_return of every seed (the ``records``' progress, one per agent), aligned
    on common frames."""
    seeds: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for agent, record in zip(agents, records):
        rows = [r for r in record.get("progress", []) if r.get("eval_return") is not None]
        if not rows:
            continue
        frames = np.array([int(r["frames"]) for r in rows])
        values = np.array([float(r["eval_return"]) for r in rows])
        seeds.setdefault(agent["algo"], []).append((frames, values))
    curves = {}
    for algo, runs in seeds.items():
        common = min(len(f) for f, _ in runs)
        curves[algo] = TrainingCurve(frames=runs[0][0][:common], returns=np.stack([v[:common] for _, v in runs]))
    return curves


def write_training_log(path: Path, agents: list[dict], records: list[dict]) -> None:
    """Every run's periodic evaluations (the ``records``' progress, one per agent) in one file, tagged with algo
    and seed."""
    with open(path, "w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=TRAINING_LOG_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for agent, record in zip(agents, records):
            for row in record.get("progress", []):
                writer.writerow({**row, "algo": agent["algo"], "seed": agent["seed"]})
