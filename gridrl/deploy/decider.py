"""Deployment-grade decisions: an ensemble of trained agents proposes, one AC power flow validates,
and an optimisation (or the proportional benchmark) is the fallback, with the reason recorded.

This follows the paper's recommendation (combine and validate the five agents before execution)."""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gridrl.envs import apply_redispatch, observation_vector
from gridrl.envs.frequency_env import production_cost
from gridrl.grid import Grid
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.deploy.policy import DeterministicPolicy, load_policy


class SnapshotError(ValueError):
    """A snapshot with a missing field, a wrong shape or a non-finite value."""


@dataclass
class Snapshot:
    """One post-disturbance operating point, arrays in the case file's row order.

    gen_setpoint_mw: (n_gen,) setpoints before the correction; load_p_mw, load_q_mvar: (n_load,)
    demand; hvdc_mw: (n_hvdc,) what each HVDC infeed still delivers; branch_outage: branch row out
    of service or -1.
    """

    gen_setpoint_mw: np.ndarray
    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    hvdc_mw: np.ndarray
    branch_outage: int = -1

    @classmethod
    def from_mapping(cls, data: Mapping) -> "Snapshot":
        """From a dict or a dataset row (TensorDict); ``hvdc_post_mw`` is accepted for ``hvdc_mw``."""
        get = lambda k: data[k] if k in data.keys() else None  # noqa: E731
        hvdc = get("hvdc_mw")
        hvdc = get("hvdc_post_mw") if hvdc is None else hvdc
        values = {"gen_setpoint_mw": get("gen_setpoint_mw"), "load_p_mw": get("load_p_mw"),
                  "load_q_mvar": get("load_q_mvar"), "hvdc_mw": hvdc}
        missing = [k for k, v in values.items() if v is None]
        if missing:
            raise SnapshotError(f"snapshot is missing {missing} (has {sorted(map(str, data.keys()))})")
        outage = get("branch_outage")
        arrays = {k: np.asarray(v.numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float64) for k, v in values.items()}
        return cls(**arrays, branch_outage=-1 if outage is None else int(np.asarray(outage).reshape(-1)[0]))

    def validate(self, grid: Grid) -> None:
        expected = {"gen_setpoint_mw": grid.n_gen, "load_p_mw": grid.n_load, "load_q_mvar": grid.n_load,
                    "hvdc_mw": len(grid.hvdc)}
        for name, size in expected.items():
            value = np.asarray(getattr(self, name))
            if value.shape != (size,):
                raise SnapshotError(f"snapshot.{name} has shape {value.shape}, grid {grid.name!r} needs ({size},)")
            bad = np.flatnonzero(~np.isfinite(value))
            if len(bad):
                raise SnapshotError(f"snapshot.{name} is not finite at rows {bad[:10].tolist()} "
                                    f"(values {value[bad[:3]].tolist()}); refusing to decide on it")
        if not -1 <= int(self.branch_outage) < grid.n_branch:
            raise SnapshotError(f"snapshot.branch_outage={self.branch_outage} is not a branch row of {grid.name!r} "
                                f"(0..{grid.n_branch - 1}) or -1")

    def inputs(self, gen_p_mw: np.ndarray | None = None, shed_mw: np.ndarray | None = None) -> PowerFlowInputs:
        """Power-flow inputs, one row per setpoint row (default: the snapshot's own setpoints)."""
        gen = self.gen_setpoint_mw[None] if gen_p_mw is None else np.atleast_2d(gen_p_mw)
        n = gen.shape[0]
        load = np.repeat(self.load_p_mw[None], n, axis=0)
        if shed_mw is not None:
            load = load - shed_mw
        return PowerFlowInputs(load_p_mw=load, load_q_mvar=np.repeat(self.load_q_mvar[None], n, axis=0), gen_p_mw=gen,
                               hvdc_p_mw=np.repeat(self.hvdc_mw[None], n, axis=0),
                               branch_outage=np.full(n, int(self.branch_outage), dtype=np.int64))


@dataclass
class Decision:
    """What to execute and why.

    source: ``"agent <i>"`` (index into the ensemble), ``"oracle"`` or ``"benchmark"``.
    action: (n_actions,) the chosen agent's action in [-1, 1], None for a fallback.
    gen_setpoint_mw: (n_gen,) setpoints to dispatch; shed_mw: (n_load,) load to shed.
    feasible: the validated state has no overflow and |delta f| within tolerance.
    reason: why a fallback was used ('' when an agent's action passed validation).
    candidates: per agent, its validated freq_dev_hz, overflow_count, loss_mw, feasible.
    timings_ms: observation, policies, validation, fallback, total.
    """

    source: str
    action: np.ndarray | None
    gen_setpoint_mw: np.ndarray
    shed_mw: np.ndarray
    feasible: bool
    freq_dev_hz: float
    overflow_count: int
    loss_mw: float
    reason: str = ""
    candidates: list[dict] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)


