"""Disturbance snapshots: load perturbation, re-dispatch, HVDC block (and optional line outage).

A snapshot's life:
  1. every load scaled independently by U(low, high) (P and Q alike), the HVDC infeeds at their scheduled
     level (``scenario.hvdc_scale`` times nominal), generators re-dispatched to the new demand and
     schedule in proportion to their headroom, solved: the *pre-disturbance* state, whose solved
     generator outputs become the setpoints;
  2. one HVDC infeed blocked: a monopole (``p_mw / poles`` lost) or the bipole (all of it), solved
     with primary response only: the *post-disturbance* state the agent observes;
  3. the paper's benchmark applied (every unit covers the imbalance in proportion to its reserve) and
     solved.
Topology changes (one branch out, drawn from the candidates) apply to the whole snapshot, as the
paper's historical snapshots reflect the topology they were taken in.

Three power flows per snapshot, and no fewer: the setpoints are the pre-disturbance state's solved
outputs (the loss change of the new demand is only estimated before it), the benchmark's correction
is the post-disturbance state's primary response, and its loss label needs its own solve. Each stage
is one batched call over the rows (``ControlProblem(grid, n_threads=...)`` threads).

Warm starts. lightsim2grid's sweep starts every row of a call from one voltage vector. The pre state
starts from the nominal state (the engine's ``v_init``). The post and benchmark states start from the
nominal case solved with the same block (HVDC infeed and poles) and, for the benchmark, its
correction: rows are solved in one call per block class. That takes the post and benchmark solves
from 3.5-4 Newton iterations to 3 on the bundled grids, 9 per snapshot instead of about 11 (3 is the
floor for a start shared by a call's rows; starting each row from its own pre-disturbance state, one
call per row, takes 4 on ACTIVSg2000). The solutions are those of a flat start to solver tolerance
(``tests/test_dataset_pipeline.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np

from gridrl.grid.matpower import BUS_TYPE, REF_BUS_TYPE, VA, VM
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.problem import ControlProblem, share_change

#: where a sampler's power flows start: "block" (the nominal case under the row's block, see the module
#: docstring), "nominal" (every solve from the nominal state) or "flat" (1 p.u., 0 degrees)
WARM_STARTS = ("block", "nominal", "flat")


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


@dataclass
class SolveStats:
    """What a sampler's power flows cost: batched calls, rows, Newton iterations, seconds in ``solve``."""

    calls: int = 0
    rows: int = 0
    iterations: int = 0
    seconds: float = 0.0


def outage_candidates(problem: ControlProblem) -> np.ndarray:
    """Branch rows a snapshot may take out of service (``Grid.outage_candidate_rows``).

    The overlay's ``scenario.outage_candidates`` when given (``load_grid`` refused any that is out of
    service, monitored or islanding); otherwise every in-service, non-monitored branch whose outage
    keeps the active (non-isolated) buses connected.
    """
    return problem.grid.outage_candidate_rows()


def flat_start(problem: ControlProblem) -> np.ndarray:
    """(n_bus,) complex flat start: 1 p.u. and 0 degrees, the reference bus at its case voltage."""
    case = problem.grid.case
    v = np.ones(problem.grid.n_bus, dtype=np.complex128)
    ref = np.flatnonzero(case.bus[:, BUS_TYPE] == REF_BUS_TYPE)
    v[ref] = case.bus[ref, VM] * np.exp(1j * np.deg2rad(case.bus[ref, VA]))
    return v


def _voltage(result: PowerFlowResult, row: int = 0) -> np.ndarray:
    return result.bus_vm_pu[row] * np.exp(1j * np.deg2rad(result.bus_va_deg[row]))


