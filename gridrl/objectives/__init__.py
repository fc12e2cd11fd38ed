"""Loss modules for safe (constrained) RL."""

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
