"""The evaluation report: agents evaluated on the test split, baselines, tables, JSON and figures."""

import json

import numpy as np

from gridrl.report import make_report
from gridrl.training.evaluation import evaluate_policy
from gridrl.training.loop import train
from tests.conftest import train_cfg


def test_report_for_two_seeds_and_plain_sac(tmp_path, monkeypatch):
    # the oracle as the reference (no optimum labels): the fallback the ensemble executes is then the reference's
    common = [
        "collector.total_frames=512",
        "eval.every_frames=256",
        "dataset.n_test=30",
        "dataset.oracle=true",
        "dataset.optimum=false",
    ]
    runs = tmp_path / "multirun"
    results = {}
    # ssac seed 2 ends with a short greedy step: the report evaluates its policy from before it too
    greedy = ("greedy=dc", "greedy.updates=8", "greedy.checks=1", "greedy.validation=30")
    for algo, seed in (("ssac", 1), ("ssac", 2), ("sac", 1)):
        extra = greedy if seed == 2 else ()
        results[(algo, seed)] = train(
            train_cfg(tmp_path, f"seed={seed}", f"algo={algo}", *common, *extra), runs / algo / f"seed{seed}"
        )
    hydra_dir = runs / "ssac" / "seed1" / ".hydra"  # as a Hydra run leaves it: the command is in the report
    hydra_dir.mkdir()
    (hydra_dir / "overrides.yaml").write_text(f"- seed=1\n- dataset.cache_dir={tmp_path}/cache\n")
    out = tmp_path / "report"
    report = make_report([runs], out, command="pytest")
    for name in ("report.md", "report.json", "agents.csv", "training_curves.csv", *report["figures"]):
        assert (out / name).stat().st_size > 0
    data = json.loads((out / "report.json").read_text())
    assert [(a["algo"], a["seed"]) for a in data["agents"]] == [("sac", 1), ("ssac", 1), ("ssac", 2)]
    for agent in data["agents"]:
        trained = results[(agent["algo"], agent["seed"])]
        # the report re-evaluates the saved policy on the same split: the training run's own final evaluation
        assert agent["total_cases"] == trained["total_cases"] == 30
        assert agent["unsolved_frequency"] == trained["unsolved_frequency"]
        assert agent["unsolved_flows"] == trained["unsolved_flows"]
        assert np.isclose(agent["success_rate"], trained["success_rate"])
        assert 0.0 <= agent["success_rate"] <= 1.0 and agent["mean_decision_ms"] > 0
        assert np.isfinite(agent["mean_loss_diff_pct"])
        # the multiplier's trace from progress.csv: plain SAC's is frozen at 0
        assert agent["lagrange_max"] >= agent["lagrange_final"] >= 0.0
        if agent["algo"] == "sac":
            assert agent["lagrange_max"] == 0.0 and agent["lagrange_left_zero"] is False
    bench, oracle, ensemble = data["baselines"]
    assert bench["success_rate"] < 0.2 and oracle["success_rate"] > 0.9  # the premise on ieee39
    assert ensemble["label"].startswith("validated ensemble of 2")
    assert ensemble["overflow_where_reference_feasible"] == 0 and data["reference"] == "oracle"
    assert ensemble["success_rate"] >= oracle["success_rate"]
    assert sum(ensemble["decisions_by_source"].values()) == 30
    # every agent's policy is saved with the report (no exported copies: export_policy makes them); the safe
    # agents' build the ensemble in one call
    saved = sorted(p.name for p in (out / "policies").iterdir())
    assert saved == ["sac_seed1.pt", "ssac_seed1.pt", "ssac_seed2.pt"]
    from gridrl.deploy import EnsembleDecider
    from gridrl.grid import load_grid
    from gridrl.scenarios.problem import ControlProblem

    assert len(EnsembleDecider.from_report(ControlProblem(load_grid("ieee39")), out).policies) == 2
    md = (out / "report.md").read_text()
    pure = [a for a in data["agents"] if "before_greedy" in a]
    assert [a["label"] for a in pure] == ["ssac seed 2"] and 0.0 <= pure[0]["before_greedy"]["success_rate"] <= 1.0
    assert "| ssac seed 2 before the greedy step | 30 |" in md
    assert "Table II" in md and "Table III" in md and md.count("| ssac seed") >= 2 and "lambda: max, final" in md
    assert f"    python recipes/train.py seed=1 dataset.cache_dir={tmp_path}/cache" in md.splitlines()
    # float16 weights (the large grids' option): the saved files hold float16 matrices, load into the same
    # rounded float32 numbers, the files are smaller, and each row says what changed
    import torch

    out16 = tmp_path / "report16"
    from gridrl.report import evaluation

    evaluated = []  # the float32 policies are not evaluated again: their runs' own final evaluation is this split's
    monkeypatch.setattr(
        evaluation,
        "evaluate_policy",
        lambda policy, *a, **k: evaluated.append(policy) or evaluate_policy(policy, *a, **k),
    )
    data16 = make_report([runs], out16, command="pytest", policy_dtype="float16")
    assert len(evaluated) == 4  # each agent's float16 policy, and ssac seed 2's before its greedy step
    assert data16["policy_dtype"] == "float16"
    for name in ("ssac_seed1", "ssac_seed2"):
        saved16 = torch.load(out16 / "policies" / f"{name}.pt", weights_only=True)
        saved32 = torch.load(out / "policies" / f"{name}.pt", weights_only=True)
        matrices = [k for k, v in saved32["actor"].items() if v.is_floating_point() and v.dim() == 2]
        assert matrices and all(saved16["actor"][k].dtype == torch.float16 for k in matrices)
        assert all(torch.equal(saved16["actor"][k].float(), saved32["actor"][k].half().float()) for k in matrices)
        assert (out16 / "policies" / f"{name}.pt").stat().st_size < 0.7 * (
            out / "policies" / f"{name}.pt"
        ).stat().st_size
    for row16, row32 in zip(data16["agents"], data["agents"]):
        check = row16["float16_vs_float32"]
        assert 0 < check["max_action_diff"] < 1e-2
        changed = abs(row16["success_rate"] - row32["success_rate"]) * row32["total_cases"]
        assert check["outcome_changes"] >= round(changed)
    ensemble16 = EnsembleDecider.from_report(ControlProblem(load_grid("ieee39")), out16)
    assert ensemble16.policies[0].meta["weights_dtype"] == "float16"
    # the report made again from its folder alone (the run folders gone): the same rows, training figures and
    # curves (the records its policy files keep), and the pure policy's figures, measured on this very split
    # (its agents evaluated on two power-flow threads: the same figures)
    shipped = make_report([out], tmp_path / "shipped", command="pytest", save_policies=False, pf_threads=2)
    rows = {a["label"]: a for a in data["agents"]}
    assert [a["label"] for a in shipped["agents"]] == ["sac seed 1", "ssac seed 1", "ssac seed 2"]
    for agent in shipped["agents"]:
        kept = ("success_rate", "unsolved_frequency", "unsolved_flows", "mean_loss_diff_pct", "optimum_share")
        for key in kept + ("train_frames", "train_cost_cumulative", "lagrange_max", "train_command", "greedy"):
            assert agent.get(key) == rows[agent["label"]].get(key), key
        assert agent["train_frames"] > 0 and agent["path"].endswith(".pt")
        assert agent.get("before_greedy") == rows[agent["label"]].get("before_greedy")
    assert "before_greedy" in shipped["agents"][2] and "fig4_training_return.png" in shipped["figures"]
    assert (tmp_path / "shipped" / "training_curves.csv").read_text() == (out / "training_curves.csv").read_text()
    assert shipped["baselines"][-1]["success_rate"] == ensemble["success_rate"]
    # a report whose policy files keep no record (as saved before they did), made in another clone (the case file
    # they record is gone: the bundled grid of their name stands in, fingerprint-checked): the record comes from
    # its report.json and training_curves.csv, the figures before the greedy step only where its baselines are
    # this split's
    import shutil

    from gridrl.training.checkpoint import read_checkpoint, save_checkpoint

    legacy = tmp_path / "legacy"
    shutil.copytree(out, legacy)
    for file in (legacy / "policies").glob("*.pt"):
        bare = read_checkpoint(file)
        bare.pop("training")
        bare["config"]["grid"]["case"] = str(tmp_path / "another_clone" / "case39.m")
        save_checkpoint(file, bare)
    again = make_report([legacy], tmp_path / "legacy_again", command="pytest", save_policies=False)
    for agent in again["agents"]:
        for key in ("train_frames", "train_cost_cumulative", "lagrange_max", "train_command", "before_greedy"):
            assert agent.get(key) == rows[agent["label"]].get(key), key
    # on a split whose oracle labels cover its first 10 rows: the agents on all 30, the oracle on its 10
    from gridrl.scenarios.dataset import DatasetConfig, make_dataset

    config = DatasetConfig(n_snapshots=31, test_size=30, seed=3, oracle_test_size=10)
    make_dataset(load_grid("ieee39"), config, out_dir=tmp_path / "part10", progress=False)
    part = make_report([out], tmp_path / "part", dataset_path=tmp_path / "part10", save_policies=False)
    assert [a["total_cases"] for a in part["agents"]] == [30, 30, 30]
    assert "before_greedy" not in part["agents"][2]  # measured on another split: not carried over
    part = make_report([legacy], tmp_path / "legacy_part", dataset_path=tmp_path / "part10", save_policies=False)
    assert "before_greedy" not in part["agents"][2] and part["agents"][2]["train_frames"] > 0
    assert part["baselines"][0]["total_cases"] == 30 and part["baselines"][1]["total_cases"] == 10
    assert "| Oracle (10 labelled snapshots) |" in (tmp_path / "part" / "report.md").read_text()
    # on a split where some snapshots have a branch out: every row also on each part, the parts adding up
    import dataclasses

    grid = load_grid("ieee39")
    outages = dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, line_outage_probability=0.5))
    make_dataset(outages, DatasetConfig(n_snapshots=31, test_size=30, seed=4), out_dir=tmp_path / "n1", progress=False)
    n1 = make_report([out], tmp_path / "n1_report", dataset_path=tmp_path / "n1", save_policies=False)
    for row in n1["agents"] + n1["baselines"]:
        parts = row["by_outage"]
        assert parts["with_outage"]["snapshots"] + parts["without_outage"]["snapshots"] == 30
        assert parts["with_outage"]["snapshots"] >= 5
        weighted = sum(p["snapshots"] * p["success_rate"] for p in parts.values()) / 30
        assert np.isclose(weighted, row["success_rate"])
    assert "With and without a branch out of service" in (tmp_path / "n1_report" / "report.md").read_text()
    assert "by_outage" not in data["agents"][0]  # a split without outages has no such parts
    # the ensemble with ranked validation: as safe, and said so in its row; a bad mode is refused before any work
    ranked = make_report(
        [runs], tmp_path / "ranked", command="pytest", save_policies=False, ensemble_validation="ranked"
    )
    row = ranked["baselines"][-1]
    assert "ranked validation" in row["label"] and row["overflow_where_reference_feasible"] == 0
    assert row["success_rate"] == ensemble["success_rate"]
    import pytest

    from gridrl.errors import InputError

    with pytest.raises(InputError, match="ensemble_validation.*'some'"):
        make_report([runs], tmp_path / "never", command="pytest", ensemble_validation="some")
    with pytest.raises(InputError, match="pf_threads.*0"):
        make_report([runs], tmp_path / "never", command="pytest", pf_threads=0)
    assert not (tmp_path / "never").exists()
    with pytest.raises(FileNotFoundError, match="no policy.pt in it or below it and no saved policies"):
        make_report([tmp_path / "shipped"], tmp_path / "never", command="pytest")
    assert not (tmp_path / "never").exists()  # refused before any folder is made


