"""The learned parts of SAVED and SALVED: world model, value functions and safe set."""

from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.ensemble_fit import EnsembleFitStats, fit_ensemble
from torchrl_salved.models.ensemble_value import (
    RECIPE_DEFAULTS,
    RECIPES,
    EnsembleValue,
    ValueFitStats,
    fit_value_mc,
    fit_value_td,
    resolve_recipe,
    td_targets,
)
from torchrl_salved.models.layers import EnsembleMLP
from torchrl_salved.models.lyapunov import (
    FORMULATION_DEFAULTS,
    FORMULATIONS,
    LyapunovFitStats,
    LyapunovValue,
    fit_lyapunov,
    lyapunov_loss,
    lyapunov_margin,
)
from torchrl_salved.models.model_env import PROPAGATIONS, EnsembleModelEnv
from torchrl_salved.models.safe_set import SafeSet, safe_states
from torchrl_salved.models.witness import WitnessFitStats, WitnessPolicy, fit_witness

__all__ = [
    "FORMULATION_DEFAULTS",
    "FORMULATIONS",
    "PROPAGATIONS",
    "RECIPES",
    "RECIPE_DEFAULTS",
    "EnsembleFitStats",
    "EnsembleMLP",
    "EnsembleModelEnv",
    "EnsembleValue",
    "LyapunovFitStats",
    "LyapunovValue",
    "ProbabilisticEnsemble",
    "SafeSet",
    "ValueFitStats",
    "WitnessFitStats",
    "WitnessPolicy",
    "fit_ensemble",
    "fit_lyapunov",
    "fit_value_mc",
    "fit_value_td",
    "fit_witness",
    "lyapunov_loss",
    "lyapunov_margin",
    "resolve_recipe",
    "safe_states",
    "td_targets",
]