class EnsembleDecider:
    """``decide(snapshot) -> Decision``: the best validated agent action, or a recorded fallback.

    Args:
        problem: the grid's ``ControlProblem`` (limits, frequency tolerance, power flow).
        policies: deterministic policies (``load_policy``), observation -> action.
        fallback: ``"oracle"`` (``RedispatchOracle``, then the benchmark if the oracle fails) or ``"benchmark"``.
        objective: ``"loss_mw"`` or ``"production_cost"``: how feasible candidates are ranked.
    """

    def __init__(self, problem: ControlProblem, policies: Sequence[DeterministicPolicy], fallback: str = "oracle",
                 objective: str = "loss_mw", oracle: RedispatchOracle | None = None):
        if fallback not in ("oracle", "benchmark"):
            raise ValueError(f"fallback must be 'oracle' or 'benchmark', got {fallback!r}")
        if objective not in ("loss_mw", "production_cost"):
            raise ValueError(f"objective must be 'loss_mw' or 'production_cost', got {objective!r}")
        if not policies:
            raise ValueError("an ensemble needs at least one policy")
        self.problem, self.grid = problem, problem.grid
        self.policies = list(policies)
        self.fallback, self.objective = fallback, objective
        self.oracle = oracle if oracle is not None or fallback != "oracle" else RedispatchOracle(problem)
        self.n_actions = self.grid.n_plant + len(self.grid.controllable_loads)

    @classmethod
    def from_runs(cls, problem: ControlProblem, paths: Sequence[str | Path], **kwargs) -> "EnsembleDecider":
        """From training run folders (or policy files); each is checked against ``problem``."""
        return cls(problem, [load_policy(p, problem)[0] for p in paths], **kwargs)

    def _feasible(self, res: PowerFlowResult) -> tuple[np.ndarray, np.ndarray]:
        count = self.problem.overflow_count(res)
        ok = self.problem.solved(res, count)
        return ok, count

    def _objective(self, res: PowerFlowResult) -> np.ndarray:
        return res.loss_mw if self.objective == "loss_mw" else production_cost(self.grid, res.gen_p_mw)

    @torch.no_grad()
    def decide(self, snapshot: Snapshot | Mapping, post: PowerFlowResult | None = None) -> Decision:
        """Decide for one snapshot; ``post`` (its solved state, one row) saves one power flow."""
        t0 = time.perf_counter()
        snap = snapshot if isinstance(snapshot, Snapshot) else Snapshot.from_mapping(snapshot)
        snap.validate(self.grid)
        if post is None:
            post = self.problem.solve(snap.inputs())
        if not post.converged[0]:
            raise SnapshotError("the snapshot's own power flow does not converge: no state to decide from")
        obs = torch.as_tensor(observation_vector(self.problem, post), dtype=torch.float32)
        t1 = time.perf_counter()
        actions = np.concatenate([p(obs).numpy() for p in self.policies]).astype(np.float64)
        actions = np.clip(np.nan_to_num(actions, nan=0.0), -1.0, 1.0)
        t2 = time.perf_counter()
        n = len(self.policies)
        setpoints, shed = apply_redispatch(self.problem, actions, np.repeat(snap.gen_setpoint_mw[None], n, axis=0),
                                           np.repeat(snap.load_p_mw[None], n, axis=0), np.zeros((n, self.grid.n_load)))
        res = self.problem.solve(snap.inputs(setpoints, shed))
        ok, count = self._feasible(res)
        score = self._objective(res)
        t3 = time.perf_counter()
        candidates = [{"agent": i, "feasible": bool(ok[i]), "converged": bool(res.converged[i]),
                       "freq_dev_hz": float(res.freq_dev_hz[i]), "overflow_count": int(count[i]),
                       "loss_mw": float(res.loss_mw[i])} for i in range(n)]
        timings = {"observation": 1e3 * (t1 - t0), "policies": 1e3 * (t2 - t1), "validation": 1e3 * (t3 - t2)}
        if ok.any():
            best = int(np.flatnonzero(ok)[np.argmin(score[ok])])
            timings["total"] = 1e3 * (time.perf_counter() - t0)
            return Decision(f"agent {best}", actions[best].astype(np.float32), setpoints[best], shed[best], True,
                            float(res.freq_dev_hz[best]), int(count[best]), float(res.loss_mw[best]),
                            candidates=candidates, timings_ms=timings)
        reason = "no agent action passed validation: " + "; ".join(
            f"agent {c['agent']}: " + ("diverged" if not c["converged"] else
                                       f"{c['overflow_count']} overflow(s), delta f {c['freq_dev_hz']:+.3f} Hz")
            for c in candidates)
        decision = self._fallback(snap, post, reason)
        decision.candidates = candidates
        timings["fallback"] = 1e3 * (time.perf_counter() - t3)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        decision.timings_ms = timings
        return decision

    def _fallback(self, snap: Snapshot, post: PowerFlowResult, reason: str) -> Decision:
        if self.fallback == "oracle":
            out = self.oracle.solve(snap.inputs(), post)
            if out.feasible:
                count = int(self.problem.overflow_count(out.result)[0])
                return Decision("oracle", None, out.gen_setpoint_mw, out.shed_mw, True, float(out.result.freq_dev_hz[0]),
                                count, float(out.loss_mw), reason=reason)
            reason += f"; oracle: {out.reason}"
        setpoint = self.problem.benchmark_setpoints(snap.gen_setpoint_mw[None], post.primary_response_mw)
        res = self.problem.solve(snap.inputs(setpoint))
        ok, count = self._feasible(res)
        return Decision("benchmark", None, setpoint[0], np.zeros(self.grid.n_load), bool(ok[0]),
                        float(res.freq_dev_hz[0]), int(count[0]), float(res.loss_mw[0]),
                        reason=reason + ("" if ok[0] else "; benchmark leaves the case unsolved too"))
