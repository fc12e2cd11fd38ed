"""Disturbance snapshots: load perturbation, re-dispatch, HVDC block (and optional line outage).

A snapshot's life:
  1. every load scaled independently by U(low, high) (P and Q alike), generators re-dispatched to the
     new demand in proportion to their headroom, solved: the *pre-disturbance* state, whose solved
     generator outputs become the setpoints;
  2. one HVDC infeed blocked: a monopole (``p_mw / poles`` lost) or the bipole (all of it), solved
     with primary response only: the *post-disturbance* state the agent observes;
  3. the paper's benchmark applied (every unit covers the imbalance in proportion to its reserve) and
     solved.
Topology changes (one branch out, drawn from the candidates) apply to the whole snapshot, as the
paper's historical snapshots reflect the topology they were taken in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import ControlProblem, share_change


@dataclass
class SnapshotBatch:
    """N sampled snapshots. Arrays have leading dimension N (case row order inside).

    Inputs: load_p_mw, load_q_mvar (N, n_load); gen_setpoint_mw (N, n_gen) pre-disturbance setpoints;
    hvdc_p_mw (N, n_hvdc) what each HVDC infeed delivers after the block (pre_hvdc_p_mw: before it);
    branch_outage (N,) (-1: none); blocked_hvdc (N,) index;
    blocked_poles (N,); lost_mw (N,).
    Solved states: pre, post, benchmark (``PowerFlowResult``); benchmark_setpoint_mw (N, n_gen).
    """

    load_p_mw: np.ndarray
    load_q_mvar: np.ndarray
    gen_setpoint_mw: np.ndarray
    pre_hvdc_p_mw: np.ndarray
    hvdc_p_mw: np.ndarray
    branch_outage: np.ndarray
    blocked_hvdc: np.ndarray
    blocked_poles: np.ndarray
    lost_mw: np.ndarray
    pre: PowerFlowResult
    post: PowerFlowResult
    benchmark: PowerFlowResult
    benchmark_setpoint_mw: np.ndarray

    def post_inputs(
        self, gen_setpoint_mw: np.ndarray | None = None, load_p_mw: np.ndarray | None = None
    ) -> PowerFlowInputs:
        """Power-flow inputs of the post-disturbance state, optionally with new setpoints or demand."""
        return PowerFlowInputs(
            load_p_mw=self.load_p_mw if load_p_mw is None else load_p_mw,
            load_q_mvar=self.load_q_mvar,
            gen_p_mw=self.gen_setpoint_mw if gen_setpoint_mw is None else gen_setpoint_mw,
            hvdc_p_mw=self.hvdc_p_mw,
            branch_outage=self.branch_outage,
        )


def outage_candidates(problem: ControlProblem) -> np.ndarray:
    """Branch rows a snapshot may take out of service (``Grid.outage_candidate_rows``).

    The overlay's ``scenario.outage_candidates`` when given (``load_grid`` refused any that is out of
    service, monitored or islanding); otherwise every in-service, non-monitored branch whose outage
    keeps the active (non-isolated) buses connected.
    """
    return problem.grid.outage_candidate_rows()


class SnapshotSampler:
    """Draws snapshots for a ``ControlProblem``; the same seed gives the same snapshots bit for bit."""

    def __init__(self, problem: ControlProblem):
        self.problem = problem
        self._candidates: np.ndarray | None = None

    def draw_inputs(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Random part of ``n`` snapshots (no power flow)."""
        p, g = self.problem, self.problem.grid
        sc = g.scenario
        nominal = p.nominal
        factors = rng.uniform(sc.load_scale_low, sc.load_scale_high, size=(n, g.n_load))
        load_p = nominal.load_p_mw[None] * factors
        load_q = nominal.load_q_mvar[None] * factors
        demand_ratio = load_p.sum(axis=1) / nominal.load_p_mw.sum()
        loss_change = nominal.result.loss_mw[0] * (demand_ratio**2 - 1.0)
        delta = load_p.sum(axis=1) - nominal.load_p_mw.sum() + loss_change
        gen_p = share_change(np.repeat(nominal.gen_p_mw[None], n, axis=0), delta, g.gen_p_min_mw, g.gen_p_max_mw)
        outage = np.full(n, -1, dtype=np.int64)
        if sc.line_outage_probability > 0:
            if self._candidates is None:
                self._candidates = outage_candidates(p)
            has = rng.random(n) < sc.line_outage_probability
            picks = rng.integers(0, len(self._candidates), size=n)
            outage[has] = self._candidates[picks[has]]
        n_hvdc = len(g.hvdc)
        blocked = rng.integers(0, n_hvdc, size=n)
        monopole = rng.random(n) < sc.monopole_probability
        poles = np.array([h.poles for h in g.hvdc])[blocked]
        p_hvdc = np.array([h.p_mw for h in g.hvdc])[blocked]
        blocked_poles = np.where(monopole & (poles > 1), 1, poles)
        lost = p_hvdc * blocked_poles / poles
        hvdc_pre = np.repeat(nominal.hvdc_p_mw[None], n, axis=0)
        hvdc_post = hvdc_pre.copy()
        hvdc_post[np.arange(n), blocked] -= lost
        return dict(
            load_p_mw=load_p,
            load_q_mvar=load_q,
            gen_p_mw=gen_p,
            pre_hvdc_p_mw=hvdc_pre,
            hvdc_p_mw=hvdc_post,
            branch_outage=outage,
            blocked_hvdc=blocked,
            blocked_poles=blocked_poles,
            lost_mw=lost,
        )

    def sample(self, n: int, rng: np.random.Generator) -> SnapshotBatch:
        """Draw and solve ``n`` snapshots (pre, post and benchmark states)."""
        d = self.draw_inputs(n, rng)
        return self.solve_inputs(d)

    def solve_inputs(self, d: dict[str, np.ndarray]) -> SnapshotBatch:
        p = self.problem
        pre = p.solve(
            PowerFlowInputs(
                load_p_mw=d["load_p_mw"],
                load_q_mvar=d["load_q_mvar"],
                gen_p_mw=d["gen_p_mw"],
                hvdc_p_mw=d["pre_hvdc_p_mw"],
                branch_outage=d["branch_outage"],
            )
        )
        # the pre-disturbance state is balanced: its solved outputs are the setpoints, clipped to the unit
        # limits (a unit at Pmax can take a little primary response above it; out-of-service units stay 0,
        # their limits being [0, 0]) so that every snapshot starts from a dispatch the units can hold
        g = p.grid
        setpoint = np.clip(
            np.where(pre.converged[:, None], pre.gen_p_mw, d["gen_p_mw"]), g.gen_p_min_mw, g.gen_p_max_mw
        )
        batch = SnapshotBatch(
            load_p_mw=d["load_p_mw"],
            load_q_mvar=d["load_q_mvar"],
            gen_setpoint_mw=setpoint,
            pre_hvdc_p_mw=d["pre_hvdc_p_mw"],
            hvdc_p_mw=d["hvdc_p_mw"],
            branch_outage=d["branch_outage"],
            blocked_hvdc=d["blocked_hvdc"],
            blocked_poles=d["blocked_poles"],
            lost_mw=d["lost_mw"],
            pre=pre,
            post=None,
            benchmark=None,
            benchmark_setpoint_mw=None,
        )  # type: ignore[arg-type]
        batch.post = p.solve(batch.post_inputs())
        imbalance = np.where(batch.post.converged, batch.post.primary_response_mw, d["lost_mw"])
        batch.benchmark_setpoint_mw = p.benchmark_setpoints(setpoint, imbalance)
        batch.benchmark = p.solve(batch.post_inputs(batch.benchmark_setpoint_mw))
        return batch
