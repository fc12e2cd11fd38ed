"""The time-domain campaign: a report's agents, the validated ensemble, the benchmark and the oracle
replayed on test snapshots, in worker processes, against their steady-state verdicts.

``run_campaign(report_dir, dataset_path, out_dir, n_snapshots)`` writes ``report.md``, ``report.json``,
``replays.csv`` and the figures into ``out_dir``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from gridrl.deploy import EnsembleDecider, Snapshot
from gridrl.envs import apply_redispatch, observation_vector
from gridrl.errors import InputError
from gridrl.grid import load_grid
from gridrl.scenarios.dataset import load_dataset, stored_result
from gridrl.scenarios.problem import ControlProblem
from gridrl.verify.replay import TimeDomainSimulator, prepare_andes

#: agreement asked of a settled replay with our power flow
FREQ_AGREEMENT_HZ = 1e-3
FLOW_AGREEMENT_MW = 2.0
#: points kept of each trace for the figures (every n-th stored step)
_DECIMATE = 3

CSV_FIELDS = (
    "snapshot",
    "maker",
    "lost_mw",
    "ok",
    "pf_feasible",
    "success",
    "settled",
    "pf_freq_dev_hz",
    "settled_freq_dev_hz",
    "freq_gap_hz",
    "flow_gap_mw",
    "nadir_hz",
    "rocof_hz_per_s",
    "recovered_after_s",
    "transient_overload_s",
    "overload_mw_s",
    "worst_element",
    "loss_mw",
    "run_s",
    "reason",
)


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
    modes = np.array([(getattr(p, "meta", None) or {}).get("action_mode", "reserve_share") for p in decider.policies])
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


# ---------------------------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(grid_name: str, freq_tolerance_hz: float, dataset_path: str, options: dict, step_check: bool) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    problem = ControlProblem(load_grid(grid_name), freq_tolerance_hz=freq_tolerance_hz)
    _WORKER["problem"] = problem
    _WORKER["sim"] = TimeDomainSimulator(problem, **options)
    _WORKER["step"] = TimeDomainSimulator(problem, **{**options, "ramp_s": 0.0}) if step_check else None
    _WORKER["test"] = load_dataset(dataset_path)[1]


def _trace(rep) -> dict:
    sl = slice(None, None, _DECIMATE)
    return {
        "t_s": rep.t_s[sl].astype(np.float32),
        "coi_freq_dev_hz": rep.coi_freq_dev_hz[sl].astype(np.float32),
        "monitored_flow_mw": rep.monitored_flow_mw[sl].astype(np.float32),
    }


def _replay_task(task: dict) -> dict:
    sim = _WORKER["sim"]
    problem = _WORKER["problem"]
    row = _WORKER["test"][task["row"]]
    prep = sim.prepare(row)
    seen: dict[bytes, dict] = {}
    out = {"row": task["row"], "results": {}, "traces": {}}
    for maker, (sp, shed) in task["makers"].items():
        key = sp.tobytes() + shed.tobytes()
        if key in seen:  # the ensemble executes one of the agents' proposals: replayed once
            out["results"][maker] = dict(seen[key])
            out["traces"][maker] = out["traces"][seen[key]["_maker"]]
            continue
        t0 = time.process_time()
        rep = sim.replay(prep, _Decision(sp, shed))
        cpu = time.process_time() - t0
        res = rep.summary()
        res["cpu_s"] = cpu
        res["loss_mw"] = float(problem.solve(prep.snapshot.inputs(sp[None], shed[None])).loss_mw[0])
        res["_maker"] = maker
        seen[key] = res
        out["results"][maker] = res
        out["traces"][maker] = _trace(rep)
    if _WORKER["step"] is not None:
        sp, shed = task["makers"]["validated ensemble"]
        rep = _WORKER["step"].replay(row, _Decision(sp, shed))
        out["step"] = rep.summary()
        out["step_trace"] = _trace(rep)
    return out


class _Decision:
    def __init__(self, gen_setpoint_mw, shed_mw):
        self.gen_setpoint_mw, self.shed_mw = gen_setpoint_mw, shed_mw


# ---------------------------------------------------------------------------------------------- campaign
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
    init = (grid_name, tol, str(dataset_path), opts, step_check)
    results: list[dict] = []
    if n_workers <= 1:
        _init_worker(*init)
        for k, task in enumerate(tasks):
            results.append(_replay_task(task))
            if progress:
                print(f"replayed snapshot {k + 1}/{n}", flush=True)
    else:
        with ProcessPoolExecutor(
            n_workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=init
        ) as pool:
            for k, res in enumerate(pool.map(_replay_task, tasks, chunksize=1)):
                results.append(res)
                if progress and (k + 1) % 10 == 0:
                    print(f"replayed {k + 1}/{n} snapshots ({time.perf_counter() - t_start:.0f} s)", flush=True)
    wall = time.perf_counter() - t_start
    sim = TimeDomainSimulator(problem, **opts)
    summary = summarise(problem, tasks, results, sim, wall, n_workers, command, report_dir, dataset_path)
    write_outputs(out_dir, problem, summary, tasks, results)
    return summary


# ---------------------------------------------------------------------------------------------- analysis
def _overload_mw_s(res: dict, limit: np.ndarray) -> float:
    return float(res.get("overload_mw_s", 0.0))


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if not v.size:
        return {"n": 0}
    return {
        "n": int(v.size),
        "min": float(v.min()),
        "p5": float(np.percentile(v, 5)),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def _cause(res: dict, tol: float, names: list[str]) -> str:
    """Why a replay disagrees with the steady state (agreement or verdict)."""
    if not res["ok"]:
        return f"simulation failed: {res['reason']}"
    parts = []
    if not res["settled"]:
        parts.append(f"not settled at the end (COI drift {1e3 * res['settle_drift_hz']:.2f} mHz over the window)")
    if res["freq_gap_hz"] > FREQ_AGREEMENT_HZ:
        parts.append(f"settled delta f {1e3 * res['freq_gap_hz']:.2f} mHz from the power flow's")
    if res["flow_gap_mw"] > FLOW_AGREEMENT_MW:
        gap = np.abs(np.asarray(res["settled_flow_mw"]) - np.asarray(res["pf_flow_mw"]))
        parts.append(f"settled flow {gap.max():.2f} MW from the power flow's on {names[int(np.argmax(gap))]}")
    if res["pf_feasible"] != res["success"]:
        pf, td = res["pf_freq_dev_hz"], res["settled_freq_dev_hz"]
        if res["pf_feasible"] and abs(td) > tol and abs(pf) <= tol:
            parts.append(
                f"at the frequency band's edge: power flow {1e3 * pf:+.2f} mHz, time domain {1e3 * td:+.2f} mHz "
                f"(band +-{1e3 * tol:.0f} mHz; the settled states differ by {1e3 * abs(td - pf):.2f} mHz)"
            )
        elif not res["pf_feasible"] and res["success"]:
            parts.append(
                f"steady state infeasible (power flow delta f {1e3 * pf:+.2f} mHz or a flow above its limit), "
                f"time domain settles inside (delta f {1e3 * td:+.2f} mHz)"
            )
        else:
            parts.append("verdicts differ (flows near a limit)")
    return "; ".join(parts) or "-"


def summarise(problem, tasks, results, sim, wall_s, n_workers, command, report_dir, dataset_path) -> dict:
    """Tables and findings of a campaign (JSON-ready)."""
    names = [m.name for m in problem.grid.monitored]
    limit = problem.limit_mw
    tol = problem.freq_tolerance_hz
    makers = list(tasks[0]["makers"]) if tasks else []
    per_maker = {}
    rows = []
    for task, res in zip(tasks, results):
        for maker in makers:
            r = res["results"][maker]
            rows.append({"snapshot": task["row"], "maker": maker, "lost_mw": task["lost_mw"], **r})
    for maker in makers:
        mine = [r for r in rows if r["maker"] == maker]
        safe = [r for r in mine if r["pf_feasible"]]
        safe_ok = [r for r in safe if r["ok"]]
        over = [r for r in safe_ok if r["transient_overload_s"] > 0]
        per_maker[maker] = {
            "replays": len(mine),
            "simulated": sum(r["ok"] for r in mine),
            "steady_state_success": sum(r["pf_feasible"] for r in mine),
            "time_domain_success": sum(r["success"] for r in mine),
            "both": sum(r["pf_feasible"] and r["success"] for r in mine),
            "steady_safe_with_transient_overload": len(over),
            "transient_overload_s": _stats([r["transient_overload_s"] for r in safe_ok]),
            "transient_overload_s_when_overloaded": _stats([r["transient_overload_s"] for r in over]),
            "overload_mw_s": _stats([r["overload_mw_s"] for r in safe_ok]),
            "nadir_hz": _stats([r["nadir_hz"] for r in mine if r["ok"]]),
            "rocof_hz_per_s": _stats([r["rocof_hz_per_s"] for r in mine if r["ok"]]),
            "recovered_after_s": _stats([r["recovered_after_s"] for r in mine if r["ok"]]),
            "not_recovered": sum(r["ok"] and not np.isfinite(r["recovered_after_s"]) for r in mine),
            "mean_loss_mw": float(np.mean([r["loss_mw"] for r in mine])) if mine else math.nan,
        }
    # agreement on distinct replays (the ensemble's copies are not counted twice)
    distinct = [r for r in rows if r["_maker"] == r["maker"]]
    agree = [
        r["ok"]
        and r["pf_converged"]
        and r["freq_gap_hz"] <= FREQ_AGREEMENT_HZ
        and r["flow_gap_mw"] <= FLOW_AGREEMENT_MW
        for r in distinct
    ]
    disagreements = [
        {
            "snapshot": r["snapshot"],
            "maker": r["maker"],
            "freq_gap_mhz": 1e3 * r["freq_gap_hz"] if r["ok"] else None,
            "flow_gap_mw": r["flow_gap_mw"] if r["ok"] else None,
            "steady_state": r["pf_feasible"],
            "time_domain": r["success"],
            "cause": _cause(r, tol, names),
        }
        for r, a in zip(distinct, agree)
        if not a or r["pf_feasible"] != r["success"]
    ]
    freq_gaps = [r["freq_gap_hz"] for r in distinct if r["ok"]]
    flow_gaps = [r["flow_gap_mw"] for r in distinct if r["ok"]]
    # ranking the ensemble's feasible proposals by transient overload instead of losses alone
    agent_labels = [m for m in makers if m not in ("validated ensemble", "benchmark", "oracle")]
    changes, overload_saved, loss_cost, choices = 0, [], [], 0
    for res in results:
        feas = [(m, res["results"][m]) for m in agent_labels if res["results"][m]["pf_feasible"]]
        if not feas:
            continue
        choices += 1
        by_loss = min(feas, key=lambda mr: mr[1]["loss_mw"])
        by_transient = min(feas, key=lambda mr: (round(mr[1]["overload_mw_s"], 6), mr[1]["loss_mw"]))
        if by_transient[0] != by_loss[0] and by_transient[1]["overload_mw_s"] < by_loss[1]["overload_mw_s"] - 1e-6:
            changes += 1
            overload_saved.append(by_loss[1]["overload_mw_s"] - by_transient[1]["overload_mw_s"])
            loss_cost.append(by_transient[1]["loss_mw"] - by_loss[1]["loss_mw"])
    ens = [res["results"]["validated ensemble"] for res in results]
    step = [res["step"] for res in results if "step" in res]
    cpu = [r["cpu_s"] for r in distinct if "cpu_s" in r]
    n_agents = len(agent_labels)
    return {
        "grid": problem.grid.name,
        "report": _rel(str(report_dir)),
        "dataset": _rel(str(dataset_path)),
        "command": command,
        "snapshots": len(tasks),
        "replays_distinct": len(distinct),
        "n_workers": n_workers,
        "wall_s": wall_s,
        "cpu_s_per_replay": _stats(cpu),
        "freq_tolerance_hz": tol,
        "limits_mw": dict(zip(names, map(float, limit))),
        "dynamics": _rel(str(sim.dynamics.path)),
        "event": {
            "t_block_s": sim.t_block_s,
            "decision_delay_s": sim.t_decision_s - sim.t_block_s,
            "ramp_s": sim.ramp_s,
            "t_end_s": sim.simulation["t_end_s"],
            "step_s": sim.simulation["step_s"],
            "settle_window_s": sim.dynamics.settle["window_s"],
        },
        "makers": per_maker,
        "agreement": {
            "share": float(np.mean(agree)) if agree else math.nan,
            "replays": len(agree),
            "freq_gap_mhz": _stats([1e3 * g for g in freq_gaps]),
            "flow_gap_mw": _stats(flow_gaps),
            "freq_tolerance_mhz": 1e3 * FREQ_AGREEMENT_HZ,
            "flow_tolerance_mw": FLOW_AGREEMENT_MW,
        },
        "disagreements": disagreements,
        "ensemble_sources": _count(t["ensemble_source"].split()[0] for t in tasks),
        "transient_ranking": {
            "snapshots_with_a_feasible_proposal": choices,
            "choice_changes": changes,
            "overload_mw_s_saved": _stats(overload_saved),
            "loss_cost_mw": _stats(loss_cost),
        },
        "step_check": {
            "replays": len(step),
            "failed": sum(not s["ok"] for s in step),
            "failed_with_ramp": sum(not r["ok"] for r in ens),
            "time_domain_success": sum(s["success"] for s in step),
            "reasons": sorted({s["reason"][:160] for s in step if not s["ok"]}),
            "transient_overload_s": _stats([s["transient_overload_s"] for s in step if s["ok"]]),
        },
        "time_domain_check_cost": {
            "cpu_s_per_replay_median": float(np.median(cpu)) if cpu else math.nan,
            "per_decision_s_with_one_core": float(np.median(cpu)) * n_agents if cpu else math.nan,
            "agents": n_agents,
        },
    }


def _count(items) -> dict:
    out: dict[str, int] = {}
    for item in items:
        out[item] = out.get(item, 0) + 1
    return out


# ---------------------------------------------------------------------------------------------- outputs
def write_outputs(out_dir: Path, problem, summary: dict, tasks, results) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [m.name for m in problem.grid.monitored]
    with open(out_dir / "replays.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for task, res in zip(tasks, results):
            for maker, r in res["results"].items():
                over = np.asarray(r["overload_after_decision_s"])
                writer.writerow(
                    {
                        **{k: _round(v) for k, v in r.items() if k in CSV_FIELDS},
                        "snapshot": task["row"],
                        "maker": maker,
                        "lost_mw": task["lost_mw"],
                        "worst_element": names[int(np.argmax(over))] if over.size and over.max() > 0 else "",
                        "run_s": _round(r.get("cpu_s")),
                        "reason": r["reason"][:200],
                    }
                )
    figures = make_figures(out_dir, problem, summary, tasks, results)
    summary["figures"] = figures
    (out_dir / "report.json").write_text(json.dumps(summary, indent=2, default=float))
    (out_dir / "report.md").write_text(markdown(summary))


def _round(v):
    return round(v, 6) if isinstance(v, float) and np.isfinite(v) else v


def _worst(tasks, results, maker_filter, key, n=4, reverse=True):
    items = []
    for task, res in zip(tasks, results):
        for maker, r in res["results"].items():
            if maker_filter(maker, r) and r["_maker"] == maker:
                items.append((r[key], task["row"], maker))
    items.sort(reverse=reverse)
    out, rows = [], set()
    for item in items:  # one case per snapshot: the worst decision maker on it
        if item[1] not in rows:
            rows.add(item[1])
            out.append(item)
    return out[:n]


def make_figures(out_dir: Path, problem, summary: dict, tasks, results) -> list[str]:
    """Frequency and flowgate flow of the worst cases (style of the paper's Figs. 4-6), and the
    distributions of transient overload and nadir per decision maker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m.name for m in problem.grid.monitored]
    kinds = [m.kind for m in problem.grid.monitored]
    fg = kinds.index("flowgate") if "flowgate" in kinds else int(np.argmax(problem.limit_mw))
    limit = problem.limit_mw
    tol = problem.freq_tolerance_hz
    by_row = {res["row"]: res for res in results}
    worst = _worst(tasks, results, lambda m, r: r["pf_feasible"] and r["ok"], "overload_mw_s")
    files = []
    if worst:
        fig, (ax_f, ax_p) = plt.subplots(1, 2, figsize=(11, 3.8))
        colors = plt.cm.tab10(np.linspace(0, 1, 10))
        for k, (_, row, maker) in enumerate(worst):
            tr = by_row[row]["traces"][maker]
            r = by_row[row]["results"][maker]
            label = f"snapshot {row}, {maker} ({r['transient_overload_s']:.1f} s above)"
            ax_f.plot(tr["t_s"], 1e3 * tr["coi_freq_dev_hz"], color=colors[k], lw=1.2, label=label)
            ax_p.plot(tr["t_s"], tr["monitored_flow_mw"][:, fg], color=colors[k], lw=1.2, label=label)
            ax_p.axhline(r["pf_flow_mw"][fg], color=colors[k], lw=0.8, ls=":")
        ax_f.axhspan(-1e3 * tol, 1e3 * tol, color="0.9", zorder=0)
        ax_f.set_xlabel("time (s)"), ax_f.set_ylabel("COI frequency deviation (mHz)")
        ax_f.set_title("Frequency, worst transient overloads (steady-state safe)")
        ax_p.axhline(limit[fg], color="k", lw=1.0, ls="--", label=f"limit {limit[fg]:.0f} MW")
        ax_p.set_xlabel("time (s)"), ax_p.set_ylabel(f"{names[fg]} flow (MW)")
        ax_p.set_title("Flowgate flow (dotted: the power flow's steady state)")
        ax_p.legend(fontsize=7, loc="best")
        fig.tight_layout(), fig.savefig(out_dir / "fig_td1_worst_transient_overload.png", dpi=120), plt.close(fig)
        files.append("fig_td1_worst_transient_overload.png")
    nadir = _worst(tasks, results, lambda m, r: r["ok"] and m != "benchmark", "nadir_hz", reverse=False)
    if nadir:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for _, row, maker in nadir:
            tr = by_row[row]["traces"][maker]
            ax.plot(tr["t_s"], 1e3 * tr["coi_freq_dev_hz"], lw=1.2, label=f"snapshot {row}, {maker}")
        ax.axhspan(-1e3 * tol, 1e3 * tol, color="0.9", zorder=0)
        ax.set_xlabel("time (s)"), ax.set_ylabel("COI frequency deviation (mHz)")
        ax.set_title("Deepest nadirs"), ax.legend(fontsize=7)
        fig.tight_layout(), fig.savefig(out_dir / "fig_td2_deepest_nadir.png", dpi=120), plt.close(fig)
        files.append("fig_td2_deepest_nadir.png")
    makers = list(summary["makers"])
    fig, (ax_o, ax_n) = plt.subplots(1, 2, figsize=(11, 3.8))
    data_o, data_n = [], []
    for maker in makers:
        mine = [res["results"][maker] for res in results]
        data_o.append([r["transient_overload_s"] for r in mine if r["ok"] and r["pf_feasible"]] or [0.0])
        data_n.append([1e3 * r["nadir_hz"] for r in mine if r["ok"]] or [0.0])
    ax_o.boxplot(data_o, orientation="horizontal", tick_labels=makers)
    ax_o.set_xlabel("seconds above a limit after the re-dispatch (steady-state safe decisions)")
    ax_n.boxplot(data_n, orientation="horizontal", tick_labels=makers)
    ax_n.set_xlabel("COI nadir (mHz)")
    for ax in (ax_o, ax_n):
        ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout(), fig.savefig(out_dir / "fig_td3_overload_and_nadir.png", dpi=120), plt.close(fig)
    files.append("fig_td3_overload_and_nadir.png")
    step = [(res["row"], res["step"], res["step_trace"]) for res in results if "step" in res]
    failed = [s for s in step if not s[1]["ok"]] or [s for s in step if s[1]["transient_overload_s"] > 0]
    if failed:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for row, _s, tr in failed[:4]:
            ramp = by_row[row]["traces"]["validated ensemble"]
            (line,) = ax.plot(tr["t_s"], 1e3 * tr["coi_freq_dev_hz"], lw=1.2, label=f"snapshot {row}, step")
            ax.plot(
                ramp["t_s"],
                1e3 * ramp["coi_freq_dev_hz"],
                lw=1.0,
                ls="--",
                color=line.get_color(),
                label=f"snapshot {row}, ramp",
            )
        ax.set_xlabel("time (s)"), ax.set_ylabel("COI frequency deviation (mHz)")
        ax.set_title("Ensemble decision: step vs ramped setpoints"), ax.legend(fontsize=7)
        fig.tight_layout(), fig.savefig(out_dir / "fig_td4_step_vs_ramp.png", dpi=120), plt.close(fig)
        files.append("fig_td4_step_vs_ramp.png")
    return files


