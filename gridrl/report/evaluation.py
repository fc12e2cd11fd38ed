"""Every decision maker of a report evaluated on the test split: the trained agents (``evaluate_agent``), the
stored benchmark, oracle and AC-OPF optimum labels (``baseline_rows``) and the validated ensemble
(``evaluate_ensemble``), each as one row of Table II with its share of the reference's loss reduction."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import OmegaConf

from gridrl.deploy import EnsembleDecider, Snapshot, half_weights, policy_from_state, read_policy_file
from gridrl.envs import action_mode_of, observation_vector
from gridrl.powerflow import PowerFlowResult
from gridrl.report.runs import RunFile, baseline_identity, lagrange_trace, training_record
from gridrl.scenarios.dataset import stored_result
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.checkpoint import POLICY_BEFORE_GREEDY_FILE, POLICY_FILE
from gridrl.training.config import exploration_name
from gridrl.training.evaluation import References, call_times_ms, evaluate_policy, reduction_share  # noqa: F401


def policy_decision_ms(policy, obs_size: int, repeats: int = 200) -> dict:
    """Wall time (ms) of one deterministic decision at batch 1: median, p99."""
    obs = torch.zeros(1, obs_size)
    with torch.no_grad():
        times = call_times_ms(lambda: policy(obs), repeats, warmup=10)
    return {"median": float(np.median(times)), "p99": float(np.percentile(times, 99))}


class PlainActor(torch.nn.Module):
    """A deterministic policy as a TensorDict module for ``evaluate_policy``."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, td):
        td.set("action", self.policy(td.get("observation")))
        return td


def snapshot_observations(problem: ControlProblem, snapshots) -> torch.Tensor:
    """(N, obs_size) observations of test snapshots (their stored post-disturbance states, else solved)."""
    post = stored_result(snapshots, "post")
    if post is None:
        rows = [Snapshot.from_mapping(snapshots[i]) for i in range(snapshots.batch_size[0])]
        post = PowerFlowResult.concatenate([problem.solve(r.inputs()) for r in rows])
    return torch.as_tensor(observation_vector(problem, post), dtype=torch.float32)


@dataclass
class AgentEvaluation:
    """One agent evaluated on the test split: its report ``row``, its ``per_snapshot`` outcomes
    (``evaluate_policy``'s), the ``policy`` as evaluated and the file ``state`` it came from (float16
    weights when the report evaluates float16 policies) and its training ``record`` (``training_record``, with
    ``before_greedy``'s figures and the split they were measured on), which a report saves with the policy."""

    row: dict
    per_snapshot: dict
    policy: object
    state: dict
    record: dict


def evaluate_agent(
    run: RunFile,
    problem: ControlProblem,
    test,
    ref: References,
    observations: torch.Tensor | None,
    half: bool,
    split_id: str,
    fingerprint: str | None = None,
) -> AgentEvaluation:
    """Evaluate ``run``'s policy on ``test`` (``split_fingerprint``: ``split_id``) with the run's own env settings;
    with ``half``, its float16 weights, and the row says how their decisions (on ``observations``) and outcomes
    differ from the float32 policy's. ``fingerprint``: the grid fingerprint the policy must carry (None: the
    problem's grid's; the policies' own grid's where ``problem`` is a changed grid of their layout)."""
    grid, path, state = problem.grid, run.path, run.state
    policy, meta = policy_from_state(state, path, problem, fingerprint)
    record = training_record(run)
    trained = record["result"]
    label = f"{meta['algo']} seed {meta['seed']}"
    run_cfg = OmegaConf.create(state["config"])
    env_cfg = run_cfg.env  # the run's own action mode and reward
    if half:
        meta16 = {**state["meta"], "weights_dtype": "float16"}
        state = {**state, "actor": half_weights(state["actor"]), "meta": meta16}
        full, policy = policy, policy_from_state(state, path, problem, fingerprint)[0]
        # on its own grid only
        full_solved = own_final_outcomes(run, trained, split_id) if fingerprint is None else None
        if full_solved is None:
            full_solved = evaluate_policy(PlainActor(full), grid, problem, test, env_cfg)["per_snapshot"]["solved"]
    ev = evaluate_policy(PlainActor(policy), grid, problem, test, env_cfg)
    snap = ev.pop("per_snapshot")
    if half:
        with torch.no_grad():
            gap = float((policy(observations) - full(observations)).abs().max())
        half_check = {"max_action_diff": gap, "outcome_changes": int((snap["solved"] != full_solved).sum())}
    timing = policy_decision_ms(policy, int(meta["obs_size"]))
    row = {
        "label": label,
        "algo": meta["algo"],
        "seed": int(meta["seed"]),
        "action_mode": action_mode_of(meta),
        "path": str(run.run),
        "total_cases": ev["total_cases"],
        "unsolved_frequency": ev["unsolved_frequency"],
        "unsolved_flows": ev["unsolved_flows"],
        "success_rate": ev["success_rate"],
        "mean_decision_ms": timing["median"],
        "p99_decision_ms": timing["p99"],
        "mean_loss_diff_pct": ev["mean_loss_diff_pct"],
        "mean_return": ev["mean_return"],
        **ref.shares(snap["loss_mw"], snap["solved"]),
        "train_cost_cumulative": trained.get("train_cost_cumulative"),
        "train_frames": trained.get("train_frames"),
        "train_seconds": trained.get("train_seconds"),
        "peak_rss_mb": trained.get("peak_rss_mb"),
        "greedy": trained.get("greedy"),  # the final greedy improvement's figures (conf/greedy/)
        **({"greedy_from": trained["greedy_from"]} if trained.get("greedy_from") else {}),
        "safe_exploration": exploration_name(run_cfg),
        "rejected_transitions": trained.get("rejected_transitions", 0),  # stored unexecuted (the DC screen)
        **lagrange_trace(record["progress"]),
        "train_command": record["train_command"],
        **({"float16_vs_float32": half_check} if half else {}),
        **by_outage(test, ref, snap["solved"], snap["loss_mw"]),
        **by_shedding(problem, ref, snap["solved"], snap["shed_mw"]),
    }
    pure = before_greedy(run, record, problem, test, ref, env_cfg, split_id, fingerprint)
    if pure is not None:
        row["before_greedy"] = pure
        record = {**record, "before_greedy": {"split": split_id, "row": pure}}
    return AgentEvaluation(row=row, per_snapshot=snap, policy=policy, state=state, record=record)


