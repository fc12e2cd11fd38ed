"""Time-domain replays (ANDES): the settled state is our power flow's, failures are reported as failures,
and the dynamic-data overlay is checked like every other input."""

import ast
from pathlib import Path

import numpy as np
import pytest

from gridrl.deploy import Snapshot
from gridrl.grid import load_grid
from gridrl.scenarios.oracle import RedispatchOracle
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler
from gridrl.verify import DynamicsConfigError, load_dynamics

PACKAGE = Path(__file__).resolve().parents[1] / "gridrl"
ABOVE = {"errors", "grid", "powerflow", "scenarios", "envs", "objectives", "training", "deploy", "verify"}


def test_verify_layer_imports_only_layers_above():
    """gridrl.verify sits beside report (layer 8): it may use deploy and everything above, not report."""
    for path in sorted((PACKAGE / "verify").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("gridrl."):
                assert node.module.split(".")[1] in ABOVE, f"{path.name} imports {node.module}"


def test_base_package_imports_without_andes():
    """andes is imported lazily: importing gridrl.verify does not import it."""
    import subprocess
    import sys

    code = "import sys, gridrl.verify, gridrl.verify.campaign; assert 'andes' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_dynamics_overlay_is_one_line_naming_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: x\ngrid: ieee39\ndynamic_case: nowhere.xlsx\nmachines: GENROU\ngovernors: TGOV1N\n"
        "models: [GENROU, TGOV1N]\nevent: {delay_s: 1}\n"
    )
    with pytest.raises(DynamicsConfigError, match=r"bad.yaml: event: unknown key\(s\) \['delay_s'\]") as err:
        load_dynamics(bad)
    assert "\n" not in str(err.value)
    with pytest.raises(DynamicsConfigError, match="no dynamic-data overlay"):
        load_dynamics("no_such_grid")


# ------------------------------------------------------------------------------ with ANDES
andes = pytest.importorskip("andes", reason="the time-domain replays need ANDES: pip install 'gridrl[verify]'")


@pytest.fixture(scope="module")
def problem():
    return ControlProblem(load_grid("ieee39"))


@pytest.fixture(scope="module")
def simulator(problem):
    from gridrl.verify import TimeDomainSimulator

    return TimeDomainSimulator(problem)


def _snapshots(problem, n=8, seed=3):
    batch = SnapshotSampler(problem).sample(n, np.random.default_rng(seed))
    rows = []
    for i in range(n):
        snap = Snapshot.from_batch(batch, i)
        post = batch.post.rows(slice(i, i + 1))
        rows.append((snap, batch.pre_hvdc_p_mw[i], float(batch.lost_mw[i]), post, batch.benchmark_setpoint_mw[i]))
    return rows


def test_dynamics_overlay_matches_the_grid(problem):
    dyn = load_dynamics("ieee39", problem.grid)
    assert dyn.event["decision_delay_s"] == 0.5
    assert len(dyn.sheets["GENROU"]) == problem.grid.n_gen
    assert dyn.overrides["GENROU"]["ra"] == 0.0


def test_470_mw_block_settles_at_imbalance_over_beta(problem, simulator):
    """A monopole block without re-dispatch settles at delta f = -imbalance / beta within 1 %."""
    snap, pre, lost, post, _ = next(r for r in _snapshots(problem) if r[2] == 470.0)
    prep = simulator.prepare(snap, pre_hvdc_p_mw=pre)
    rep = simulator.replay(prep, None)
    assert rep.ok, rep.reason
    expected = -float(post.primary_response_mw[0]) / problem.engine.beta_mw_per_hz
    assert abs(rep.settled_freq_dev_hz - expected) <= 0.01 * abs(expected)
    assert (
        abs(rep.settled_freq_dev_hz - (-lost / problem.engine.beta_mw_per_hz))
        <= 0.03 * lost / problem.engine.beta_mw_per_hz
    )
    assert rep.nadir_hz < rep.settled_freq_dev_hz < 0  # the nadir lies below the settled value
    assert rep.rocof_hz_per_s > 0 and rep.t_s[-1] == pytest.approx(simulator.simulation["t_end_s"])
    assert rep.bus_freq_dev_hz.shape == (rep.t_s.size, problem.grid.n_bus)


@pytest.mark.slow
def test_redispatch_settles_at_the_power_flow_flows(problem, simulator):
    """A re-dispatch (the proportional benchmark's, which moves every unit) settles within 2 MW of our power
    flow's monitored flows and 1 mHz of its delta f."""
    for snap, pre, _, _, benchmark in _snapshots(problem)[:3]:
        rep = simulator.replay(simulator.prepare(snap, pre_hvdc_p_mw=pre), benchmark)
        assert rep.ok, rep.reason
        assert rep.flow_gap_mw <= 2.0, (rep.settled_flow_mw, rep.pf_flow_mw)
        assert rep.freq_gap_hz <= 1e-3
        assert rep.agrees()


@pytest.mark.slow
def test_failed_simulation_is_reported_with_its_reason(problem):
    """Stepping a large re-dispatch at once (no ramp) collapses the voltage with the stock stabilisers:
    the replay says so (ok False, the time ANDES stopped and its message), and is not a success."""
    from gridrl.verify import TimeDomainSimulator

    step = TimeDomainSimulator(problem, ramp_s=0.0)
    oracle = RedispatchOracle(problem)
    failed = []
    for snap, pre, lost, post, _ in _snapshots(problem, n=12, seed=5):
        if lost != 940.0:
            continue
        rep = step.replay(step.prepare(snap, pre_hvdc_p_mw=pre), oracle.solve(snap.inputs(), post))
        if not rep.ok:
            failed.append(rep)
            break
    assert failed, "no stepped re-dispatch failed on these snapshots"
    rep = failed[0]
    assert not rep.success and not rep.settled
    assert "ANDES TDS stopped at t=" in rep.reason and "of 25 s" in rep.reason
    assert rep.t_s[-1] < step.simulation["t_end_s"]


@pytest.mark.slow
def test_an_outaged_monitored_line_carries_no_flow_in_the_replay(problem, simulator):
    """With a monitored tie-line out of service, its replayed flow is zero, as in our power flow, and the replay
    settles at the power flow's monitored flows."""
    tie = next(m for m in problem.grid.monitored if m.kind == "tie" and len(m.branches) == 1)
    snap, pre, _, _, benchmark = _snapshots(problem)[0]
    snap = Snapshot(
        gen_setpoint_mw=snap.gen_setpoint_mw,
        load_p_mw=snap.load_p_mw,
        load_q_mvar=snap.load_q_mvar,
        hvdc_p_mw=snap.hvdc_p_mw,
        branch_outage=int(tie.branches[0]),
    )
    rep = simulator.replay(simulator.prepare(snap, pre_hvdc_p_mw=pre), benchmark)
    assert rep.ok, rep.reason
    k = [m.name for m in problem.grid.monitored].index(tie.name)
    assert np.all(rep.monitored_flow_mw[:, k] == 0.0) and rep.pf_flow_mw[k] == 0.0
    assert rep.flow_gap_mw <= 2.0, (rep.settled_flow_mw, rep.pf_flow_mw)
