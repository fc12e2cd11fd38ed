"""The gymnasium env's NumPy path (``gridrl.envs.gym_fast``) against the TorchRL env it replaces, bit for bit.

Each test steps ``gymnasium.make("gridrl/FrequencyControl-v0", ...)`` and the TorchRL path it had before
(``make_env(FrequencyControlEnv(...))`` at batch 1, stepped through TensorDicts as the gymnasium env stepped it:
``TorchRLGym``) side by side on the same snapshots (the same seed, grid and dataset) with the same actions: random
in [-1, 1], zeros, the corners of the action box and values beyond it. Observations, rewards, costs,
terminated/truncated and every info entry must be bitwise equal (the bytes of every array, the bits of every
float, the same types). No tolerance is needed: the NumPy path keeps every reduction of the TorchRL path in its
order (the monitored flows' and the bus injections' sums, the losses' and the primary response's, the squared
overflows', which it leaves to torch), and solves the same power flows on the same solver in the same order.
"""

import math
import struct
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import gridrl  # noqa: F401  (registers the gymnasium env)
from gridrl.envs import FrequencyControlEnv, apply_redispatch, make_env
from gridrl.envs.frequency_env import PHYSICAL_VECTOR_KEYS
from gridrl.envs.gym import INFO_KEYS
from gridrl.envs.gym_rows import Redispatch, RowState
from gridrl.grid import load_grid
from gridrl.scenarios.dataset import DatasetConfig, make_dataset

GRID_CONF = Path(__file__).resolve().parents[1] / "gridrl" / "conf" / "grid"
CASE39 = Path(__file__).resolve().parents[1] / "gridrl" / "grid" / "data" / "case39.m"


class TorchRLGym:
    """The gymnasium env's former path: ``make_env(FrequencyControlEnv(...))`` stepped through TensorDicts, the
    info converted from the emitted float32 TensorDict (vectors as float64, scalars as Python numbers)."""

    def __init__(self, grid, dataset=None, max_steps=1, freq_tolerance_hz=0.02, reward=None, **kwargs):
        self.base = FrequencyControlEnv(
            grid, dataset=dataset, max_steps=max_steps, freq_tolerance_hz=freq_tolerance_hz, **kwargs
        )
        self.env = make_env(self.base, reward=reward)
        self.td = None

    @staticmethod
    def info(td, cost: float) -> dict:
        info = {"cost": cost}
        for key in INFO_KEYS[1:]:
            value = td.get(key).numpy()
            if key in PHYSICAL_VECTOR_KEYS:
                info[key] = value.astype(np.float64)
            elif value.dtype == np.bool_:
                info[key] = bool(value.reshape(-1)[0])
            elif np.issubdtype(value.dtype, np.integer):
                info[key] = int(value.reshape(-1)[0])
            else:
                info[key] = float(value.reshape(-1)[0])
        return info

    def reset(self, seed=None):
        if seed is not None:
            self.env.set_seed(seed)
        self.td = self.env.reset()
        return self.td["observation"].numpy().copy(), self.info(self.td, 0.0)

    def step(self, action):
        td = self.td.clone(False)
        td.set("action", torch.as_tensor(np.asarray(action, dtype=np.float32)))
        nxt = self.env.step(td).get("next")
        self.td = nxt.exclude("reward", "cost", "done", "terminated", "truncated")
        cost = float(nxt["cost"].item())
        return (
            nxt["observation"].numpy().copy(),
            float(nxt["reward"].item()),
            bool(nxt["terminated"].item()),
            bool(nxt["truncated"].item()),
            self.info(nxt, cost),
        )


def bits(value):
    """What must match bit for bit: an array's dtype, shape and bytes; a float's IEEE bits; other values."""
    if isinstance(value, np.ndarray):
        return value.dtype.str, value.shape, value.tobytes()
    if isinstance(value, float):
        return "float", struct.pack("<d", value)
    return type(value).__name__, value


def assert_same(fast, ref, where: str) -> None:
    """Gymnasium reset or step results (tuples, info dicts last) equal bit for bit."""
    assert len(fast) == len(ref), where
    for k, (a, b) in enumerate(zip(fast, ref)):
        if isinstance(b, dict):
            assert list(a) == list(b), f"{where}: info keys"
            for key in b:
                assert bits(a[key]) == bits(b[key]), f"{where}: info[{key!r}] {a[key]} != {b[key]}"
        else:
            assert bits(a) == bits(b), f"{where}: item {k}: {a} != {b}"