def own_final_outcomes(run: RunFile, trained: dict, split_id: str) -> np.ndarray | None:
    """Which snapshots the run's own final evaluation of its float32 policy solved (``eval_per_snapshot.npz``),
    where that policy is the one evaluated here and was measured on this very split (its ``result.json``,
    ``trained``, has ``test_split`` ``split_id``); None otherwise (a saved policy file, another split, a run from
    before runs recorded their split)."""
    outcomes = run.run / "eval_per_snapshot.npz"
    if run.path != run.run / POLICY_FILE or trained.get("test_split") != split_id or not outcomes.is_file():
        return None
    with np.load(outcomes) as saved:
        return saved["solved"]


def before_greedy(
    run: RunFile,
    record: dict,
    problem: ControlProblem,
    test,
    ref: References,
    env_cfg,
    split_id: str,
    fingerprint: str | None = None,
) -> dict | None:
    """The ``before_greedy`` figures of ``run``: its policy as its training left it before the greedy step
    (``policy_before_greedy.pt``, float32) on the same split, so that pure SSAC stands beside the improved
    policy; for a saved policy file, the figures its ``record`` kept when they were measured on this very split
    (``split_id``, its ``split_fingerprint``); None otherwise (no greedy step, or no such policy or figures)."""
    path = run.run / POLICY_BEFORE_GREEDY_FILE
    if not path.is_file():
        kept = record.get("before_greedy")
        return dict(kept["row"]) if kept and kept.get("split") == split_id else None
    _, state = read_policy_file(path)
    policy = policy_from_state(state, path, problem, fingerprint)[0]
    ev = evaluate_policy(PlainActor(policy), problem.grid, problem, test, env_cfg)
    snap = ev.pop("per_snapshot")
    return {
        "success_rate": ev["success_rate"],
        "unsolved_frequency": ev["unsolved_frequency"],
        "unsolved_flows": ev["unsolved_flows"],
        "mean_loss_diff_pct": ev["mean_loss_diff_pct"],
        **ref.shares(snap["loss_mw"], snap["solved"]),
    }


def by_outage(test, ref: References, solved: np.ndarray, loss: np.ndarray) -> dict:
    """``{"by_outage": ...}``: success and the shares of a decision maker's (N,) outcomes on the snapshots with a
    branch out of service (``with_outage``) and on the others (``without_outage``); {} for a split without any."""
    outage = test["branch_outage"].numpy() >= 0
    if not outage.any():
        return {}
    parts = {}
    for name, mask in (("with_outage", outage), ("without_outage", ~outage)):
        if mask.any():
            shares = ref.subset(mask).shares(loss[mask], solved[mask])
            parts[name] = {"snapshots": int(mask.sum()), "success_rate": float(solved[mask].mean()), **shares}
    return {"by_outage": parts}


