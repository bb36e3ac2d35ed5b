"""The RLS environment estimator, (10)-(14) with Remarks 4-5.

- :mod:`.config`: :class:`RlsConfig` (the paper's values) and its validation;
- :mod:`.equations`: the equations, compiled, named after the paper (the file to change to try
  an idea), and the packed state layout;
- :mod:`.system`: the LeafSystem :class:`RlsEnvironmentEstimator` and
  :func:`AddRlsEnvironmentEstimator`.

Design and measurements: ``docs/design/estimator.md``.
"""

from mfi_drake.control.estimator.config import FORGETTING_LAWS, RlsConfig
from mfi_drake.control.estimator.equations import (
    contact_detector_step,
    covariance_frozen,
    estimator_step,
    lambda_max_sym3,
    latch,
    lyapunov_v_theta,
    rls_step,
    rls_update,
    xe_from_offset,
)
from mfi_drake.control.estimator.system import (
    AddRlsEnvironmentEstimator,
    RlsEnvironmentEstimator,
)

__all__ = [
    "FORGETTING_LAWS",
    "AddRlsEnvironmentEstimator",
    "RlsConfig",
    "RlsEnvironmentEstimator",
    "contact_detector_step",
    "covariance_frozen",
    "estimator_step",
    "lambda_max_sym3",
    "latch",
    "lyapunov_v_theta",
    "rls_step",
    "rls_update",
    "xe_from_offset",
]