def actions(n: int, n_actions: int, seed: int) -> np.ndarray:
    """(n, n_actions) float32 actions: uniform in [-1, 1], with every tenth zero, every tenth +1 a corner of
    the action box, every tenth +2 beyond it (clipped by both envs), every tenth +3 with one entry at -1."""
    rng = np.random.default_rng(seed)
    out = rng.uniform(-1.0, 1.0, size=(n, n_actions))
    out[0::10] = 0.0
    out[1::10] = np.where(rng.random((len(out[1::10]), n_actions)) < 0.5, -1.0, 1.0)
    out[2::10] *= 3.0
    out[3::10, 0] = -1.0
    return out.astype(np.float32)


def run_side_by_side(
    n_snapshots: int, seed: int = 7, actions_seed: int = 0, newton: tuple | None = None, **env_kwargs
) -> dict:
    """Step both envs on ``n_snapshots`` snapshots (each episode to its end) and compare every result; returns
    counts of what was seen (solved, overflowing and diverged steps), to show the comparison covered them.
    ``newton``: both engines' (iteration cap, tolerance), to have power flows that do not converge."""
    fast = gymnasium.make("gridrl/FrequencyControl-v0", **env_kwargs)
    ref = TorchRLGym(**env_kwargs)
    if newton is not None:
        for engine in (fast.unwrapped._base.problem.engine, ref.base.problem.engine):
            engine.max_iter, engine.tol = newton
    acts = actions(4 * n_snapshots, fast.action_space.shape[0], actions_seed)
    seen = {"steps": 0, "solved": 0, "overflow": 0, "diverged": 0, "multi_overflow": 0}
    k = 0
    for snapshot in range(n_snapshots):
        first = seed if snapshot == 0 else None
        assert_same(fast.reset(seed=first), ref.reset(seed=first), f"reset {snapshot}")
        done = False
        while not done:
            fast_out, ref_out = fast.step(acts[k]), ref.step(acts[k])
            assert_same(fast_out, ref_out, f"snapshot {snapshot}, step {k}")
            info = ref_out[-1]
            seen["steps"] += 1
            seen["solved"] += info["solved"]
            seen["overflow"] += info["overflow_count"] > 0
            seen["multi_overflow"] += info["overflow_count"] > 1
            seen["diverged"] += not info["converged"]
            done = ref_out[2] or ref_out[3]
            k += 1
    return seen


@pytest.fixture(scope="module")
def ieee39_dataset():
    train, _, _ = make_dataset(
        load_grid("ieee39"),
        DatasetConfig(n_snapshots=161, test_size=1, seed=3, oracle=False, store_states=True),
        progress=False,
    )
    return train


@pytest.fixture(scope="module")
def shed_and_outage_grid(tmp_path_factory):
    """ieee39 with five controllable loads, a line out in 30 % of the snapshots and the HVDC infeed scheduled at
    80 %: the paths the bundled grids leave out (shedding in eq. 18, contingency masks on the solver, the
    plants covering the schedule's change)."""
    overlay = (GRID_CONF / "ieee39.yaml").read_text()
    overlay = overlay.replace("name: ieee39", "name: ieee39_shed").replace("case: case39.m", f"case: {CASE39}")
    overlay = overlay.replace("{buses: none,", "{buses: [3, 4, 7, 8, 20],")
    overlay = overlay.replace("line_outage_probability: 0.0", "line_outage_probability: 0.3")
    overlay = overlay.replace("hvdc_scale: 1.0", "hvdc_scale: 0.8")
    path = tmp_path_factory.mktemp("grid") / "ieee39_shed.yaml"
    path.write_text(overlay)
    grid = load_grid(str(path))
    assert len(grid.controllable_loads) == 5 and grid.scenario.line_outage_probability == 0.3
    assert grid.scenario.hvdc_scale == 0.8
    return grid


@pytest.mark.parametrize("action_mode", ["benchmark_residual", "reserve_share"])
def test_sampled_snapshots_match_torchrl_ieee39(action_mode):
    seen = run_side_by_side(1000, grid="ieee39", action_mode=action_mode)
    assert seen["steps"] == 1000 and seen["solved"] > 0 and seen["multi_overflow"] > 0


def test_sampled_snapshots_match_torchrl_ieee118():
    seen = run_side_by_side(300, seed=11, grid="ieee118")
    assert seen["overflow"] > 0


@pytest.mark.parametrize("sequential", [False, True])
def test_dataset_snapshots_match_torchrl(ieee39_dataset, sequential):
    seen = run_side_by_side(400, seed=5, grid="ieee39", dataset=ieee39_dataset, sequential=sequential)
    assert seen["steps"] == 400


