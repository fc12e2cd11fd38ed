"""The drift study: a report's agents on test splits sampled away from their training distribution."""

import json
import re

import numpy as np
import pytest
import yaml

from gridrl.errors import InputError
from gridrl.grid import build_grid, load_grid
from gridrl.report import make_report
from gridrl.report.drift import DriftSplit, drift_study, units_out
from gridrl.scenarios.dataset import DatasetConfig, load_dataset
from gridrl.scenarios.problem import ControlProblem, InfeasibleDispatchError
from gridrl.training.loop import train
from tests.conftest import train_cfg


def test_drift_study_on_two_splits(tmp_path):
    common = ("collector.total_frames=256", "eval.every_frames=256", "dataset.n_test=20", "dataset.oracle=true")
    train(train_cfg(tmp_path, *common), tmp_path / "run")
    report = tmp_path / "report"
    make_report([tmp_path / "run"], report, command="pytest")
    grid = load_grid("ieee39")
    splits = [DriftSplit("loads_115_120", {"load_scale": [1.15, 1.2]}), DriftSplit("hvdc_70", {"hvdc_scale": 0.7})]
    config = DatasetConfig(
        n_snapshots=21, test_size=20, seed=5, chunk_size=21, oracle_preset="near_optimal", optimum=True
    )
    data, out = tmp_path / "data", tmp_path / "drift"

    with pytest.raises(InputError, match="drift split 'bad': unknown scenario keys \\['monopole'\\]"):
        drift_study(grid, report, [*splits, DriftSplit("bad", {"monopole": 1.0})], config, data, out)
    assert not data.exists() and not out.exists()  # refused before any work

    overlay = yaml.safe_load(grid.overlay_path.read_text())
    unit = DriftSplit("unit_out", {"gens_out": "largest_in_receiving_area"})
    with pytest.raises(InputError, match="gens_out needs the grid's overlay"):
        drift_study(grid, report, [unit], config, data, out)
    assert not data.exists() and not out.exists()

    rows = drift_study(grid, report, [*splits, unit], config, data, out, grid_config=overlay)
    assert [r["split"] for r in rows][1:] == ["loads_115_120", "hvdc_70", "unit_out"]
    # the unit out: the largest of the receiving area whose outage leaves a feasible dispatch, its plant kept
    readme_unit = (out / "README.md").read_text()
    largest = int(re.search(r"Generator row\(s\) \[(\d+)\] out of service", readme_unit).group(1))
    area = grid.bus_area[grid.hvdc[0].bus]
    units = np.flatnonzero(grid.gen_in_service & (grid.bus_area[grid.gen_bus] == area))
    assert largest - 1 in units
    for row in units[grid.gen_p_max_mw[units] > grid.gen_p_max_mw[largest - 1]]:  # ieee39: the 1,100 MW unit
        with pytest.raises(InfeasibleDispatchError):
            ControlProblem(build_grid(units_out(overlay, [int(row) + 1]), overlay_path=grid.overlay_path))
    unit_report = json.loads((out / "unit_out" / "report.json").read_text())
    assert unit_report["trained_on"]["grid"] == "ieee39" and len(unit_report["agents"]) == 1
    unit_meta = load_dataset(data / "ieee39_drift_unit_out")[2]
    assert unit_meta["fingerprint"] != unit_report["trained_on"]["fingerprint"]
    assert np.all(load_dataset(data / "ieee39_drift_unit_out")[1]["gen_setpoint_mw"].numpy()[:, largest - 1] == 0)
    changed = unit.resolve(grid, overlay).grid(grid, overlay)
    with pytest.raises(InputError, match="a changed grid needs its own test split"):
        make_report([report], tmp_path / "nowhere", grid=changed)
    assert f"'++grid.out_of_service.gens=[{largest}]' ++grid.out_of_service.keep_plants=true" in readme_unit
    assert f"+grid=ieee39 '++grid.out_of_service.gens=[{largest}]'" in readme_unit  # the evaluate command
    assert f"Generator row(s) [{largest}] out of service" in readme_unit
    rows = rows[:3]
    loads = load_dataset(data / "ieee39_drift_loads_115_120")
    assert loads[2]["scenario"]["load_scale"] == [1.15, 1.2]
    factor = loads[1]["load_p_mw"].numpy()[:, grid.load_p_mw != 0] / grid.load_p_mw[grid.load_p_mw != 0]
    assert factor.min() >= 1.15 and factor.max() <= 1.2
    hvdc = load_dataset(data / "ieee39_drift_hvdc_70")
    assert hvdc[2]["scenario"]["hvdc_scale"] == 0.7
    lost = hvdc[1]["hvdc_p_mw"].numpy()[:, 0]
    assert np.all(np.isin(np.round(lost, 6), np.round([0.7 * 940 / 2, 0.0], 6)))  # one pole or both of 658 MW out
    for row, split in zip(rows[1:], splits):
        split_report = json.loads((out / split.name / "report.json").read_text())
        assert row["snapshots"] == split_report["test_snapshots"] == 20
        assert row["ssac_success"] == [a["success_rate"] for a in split_report["agents"]]
        assert split_report["scenario"] == load_dataset(data / f"ieee39_drift_{split.name}")[2]["scenario"]
        assert not (out / split.name / "training_curves.csv").exists() and split_report["figures"] == []
        ensemble = split_report["baselines"][-1]
        sources = ensemble["decisions_by_source"]
        assert row["fallback"] == 1 - sources.get("agent", 0) / 20 and sum(sources.values()) == 20
        assert row["unsafe_executed"] == ensemble["overflow_where_reference_feasible"]
    readme = (out / "README.md").read_text()
    assert "every load at 115-120 % of nominal" in readme and "HVDC infeeds scheduled at 70 %" in readme
    assert "grid.scenario.load_scale=[1.15,1.2]" in readme and "grid.scenario.hvdc_scale=0.7" in readme
    assert (out / "drift_load_level.png").stat().st_size > 0
    again = drift_study(grid, report, splits[1:], config, data, out)  # one split again: the others' rows kept
    assert [r["split"] for r in again][1:] == ["loads_115_120", "hvdc_70", "unit_out"]
    assert "grid.scenario.load_scale=[1.15,1.2]" in (out / "README.md").read_text()
    made = (data / "ieee39_drift_hvdc_70" / "meta.json").stat().st_mtime_ns
    drift_study(grid, report, splits[1:], config, data, tmp_path / "again")  # the split is reused, not made again
    assert (data / "ieee39_drift_hvdc_70" / "meta.json").stat().st_mtime_ns == made
