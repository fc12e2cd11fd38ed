"""Loss modules for safe (constrained) RL."""

from gridrl.objectives.lagrange import (
    FixedLagrangeMultiplier,
    GradientLagrangeMultiplier,
    LagrangeMultiplier,
    PIDLagrangeMultiplier,
)
from gridrl.objectives.sac_lagrangian import discounted_cost_limit, SACLagrangianLoss

__all__ = [
    "FixedLagrangeMultiplier",
    "GradientLagrangeMultiplier",
    "LagrangeMultiplier",
    "PIDLagrangeMultiplier",
    "SACLagrangianLoss",
    "discounted_cost_limit",
]
