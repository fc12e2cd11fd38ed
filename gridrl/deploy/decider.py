"""Deployment-grade decisions: an ensemble of trained agents proposes, one AC power flow validates,
and an optimisation (or the proportional benchmark) is the fallback, with the reason recorded.

This follows the paper's recommendation (combine and validate the five agents before execution)."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gridrl.deploy.decision import Candidate, Decision

# check_layout and its error come through gridrl.deploy.policy, so that where they live is decided in one place
from gridrl.deploy.policy import (
    CheckpointMismatchError,
    DeterministicPolicy,
    StackedPolicies,
    check_layout,
    is_safe_agent,
    load_policy,
)
from gridrl.deploy.snapshot import Snapshot, SnapshotError
from gridrl.envs import LEGACY_ACTION_MODE, action_mode_of, apply_redispatch, observation_size, observation_vector
from gridrl.envs.frequency_env import ACTION_MODES, production_cost_per_h
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.dataset import grid_fingerprint
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import SHED_RANK_WEIGHT, ControlProblem, complex_voltage
from gridrl.training.checkpoint import read_checkpoint

#: what decides where no agent's action passes validation, each stage tried in turn until one is feasible:
#: ``"oracle"`` (``RedispatchOracle``, then the proportional benchmark), ``"oracle_optimum"`` (the oracle, then
#: the AC optimum, ``gridrl.scenarios.optimum.ACOptimum``, then the benchmark) or ``"benchmark"`` alone
FALLBACKS = ("oracle", "oracle_optimum", "benchmark")


def _shared_projections(policies: Sequence) -> list[int | None]:
    """For each policy, the index of the first policy whose observation projection equals its own (the seeds
    of a large-grid preset fit theirs on the same reset states), or None for a policy without one."""
    out: list[int | None] = []
    for i, policy in enumerate(policies):
        mine = getattr(policy, "projection", None)
        if mine is None:
            out.append(None)
            continue
        state = mine.state_dict()
        out.append(
            next(
                j
                for j in range(i + 1)
                if (theirs := getattr(policies[j], "projection", None)) is not None
                and all(torch.equal(v, theirs.state_dict()[k]) for k, v in state.items())
            )
        )
    return out


@dataclass(frozen=True)
class _Validation:
    """AC power flows of some of the proposals: ``rows`` (indices into the finite proposals) in the order of
    ``result``, each state's ``feasible``, ``overflow_count`` and ``objective`` (what ranks feasible ones)."""

    rows: np.ndarray
    result: PowerFlowResult
    feasible: np.ndarray
    overflow_count: np.ndarray
    objective: np.ndarray

    def followed_by(self, more: _Validation) -> _Validation:
        """These validations, then ``more``'s."""
        return _Validation(
            rows=np.concatenate([self.rows, more.rows]),
            result=PowerFlowResult.concatenate([self.result, more.result]),
            feasible=np.concatenate([self.feasible, more.feasible]),
            overflow_count=np.concatenate([self.overflow_count, more.overflow_count]),
            objective=np.concatenate([self.objective, more.objective]),
        )

    def candidates(self, agents: np.ndarray, estimate: np.ndarray | None) -> dict[int, Candidate]:
        """Agent -> ``Candidate`` of every finite proposal (``agents``: the agent of each proposal row;
        ``estimate``: the ranking's estimate per row, None without one), with its state where it was validated."""
        validated_at = {row: j for j, row in enumerate(self.rows.tolist())}
        out = {}
        for row, agent in enumerate(agents.tolist()):
            loss_estimate_mw = float(estimate[row]) if estimate is not None else None
            j = validated_at.get(row)
            if j is None:
                out[agent] = Candidate(agent=agent, refused=False, loss_estimate_mw=loss_estimate_mw)
                continue
            out[agent] = Candidate(
                agent=agent,
                refused=False,
                validated=True,
                feasible=bool(self.feasible[j]),
                converged=bool(self.result.converged[j]),
                freq_dev_hz=float(self.result.freq_dev_hz[j]),
                overflow_count=int(self.overflow_count[j]),
                loss_mw=float(self.result.loss_mw[j]),
                loss_estimate_mw=loss_estimate_mw,
            )
        return out


VALIDATION_MODES = ("all", "ranked")

#: a power flow below this many ms is validated on one thread (``EnsembleDecider(validation_threads=None)``)
THREADED_PF_MS = 1.0