def test_shares_and_the_loss_gap_to_the_optimum_by_hand():
    """Three snapshots, the third unsolved by the agent and the second infeasible for the optimum: the shares sum
    the reductions over the snapshots both solve, the gap averages 100 (loss - optimum) / optimum over them."""
    from gridrl.report.tables import table_ii
    from gridrl.training.evaluation import References

    refs = References(
        bench_loss=np.array([110.0, 120.0, 130.0]),
        oracle_ok=np.array([True, True, True]),
        oracle_loss=np.array([101.0, 111.0, 121.0]),
        optimum_ok=np.array([True, False, True]),
        optimum_loss=np.array([100.0, 110.0, 120.0]),
    )
    out = refs.shares(np.array([104.0, 114.0, 100.0]), np.array([True, True, False]))
    assert np.isclose(out["optimum_share"], 6.0 / 10.0)  # the first snapshot only
    assert np.isclose(out["oracle_share"], (6.0 + 6.0) / (9.0 + 9.0))
    assert np.isclose(out["optimum_gap_pct"], 4.0)
    row = {"label": "agent", "total_cases": 3, "success_rate": 2 / 3, **out}
    assert table_ii([row]).splitlines()[-1].endswith("| 0.600 | 4.000 |")
    no_optimum = References(refs.bench_loss, refs.oracle_ok, refs.oracle_loss, None, None)
    assert "optimum_gap_pct" not in no_optimum.shares(np.array([104.0, 114.0, 100.0]), np.array([True] * 3))


