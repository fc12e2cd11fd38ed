"""The time-domain campaign's workers: each builds a grid's problem, its time-domain simulators and
the test split once (``ReplayerSpec.build``), then replays one snapshot's decisions per task
(``Replayer.run``), in a ``gridrl.scenarios.workers.ProcessPool`` or in the campaign's own process."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from gridrl.grid import load_grid
from gridrl.scenarios.dataset import load_dataset
from gridrl.scenarios.problem import ControlProblem
from gridrl.verify.replay import TimeDomainSimulator

#: points kept of each trace for the figures (every n-th stored step)
DECIMATE = 3


@dataclass(frozen=True)
class ReplayerSpec:
    """A ``Replayer`` to build where it will run (picklable): the grid by name, its frequency band, the
    dataset whose test split holds the snapshots, the simulator's ``options`` (``TimeDomainSimulator``
    timings) and ``step_check`` (replay the ensemble's decision with a step too)."""

    grid_name: str
    freq_tolerance_hz: float
    dataset_path: str
    options: dict
    step_check: bool

    def build(self) -> Replayer:
        """The replayer, on one core."""
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        torch.set_num_threads(1)
        problem = ControlProblem(load_grid(self.grid_name), freq_tolerance_hz=self.freq_tolerance_hz)
        sim = TimeDomainSimulator(problem, **self.options)
        step = TimeDomainSimulator(problem, **{**self.options, "ramp_s": 0.0}) if self.step_check else None
        return Replayer(problem, sim, step, load_dataset(self.dataset_path)[1])


class Replayer:
    """Replays a snapshot's decisions (``run``): ``sim`` the campaign's simulator, ``step`` the same with
    the setpoints stepped at once (None: no step check), ``test`` the test split."""

    def __init__(self, problem: ControlProblem, sim: TimeDomainSimulator, step: TimeDomainSimulator | None, test):
        self.problem, self.sim, self.step, self.test = problem, sim, step, test

    def run(self, task: dict) -> dict:
        """Every decision maker's replay of ``task["row"]`` (one per distinct decision), its summary,
        AC losses and decimated trace; with ``step``, the ensemble's decision stepped too."""
        sim, problem = self.sim, self.problem
        row = self.test[task["row"]]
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
        if self.step is not None:
            sp, shed = task["makers"]["validated ensemble"]
            rep = self.step.replay(row, _Decision(sp, shed))
            out["step"] = rep.summary()
            out["step_trace"] = _trace(rep)
        return out


def _trace(rep) -> dict:
    """A replay's COI frequency and monitored flows, every ``DECIMATE``-th step, in float32."""
    sl = slice(None, None, DECIMATE)
    return {
        "t_s": rep.t_s[sl].astype(np.float32),
        "coi_freq_dev_hz": rep.coi_freq_dev_hz[sl].astype(np.float32),
        "monitored_flow_mw": rep.monitored_flow_mw[sl].astype(np.float32),
    }


@dataclass
class _Decision:
    """A re-dispatch as ``TimeDomainSimulator.replay`` reads it."""

    gen_setpoint_mw: np.ndarray
    shed_mw: np.ndarray
