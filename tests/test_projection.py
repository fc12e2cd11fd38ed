"""The observation projection of large grids: the fitted basis, and a training run that learns on it."""

import numpy as np
import pytest
import torch

from gridrl.deploy import load_policy
from gridrl.envs import observation_size
from gridrl.errors import InputError
from gridrl.grid import load_grid
from gridrl.training.loop import read_checkpoint, train
from gridrl.training.projection import fit_projection
from tests.conftest import train_cfg


def test_projection_keeps_a_low_rank_sample_and_has_an_orthonormal_basis():
    gen = torch.Generator().manual_seed(0)
    scale = torch.rand(50, generator=gen) * 10 + 0.5
    rank5 = (torch.randn(400, 5, generator=gen) @ torch.randn(5, 50, generator=gen)) * scale + 3.0
    projection, explained = fit_projection(rank5, 5)
    assert explained == pytest.approx(1.0, abs=1e-5)  # float32 eigh
    assert torch.allclose(projection.basis.T @ projection.basis, torch.eye(5), atol=1e-5)
    # the kept components reproduce the standardised observations
    z = (rank5 - projection.obs_mean) / projection.obs_std
    assert torch.allclose(projection(rank5) @ projection.basis.T, z, atol=1e-3)
    noisy = rank5 + 0.01 * torch.randn(400, 50, generator=gen)
    _, explained3 = fit_projection(noisy, 3)
    assert 0.3 < explained3 < 0.99  # 3 of 5 strong directions
    with pytest.raises(InputError, match="algo.observation_projection=50"):
        fit_projection(rank5, 50)


def test_training_on_projected_observations_deploys_on_full_ones(tmp_path):
    run = tmp_path / "run"
    result = train(train_cfg(tmp_path, "algo.observation_projection=24"), run)
    assert result["train_frames"] >= 2048 and 0.0 <= result["success_rate"] <= 1.0
    n_obs = observation_size(load_grid("ieee39"))
    checkpoint = read_checkpoint(run / "checkpoint.pt")
    stored = checkpoint["buffer"]["_storage"]["_storage"]["observation"]  # TorchRL's replay-buffer state_dict
    assert stored.shape[1] == 24 and checkpoint["learner"]["projection"]["basis"].shape == (n_obs, 24)
    # the deployed policy reads the full observation through the run's projection
    policy, meta = load_policy(run)
    assert policy.obs_size == meta["obs_size"] == n_obs
    fitted = checkpoint["learner"]["projection"]
    obs = torch.randn(8, n_obs)
    with torch.no_grad():
        action, projected = policy(obs), policy.mlp[0](obs)
    assert torch.allclose(projected, ((obs - fitted["obs_mean"]) / fitted["obs_std"]) @ fitted["basis"])
    assert action.shape == (8, meta["n_actions"]) and bool(torch.isfinite(action).all())

    # the greedy step trains the layers after the projection on the buffer's projected observations
    before = torch.load(run / "policy.pt", weights_only=True)["actor"]
    greedy = ("greedy=critics", "greedy.updates=40", "greedy.lr=3e-4", "greedy.checks=2", "greedy.validation=100")
    again = train(train_cfg(tmp_path, "algo.observation_projection=24", *greedy), run)
    assert again["greedy"]["updates"] >= 40 and again["train_frames"] == result["train_frames"]
    after = torch.load(run / "policy.pt", weights_only=True)["actor"]
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert again["greedy"]["updates_kept"] > 0 and changed  # this seed's rounds validate
    assert not any("projection" in k for k in changed)  # the projection stays frozen


def test_after_projection_is_the_same_policy_on_projected_observations():
    from tensordict import TensorDict

    from gridrl.training.builders import after_projection, make_actor

    torch.manual_seed(0)
    actor = make_actor(30, 4, [16], projection=6)
    inner = after_projection(actor)
    obs = torch.randn(5, 30)
    projected = actor.module[0].module[0](obs)
    with torch.no_grad():
        full = actor(TensorDict({"observation": obs}, [5]))["loc"]
        part = inner(TensorDict({"observation": projected}, [5]))["loc"]
    torch.testing.assert_close(full, part)
    assert {id(p) for p in inner.parameters()} <= {id(p) for p in actor.parameters()}  # shared, not copied
    with pytest.raises(ValueError, match="does not start with an ObservationProjection"):
        after_projection(inner)