def _rel(path: str) -> str:
    """``path`` relative to the working directory when it lies below it (the repository's own files)."""
    p = Path(path).resolve()
    return os.path.relpath(p) if p.is_relative_to(Path.cwd()) else str(path)


def render(out_dir: str | Path) -> str:
    """Rewrite ``report.md`` from ``report.json`` (the tables only; the figures need the traces)."""
    out_dir = Path(out_dir)
    text = markdown(json.loads((out_dir / "report.json").read_text()))
    (out_dir / "report.md").write_text(text)
    return text


def _f(v, digits=3):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def markdown(s: dict) -> str:
    ev = s["event"]
    lines = [
        f"# Time-domain verification ({s['grid']}, ANDES)",
        "",
        f"Made with `{s['command']}`" if s["command"] else "",
        "",
        f"{s['snapshots']} test snapshots of `{_rel(s['dataset'])}`, decisions of `{_rel(s['report'])}`; "
        f"{s['replays_distinct']} distinct "
        f"replays in {s['wall_s'] / 60:.1f} min on {s['n_workers']} processes (CPU per replay: median "
        f"{_f(s['cpu_s_per_replay'].get('median'), 2)} s). Dynamics `{_rel(s['dynamics'])}`; HVDC block at "
        f"{ev['t_block_s']:g} s, setpoints from {ev['t_block_s'] + ev['decision_delay_s']:g} s (delay "
        f"{ev['decision_delay_s']:g} s) "
        f"ramped over {ev['ramp_s']:g} s, run to {ev['t_end_s']:g} s (step {1e3 * ev['step_s']:.1f} ms), settled = "
        "mean of the "
        f"last {ev['settle_window_s']:g} s.",
        "",
        "Time-domain success: the simulation runs to the end, has settled (COI drift over the window <= 0.5 mHz), "
        "the settled "
        f"COI delta f is within +-{1e3 * s['freq_tolerance_hz']:.0f} mHz and every settled monitored flow within "
        "its limit. "
        "Transient overload: seconds a monitored element spends above its limit after the re-dispatch starts.",
        "",
        "| Decision maker | Replays | Simulated | Steady-state success | Time-domain success | Both | Steady-safe "
        "with transient "
        "overload | Overload s (median / p95 / max, when overloaded) | Nadir mHz (min / median / max) | RoCoF Hz/s "
        "(max) | Back in band "
        "after s (median / p95) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for maker, m in s["makers"].items():
        o, nd, rc, rb = (
            m["transient_overload_s_when_overloaded"],
            m["nadir_hz"],
            m["rocof_hz_per_s"],
            m["recovered_after_s"],
        )
        lines.append(
            f"| {maker} | {m['replays']} | {m['simulated']} | {m['steady_state_success']} | "
            f"{m['time_domain_success']} | "
            f"{m['both']} | {m['steady_safe_with_transient_overload']} | "
            f"{_f(o.get('median'), 2)} / {_f(o.get('p95'), 2)} / {_f(o.get('max'), 2)} | "
            f"{_f(1e3 * nd['min'], 0) if nd.get('n') else '-'} / {_f(1e3 * nd['median'], 0) if nd.get('n') else '-'} / "
            f"{_f(1e3 * nd['max'], 0) if nd.get('n') else '-'} | {_f(rc.get('max'), 3)} | "
            f"{_f(rb.get('median'), 2)} / {_f(rb.get('p95'), 2)} |"
        )
    a = s["agreement"]
    lines += [
        "",
        "## Agreement with the steady-state power flow",
        "",
        f"Settled COI delta f within {a['freq_tolerance_mhz']:g} mHz and every settled monitored flow within "
        f"{a['flow_tolerance_mw']:g} MW of our power flow: **{100 * a['share']:.2f} %** of {a['replays']} distinct "
        "replays "
        f"(target >= 99 %). |delta f gap| mHz: median {_f(a['freq_gap_mhz'].get('median'))}, p95 "
        f"{_f(a['freq_gap_mhz'].get('p95'))}, "
        f"max {_f(a['freq_gap_mhz'].get('max'))}; flow gap MW: median {_f(a['flow_gap_mw'].get('median'))}, "
        f"p95 {_f(a['flow_gap_mw'].get('p95'))}, max {_f(a['flow_gap_mw'].get('max'))}.",
        "",
        "Every disagreement (agreement missed, or steady-state and time-domain verdicts differ): "
        f"{len(s['disagreements'])}",
        "",
        "| Snapshot | Decision maker | delta f gap (mHz) | flow gap (MW) | steady state | time domain | cause |",
        "|---|---|---|---|---|---|---|",
    ]
    for d in s["disagreements"]:
        lines.append(
            f"| {d['snapshot']} | {d['maker']} | {_f(d['freq_gap_mhz'], 2)} | {_f(d['flow_gap_mw'], 2)} | "
            f"{'success' if d['steady_state'] else 'fail'} | {'success' if d['time_domain'] else 'fail'} | "
            f"{d['cause']} |"
        )
    tr = s["transient_ranking"]
    lines += [
        "",
        "## Ranking the ensemble's proposals by transient overload",
        "",
        "Among the agents' steady-state feasible proposals, picking the one with the least transient overload (MW "
        "s above "
        f"limits after the re-dispatch; ties by losses) instead of the lowest losses changes the choice on "
        f"**{tr['choice_changes']} of {tr['snapshots_with_a_feasible_proposal']}** snapshots (overload saved MW s: "
        "median "
        f"{_f(tr['overload_mw_s_saved'].get('median'), 1)}, max {_f(tr['overload_mw_s_saved'].get('max'), 1)}; "
        "losses added MW: "
        f"median {_f(tr['loss_cost_mw'].get('median'), 2)}, max {_f(tr['loss_cost_mw'].get('max'), 2)}).",
    ]
    c = s["time_domain_check_cost"]
    lines += [
        "",
        f"Cost of such a check in the decider: {c['agents']} replays per decision at a median "
        f"{_f(c['cpu_s_per_replay_median'], 2)} "
        f"CPU s each = {_f(c['per_decision_s_with_one_core'], 1)} s on one core (against about 11 ms for the "
        "validated ensemble): "
        'too slow for the decision itself, so `EnsembleDecider` has no `verify="time_domain"` option.',
    ]
    st = s["step_check"]
    if st["replays"]:
        lines += [
            "",
            "## Step instead of ramp",
            "",
            f"The ensemble's decision replayed with the setpoints stepped at once (ramp 0 s): {st['failed']} of "
            f"{st['replays']} "
            f"simulations fail (with the ramp: {st['failed_with_ramp']}); time-domain success "
            f"{st['time_domain_success']}. "
            + ("Reasons: " + "; ".join(f"`{r}`" for r in st["reasons"][:3]) if st["reasons"] else ""),
        ]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in s.get("figures", [])]
    return "\n".join(lines) + "\n"
