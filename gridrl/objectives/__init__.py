"""Layer 5: loss modules for safe (constrained) RL: ``SACLagrangianLoss`` and its Lagrange multiplier updaters."""

from gridrl.objectives.lagrange import (
    FixedLagrangeMultiplier,
    GradientLagrangeMultiplier,
    LagrangeMultiplier,
    PIDLagrangeMultiplier,
    ProjectedLagrangeMultiplier,
)
from gridrl.objectives.sac_lagrangian import SACLagrangianLoss, discounted_cost_limit

__all__ = [
    "FixedLagrangeMultiplier",
    "GradientLagrangeMultiplier",
    "LagrangeMultiplier",
    "PIDLagrangeMultiplier",
    "ProjectedLagrangeMultiplier",
    "SACLagrangianLoss",
    "discounted_cost_limit",
]