def test_ensemble_computes_a_shared_projection_once(problem):
    from gridrl.deploy import EnsembleDecider, deterministic_policy
    from gridrl.training.builders import make_actor

    n_obs, n_act = observation_size(problem.grid), problem.grid.n_plant + len(problem.grid.controllable_loads)
    gen = torch.Generator().manual_seed(0)
    shared, other = (torch.linalg.qr(torch.randn(n_obs, 8, generator=gen))[0] for _ in range(2))
    policies = []
    for seed, basis in enumerate((shared, shared, other)):
        torch.manual_seed(seed)
        policy = deterministic_policy(make_actor(n_obs, n_act, [16], projection=8), n_act)
        policy.projection.basis.copy_(basis)
        policies.append(policy)
    decider = EnsembleDecider(problem, policies, fallback="benchmark")
    assert decider._projection_of == [0, 0, 2]
    calls = []
    for policy in policies:
        policy.projection.register_forward_hook(lambda module, args, out: calls.append(module))
    obs = torch.randn(1, n_obs)
    with torch.no_grad():
        proposals = decider._propose(obs.numpy())
        assert len(calls) == 2 and calls[0] is policies[0].projection and calls[1] is policies[2].projection
        for policy, proposal in zip(policies, proposals):
            np.testing.assert_allclose(policy(obs)[0].numpy(), proposal, atol=1e-6, rtol=0)


def test_report_policies_store_a_shared_projection_once(problem, tmp_path):
    """Policies of the seeds of one preset share their projection: the report keeps it once, content-addressed,
    for the .pt files and the ONNX copies, and loading puts it back (a tampered or missing copy is refused)."""
    from gridrl.deploy import deterministic_policy, export_policy, policy_from_state, read_policy_file
    from gridrl.deploy.policy import share_onnx_initializers, share_projection
    from gridrl.training.builders import make_actor
    from gridrl.training.checkpoint import CheckpointError, save_checkpoint

    n_obs, n_act = observation_size(problem.grid), problem.grid.n_plant
    basis = torch.linalg.qr(torch.randn(n_obs, 8, generator=torch.Generator().manual_seed(0)))[0]
    obs = torch.randn(5, n_obs)
    for seed in (1, 2):
        torch.manual_seed(seed)
        actor = make_actor(n_obs, n_act, [16], projection=8)
        actor.module[0].module[0].basis.copy_(basis)
        state = {
            "actor": actor.state_dict(),
            "meta": {"obs_size": n_obs, "n_actions": n_act},
            "config": {"algo": {"hidden": [16], "activation": "relu", "observation_projection": 8}},
        }
        save_checkpoint(tmp_path / f"p{seed}.pt", share_projection(state, tmp_path))
        assert not any(k.endswith("basis") for k in torch.load(tmp_path / f"p{seed}.pt", weights_only=True)["actor"])
        policy, _ = policy_from_state(*reversed(read_policy_file(tmp_path / f"p{seed}.pt")))
        with torch.no_grad():
            assert torch.equal(policy(obs), deterministic_policy(actor, n_act)(obs))
        pytest.importorskip("onnxruntime")
        import onnxruntime as ort

        onnx_file = export_policy(policy, tmp_path / f"p{seed}.onnx", n_obs, fmt="onnx")
        whole = onnx_file.stat().st_size
        share_onnx_initializers(onnx_file, min_elements=n_obs * 8)
        assert onnx_file.stat().st_size < whole - 0.9 * basis.numel() * 4  # the basis left the model file
        served = ort.InferenceSession(str(onnx_file)).run(None, {"observation": obs.numpy()})[0]
        with torch.no_grad():
            assert abs(served - policy(obs).numpy()).max() < 1e-5
    assert len(list((tmp_path / "shared").glob("projection_*.pt"))) == 1
    assert len(list((tmp_path / "shared").glob("*.bin"))) == 1
    shared = next((tmp_path / "shared").glob("projection_*.pt"))
    part = torch.load(shared, weights_only=True)
    part["tensors"]["basis"][0, 0] += 1.0
    save_checkpoint(shared, part)
    with pytest.raises(CheckpointError, match="does not match the sha256"):
        read_policy_file(tmp_path / "p1.pt")
    shared.unlink()
    with pytest.raises(CheckpointError, match="its shared observation projection .* is missing"):
        read_policy_file(tmp_path / "p2.pt")