class SnapshotSampler:
    """Draws snapshots for a ``ControlProblem``; the same seed gives the same snapshots bit for bit.

    Args:
        warm_start: one of ``WARM_STARTS`` (where the power flows start; "block" unless comparing).

    ``stats`` counts the power flows solved; set ``solve_log`` to a list to record every batched
    call as ``(v_init, inputs)`` (to replay the identical solves, e.g. to time them alone).
    """

    def __init__(self, problem: ControlProblem, warm_start: str = "block"):
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start={warm_start!r}: must be one of {list(WARM_STARTS)}")
        self.problem = problem
        self.warm_start = warm_start
        self._candidates: np.ndarray | None = None
        self._starts: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] | None = None
        self.stats = SolveStats()
        self.solve_log: list | None = None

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
        hvdc_pre_mw = nominal.hvdc_p_mw
        if sc.hvdc_scale != 1.0:  # the plants cover what the infeeds' schedule moved from nominal
            hvdc_pre_mw = nominal.hvdc_p_mw * sc.hvdc_scale
            delta = delta + (nominal.hvdc_p_mw.sum() - hvdc_pre_mw.sum())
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
        if sc.hvdc_scale != 1.0:
            p_hvdc = p_hvdc * sc.hvdc_scale
        blocked_poles = np.where(monopole & (poles > 1), 1, poles)
        lost = p_hvdc * blocked_poles / poles
        hvdc_pre = np.repeat(hvdc_pre_mw[None], n, axis=0)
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

    # ------------------------------------------------------------------ power flows
    def _solve(self, inputs: PowerFlowInputs, v_init: np.ndarray | None) -> PowerFlowResult:
        """One batched solve from ``v_init`` (None: the engine's own, the nominal state)."""
        engine = self.problem.engine
        saved = engine.v_init
        if v_init is not None:
            engine.v_init = v_init
        if self.solve_log is not None:
            self.solve_log.append((engine.v_init.copy(), inputs))
        start = time.perf_counter()
        try:
            result = self.problem.solve(inputs)
        finally:
            engine.v_init = saved
        s = self.stats
        s.seconds += time.perf_counter() - start
        s.calls += 1
        s.rows += inputs.batch_size
        s.iterations += int(result.n_iter.sum())
        return result

    def _solve_by_block(self, inputs: PowerFlowInputs, d: dict[str, np.ndarray], stage: int) -> PowerFlowResult:
        """Solve the rows one call per block class, each from its class's start (``stage`` 0: the
        post-disturbance start, 1: the benchmark's); rows come back in their order."""
        if self.warm_start != "block":
            return self._solve(inputs, self._plain_start())
        starts = self.block_starts()
        keys = d["blocked_hvdc"].astype(np.int64) * (1 + int(d["blocked_poles"].max(initial=0))) + d["blocked_poles"]
        classes = np.unique(keys)
        if len(classes) == 1:
            row = 0
            return self._solve(inputs, starts[(int(d["blocked_hvdc"][row]), int(d["blocked_poles"][row]))][stage])
        out: dict[str, np.ndarray] = {}
        for key in classes:
            rows = np.flatnonzero(keys == key)
            block = (int(d["blocked_hvdc"][rows[0]]), int(d["blocked_poles"][rows[0]]))
            part = self._solve(inputs.rows(rows), starts[block][stage])
            for f in fields(PowerFlowResult):
                value = getattr(part, f.name)
                if f.name not in out:
                    out[f.name] = np.empty((inputs.batch_size,) + value.shape[1:], dtype=value.dtype)
                out[f.name][rows] = value
        return PowerFlowResult(**out)

    def _plain_start(self) -> np.ndarray | None:
        return flat_start(self.problem) if self.warm_start == "flat" else None

    def block_starts(self) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
        """(blocked HVDC index, blocked poles) -> (post-disturbance start, benchmark start): the nominal
        case solved with that block, and with the benchmark's correction of it. Solved once, on fresh
        solvers (so that they do not depend on what the engine solved before)."""
        if self._starts is not None:
            return self._starts
        p, engine = self.problem, self.problem.engine
        nominal = p.nominal
        starts = {}
        engine.reset_solvers()
        for h, hvdc in enumerate(p.grid.hvdc):
            for poles in sorted({1, hvdc.poles}):
                inputs = engine.case_inputs(1)
                inputs.gen_p_mw = nominal.gen_p_mw[None].copy()
                inputs.hvdc_p_mw = nominal.hvdc_p_mw[None].copy()
                inputs.hvdc_p_mw[0, h] -= hvdc.p_mw * poles / hvdc.poles
                post = engine.solve(inputs)
                if not post.converged[0]:
                    starts[(h, poles)] = (engine.v_init, engine.v_init)
                    continue
                inputs.gen_p_mw = p.benchmark_setpoints(inputs.gen_p_mw, post.primary_response_mw)
                bench = engine.solve(inputs)
                starts[(h, poles)] = (_voltage(post), _voltage(bench) if bench.converged[0] else _voltage(post))
        engine.reset_solvers()
        self._starts = starts
        return starts

    def solve_inputs(self, d: dict[str, np.ndarray]) -> SnapshotBatch:
        p = self.problem
        pre = self._solve(
            PowerFlowInputs(
                load_p_mw=d["load_p_mw"],
                load_q_mvar=d["load_q_mvar"],
                gen_p_mw=d["gen_p_mw"],
                hvdc_p_mw=d["pre_hvdc_p_mw"],
                branch_outage=d["branch_outage"],
            ),
            self._plain_start(),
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
        batch.post = self._solve_by_block(batch.post_inputs(), d, 0)
        imbalance = np.where(batch.post.converged, batch.post.primary_response_mw, d["lost_mw"])
        batch.benchmark_setpoint_mw = p.benchmark_setpoints(setpoint, imbalance)
        batch.benchmark = self._solve_by_block(batch.post_inputs(batch.benchmark_setpoint_mw), d, 1)
        return batch