class EnsembleDecider:
    """``decide(snapshot) -> Decision``: the best validated agent action, or a recorded fallback.

    Args:
        problem: the grid's ``ControlProblem`` (limits, frequency tolerance, power flow).
        policies: deterministic policies (``load_policy``), observation -> action. Each is checked on
            construction: a ``meta`` with a fingerprint (``load_policy`` sets it) must match ``problem``'s
            grid and layout, and a zeros observation of the grid's size must give a finite
            (1, n_actions) action; else ``CheckpointMismatchError`` names the agent and both layouts.
        fallback: one of ``FALLBACKS``: ``"oracle"`` (``RedispatchOracle``, then the benchmark if the oracle
            fails), ``"oracle_optimum"`` (the AC optimum between them: where the oracle fails but the optimum
            is feasible, the optimum's re-dispatch, at its solve time; it is built with the decider) or
            ``"benchmark"``.
        objective: ``"loss_mw"`` or ``"production_cost_per_h"``: how feasible candidates are ranked.
        validation_threads: threads of the one power flow that validates the proposals (default: one
            where a power flow of the grid takes under ``THREADED_PF_MS`` (starting and joining threads
            then costs more than they save: ieee118), else the machine's cores, at most one per proposal).
        validation: ``"all"`` (every proposal's AC power flow; the feasible one with the best objective is
            executed) or ``"ranked"`` (proposals ranked by an estimate of the objective, ``_estimate``: the
            first is validated alone and executed if feasible, else the others are validated as with
            ``"all"``; one power flow instead of five where agents are mostly right, on a grid whose power
            flow costs milliseconds). Either way only an AC-validated feasible action is executed.
        projection_threads: threads of the shared observation projection's product where the policies share one
            (default: ``validation_threads``, which wait for it).
        policy_fingerprint: the grid fingerprint the policies must carry (default: ``problem``'s grid's); another
            grid's, for agents deciding on a changed grid of their layout (``make_report(grid=)``: a unit out).
    """

    def __init__(
        self,
        problem: ControlProblem,
        policies: Sequence[DeterministicPolicy],
        fallback: str = "oracle",
        objective: str = "loss_mw",
        oracle: RedispatchOracle | None = None,
        validation_threads: int | None = None,
        validation: str = "all",
        policy_fingerprint: str | None = None,
        projection_threads: int | None = None,
    ):
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {list(FALLBACKS)}, got {fallback!r}")
        if objective not in ("loss_mw", "production_cost_per_h"):
            raise ValueError(f"objective must be 'loss_mw' or 'production_cost_per_h', got {objective!r}")
        if not policies:
            raise ValueError("an ensemble needs at least one policy")
        if validation not in VALIDATION_MODES:
            raise ValueError(f"validation must be one of {list(VALIDATION_MODES)}, got {validation!r}")
        self.validation = validation
        self.problem, self.grid = problem, problem.grid
        self.policies = list(policies)
        self.fallback, self.objective = fallback, objective
        self.validation_threads = int(validation_threads or self._default_threads())
        self.oracle = oracle if oracle is not None or fallback == "benchmark" else RedispatchOracle(problem)
        self.optimum = None
        if fallback == "oracle_optimum":  # built here (refused here for a grid it does not model), not mid-decision
            from gridrl.scenarios.optimum import ACOptimum

            self.optimum = ACOptimum(problem)
        self.n_actions = self.grid.n_plant + len(self.grid.controllable_loads)
        self._check_policies(policy_fingerprint)
        self._projection_of = _shared_projections(self.policies)
        # one batched forward pass for all, where they share their projection (or have none) and an architecture
        shared = self._projection_of[0]
        self._stack = (
            StackedPolicies.of(self.policies, None if shared is None else self.policies[shared].projection)
            if len(set(self._projection_of)) == 1
            else None
        )
        if self._stack is not None and self.validation_threads > 1:
            self._stack.blas_threads = 1
        if self._stack is not None:
            self._stack.projection_threads = int(projection_threads or self.validation_threads)
        # how each agent's action maps to setpoints (its training env's action_mode; eq. 18 by default)
        self._action_modes = np.array([action_mode_of(p) or LEGACY_ACTION_MODE for p in self.policies])
        unknown = sorted(set(self._action_modes) - set(ACTION_MODES))
        if unknown:
            raise CheckpointMismatchError(f"agents with unknown action_mode {unknown}; known: {list(ACTION_MODES)}")

    def _default_threads(self) -> int:
        cores = min(os.cpu_count() or 1, len(self.policies))
        if cores == 1:
            return 1
        inputs = self.problem.engine.case_inputs(1)
        self.problem.solve(inputs)  # the first call also builds the solver
        times = []
        for _ in range(3):  # the least of three: a busy machine inflates single timings
            start = time.perf_counter()
            self.problem.solve(inputs)
            times.append(1e3 * (time.perf_counter() - start))
        return 1 if min(times) < THREADED_PF_MS else cores

    def _check_policies(self, fingerprint: str | None) -> None:
        """Refuse, at construction, a policy made for another grid (``fingerprint``: the one they must carry,
        None for the problem's) or layout (``CheckpointMismatchError``)."""
        g, n_obs, n_act = self.grid, observation_size(self.grid), self.n_actions
        target = f"grid {g.name!r}"
        ours = f"observation size {n_obs}, {n_act} actions"
        for i, policy in enumerate(self.policies):
            meta = getattr(policy, "meta", None)
            if isinstance(meta, Mapping) and meta.get("fingerprint") is not None:
                fingerprint = grid_fingerprint(self.problem) if fingerprint is None else fingerprint
                check_layout(
                    f"agent {i} ({meta.get('path', 'policy in memory')})",
                    dict(meta),
                    fingerprint,
                    n_obs,
                    n_act,
                    target=target,
                )
            obs_size, actions = getattr(policy, "obs_size", None), getattr(policy, "n_actions", None)
            theirs = (
                f"observation size {'unknown' if obs_size is None else obs_size}, "
                f"{'unknown' if actions is None else actions} actions"
            )
            if (obs_size is not None and obs_size != n_obs) or (actions is not None and actions != n_act):
                raise CheckpointMismatchError(f"agent {i}: policy made for {theirs}, not for {target} ({ours})")
            try:
                with torch.no_grad():
                    out = torch.as_tensor(policy(torch.zeros(1, n_obs, dtype=torch.float32)))
            except Exception as err:  # any failure on the grid's observation is a layout mismatch
                first = (str(err).strip().splitlines() or [""])[0]
                raise CheckpointMismatchError(
                    f"agent {i}: policy ({theirs}) fails on a (1, {n_obs}) observation of "
                    f"{target} ({ours}): {type(err).__name__}: {first}"
                ) from err
            if tuple(out.shape) != (1, n_act):
                raise CheckpointMismatchError(
                    f"agent {i}: policy ({theirs}) gives an action of shape {tuple(out.shape)} "
                    f"on a (1, {n_obs}) observation of {target}, which needs (1, {n_act}) "
                    f"({ours})"
                )
            if not bool(torch.isfinite(out).all()):
                raise CheckpointMismatchError(
                    f"agent {i}: policy ({theirs}) gives a non-finite action on a zeros "
                    f"observation of {target} ({ours})"
                )

    @classmethod
    def from_runs(cls, problem: ControlProblem, paths: Sequence[str | Path], **kwargs) -> EnsembleDecider:
        """From training run folders (or policy files); each is checked against ``problem``."""
        return cls(problem, [load_policy(p, problem)[0] for p in paths], **kwargs)

    @classmethod
    def from_report(cls, problem: ControlProblem, report_dir: str | Path, **kwargs) -> EnsembleDecider:
        """From the safe agents' policies a report saved (``<report_dir>/policies/*.pt``, e.g. ``docs/results/ieee39``;
        plain SAC's, saved beside them so that the report can be made again, are left out: ``is_safe_agent``)."""
        paths = sorted(Path(report_dir, "policies").glob("*.pt"))
        paths = [p for p in paths if is_safe_agent(read_checkpoint(p).get("meta", {}))]
        if not paths:
            raise FileNotFoundError(f"{report_dir}/policies: no saved policies of safe agents (*.pt) in it")
        return cls.from_runs(problem, paths, **kwargs)

    def _propose(self, obs: np.ndarray) -> np.ndarray:
        """(K, n_actions) every policy's action on a (1, observation_size) float32 ``obs``; a projection that
        several policies share is computed once."""
        if self._stack is not None:
            return self._stack(obs)[:, 0]
        tensor = torch.from_numpy(obs)
        features: dict[int, torch.Tensor] = {}
        actions = []
        for policy, first in zip(self.policies, self._projection_of):
            if first is None:
                actions.append(torch.as_tensor(policy(tensor)))
                continue
            if first not in features:
                features[first] = self.policies[first].projection(tensor)
            actions.append(policy.act_on_features(features[first]))
        return np.concatenate([a.cpu().numpy().reshape(1, -1) for a in actions])

    def _estimate(
        self,
        post: PowerFlowResult,
        inputs: PowerFlowInputs,
        setpoints: np.ndarray,
        shed_mw: np.ndarray,
        angles: np.ndarray | None,
    ) -> np.ndarray:
        """(m,) the ranking of ``validation="ranked"``: each proposal's DC estimate of its loss change from the
        snapshot's state (``PowerFlowEngine.dc_loss_change_mw`` of the proposals' DC ``angles``), or its
        production cost at its setpoints, plus ``SHED_RANK_WEIGHT`` x the MW it sheds (``shed_mw``, (m,))."""
        if self.objective == "production_cost_per_h":
            estimate = production_cost_per_h(self.grid, setpoints)
        else:
            estimate = None if angles is None else self.problem.engine.dc_loss_change_mw(post, inputs, angles)
        return (np.zeros(len(setpoints)) if estimate is None else estimate) + SHED_RANK_WEIGHT * shed_mw

    def _validate(
        self,
        post: PowerFlowResult,
        inputs: PowerFlowInputs,
        setpoints: np.ndarray,
        shed_mw: np.ndarray,
        rows: np.ndarray,
        angles: np.ndarray | None = None,
    ) -> _Validation:
        """AC power flows of the proposals ``rows`` on parallel threads. Warm-started from the snapshot's state,
        moved by the DC response to the proposals' mean change of injections where the engine takes the chord
        method (a large grid: ACTIVSg2000 14 -> 9 iterations; ``angles``: every proposal's DC angle changes where
        the ranking computed them); on a small grid the DC solve costs more than it saves (ieee118: 0.1 ms for 0.6
        of a 0.04 ms iteration per row)."""
        part = inputs.rows(rows)
        engine = self.problem.engine
        if engine.chord:
            v_start = engine.dc_warm_start(post, part, None if angles is None else angles[rows])
        else:
            v_start = complex_voltage(post)
        res = self.problem.solve(part, v_start=v_start, n_threads=min(len(rows), self.validation_threads))
        ok, count = self._feasible(res, setpoints[rows])
        objective = self._objective(res, shed_mw[rows])
        return _Validation(rows=rows, result=res, feasible=ok, overflow_count=count, objective=objective)

    def _feasible(self, res: PowerFlowResult, gen_setpoint_mw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((m,) feasible (``ControlProblem.solved``), (m,) overflow count) of the solved states ``res``."""
        count = self.problem.overflow_count(res)
        ok = self.problem.solved(res, gen_setpoint_mw, count)
        return ok, count

    def _objective(self, res: PowerFlowResult, shed_mw: np.ndarray) -> np.ndarray:
        """(m,) what ranks feasible states: their losses (MW) or their production cost (per h), plus
        ``SHED_RANK_WEIGHT`` x the MW each sheds (``shed_mw``, (m,))."""
        cost = res.loss_mw if self.objective == "loss_mw" else production_cost_per_h(self.grid, res.gen_p_mw)
        return cost + SHED_RANK_WEIGHT * shed_mw

    @staticmethod
    def _non_finite(i: int, action: np.ndarray) -> str:
        """Why agent ``i``'s ``action`` is refused: the rows holding NaN and inf."""
        parts = [
            f"{label} at action rows {np.flatnonzero(mask)[:10].tolist()}"
            for label, mask in (("NaN", np.isnan(action)), ("inf", np.isinf(action)))
            if mask.any()
        ]
        return f"agent {i} proposed a non-finite action ({'; '.join(parts)})"

    @torch.no_grad()
    def decide(self, snapshot: Snapshot | Mapping, post: PowerFlowResult | None = None) -> Decision:
        """Decide for one snapshot; ``post`` (its solved state, one row) saves one power flow.

        A proposal holding NaN or inf is refused (never validated, never executed, named in the
        reason); finite proposals are clipped to [-1, 1] and validated with one AC power flow."""
        t0 = time.perf_counter()
        snap = snapshot if isinstance(snapshot, Snapshot) else Snapshot.from_mapping(snapshot)
        snap.validate(self.grid)
        if post is None:
            post = self.problem.solve(snap.inputs())
        if not post.converged[0]:
            raise SnapshotError("the snapshot's own power flow does not converge: no state to decide from")
        obs = observation_vector(self.problem, post).astype(np.float32)
        t1 = time.perf_counter()
        raw = self._propose(obs).astype(np.float64)
        t2 = time.perf_counter()
        n = len(self.policies)
        refused = {i: self._non_finite(i, raw[i]) for i in np.flatnonzero(~np.isfinite(raw).all(axis=1)).tolist()}
        valid = np.array([i for i in range(n) if i not in refused], dtype=np.int64)
        actions = np.clip(raw[valid], -1.0, 1.0)
        m = len(valid)
        by_agent = {i: Candidate.refusal(i, reason) for i, reason in refused.items()}
        checked: _Validation | None = None
        if m:
            setpoints, shed = apply_redispatch(
                self.problem,
                actions,
                np.repeat(snap.gen_setpoint_mw[None], m, axis=0),
                np.repeat(snap.load_p_mw[None], m, axis=0),
                np.zeros((m, self.grid.n_load)),
                imbalance_mw=np.repeat(post.primary_response_mw, m),
                mode=self._action_modes[valid],
            )
            inputs, shed_mw = snap.inputs(setpoints, shed), shed.sum(axis=1)
            rows, estimate, angles = np.arange(m), None, None
            if self.validation == "ranked" and m > 1:
                if self.objective == "loss_mw":  # the ranking's DC angles also move the validation's start
                    angles = self.problem.engine.dc_angle_change(post, inputs)
                estimate = self._estimate(post, inputs, setpoints, shed_mw, angles)
                rows = np.argsort(estimate, kind="stable")
            first = rows[:1] if estimate is not None else rows
            checked = self._validate(post, inputs, setpoints, shed_mw, first, angles)
            if estimate is not None and not checked.feasible.any():  # the predicted best failed: validate the rest
                checked = checked.followed_by(self._validate(post, inputs, setpoints, shed_mw, rows[1:], angles))
            by_agent.update(checked.candidates(valid, estimate))
        candidates = [by_agent[i] for i in range(n)]
        t3 = time.perf_counter()
        timings = {"observation": 1e3 * (t1 - t0), "policies": 1e3 * (t2 - t1), "validation": 1e3 * (t3 - t2)}
        if checked is not None and checked.feasible.any():
            ok, res = checked.feasible, checked.result
            j = int(np.flatnonzero(ok)[np.argmin(checked.objective[ok])])
            row = int(checked.rows[j])
            timings["total"] = 1e3 * (time.perf_counter() - t0)
            return Decision(
                source=f"agent {int(valid[row])}",
                action=actions[row].astype(np.float32),
                gen_setpoint_mw=setpoints[row],
                shed_mw=shed[row],
                feasible=True,
                freq_dev_hz=float(res.freq_dev_hz[j]),
                overflow_count=int(checked.overflow_count[j]),
                loss_mw=float(res.loss_mw[j]),
                reason="; ".join(refused.values()),
                candidates=candidates,
                timings_ms=timings,
            )
        reason = "no agent action passed validation: " + "; ".join(c.failure() for c in candidates)
        decision = self._fallback(snap, post, reason)
        decision.candidates = candidates
        timings["fallback"] = 1e3 * (time.perf_counter() - t3)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        decision.timings_ms = timings
        return decision

    def _feasible_fallback(self, source: str, out, reason: str) -> Decision:
        """The decision of a feasible oracle or optimum result ``out`` (its setpoints, shed and solved state)."""
        return Decision(
            source=source,
            action=None,
            gen_setpoint_mw=out.gen_setpoint_mw,
            shed_mw=out.shed_mw,
            feasible=True,
            freq_dev_hz=float(out.result.freq_dev_hz[0]),
            overflow_count=int(self.problem.overflow_count(out.result)[0]),
            loss_mw=float(out.loss_mw),
            reason=reason,
        )

    def _fallback(self, snap: Snapshot, post: PowerFlowResult, reason: str) -> Decision:
        """The oracle's re-dispatch where it is feasible (``fallback="oracle"`` or ``"oracle_optimum"``), else the
        AC optimum's where it is feasible (``"oracle_optimum"``), else the proportional benchmark's, with
        ``reason`` extended by what failed."""
        if self.fallback != "benchmark":
            out = self.oracle.solve(snap.inputs(), post)
            if out.feasible:
                return self._feasible_fallback("oracle", out, reason)
            reason += f"; oracle: {out.reason}"
        if self.optimum is not None:
            best = self.optimum.solve(snap.inputs(), post)
            if best.feasible:
                return self._feasible_fallback("optimum", best, reason)
            reason += f"; optimum: not feasible ({best.status})"
        setpoint = self.problem.benchmark_setpoints(snap.gen_setpoint_mw[None], post.primary_response_mw)
        res = self.problem.solve(snap.inputs(setpoint))
        ok, count = self._feasible(res, setpoint)
        return Decision(
            source="benchmark",
            action=None,
            gen_setpoint_mw=setpoint[0],
            shed_mw=np.zeros(self.grid.n_load),
            feasible=bool(ok[0]),
            freq_dev_hz=float(res.freq_dev_hz[0]),
            overflow_count=int(count[0]),
            loss_mw=float(res.loss_mw[0]),
            reason=reason + ("" if ok[0] else "; benchmark leaves the case unsolved too"),
        )
