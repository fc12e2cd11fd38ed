"""Layer 2: AC power flow with primary frequency response (lightsim2grid adapter)."""

from gridrl.powerflow.engine import PowerFlowEngine, PowerFlowInputs, PowerFlowResult, auto_algorithm

__all__ = ["PowerFlowEngine", "PowerFlowInputs", "PowerFlowResult", "auto_algorithm"]
