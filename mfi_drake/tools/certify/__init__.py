"""Certificates of the paper's guarantees on a logged run (Theorem 1, Remark 6, Theorem 2).

``certify_run(run_dir)`` (and ``mfi-drake certify RUN_DIR [--force]``) reads ``run.npz`` and
``run.json`` and checks, sample by sample, whether Theorem 2 (:mod:`.theorem2`, (29)),
Theorem 1 (:mod:`.theorem1`, (14)), Remark 6 (:mod:`.remark6`: passivity and the energy balance
of the target model (17)) and reaching (:mod:`.reaching`) held, and counts by reason where
they could not apply. Each result has ``status`` (``pass``, ``fail``, ``not_applicable``),
``margin`` (>= 0 when it holds), ``worst_time`` and ``counts``; the run's ``verdict`` exits 0
(pass), 1 (fail), 2 (bad input) or 3 (not applicable). What each check reads and decides:
docs/design/certify.md.
"""

from mfi_drake.tools.certify.cli import add_subcommand
from mfi_drake.tools.certify.common import (
    EXIT_FAIL,
    EXIT_NOT_APPLICABLE,
    EXIT_OK,
    EXIT_USAGE,
    CertifyTolerances,
)
from mfi_drake.tools.certify.reaching import reaching_certificate
from mfi_drake.tools.certify.remark6 import (
    TargetModelLog,
    energy_balance_certificate,
    held_integration_steps,
    passivity_certificate,
    piecewise_derivative,
    reference_resets,
    unadmitted_force_steps,
)
from mfi_drake.tools.certify.run import (
    CERTIFICATES,
    NEEDS,
    REQUIRED_ARRAYS,
    certify_arrays,
    certify_run,
    load_run,
)
from mfi_drake.tools.certify.theorem1 import (
    least_squares_on_run,
    replay_estimator,
    rls_residual_bound,
    rls_truth_bound,
    theorem1_certificate,
    theorem1_on_run,
)
from mfi_drake.tools.certify.theorem2 import (
    BoundaryLayer,
    Theorem2Constants,
    lyapunov_v,
    operational_space_kinematics,
    theorem2_bound_rate,
    theorem2_certificate,
    theorem2_layer_bound_rate,
)

__all__ = [
    "CERTIFICATES", "EXIT_FAIL", "EXIT_NOT_APPLICABLE", "EXIT_OK", "EXIT_USAGE", "NEEDS",
    "REQUIRED_ARRAYS", "BoundaryLayer", "CertifyTolerances", "TargetModelLog",
    "Theorem2Constants", "add_subcommand", "certify_arrays", "certify_run",
    "energy_balance_certificate", "held_integration_steps", "least_squares_on_run",
    "load_run", "lyapunov_v", "operational_space_kinematics", "passivity_certificate",
    "piecewise_derivative", "reaching_certificate", "reference_resets", "replay_estimator",
    "rls_residual_bound", "rls_truth_bound", "theorem1_certificate", "theorem1_on_run",
    "theorem2_bound_rate", "theorem2_certificate", "theorem2_layer_bound_rate",
    "unadmitted_force_steps",
]
