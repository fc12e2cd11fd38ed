"""Layer 6 (beside training): decisions for operators' tools from trained agents.

``EnsembleDecider.decide(snapshot)`` validates every agent's proposal with one AC power flow and
falls back to the optimisation oracle (or the benchmark); ``load_policy`` / ``export_policy`` move
policies out of training runs."""

from gridrl.deploy.decider import Decision, EnsembleDecider, Snapshot, SnapshotError
from gridrl.deploy.policy import (
    DeterministicPolicy,
    StackedPolicies,
    deterministic_policy,
    export_policy,
    half_weights,
    load_policy,
    policy_from_state,
    quantize_policy,
    read_policy_file,
    share_onnx_initializers,
    share_projection,
)

__all__ = [
    "Decision",
    "EnsembleDecider",
    "Snapshot",
    "SnapshotError",
    "DeterministicPolicy",
    "StackedPolicies",
    "deterministic_policy",
    "export_policy",
    "half_weights",
    "load_policy",
    "policy_from_state",
    "quantize_policy",
    "read_policy_file",
    "share_onnx_initializers",
    "share_projection",
]
