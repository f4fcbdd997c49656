"""Certify what was learned: a sampled Lyapunov certificate of a value under a controller, and an
exact one (every state of a level set, on the true dynamics, under a witness policy)."""

from torchrl_salved.certify.bound import sampled_bound, verified_level
from torchrl_salved.certify.bounds import Bound, affine_forms, bound_module, bound_policy, bound_value, error_symbols
from torchrl_salved.certify.certificate import certificate_from_step, certify, certify_values
from torchrl_salved.certify.certified import Certified, load_certified
from torchrl_salved.certify.certified_training import CertifiedRegion, certified_region, fit_certified
from torchrl_salved.certify.cli import main  # noqa: F401 -- for console scripts naming the package
from torchrl_salved.certify.closed_loop import LinearFeedback, closed_loop_check, closed_loop_step
from torchrl_salved.certify.condition import decrease_margin
from torchrl_salved.certify.counterexamples import CounterexampleBuffer, closed_loop_score, pgd_counterexamples
from torchrl_salved.certify.exact import ExactCertificate, LevelCheck, exact_level, recheck, verify_level
from torchrl_salved.certify.exact_run import exact_section, model_section, run_witness
from torchrl_salved.certify.falsify import falsify_tube
from torchrl_salved.certify.figure import plot_certificate
from torchrl_salved.certify.goal_hold import GoalHold, goal_hold
from torchrl_salved.certify.model_system import MODEL_MODES, model_system
from torchrl_salved.certify.quadratic import QuadraticValue, discrete_lyapunov, saturation_level
from torchrl_salved.certify.region import region_from_states, sample_states, task_region
from torchrl_salved.certify.report import Certificate, ClosedLoopCheck, format_table
from torchrl_salved.certify.run import RunCertificate, certify_run
from torchrl_salved.certify.run_models import RunModels, load_run_models
from torchrl_salved.certify.systems import System, pendulum_system, pointbot_system, system_for_task
from torchrl_salved.certify.terminal import SwitchedPolicy, TerminalSet, design_terminal_set, invariant_ellipsoid
from torchrl_salved.certify.tube import TubeCertificate, TubeCheck, reach_tube
from torchrl_salved.certify.witness_refit import WitnessRefit, refit_witness

__all__ = [
    "MODEL_MODES",
    "Bound",
    "Certificate",
    "Certified",
    "CertifiedRegion",
    "CounterexampleBuffer",
    "ExactCertificate",
    "GoalHold",
    "LevelCheck",
    "QuadraticValue",
    "SwitchedPolicy",
    "System",
    "TerminalSet",
    "TubeCertificate",
    "TubeCheck",
    "WitnessRefit",
    "ClosedLoopCheck",
    "LinearFeedback",
    "RunCertificate",
    "RunModels",
    "affine_forms",
    "bound_module",
    "bound_policy",
    "bound_value",
    "error_symbols",
    "certificate_from_step",
    "certify",
    "certify_run",
    "certify_values",
    "certified_region",
    "closed_loop_score",
    "closed_loop_check",
    "closed_loop_step",
    "decrease_margin",
    "design_terminal_set",
    "discrete_lyapunov",
    "exact_level",
    "exact_section",
    "fit_certified",
    "format_table",
    "goal_hold",
    "invariant_ellipsoid",
    "load_certified",
    "load_run_models",
    "model_section",
    "model_system",
    "pendulum_system",
    "pgd_counterexamples",
    "plot_certificate",
    "pointbot_system",
    "reach_tube",
    "falsify_tube",
    "recheck",
    "refit_witness",
    "region_from_states",
    "run_witness",
    "sample_states",
    "sampled_bound",
    "saturation_level",
    "system_for_task",
    "task_region",
    "verified_level",
    "verify_level",
]
