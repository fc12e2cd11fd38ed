"""``FrequencyControlEnv``: a batched TorchRL environment over disturbance snapshots.

An episode is one snapshot just after an HVDC block. The agent re-dispatches plants (eq. 18) and
the grid is re-solved with primary response; the episode ends when the case is solved (frequency
within tolerance and no monitored element above its limit), when the power flow diverges, or after
``max_steps`` actions. The env emits physical quantities only; ``FrequencyControlReward`` and
``OverflowCost`` (``gridrl.envs.transforms``) turn them into ``reward`` and ``cost``, and
``make_env`` assembles the usual stack.

Action, per env, shape (n_plant + n_controllable_load,), in [-1, 1]:
  * plant k: a_k > 0 raises every unit of the plant by a_k times its up-reserve (Pmax - P), a_k < 0
    lowers it by |a_k| times its down-reserve (P - Pmin): units inside a plant move in proportion
    to their reserves and generator limits hold by construction;
  * controllable load j: max(a_j, 0) times its sheddable amount (``max_shed_fraction`` of its demand)
    is shed; a_j <= 0 sheds nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from gridrl.envs.action_modes import ACTION_MODES, DEFAULT_ACTION_MODE
from gridrl.grid import Grid, GridConfigError, load_grid
from gridrl.powerflow import PowerFlowInputs, PowerFlowResult
from gridrl.scenarios.dataset import RESULT_FIELDS, STATE_FIELDS, grid_fingerprint, result_from_arrays
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler

PHYSICAL_VECTOR_KEYS = {  # key -> size attribute (units in the key name)
    "bus_vm_pu": "n_bus",
    "bus_va_deg": "n_bus",
    "bus_p_inj_mw": "n_bus",
    "bus_q_inj_mvar": "n_bus",
    "branch_p_from_mw": "n_branch",
    "branch_q_from_mvar": "n_branch",
    "branch_p_to_mw": "n_branch",
    "branch_q_to_mvar": "n_branch",
    "gen_p_mw": "n_gen",
    "gen_q_mvar": "n_gen",
    "monitored_flow_mw": "n_monitored",
    "monitored_loading_frac": "n_monitored",
    "overflow_mw": "n_monitored",
}
PHYSICAL_SCALAR_KEYS = (
    "imbalance_mw",
    "freq_dev_hz",
    "loss_mw",
    "production_cost_per_h",
    "benchmark_loss_mw",
    "shed_mw",  # the demand shed so far, summed over the controllable loads (0 on grids without them)
)
FLAG_KEYS = ("converged", "solved")


def production_cost_per_h(grid: Grid, gen_p_mw: np.ndarray) -> np.ndarray:
    """(B,) total production cost from the case's polynomial gencost ($/h); 0 without gencost."""
    gc = grid.case.gencost
    if gc is None:
        return np.zeros(gen_p_mw.shape[0])
    n = int(gc[0, 3])
    coeffs = gc[: grid.n_gen, 4 : 4 + n]  # highest power first
    if np.any(gc[: grid.n_gen, 0] != 2):
        return np.zeros(gen_p_mw.shape[0])  # piecewise-linear costs: not supported, reported as 0
    cost = np.zeros_like(gen_p_mw)
    for k in range(n):
        cost = cost * gen_p_mw + coeffs[:, k]
    return (cost * grid.gen_in_service).sum(axis=1)


def observation_size(grid: Grid) -> int:
    """Width of the flat observation (eq. 17 plus frequency deviation and monitored loadings)."""
    return grid.n_bus + 2 * grid.n_branch + 2 * grid.n_gen + 2 + grid.n_monitored


