"""Model-predictive planners: the safe, chance-constrained CEM of SAVED and SALVED."""

from torchrl_salved.planners.cem import SafeCEMPlanner

__all__ = ["SafeCEMPlanner"]
