"""The time-domain campaign: a report's agents, the validated ensemble, the benchmark and the oracle
replayed on test snapshots, in worker processes, against their steady-state verdicts.

``run_campaign(report_dir, dataset_path, out_dir, n_snapshots)`` writes ``report.md``, ``report.json``,
``replays.csv`` and the figures into ``out_dir``. Here: the decisions to replay (made in this
process) and the run; the replays in ``gridrl.verify.campaign_worker``, the findings in
``gridrl.verify.campaign_summary``, the outputs in ``gridrl.verify.campaign_report``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from gridrl.deploy import EnsembleDecider, Snapshot
from gridrl.envs import LEGACY_ACTION_MODE, action_mode_of, apply_redispatch, observation_vector
from gridrl.errors import InputError
from gridrl.grid import load_grid
from gridrl.scenarios.dataset import load_dataset, stored_result
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.workers import ProcessPool
from gridrl.verify.campaign_report import CSV_FIELDS, make_figures, markdown, render, write_outputs
from gridrl.verify.campaign_summary import FLOW_AGREEMENT_MW, FREQ_AGREEMENT_HZ, summarise
from gridrl.verify.campaign_worker import Replayer, ReplayerSpec
from gridrl.verify.replay import TimeDomainSimulator, prepare_andes

__all__ = [
    "CSV_FIELDS",
    "FLOW_AGREEMENT_MW",
    "FREQ_AGREEMENT_HZ",
    "CampaignError",
    "Replayer",
    "ReplayerSpec",
    "agent_proposals",
    "campaign_decisions",
    "make_figures",
    "markdown",
    "render",
    "run_campaign",
    "summarise",
    "write_outputs",
]


class CampaignError(InputError):
    """A campaign asked for with inputs it cannot use (no policies, a dataset of another grid)."""


# ---------------------------------------------------------------------------------------------- decisions
def agent_proposals(decider: EnsembleDecider, snap: Snapshot, post) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's proposal as the validated ensemble computes it: (n_agents, n_gen) setpoints and
    (n_agents, n_load) shed MW (a non-finite action is clipped to the benchmark's zero here)."""
    problem = decider.problem
    obs = torch.as_tensor(observation_vector(problem, post), dtype=torch.float32)
    with torch.no_grad():
        raw = np.concatenate([torch.as_tensor(p(obs)).cpu().numpy().reshape(1, -1) for p in decider.policies])
    actions = np.clip(np.nan_to_num(raw.astype(np.float64), nan=0.0), -1.0, 1.0)
    m, g = len(actions), problem.grid
    modes = np.array([action_mode_of(p) or LEGACY_ACTION_MODE for p in decider.policies])
    return apply_redispatch(
        problem,
        actions,
        np.repeat(snap.gen_setpoint_mw[None], m, axis=0),
        np.repeat(snap.load_p_mw[None], m, axis=0),
        np.zeros((m, g.n_load)),
        imbalance_mw=np.repeat(post.primary_response_mw, m),
        mode=modes,
    )


def campaign_decisions(problem: ControlProblem, decider: EnsembleDecider, labels: list[str], test, rows) -> list[dict]:
    """Per snapshot row: the decision makers' setpoints (agents, ensemble, benchmark, oracle labels)."""
    tasks = []
    for r in rows:
        row = test[int(r)]
        snap = Snapshot.from_mapping(row)
        post = stored_result(row, "post")
        if post is None:
            post = problem.solve(snap.inputs())
        sp, shed = agent_proposals(decider, snap, post)
        makers = {label: (sp[i], shed[i]) for i, label in enumerate(labels)}
        d = decider.decide(snap, post=post)
        makers["validated ensemble"] = (d.gen_setpoint_mw, d.shed_mw)
        bench = problem.benchmark_setpoints(snap.gen_setpoint_mw[None], post.primary_response_mw)[0]
        makers["benchmark"] = (bench, np.zeros(problem.grid.n_load))
        makers["oracle"] = (row["oracle", "gen_setpoint_mw"].numpy(), row["oracle", "shed_mw"].numpy())
        tasks.append(
            {
                "row": int(r),
                "lost_mw": float(row["lost_mw"]),
                "makers": {
                    k: (np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
                    for k, (a, b) in makers.items()
                },
                "ensemble_source": d.source,
                "candidates": d.candidates,
            }
        )
    return tasks


def run_campaign(
    report_dir: str | Path,
    dataset_path: str | Path,
    out_dir: str | Path,
    n_snapshots: int = 200,
    n_workers: int = 2,
    step_check: bool = True,
    options: dict | None = None,
    command: str = "",
    progress: bool = True,
) -> dict:
    """Replay every decision maker of ``report_dir`` (its ``report.json`` and ``policies/``) on the first
    ``n_snapshots`` rows of ``dataset_path``'s test split, in ``n_workers`` processes, and write the
    time-domain report into ``out_dir``. ``options``: ``TimeDomainSimulator`` timings (``t_end_s``,
    ``decision_delay_s``, ``ramp_s``). ``step_check``: replay the ensemble's decision with a step too."""
    report_dir, out_dir = Path(report_dir), Path(out_dir)
    report_file = report_dir / "report.json"
    if not report_file.is_file():
        raise CampaignError(f"{report_file}: no report (make it with recipes/evaluate.py)")
    report = json.loads(report_file.read_text())
    grid_name = report.get("grid")
    if not isinstance(grid_name, str):
        raise CampaignError(f"{report_file}: key 'grid' missing or not a grid name")
    tol = float(report.get("freq_tolerance_hz", 0.02))
    problem = ControlProblem(load_grid(grid_name), freq_tolerance_hz=tol)
    policy_files = sorted((report_dir / "policies").glob("*.pt"))
    if not policy_files:
        raise CampaignError(f"{report_dir}/policies: no saved policies (*.pt) to replay")
    decider = EnsembleDecider.from_report(problem, report_dir, fallback="oracle")
    labels = [p.stem.replace("_seed", " seed ") for p in policy_files]
    _, test, _ = load_dataset(dataset_path)
    if "oracle" not in test.keys():
        raise CampaignError(f"{dataset_path}: the test split has no oracle labels (make_dataset oracle=true)")
    n = min(int(n_snapshots), int(test.batch_size[0]))
    t_start = time.perf_counter()
    tasks = campaign_decisions(problem, decider, labels, test, range(n))
    prepare_andes()  # generated code in place before the workers start
    opts = dict(options or {})
    spec = ReplayerSpec(grid_name, tol, str(dataset_path), opts, step_check)
    results: list[dict] = []
    if n_workers <= 1:
        replayer = spec.build()
        for k, task in enumerate(tasks):
            results.append(replayer.run(task))
            if progress:
                print(f"replayed snapshot {k + 1}/{n}", flush=True)
    else:
        with ProcessPool(spec, n_workers, "spawn") as pool:
            for k, res in enumerate(pool.imap(tasks)):
                results.append(res)
                if progress and (k + 1) % 10 == 0:
                    print(f"replayed {k + 1}/{n} snapshots ({time.perf_counter() - t_start:.0f} s)", flush=True)
    wall = time.perf_counter() - t_start
    sim = TimeDomainSimulator(problem, **opts)
    summary = summarise(problem, tasks, results, sim, wall, n_workers, command, report_dir, dataset_path)
    write_outputs(out_dir, problem, summary, tasks, results)
    return summary