#: MW (summed over the loads) below which a decision counts as shedding nothing: the AC optimum's interior-point
#: solution leaves shed variables at about 1e-6 MW where it sheds nothing
SHED_RESOLUTION_MW = 0.1


def by_shedding(problem: ControlProblem, ref: References, solved: np.ndarray, shed_mw: np.ndarray) -> dict:
    """``{"shedding": ...}`` on a grid with controllable loads ({} elsewhere): a decision maker's (N,) shed MW
    against the minimum the AC optimum sheds (the oracle's where the split has no optimum), on the snapshots the
    reference solves. ``needed``: the reference sheds more than ``SHED_RESOLUTION_MW``; there, the decision's
    mean shed, the reference's, the success rate and, where both solve, the decision's shed over the reference's
    minimum. ``unnecessary``: snapshots where the reference sheds nothing and the decision sheds more than the
    resolution, and the MW it sheds on all of those the reference solves without shedding (the paper's "avoid
    shedding load unless necessary")."""
    if not len(problem.grid.controllable_loads):
        return {}
    name = "optimum" if ref.has_optimum else "oracle"
    ok, ref_shed = getattr(ref, f"{name}_ok"), getattr(ref, f"{name}_shed")
    needed = ok & (np.nan_to_num(ref_shed) > SHED_RESOLUTION_MW)
    none_needed = ok & ~needed
    both = needed & solved
    mean = lambda a, m: float(a[m].mean()) if m.any() else float("nan")  # noqa: E731
    return {
        "shedding": {
            "reference": name,
            "resolution_mw": SHED_RESOLUTION_MW,
            "needed_snapshots": int(needed.sum()),
            "mean_shed_mw_where_needed": mean(shed_mw, needed),
            "reference_mean_shed_mw_where_needed": mean(ref_shed, needed),
            "success_rate_where_needed": mean(solved.astype(float), needed),
            "shed_over_minimum": float(shed_mw[both].sum() / ref_shed[both].sum()) if both.any() else float("nan"),
            "none_needed_snapshots": int(none_needed.sum()),
            "unnecessary_shed_snapshots": int((shed_mw[none_needed] > SHED_RESOLUTION_MW).sum()),
            "unnecessary_shed_mw": float(shed_mw[none_needed].sum()),
        }
    }


def adopt_report_figures(evaluations: list[AgentEvaluation], baselines: list[dict], split_id: str) -> None:
    """For agents read from the policy files of a report made before those kept their records: their figures
    before the greedy step from that report, when its baseline rows are this split's (``baseline_identity``)."""
    for e in evaluations:
        kept = e.record.get("before_greedy")
        if kept and "baselines" in kept and "before_greedy" not in e.row:
            if kept["baselines"] == baseline_identity(baselines):
                e.row["before_greedy"] = dict(kept["row"])
                e.record["before_greedy"] = {"split": split_id, "row": dict(kept["row"])}


def _labelled_rows(problem: ControlProblem, test, name: str, labelled: np.ndarray, ok: np.ndarray) -> dict:
    """A stored label's Table II counts over the rows it labelled (``labelled``; the optimum stores no
    frequency deviation or overflow counts, only its feasibility)."""
    row = {"total_cases": int(labelled.sum())}
    if name == "oracle":
        freq = np.abs(test["oracle", "freq_dev_hz"].numpy()[labelled])
        row["unsolved_frequency"] = int((freq > problem.freq_tolerance_hz).sum())
        row["unsolved_flows"] = int((test["oracle", "overflow_count"].numpy()[labelled] > 0).sum())
    else:
        row["unsolved_frequency"] = row["unsolved_flows"] = None
    row["success_rate"] = float(ok[labelled].mean())
    row["mean_decision_ms"] = float(test[name, "solve_ms"].numpy()[labelled].mean())
    return row


