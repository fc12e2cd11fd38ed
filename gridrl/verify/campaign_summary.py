"""The time-domain campaign's findings (``summarise``): per decision maker, steady-state and time-domain
success, transient overloads, nadir, RoCoF and recovery; the agreement of the settled replays with
the power flow, every disagreement with its cause; the ensemble's choice ranked by transient overload;
and the cost of a time-domain check per decision."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

#: agreement asked of a settled replay with our power flow
FREQ_AGREEMENT_HZ = 1e-3
FLOW_AGREEMENT_MW = 2.0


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
        "report": relative_path(str(report_dir)),
        "dataset": relative_path(str(dataset_path)),
        "command": command,
        "snapshots": len(tasks),
        "replays_distinct": len(distinct),
        "n_workers": n_workers,
        "wall_s": wall_s,
        "cpu_s_per_replay": _stats(cpu),
        "freq_tolerance_hz": tol,
        "limits_mw": dict(zip(names, map(float, limit))),
        "dynamics": relative_path(str(sim.dynamics.path)),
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


def relative_path(path: str) -> str:
    """``path`` relative to the working directory when it lies below it (the repository's own files)."""
    p = Path(path).resolve()
    return os.path.relpath(p) if p.is_relative_to(Path.cwd()) else str(path)
