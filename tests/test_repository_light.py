"""The repository stays light: shipped policies stored once (a grid's shared projection once, no ONNX copies,
which ``export_policy`` regenerates: checked here in ONNX Runtime on a shipped policy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gridrl.deploy import export_policy, load_policy
from gridrl.envs import FrequencyControlEnv

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
MIB = 1 << 20
FIRST_GRIDS = ("ieee39", "ieee118", "activsg2000")


def _size(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def _raw_input_layers(policy_file: Path) -> list[str]:
    """The actor weights of a policy file that take the raw observation as their input."""
    state = torch.load(policy_file, weights_only=True, map_location="cpu")
    obs_size = int(state["meta"]["obs_size"])
    return [k for k, v in state["actor"].items() if torch.is_tensor(v) and v.ndim == 2 and v.shape[1] == obs_size]


def test_results_of_the_first_three_grids_stay_under_25_mb():
    total = sum(_size(RESULTS / g) for g in FIRST_GRIDS)
    assert total < 25 * MIB, f"docs/results of {FIRST_GRIDS}: {total / MIB:.1f} MiB"


def test_no_exported_models_in_results():
    exported = [str(p.relative_to(RESULTS)) for p in RESULTS.rglob("*") if p.suffix in (".onnx", ".bin", ".pt2")]
    assert not exported, f"export_policy regenerates these; do not store them: {exported}"


@pytest.mark.parametrize("grid", sorted(p.name for p in RESULTS.iterdir() if p.is_dir()))
def test_each_grid_stores_one_projection_and_small_agents(grid):
    folder = RESULTS / grid
    projections = list(folder.rglob("projection_*.pt"))
    assert len(projections) <= 1, f"{grid}: shared projections stored more than once: {projections}"
    agents = [p for p in folder.rglob("policies/*.pt")]
    if projections:  # the observation's input layer is the projection's: no agent reads the raw observation
        wide = [f"{p.relative_to(RESULTS)}: {key}" for p in agents for key in _raw_input_layers(p)]
        assert not wide, (
            f"agents holding an input layer over the raw observation (it belongs in the projection): {wide}"
        )
    else:
        big = [f"{p.relative_to(RESULTS)} ({p.stat().st_size / MIB:.2f} MiB)" for p in agents if p.stat().st_size > MIB]
        assert not big, f"agents over 1 MiB (a large input layer belongs in a shared projection): {big}"
    policy_folders = {p.parent for p in agents}
    assert len(policy_folders) <= 2, f"{grid}: policy folders {sorted(map(str, policy_folders))}"


def test_a_shipped_policy_exported_to_onnx_matches_in_onnx_runtime(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    policy_file = RESULTS / "ieee118" / "policies" / "ssac_seed8.pt"
    policy, meta = load_policy(policy_file)
    path = export_policy(policy, tmp_path / "policy.onnx", int(meta["obs_size"]), fmt="onnx")
    env = FrequencyControlEnv(meta["grid"], batch_size=(16,), seed=0)  # the states the policy decides on
    obs = env.reset()["observation"]
    with torch.no_grad():
        expected = np.asarray(policy(obs))
    session = ort.InferenceSession(str(path))
    served = session.run(None, {session.get_inputs()[0].name: obs.numpy()})[0]
    np.testing.assert_allclose(served, expected, atol=1e-5, rtol=0)