def observation_vector(
    problem: ControlProblem, res: PowerFlowResult, monitored_flow_mw: np.ndarray | None = None
) -> np.ndarray:
    """(B, observation_size) flat observation of solved states, MW and MVAr in per unit of the case's base.

    Layout: bus |V| (p.u.), branch P_from and Q_from, generator P and Q, the imbalance taken up by
    primary response, delta f (Hz), monitored flow / limit.
    """
    base = problem.grid.base_mva
    flow = problem.monitored_flow_mw(res) if monitored_flow_mw is None else monitored_flow_mw
    return np.concatenate(
        [
            res.bus_vm_pu,
            res.branch_p_from_mw / base,
            res.branch_q_from_mvar / base,
            res.gen_p_mw / base,
            res.gen_q_mvar / base,
            res.primary_response_mw[:, None] / base,
            res.freq_dev_hz[:, None],
            flow / problem.limit_mw,
        ],
        axis=1,
    )


def apply_redispatch(
    problem: ControlProblem,
    action: np.ndarray,
    setpoint_mw: np.ndarray,
    load_p_mw: np.ndarray,
    shed_mw: np.ndarray,
    imbalance_mw: np.ndarray | None = None,
    mode: str | np.ndarray = "reserve_share",
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 18: new (B, n_gen) setpoints and (B, n_load) shed MW after a (B, n_actions) action in [-1, 1].

    Plant k moves each of its units by a_k times the unit's up- (a_k > 0) or down-reserve (a_k < 0);
    controllable load j sheds max(a_j, 0) times its sheddable share of demand (shedding never undone).

    mode (one, or one per row): ``"reserve_share"`` is eq. 18 as printed. ``"benchmark_residual"``
    then lets the proportional benchmark cover what the moves left of ``imbalance_mw`` ((B,), the
    imbalance taken up by primary response before the action): every unit covers the residual in
    proportion to its remaining reserve, so a zero action is the benchmark itself and any action
    covers the lost power up to the change in losses it causes.
    """
    g = problem.grid
    # each unit's plant action; a unit in no plant (plant -1) reads the appended zero column
    per_gen = np.concatenate([action[:, : g.n_plant], np.zeros((len(action), 1))], axis=1)[:, g.plant_of_gen]
    reserve = np.where(per_gen >= 0, problem.up_reserve_mw(setpoint_mw), problem.down_reserve_mw(setpoint_mw))
    setpoint = np.minimum(np.maximum(setpoint_mw + per_gen * reserve, g.gen_p_min_mw), g.gen_p_max_mw)
    shed = np.array(shed_mw, dtype=np.float64, copy=True)
    if len(g.controllable_loads):
        loads = g.controllable_loads
        shed_share = np.clip(action[:, g.n_plant :], 0.0, 1.0)
        target = shed_share * g.max_shed_fraction * np.clip(load_p_mw[:, loads], 0.0, None)
        shed[:, loads] = np.maximum(shed[:, loads], target)
    residual = np.broadcast_to(np.asarray(mode) == "benchmark_residual", setpoint.shape[:1])
    if residual.any():
        if imbalance_mw is None:
            raise ValueError("apply_redispatch: mode 'benchmark_residual' needs imbalance_mw")
        moved = (setpoint - setpoint_mw).sum(axis=1) + (shed - shed_mw).sum(axis=1)
        covered = problem.benchmark_setpoints(setpoint, np.asarray(imbalance_mw, dtype=np.float64) - moved)
        setpoint = np.where(residual[:, None], covered, setpoint)
    return setpoint, shed


def redispatch_action(
    problem: ControlProblem,
    setpoint_mw: np.ndarray,
    target_setpoint_mw: np.ndarray,
    load_p_mw: np.ndarray,
    target_shed_mw: np.ndarray,
) -> np.ndarray:
    """(B, n_actions) actions in [-1, 1] whose eq.-18 moves come closest to given target setpoints and shedding
    (an oracle's or the optimum's labels): the inverse of ``apply_redispatch``.

    Plant k's action is its units' summed move over their summed reserve in that direction, so a plant's total
    move is exact within its reserve and its units share it as eq. 18 shares it; a controllable load's is its
    shed MW over its sheddable MW. Either mode covers what is left of the imbalance the same way, so one
    action serves both (``benchmark_residual`` covers the rest of the lost power as for any action)."""
    g = problem.grid
    move = np.asarray(target_setpoint_mw, dtype=np.float64) - setpoint_mw
    plant = np.where(g.plant_of_gen >= 0, g.plant_of_gen, g.n_plant)  # units in no plant: a dropped bin
    n_rows = move.shape[0]
    plant_move = np.zeros((n_rows, g.n_plant + 1))
    up, down = np.zeros_like(plant_move), np.zeros_like(plant_move)
    for out, values in (
        (plant_move, move),
        (up, problem.up_reserve_mw(setpoint_mw)),
        (down, problem.down_reserve_mw(setpoint_mw)),
    ):
        np.add.at(out, (slice(None), plant), values)
    reserve = np.where(plant_move >= 0, up, down)[:, : g.n_plant]
    plant_move = plant_move[:, : g.n_plant]
    action = np.divide(plant_move, reserve, out=np.zeros_like(plant_move), where=reserve > 1e-9)
    if len(g.controllable_loads):
        loads = g.controllable_loads
        sheddable = g.sheddable_mw(load_p_mw)
        shed = np.asarray(target_shed_mw, dtype=np.float64)[:, loads]
        action = np.concatenate(
            [action, np.divide(shed, sheddable, out=np.zeros_like(shed), where=sheddable > 1e-9)], axis=1
        )
    return np.clip(action, -1.0, 1.0)


class FrequencyControlEnv(EnvBase):
    """Coordinated frequency and tie-line flow control over disturbance snapshots.

    Args:
        grid: a ``Grid`` or a grid name / path for ``load_grid``.
        dataset: a dataset split (TensorDict from ``make_dataset``/``load_dataset``) to draw snapshots
            from; None samples fresh snapshots from the grid's scenario config with the env's seed.
        batch_size: envs stepped at once (power flows solved in one threaded call).
        max_steps: corrective actions per episode (1: the paper's one-shot decision).
        freq_tolerance_hz: |delta f| counted as recovered.
        sequential: draw dataset snapshots in order (for evaluation) instead of at random.
        n_threads: power-flow threads.
        action_mode: ``"benchmark_residual"`` (the default, as in training: eq. 18, then the proportional
            benchmark covers what is left of the imbalance) or ``"reserve_share"`` (eq. 18 alone); see
            ``apply_redispatch``. A policy acts correctly only in the mode it was trained in
            (``gridrl.envs.check_action_mode``).
    """

    def __init__(
        self,
        grid: Grid | str = "ieee39",
        dataset: TensorDictBase | None = None,
        batch_size: tuple[int, ...] | torch.Size = (),
        max_steps: int = 1,
        freq_tolerance_hz: float = 0.02,
        sequential: bool = False,
        n_threads: int = 1,
        seed: int | None = None,
        problem: ControlProblem | None = None,
        device: Any = "cpu",
        action_mode: str = DEFAULT_ACTION_MODE,
    ):
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {list(ACTION_MODES)}, got {action_mode!r}")
        self.action_mode = action_mode
        self.grid = load_grid(grid) if not isinstance(grid, Grid) else grid
        if not self.grid.hvdc:
            raise GridConfigError(
                f"{self.grid.overlay_path or self.grid.case_path}: grid {self.grid.name!r} has no HVDC "
                "infeed, so there is no disturbance to control: add one under 'hvdc:' in its overlay"
            )
        self.problem = problem or ControlProblem(self.grid, n_threads=n_threads, freq_tolerance_hz=freq_tolerance_hz)
        self.max_steps = int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.dataset = dataset
        self.sequential = sequential
        self._cursor = 0
        self._sampler = SnapshotSampler(self.problem)
        self._rng = np.random.default_rng(seed)
        g = self.grid
        self.n_envs = int(np.prod(self.batch_size)) if len(self.batch_size) else 1
        self.n_actions = g.n_plant + len(g.controllable_loads)
        self.fingerprint = grid_fingerprint(self.problem)
        # per-env snapshot state (flattened over the batch)
        n = self.n_envs
        self._setpoint = np.zeros((n, g.n_gen))
        self._load_p = np.zeros((n, g.n_load))
        self._load_q = np.zeros((n, g.n_load))
        self._hvdc = np.zeros((n, len(g.hvdc)))
        self._outage = np.full(n, -1, dtype=np.int64)
        self._shed = np.zeros((n, g.n_load))
        self._steps = np.zeros(n, dtype=np.int64)
        self._benchmark_loss = np.zeros(n)
        self._index = np.full(n, -1, dtype=np.int64)
        self._last: dict[str, np.ndarray] | None = None
        self._draw_state: dict | None = None
        self._snapshots = self._dataset_arrays(dataset)
        self._make_specs()
        # every float entry of the spec is written into one float32 block per call, then handed out as views
        self._float_slices, start = {}, 0
        for key, spec in self.observation_spec.items():
            if spec.dtype == torch.float32:
                self._float_slices[key] = slice(start, start + spec.shape[-1])
                start += spec.shape[-1]
        self._float_width = start

    # ------------------------------------------------------------------ specs
    def observation_size(self) -> int:
        return observation_size(self.grid)

    def _make_specs(self) -> None:
        g, bs = self.grid, self.batch_size
        spec = {"observation": Unbounded(bs + (self.observation_size(),), dtype=torch.float32)}
        for key, size in PHYSICAL_VECTOR_KEYS.items():
            spec[key] = Unbounded(bs + (getattr(g, size),), dtype=torch.float32)
        for key in PHYSICAL_SCALAR_KEYS:
            spec[key] = Unbounded(bs + (1,), dtype=torch.float32)
        for key in FLAG_KEYS:
            spec[key] = Unbounded(bs + (1,), dtype=torch.bool)
        spec["overflow_count"] = Unbounded(bs + (1,), dtype=torch.int64)
        spec["snapshot_index"] = Unbounded(bs + (1,), dtype=torch.int64)
        self.observation_spec = Composite(spec, shape=bs)
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=bs + (self.n_actions,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=bs + (1,), dtype=torch.float32)
        flag = Categorical(2, shape=bs + (1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs)

    # ------------------------------------------------------------------ physics to tensors
    def _observation(self, res: PowerFlowResult, rows: np.ndarray | slice) -> dict[str, np.ndarray]:
        """Physical quantities (float arrays, leading dim len(rows)) of solved rows."""
        p, g = self.problem, self.grid
        flow = p.monitored_flow_mw(res)
        overflow = np.clip(flow - p.limit_mw, 0.0, None)
        count = (flow > p.limit_mw).sum(axis=1)
        converged = res.converged
        solved = p.solved(res, self._setpoint[rows], count)
        out = {k: getattr(res, k) for k in STATE_FIELDS}
        out.update(
            monitored_flow_mw=flow,
            monitored_loading_frac=flow / p.limit_mw,
            overflow_mw=overflow,
            imbalance_mw=res.primary_response_mw[:, None],
            freq_dev_hz=res.freq_dev_hz[:, None],
            loss_mw=res.loss_mw[:, None],
            production_cost_per_h=production_cost_per_h(g, res.gen_p_mw)[:, None],
            benchmark_loss_mw=self._benchmark_loss[rows][:, None],
            shed_mw=self._shed[rows].sum(axis=1)[:, None],
            converged=converged[:, None],
            solved=solved[:, None],
            overflow_count=count[:, None],
            snapshot_index=self._index[rows][:, None],
        )
        out["observation"] = observation_vector(p, res, flow)
        return out

    def _emit(self, values: dict[str, np.ndarray]) -> TensorDict:
        """A TensorDict of the env's batch shape holding ``values`` (leading dim ``n_envs``)."""
        shape, n = self.batch_size, self.n_envs
        block = np.empty((n, self._float_width), dtype=np.float32)
        for key, cols in self._float_slices.items():
            block[:, cols] = values[key]
        floats = torch.from_numpy(block).reshape(shape + (self._float_width,))
        data = {key: floats[..., cols] for key, cols in self._float_slices.items()}
        for key in FLAG_KEYS:
            data[key] = torch.from_numpy(values[key].astype(bool)).reshape(shape + (1,))
        for key in ("overflow_count", "snapshot_index"):
            data[key] = torch.from_numpy(values[key].astype(np.int64)).reshape(shape + (1,))
        return TensorDict._new_unsafe(data, batch_size=shape)

    @staticmethod
    def _dataset_arrays(dataset: TensorDictBase | None) -> dict[str, np.ndarray] | None:
        """NumPy views (no copy for memory-mapped datasets) of the fields a reset reads."""
        if dataset is None:
            return None
        keys = ["gen_setpoint_mw", "load_p_mw", "load_q_mvar", "hvdc_p_mw", "branch_outage", ("benchmark", "loss_mw")]
        post = dataset.get("post", None)
        if post is not None and "bus_vm_pu" in post.keys():
            keys += [("post", f) for f in RESULT_FIELDS + ("converged",)]
        return {key: dataset.get(key).numpy() for key in keys}

    # ------------------------------------------------------------------ reset
    def _draw(self, rows: np.ndarray | slice) -> PowerFlowResult | None:
        """Load snapshots into ``rows`` (indices, or ``slice(None)`` for all); returns their
        post-disturbance state when stored."""
        k = self.n_envs if isinstance(rows, slice) else len(rows)
        self._draw_state = {
            "rng": self._rng.bit_generator.state,
            "cursor": self._cursor,
            "all_rows": isinstance(rows, slice),
        }
        if self.dataset is None:
            batch = self._sampler.sample(k, self._rng)
            self._setpoint[rows] = batch.gen_setpoint_mw
            self._load_p[rows] = batch.load_p_mw
            self._load_q[rows] = batch.load_q_mvar
            self._hvdc[rows] = batch.hvdc_p_mw
            self._outage[rows] = batch.branch_outage
            self._benchmark_loss[rows] = batch.benchmark.loss_mw
            self._index[rows] = -1
            return batch.post
        n_data = self.dataset.batch_size[0]
        if self.sequential:
            idx = (self._cursor + np.arange(k)) % n_data
            self._cursor = int((self._cursor + k) % n_data)
        else:
            idx = self._rng.integers(0, n_data, size=k)
        snap = self._snapshots
        self._setpoint[rows] = snap["gen_setpoint_mw"][idx]
        self._load_p[rows] = snap["load_p_mw"][idx]
        self._load_q[rows] = snap["load_q_mvar"][idx]
        self._hvdc[rows] = snap["hvdc_p_mw"][idx]
        self._outage[rows] = snap["branch_outage"][idx]
        self._benchmark_loss[rows] = snap["benchmark", "loss_mw"][idx]
        self._index[rows] = idx
        if ("post", "bus_vm_pu") not in snap:
            return None
        return result_from_arrays({f: snap["post", f][idx] for f in RESULT_FIELDS + ("converged",)})

    def _inputs(self, rows: np.ndarray | slice) -> PowerFlowInputs:
        return PowerFlowInputs(
            load_p_mw=self._load_p[rows] - self._shed[rows],
            load_q_mvar=self._load_q[rows],
            gen_p_mw=self._setpoint[rows],
            hvdc_p_mw=self._hvdc[rows],
            branch_outage=self._outage[rows],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(-1).cpu().numpy().astype(bool)
        if mask is None or self._last is None or mask.all():
            rows = slice(None)
        else:
            rows = np.flatnonzero(mask)
        if isinstance(rows, slice) or len(rows):
            self._shed[rows] = 0.0
            self._steps[rows] = 0
            res = self._draw(rows)
            if res is None:
                res = self.problem.solve(self._inputs(rows))
            values = self._observation(res, rows)
            if isinstance(rows, slice):
                self._last = values
            else:
                for k, v in values.items():
                    self._last[k][rows] = v
        out = self._emit(self._last)
        for key in ("done", "terminated", "truncated"):
            out.set(key, torch.zeros(self.batch_size + (1,), dtype=torch.bool))
        return out

    # ------------------------------------------------------------------ step
    def validate_action(self, action: torch.Tensor) -> np.ndarray:
        expected = self.batch_size + (self.n_actions,)
        if tuple(action.shape) != tuple(expected):
            raise ValueError(
                f"action has shape {tuple(action.shape)}, expected {tuple(expected)} "
                f"({self.grid.n_plant} plants + {len(self.grid.controllable_loads)} controllable loads)"
            )
        a = action.detach().cpu().numpy().reshape(self.n_envs, self.n_actions).astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        return np.clip(a, -1.0, 1.0)

    def apply_action(self, action: np.ndarray, rows: np.ndarray | slice | None = None) -> None:
        """Move setpoints (and shed load) of ``rows`` by a (len(rows), n_actions) action in [-1, 1]."""
        rows = slice(None) if rows is None else rows
        self._setpoint[rows], self._shed[rows] = apply_redispatch(
            self.problem,
            action,
            self._setpoint[rows],
            self._load_p[rows],
            self._shed[rows],
            imbalance_mw=self._last["imbalance_mw"][rows, 0],
            mode=self.action_mode,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.validate_action(tensordict.get("action"))
        rows = slice(None)
        self.apply_action(action, rows)
        self._steps += 1
        res = self.problem.solve(self._inputs(rows))
        values = self._observation(res, rows)
        self._last = values
        out = self._emit(values)
        converged = out.get("converged")
        solved = out.get("solved")
        # the decision horizon is part of the task (an operator acts at most max_steps times), so its
        # end is terminal, not a time-limit truncation: nothing is bootstrapped past it
        horizon = torch.from_numpy(self._steps >= self.max_steps).reshape(self.batch_size + (1,))
        terminated = solved | ~converged | horizon
        out.set("reward", torch.zeros(self.batch_size + (1,), dtype=torch.float32))
        out.set("terminated", terminated)
        out.set("truncated", torch.zeros_like(terminated))
        out.set("done", terminated.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._cursor = 0
        self._draw_state = None

    def snapshot_state(self) -> dict | None:
        """Where the snapshot stream stood before the current snapshots were drawn: ``rng`` (the
        generator's state, plain ints), ``cursor`` (dataset position) and ``all_rows`` (the draw
        filled every env). ``load_snapshot_state`` of it makes the next reset draw the same
        snapshots again, so a resumed run sees what an uninterrupted one would. None before any reset."""
        return self._draw_state

    def load_snapshot_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state["rng"]
        self._cursor = int(state["cursor"])

    # ------------------------------------------------------------------ helpers
    def benchmark_action(self) -> torch.Tensor:
        """The action that reproduces the proportional benchmark on the current snapshots.

        Every plant moves the same share of its reserve in the needed direction: imbalance / total
        reserve (``"benchmark_residual"``: the zero action).
        """
        if self.action_mode == "benchmark_residual":
            return torch.zeros(self.batch_size + (self.n_actions,))
        imbalance = self._last["imbalance_mw"][:, 0]
        reserve = np.where(
            imbalance >= 0,
            self.problem.up_reserve_mw(self._setpoint).sum(axis=1),
            self.problem.down_reserve_mw(self._setpoint).sum(axis=1),
        )
        share = np.clip(np.divide(imbalance, reserve, out=np.zeros_like(reserve), where=reserve > 0), -1.0, 1.0)
        action = np.zeros((self.n_envs, self.n_actions))
        action[:, : self.grid.n_plant] = share[:, None]
        return torch.as_tensor(action, dtype=torch.float32).reshape(self.batch_size + (self.n_actions,))
