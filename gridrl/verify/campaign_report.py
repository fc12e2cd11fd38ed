"""The time-domain campaign's outputs: ``replays.csv`` (one row per snapshot and decision maker), the
figures (worst transient overloads and nadirs, distributions, step against ramp), ``report.json`` and
``report.md`` (``markdown``; ``render`` rewrites it from ``report.json``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from gridrl.verify.campaign_summary import relative_path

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
        f"{s['snapshots']} test snapshots of `{relative_path(s['dataset'])}`, "
        f"decisions of `{relative_path(s['report'])}`; "
        f"{s['replays_distinct']} distinct "
        f"replays in {s['wall_s'] / 60:.1f} min on {s['n_workers']} processes (CPU per replay: median "
        f"{_f(s['cpu_s_per_replay'].get('median'), 2)} s). Dynamics `{relative_path(s['dynamics'])}`; HVDC block at "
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
