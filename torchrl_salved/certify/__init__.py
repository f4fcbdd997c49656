"""Certify what was learned: a sampled Lyapunov certificate of a value under a controller."""

from torchrl_salved.certify.bound import sampled_bound, verified_level
from torchrl_salved.certify.certificate import certificate_from_step, certify, certify_values
from torchrl_salved.certify.closed_loop import LinearFeedback, closed_loop_check, closed_loop_step
from torchrl_salved.certify.condition import decrease_margin
from torchrl_salved.certify.figure import plot_certificate
from torchrl_salved.certify.region import region_from_states, sample_states
from torchrl_salved.certify.report import Certificate, ClosedLoopCheck, format_table
from torchrl_salved.certify.run import (
    RunCertificate,
    RunModels,
    certify_run,
    load_run_models,
    main,  # noqa: F401 -- for console scripts installed before setup.cfg named the cli module
)

__all__ = [
    "Certificate",
    "ClosedLoopCheck",
    "LinearFeedback",
    "RunCertificate",
    "RunModels",
    "certificate_from_step",
    "certify",
    "certify_run",
    "certify_values",
    "closed_loop_check",
    "closed_loop_step",
    "decrease_margin",
    "format_table",
    "load_run_models",
    "plot_certificate",
    "region_from_states",
    "sample_states",
    "sampled_bound",
    "verified_level",
]