def test_dataset_without_stored_states_matches_torchrl():
    train, _, _ = make_dataset(
        load_grid("ieee39"),
        DatasetConfig(n_snapshots=41, test_size=1, seed=4, oracle=False, store_states=False),
        progress=False,
    )
    assert ("post", "bus_vm_pu") not in train.keys(True)
    run_side_by_side(200, seed=2, grid="ieee39", dataset=train, action_mode="reserve_share")


@pytest.mark.parametrize("action_mode", ["benchmark_residual", "reserve_share"])
def test_multi_step_episodes_match_torchrl(action_mode):
    seen = run_side_by_side(200, seed=3, grid="ieee39", max_steps=4, action_mode=action_mode)
    assert seen["steps"] > 200  # some episodes took more than one action


def test_shedding_and_outages_match_torchrl(shed_and_outage_grid):
    for mode in ("benchmark_residual", "reserve_share"):
        run_side_by_side(150, seed=9, grid=shed_and_outage_grid, max_steps=2, action_mode=mode)


def test_diverged_power_flows_match_torchrl():
    """Four Newton iterations to 2e-11: about one step in eight does not converge (zeros, the diverged reward and
    cost)."""
    seen = run_side_by_side(200, seed=17, grid="ieee39", newton=(4, 2e-11))
    assert 0 < seen["diverged"] < seen["steps"]


def test_reward_settings_match_torchrl():
    reward = {"variant": "paper", "c_sys": "production_cost_per_h", "e1": 2.0, "e2": 5.0e4, "diverged_reward": -3}
    run_side_by_side(300, seed=13, grid="ieee39", reward=reward, freq_tolerance_hz=0.03)


def test_reseeding_restarts_the_same_stream():
    fast = gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39")
    first, _ = fast.reset(seed=21)
    for _ in range(5):
        fast.step(fast.action_space.sample())
        fast.reset()
    again, _ = fast.reset(seed=21)
    assert first.tobytes() == again.tobytes()


def test_bad_actions_are_refused_as_before():
    fast = gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39").unwrapped
    ref = TorchRLGym(grid="ieee39")
    fast.reset(seed=1)
    ref.reset(seed=1)
    n = fast.action_space.shape[0]
    for bad in (np.zeros(n + 1, np.float32), np.zeros((1, n), np.float32), np.full(n, np.nan, np.float32)):
        with pytest.raises(ValueError) as fast_error:
            fast.step(bad)
        with pytest.raises(ValueError) as ref_error:
            ref.step(bad)
        assert str(fast_error.value) == str(ref_error.value)
    with pytest.raises(RuntimeError, match="reset"):
        gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39").unwrapped.step(np.zeros(n, np.float32))


def test_redispatch_is_apply_redispatch(shed_and_outage_grid):
    """``Redispatch`` (eq. 18 for one row) against the batched ``apply_redispatch``, on random states and actions."""
    env = FrequencyControlEnv(shed_and_outage_grid, seed=0)
    problem, grid = env.problem, env.grid
    rng = np.random.default_rng(1)
    for mode in ("benchmark_residual", "reserve_share"):
        kernel = Redispatch(problem, mode)
        for _ in range(300):
            row = RowState.empty(grid)
            row.setpoint_mw[:] = rng.uniform(grid.gen_p_min_mw - 5.0, grid.gen_p_max_mw + 5.0)
            row.load_p_mw[:] = rng.uniform(-5.0, 300.0, size=grid.n_load)
            row.shed_mw[:] = rng.uniform(0.0, 3.0, size=grid.n_load) * (rng.random(grid.n_load) < 0.5)
            row.imbalance_mw = float(rng.normal(0.0, 300.0))
            action = np.clip(rng.uniform(-1.5, 1.5, size=(1, env.n_actions)), -1.0, 1.0)
            setpoint, shed = apply_redispatch(
                problem,
                action,
                row.setpoint_mw.copy(),
                row.load_p_mw,
                row.shed_mw.copy(),
                imbalance_mw=np.array([row.imbalance_mw]),
                mode=mode,
            )
            kernel.apply(action, row)
            assert row.setpoint_mw.tobytes() == setpoint.tobytes() and row.shed_mw.tobytes() == shed.tobytes()


@pytest.mark.slow
def test_chord_grid_matches_torchrl():
    """activsg2000 solves with the chord method (rows that stall solved again with full Newton)."""
    run_side_by_side(20, seed=1, grid="activsg2000")


def test_info_scalars_are_python_numbers():
    _, info = gymnasium.make("gridrl/FrequencyControl-v0", grid="ieee39").reset(seed=0)
    assert isinstance(info["solved"], bool) and isinstance(info["overflow_count"], int)
    for key in ("freq_dev_hz", "imbalance_mw", "loss_mw"):
        assert isinstance(info[key], float) and math.isfinite(info[key])
