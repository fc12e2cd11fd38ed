"""The runs a report evaluates and what their training left behind: the policy files found under the given
paths, each run's periodic evaluations (``progress.csv``), and the train command of a Hydra run."""

from __future__ import annotations

import csv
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
    ``policies/``: the agents a report shipped, evaluated on another split; no training figures then)."""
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


def lagrange_trace(run: Path) -> dict:
    """The multiplier over a run's periodic evaluations (``progress.csv``): ``lagrange_max`` and
    ``lagrange_final``, and ``lagrange_left_zero`` (whether it ever rose above 0); {} without the file."""
    path = Path(run) / "progress.csv"
    if not path.is_file():
        return {}
    with open(path) as f:
        values = [float(r["lagrange"]) for r in csv.DictReader(f) if r.get("lagrange")]
    if not values:
        return {}
    return {"lagrange_max": max(values), "lagrange_final": values[-1], "lagrange_left_zero": max(values) > 0.0}


@dataclass
class TrainingCurve:
    """One algo's evaluation return during training: ``frames`` (F,) env steps and ``returns`` (seeds, F),
    every seed cut to the frames they all reached."""

    frames: np.ndarray
    returns: np.ndarray


def training_curves(agents: list[dict]) -> dict[str, TrainingCurve]:
    """Per algo: frames and the eval_return of every seed (progress.csv), aligned on common frames."""
    seeds: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for agent in agents:
        path = Path(agent["path"]) / "progress.csv"
        if not path.is_file():
            continue
        with open(path) as f:
            rows = [r for r in csv.DictReader(f) if r.get("eval_return")]
        frames = np.array([int(r["frames"]) for r in rows])
        values = np.array([float(r["eval_return"]) for r in rows])
        seeds.setdefault(agent["algo"], []).append((frames, values))
    curves = {}
    for algo, runs in seeds.items():
        common = min(len(f) for f, _ in runs)
        curves[algo] = TrainingCurve(frames=runs[0][0][:common], returns=np.stack([v[:common] for _, v in runs]))
    return curves


def write_training_log(path: Path, agents: list[dict]) -> None:
    """Every run's periodic evaluations (progress.csv) in one file, tagged with algo and seed."""
    with open(path, "w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=TRAINING_LOG_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for agent in agents:
            progress = Path(agent["path"]) / "progress.csv"
            if progress.is_file():
                with open(progress) as f:
                    for row in csv.DictReader(f):
                        writer.writerow({**row, "algo": agent["algo"], "seed": agent["seed"]})
