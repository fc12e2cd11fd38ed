"""The report's text (markdown): the paper's Table II (with eq. 23 and the share of the reference's loss
reduction), Table III (snapshots by number of overflows), the training table and ``report.md`` as a whole."""

from __future__ import annotations

import numpy as np

from gridrl.scenarios.dataset import overflow_table


def _fmt(value, pct: bool = False, digits: int = 3) -> str:
    """A table cell: ``-`` for None or a non-finite float, a share in % with ``pct``, floats to ``digits``."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return f"{100 * value:.2f}" if pct else (f"{value:.{digits}f}" if isinstance(value, float) else str(value))


def table_ii(rows: list[dict]) -> str:
    """The paper's Table II (plus eq. 23 and the share of the reference's loss reduction) in markdown,
    one line per row dict (``label`` or ``algo`` + ``seed``, the counts of ``evaluate_policy``). The
    reference is the AC-OPF optimum where any row has ``optimum_share`` (then with the mean total-loss gap to
    it), else the oracle."""
    key = "optimum_share" if any(r.get("optimum_share") is not None for r in rows) else "oracle_share"
    share = "Share of optimum's loss reduction" if key == "optimum_share" else "Share of oracle's loss reduction"
    gap = key == "optimum_share"
    lines = [
        "| Agent | Total cases | Unsolved w.r.t. freq. | Unsolved w.r.t. flows | Success rate (%) | "
        f"Avg. decision time (ms) | Loss diff. eq. 23 (%) | {share} |" + (" Loss gap to optimum (%) |" if gap else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if gap else ""),
    ]
    for row in rows:
        label = row.get("label") or f"{row['algo']} seed {row['seed']}"
        lines.append(
            f"| {label} | {row['total_cases']} | {_fmt(row.get('unsolved_frequency'))} | "
            f"{_fmt(row.get('unsolved_flows'))} | {_fmt(row['success_rate'], pct=True)} | "
            f"{_fmt(row.get('mean_decision_ms'))} | {_fmt(row.get('mean_loss_diff_pct'))} | {_fmt(row.get(key))} |"
            + (f" {_fmt(row.get('optimum_gap_pct'))} |" if gap else "")
        )
    return "\n".join(lines)


def by_outage_table(rows: list[dict]) -> str:
    """Success and the share of the reference's loss reduction on the snapshots with a branch out of service and
    on the others, one line per row that has them (``by_outage``)."""
    key = "optimum_share" if any(r.get("optimum_share") is not None for r in rows) else "oracle_share"
    lines = [
        "| Agent | with an outage: snapshots | success (%) | share | without: snapshots | success (%) | share |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        cells = []
        for part in (row["by_outage"].get(k, {}) for k in ("with_outage", "without_outage")):
            success = _fmt(part.get("success_rate"), pct=True)
            cells.append(f"{part.get('snapshots', 0)} | {success} | {_fmt(part.get(key))}")
        label = row.get("label") or f"{row['algo']} seed {row['seed']}"
        lines.append(f"| {label} | {' | '.join(cells)} |")
    return "\n".join(lines)


def shedding_table(rows: list[dict]) -> str:
    """Load shedding against the reference's minimum, one line per row that has it (``by_shedding``): where the
    reference sheds, the mean MW of each and the success; where it sheds nothing, the snapshots shed on anyway."""
    lines = [
        "| Agent | snapshots needing shed | mean shed (MW) | reference's minimum (MW) | shed / minimum | success (%) "
        "| snapshots needing none | shed on anyway | MW shed there |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        s = row["shedding"]
        label = row.get("label") or f"{row['algo']} seed {row['seed']}"
        lines.append(
            f"| {label} | {s['needed_snapshots']} | {_fmt(s['mean_shed_mw_where_needed'])} | "
            f"{_fmt(s['reference_mean_shed_mw_where_needed'])} | {_fmt(s['shed_over_minimum'])} | "
            f"{_fmt(s['success_rate_where_needed'], pct=True)} | {s['none_needed_snapshots']} | "
            f"{s['unnecessary_shed_snapshots']} | {_fmt(s['unnecessary_shed_mw'])} |"
        )
    return "\n".join(lines)


def _greedy_cell(greedy: dict | None) -> str:
    """The training table's summary of a run's greedy improvement (conf/greedy/)."""
    if not greedy:
        return "-"
    return (
        f"{greedy.get('objective', 'critics')}, {greedy['updates_kept']} / {greedy['updates']}, "
        f"{greedy['validation_loss_mw_before']:.2f} -> {greedy['validation_loss_mw_after']:.2f}"
    )


def _training_lines(train: list[dict]) -> list[str]:
    """The training section: one row per trained agent, the mean cumulative training cost per algo, the
    train commands, and SSAC's cost against plain SAC's."""
    lines = [
        "## Training",
        "",
        "| Agent | exploration | env steps | seconds | peak memory (MB) | overflows met while training "
        "(cumulative cost) | lambda: max, final | rejected draws stored unexecuted | greedy step: objective, "
        "updates kept / taken, validation losses (MW) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {a['label']} | {a.get('safe_exploration', 'none')} | {a['train_frames']} | {a['train_seconds']:.0f} | "
        f"{_fmt(a.get('peak_rss_mb'), digits=0)} | {a['train_cost_cumulative']:.0f} | "
        f"{_fmt(a.get('lagrange_max'), digits=4)}, {_fmt(a.get('lagrange_final'), digits=4)} | "
        f"{a.get('rejected_transitions', 0)} | {_greedy_cell(a.get('greedy'))} |"
        for a in train
    ]
    by_algo: dict[str, list[float]] = {}
    for a in train:
        by_algo.setdefault(a["algo"], []).append(float(a["train_cost_cumulative"]))
    lines += [
        "",
        "Mean cumulative training cost over seeds: "
        + "; ".join(
            f"{algo} {np.mean(v):.0f} (min {np.min(v):.0f}, max {np.max(v):.0f}, {len(v)} seeds)"
            for algo, v in by_algo.items()
        ),
        "",
    ]
    commands = [a["train_command"] for a in train if a.get("train_command")]
    if commands:
        lines += ["Trained with (each run's `.hydra/overrides.yaml`):", ""] + [f"    {c}" for c in commands] + [""]
    if "ssac" in by_algo and "sac" in by_algo:
        ratio = np.mean(by_algo["ssac"]) / max(np.mean(by_algo["sac"]), 1e-9)
        lines += [f"SSAC's mean cumulative training cost is {ratio:.2f} of plain SAC's.", ""]
    return lines


#: the paper's own figures (Zhou et al., Tables II and III, Fig. 6), printed beside every report's
PAPER_FIGURES = (
    "The paper's own figures (East China grid, 4,463 buses, five SSAC agents on 20,000 test snapshots): success "
    "99.57-100 % per agent, eq. 23 loss improvement against its proportional benchmark 1.826-3.071 % on average, "
    "decisions under 20 ms (the policy alone); its benchmark overflows on every test snapshot (1 to 3 elements)."
)


def scenario_sentence(scenario: dict | None) -> str:
    """What a split's snapshots were sampled with (a dataset meta's ``scenario``), in one sentence."""
    if not scenario:
        return ""
    low, high = (100 * x for x in scenario["load_scale"])
    outages = scenario["line_outage_probability"]
    candidates = scenario["outage_candidates"]
    return (
        f"Sampled with every load at {low:.0f}-{high:.0f} % of nominal, "
        f"{100 * scenario['monopole_probability']:.0f} % single-pole blocks, "
        + (
            f"one branch out in {100 * outages:.0f} % of snapshots "
            f"({f'{len(candidates)} listed candidates' if candidates else 'any non-monitored, non-islanding branch'}), "
            if outages
            else "no branch outage, "
        )
        + f"HVDC infeeds scheduled at {100 * scenario['hvdc_scale']:.0f} % of their rating."
    )


def report_markdown(report: dict, counts: dict) -> str:
    """``report.md`` of a report dict (``make_report``'s) and Table III's overflow counts per decision maker
    (name -> (N,) counts)."""
    lines = [f"# Evaluation report: {report['grid']}", ""]
    if report["command"]:
        lines += ["Made with:", "", f"    {report['command']}", ""]
    lines += [
        f"{report['test_snapshots']} held-out test snapshots; success = converged, no monitored element above "
        f"its limit and |delta f| <= {report['freq_tolerance_hz']} Hz. Decision times on {report['hardware']}"
        + (f", power flows by {report['powerflow_algorithm']}." if report.get("powerflow_algorithm") else ".")
        + (f" {scenario_sentence(report.get('scenario'))}" if report.get("scenario") else "")
        + (
            f" The agents were trained on grid {report['trained_on']['grid']!r} and decide here, unchanged, on this "
            "changed grid of their layout."
            if report.get("trained_on")
            else ""
        ),
        "",
        "## Table II: testing results",
        "",
        table_ii(report["agents"] + report["baselines"]),
        "",
        PAPER_FIGURES,
    ]
    split = [r for r in report["agents"] + report["baselines"] if r.get("by_outage")]
    if split:
        lines += ["", "With and without a branch out of service (the same decisions):", "", by_outage_table(split)]
    shedding = [r for r in report["agents"] + report["baselines"] if r.get("shedding")]
    if shedding:
        first = shedding[0]["shedding"]
        lines += [
            "",
            f"Load shedding against the {first['reference']}'s minimum (a decision sheds when it sheds more than "
            f"{first['resolution_mw']} MW in all):",
            "",
            shedding_table(shedding),
        ]
    ens = [b for b in report["baselines"] if "decisions_by_source" in b]
    if ens:
        e = ens[0]
        lines += [
            "",
            f"Validated ensemble: decisions by source {e['decisions_by_source']}; executed actions leaving an "
            f"overflow on a snapshot the reference ({report['reference']}) solves: "
            f"{e['overflow_where_reference_feasible']}.",
        ]
    pure = [
        {"label": f"{a['label']} before the greedy step", "total_cases": a["total_cases"], **a["before_greedy"]}
        for a in report["agents"]
        if a.get("before_greedy")
    ]
    if pure:
        lines += [
            "",
            "The agents as their training left them, before the greedy step (beyond the paper; conf/greedy/):",
            "",
            table_ii(pure),
        ]
    lines += ["", "## Table III: snapshots by number of overflows", "", overflow_table(counts), ""]
    train = [a for a in report["agents"] if a.get("train_cost_cumulative") is not None]
    if train:
        lines += _training_lines(train)
    halves = [a for a in report["agents"] if "float16_vs_float32" in a]
    if halves:
        lines += [
            "Policies saved and evaluated with float16 weights (computed in float32); against the float32 "
            "policies: "
            + "; ".join(
                f"{a['label']} max action difference {a['float16_vs_float32']['max_action_diff']:.1e}, "
                f"{a['float16_vs_float32']['outcome_changes']} of {a['total_cases']} outcomes changed"
                for a in halves
            ),
            "",
        ]
    lines += ["## Figures", ""] + [f"![{name}]({name})" for name in report["figures"]] + [""]
    return "\n".join(lines)
