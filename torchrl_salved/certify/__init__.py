"""Certify what was learned: a sampled Lyapunov certificate of a value under a controller."""

from torchrl_salved.certify.certificate import (
    Certificate,
    ClosedLoopCheck,
    LinearFeedback,
    certificate_from_step,
    certify,
    certify_values,
    closed_loop_check,
    closed_loop_step,
    decrease_margin,
    format_table,
    region_from_states,
    sample_states,
    sampled_bound,
    verified_level,
)
from torchrl_salved.certify.run import (
    RunCertificate,
    RunModels,
    certify_run,
    load_run_models,
    main,  # noqa: F401 -- for console scripts installed before setup.cfg named the cli module
    plot_certificate,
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
