"""Layer 7: decisions for operators' tools from trained agents.

``EnsembleDecider.decide(snapshot)`` validates every agent's proposal with one AC power flow and
falls back to the optimisation oracle (or the benchmark); ``load_policy`` / ``export_policy`` move
policies out of training runs; ``make_env_for(policy_file)`` is the env a policy was trained for."""

from gridrl.deploy.decider import EnsembleDecider
from gridrl.deploy.decision import Candidate, Decision
from gridrl.deploy.environment import make_env_for
from gridrl.deploy.policy import (
    DeterministicPolicy,
    StackedPolicies,
    deterministic_policy,
    export_policy,
    half_weights,
    is_safe_agent,
    load_policy,
    policy_from_state,
    quantize_policy,
    read_policy_file,
    share_onnx_initializers,
    share_projection,
)
from gridrl.deploy.snapshot import Snapshot, SnapshotError

__all__ = [
    "Candidate",
    "Decision",
    "EnsembleDecider",
    "Snapshot",
    "SnapshotError",
    "DeterministicPolicy",
    "StackedPolicies",
    "deterministic_policy",
    "export_policy",
    "half_weights",
    "is_safe_agent",
    "load_policy",
    "make_env_for",
    "policy_from_state",
    "quantize_policy",
    "read_policy_file",
    "share_onnx_initializers",
    "share_projection",
]