def baseline_rows(problem: ControlProblem, test, ref: References) -> list[dict]:
    """Table II's rows of the split's stored labels: the proportional benchmark, the oracle and, when stored,
    the AC-OPF optimum."""
    n = test.batch_size[0]
    bench_counts = test["benchmark", "overflow_count"].numpy()
    bench_freq_ok = np.abs(test["benchmark", "freq_dev_hz"].numpy()) <= problem.freq_tolerance_hz
    oracle_diff = ref.loss_diff_pct(ref.oracle_loss, ref.oracle_ok)
    rows = [
        {
            "label": "benchmark (proportional to reserves)",
            "total_cases": n,
            "unsolved_frequency": int((~bench_freq_ok).sum()),
            "unsolved_flows": int((bench_counts > 0).sum()),
            "success_rate": float((bench_freq_ok & (bench_counts == 0)).mean()),
            "mean_loss_diff_pct": 0.0,
            **ref.shares(ref.bench_loss, bench_freq_ok & (bench_counts == 0)),
            **by_outage(test, ref, bench_freq_ok & (bench_counts == 0), ref.bench_loss),
            **by_shedding(problem, ref, bench_freq_ok & (bench_counts == 0), np.zeros(n)),
        },
        {
            "label": "oracle (LP + AC re-dispatch)",
            **_labelled_rows(problem, test, "oracle", ref.oracle_labelled, ref.oracle_ok),
            "mean_loss_diff_pct": float(np.nanmean(oracle_diff)),
            **ref.shares(ref.oracle_loss, ref.oracle_ok),
            **by_outage(test, ref, ref.oracle_ok, ref.oracle_loss),
            **by_shedding(problem, ref, ref.oracle_ok, ref.oracle_shed),
        },
    ]
    if ref.has_optimum:
        optimum_diff = ref.loss_diff_pct(ref.optimum_loss, ref.optimum_ok)
        rows.append(
            {
                "label": "AC-OPF optimum (IPOPT, reference)",
                **_labelled_rows(problem, test, "optimum", ref.optimum_labelled, ref.optimum_ok),
                "mean_loss_diff_pct": float(np.nanmean(optimum_diff)),
                **ref.shares(ref.optimum_loss, ref.optimum_ok),
                **by_outage(test, ref, ref.optimum_ok, ref.optimum_loss),
                **by_shedding(problem, ref, ref.optimum_ok, ref.optimum_shed),
            }
        )
    return rows


@dataclass
class EnsembleEvaluation:
    """The validated ensemble on the test split: its Table II ``row`` and its executed decisions' overflow
    counts (N,) for Table III."""

    row: dict
    overflow_counts: np.ndarray


#: how a report's ensemble row names its fallback (``EnsembleDecider``'s ``fallback``)
FALLBACK_LABELS = {"oracle": "oracle", "oracle_optimum": "oracle, then AC optimum", "benchmark": "benchmark"}


def evaluate_ensemble(
    problem: ControlProblem,
    policies,
    test,
    ref: References,
    validation: str,
    fallback: str = "oracle",
    policy_fingerprint: str | None = None,
) -> EnsembleEvaluation:
    """The ``EnsembleDecider`` of ``policies`` (``fallback``, ``validation`` mode, ``policy_fingerprint``)
    deciding every test snapshot."""
    decider = EnsembleDecider(
        problem, policies, fallback=fallback, validation=validation, policy_fingerprint=policy_fingerprint
    )
    n = test.batch_size[0]
    solved, counts, freq_ok, loss, shed, totals, sources = [], [], [], [], [], [], {}
    for i in range(n):
        row = test[i]
        post = stored_result(row, "post")
        d = decider.decide(Snapshot.from_mapping(row), post=post)
        solved.append(d.feasible), counts.append(d.overflow_count), loss.append(d.loss_mw)
        shed.append(float(d.shed_mw.sum()))
        freq_ok.append(abs(d.freq_dev_hz) <= problem.freq_tolerance_hz)
        kind = d.source.split()[0]
        sources[kind] = sources.get(kind, 0) + 1
        totals.append(d.timings_ms["total"])
    solved, counts, loss, freq_ok, shed = map(np.asarray, (solved, counts, loss, freq_ok, shed))
    feasible_ref = ref.optimum_ok if ref.has_optimum else ref.oracle_ok
    unsafe = int(((counts > 0) & feasible_ref).sum())
    row = {
        "label": f"validated ensemble of {len(policies)} ({FALLBACK_LABELS[fallback]} fallback"
        + (", ranked validation)" if validation == "ranked" else ")"),
        "total_cases": n,
        "unsolved_frequency": int((~freq_ok).sum()),
        "unsolved_flows": int((counts > 0).sum()),
        "success_rate": float(solved.mean()),
        "mean_decision_ms": float(np.mean(totals)),
        "p99_decision_ms": float(np.percentile(totals, 99)),
        "mean_loss_diff_pct": float(np.mean(100.0 * (ref.bench_loss - loss) / ref.bench_loss)),
        **ref.shares(loss, solved),
        "decisions_by_source": sources,
        "overflow_where_reference_feasible": unsafe,
        **by_outage(test, ref, solved, loss),
        **by_shedding(problem, ref, solved, shed),
    }
    return EnsembleEvaluation(row=row, overflow_counts=counts)