def test_shedding_against_the_optimums_minimum_by_hand():
    """Four snapshots on a grid with controllable loads: the optimum sheds on the first two (one of which the agent
    leaves unsolved), nothing on the third and cannot solve the fourth. The agent's shed is compared where the
    optimum sheds, its shedding on the third is unnecessary, the fourth counts nowhere; a grid without
    controllable loads has no such block."""
    from types import SimpleNamespace

    from gridrl.report.evaluation import by_shedding
    from gridrl.report.tables import shedding_table
    from gridrl.training.evaluation import References

    ok = np.array([True, True, True, False])
    refs = References(
        bench_loss=np.full(4, 100.0),
        oracle_ok=ok,
        oracle_loss=np.full(4, 90.0),
        optimum_ok=ok,
        optimum_loss=np.full(4, 80.0),
        oracle_shed=np.array([120.0, 60.0, 0.0, np.nan]),
        optimum_shed=np.array([100.0, 50.0, 1e-6, np.nan]),
    )
    problem = SimpleNamespace(grid=SimpleNamespace(controllable_loads=np.array([3, 5])))
    out = by_shedding(problem, refs, np.array([True, False, True, True]), np.array([110.0, 40.0, 2.0, 30.0]))
    s = out["shedding"]
    assert s["reference"] == "optimum" and s["needed_snapshots"] == 2 and s["none_needed_snapshots"] == 1
    assert np.isclose(s["mean_shed_mw_where_needed"], 75.0) and np.isclose(
        s["reference_mean_shed_mw_where_needed"], 75.0
    )
    assert np.isclose(s["success_rate_where_needed"], 0.5) and np.isclose(s["shed_over_minimum"], 1.1)
    assert s["unnecessary_shed_snapshots"] == 1 and np.isclose(s["unnecessary_shed_mw"], 2.0)
    line = shedding_table([{"label": "agent", **out}]).splitlines()[-1]
    assert line.startswith("| agent | 2 | 75.000 | 75.000 | 1.100 | 50.0") and line.endswith("| 1 | 1 | 2.000 |")
    plain = SimpleNamespace(grid=SimpleNamespace(controllable_loads=np.array([], dtype=int)))
    assert by_shedding(plain, refs, ok, np.zeros(4)) == {}


def test_saving_policies_drops_the_shared_projections_no_policy_names(tmp_path):
    """A report written into a folder that held an earlier report's policies keeps one projection per grid."""
    import shutil
    from pathlib import Path

    from gridrl.deploy import read_policy_file
    from gridrl.report.policies import save_policies

    shipped = Path(__file__).resolve().parents[1] / "docs" / "results" / "activsg2000" / "policies"
    folder = tmp_path / "policies"
    (folder / "shared").mkdir(parents=True)
    shutil.copy(shipped / "ssac_seed8.pt", folder)
    for projection in (shipped / "shared").glob("projection_*.pt"):
        shutil.copy(projection, folder / "shared")
    stale = folder / "shared" / "projection_0123456789abcdef.pt"
    stale.write_bytes(b"an earlier report's")
    save_policies(folder, [])
    assert not stale.exists() and len(list((folder / "shared").iterdir())) == 1
    assert read_policy_file(folder / "ssac_seed8.pt")[1]["meta"]["seed"] == 8
