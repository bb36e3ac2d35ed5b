"""What every certificate shares: the tolerances, the result record and the exit codes."""

import math
from dataclasses import dataclass, fields

import numpy as np

from mfi_drake.control.model_reaching.equations import weighted_norm as _row_norm
from mfi_drake.errors import ConfigError

__all__ = ["CertifyTolerances", "EXIT_FAIL", "EXIT_NOT_APPLICABLE", "EXIT_OK", "EXIT_USAGE",
           "config_value", "contact_debounce", "not_applicable", "result", "weighted_norm"]

#: ``mfi-drake certify`` exit codes: every check that applies holds; one fails; bad input; none
#: fails but a theorem was exercised on too few samples to say (``min_tested_fraction``).
EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_NOT_APPLICABLE = 0, 1, 2, 3


@dataclass
class CertifyTolerances:
    """Numeric tolerances of the certificates (settable with ``--tolerance NAME=VALUE``)."""

    theorem2: float = 1e-4
    """Allowed excess of V' over the bound (29) per step (W = J/s)."""
    theorem1: float = 0.05
    """Relative tolerance on Theorem 1's bound: V_theta <= (1 + theorem1) B."""
    passivity: float = 1e-6
    """Allowed positive part of M_d' - 2 D_d (kg/s) and of K_d' (N/m/s, N m/rad/s)."""
    energy: float = 1e-3
    """Allowed accumulated excess of the energy balance (J)."""
    s_reach: float = 0.0
    """Reaching tolerance on ``|s|_W`` (m/s); 0 = the law's boundary layer, sample by sample
    (``|s|_W / phi < 1``; runs without it: ``boundary_layer``, 0.02 if that is 0)."""
    reach_dwell: float = 0.1
    """||s|| must stay below s_reach for at least this long before the end (s)."""
    contact_transient: float = 0.05
    """Window after a contact change where Theorem 2 does not apply (s)."""
    min_tested_fraction: float = 0.5
    """Theorem 2 must be tested on at least this fraction of the contact-free steps and of the
    contact steps (each, where the run has them); else it is not applicable (exit 3)."""

    def validate(self, path: str = "--tolerance") -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"{path} {f.name}", f"must be a finite number >= 0 "
                                                      f"(got {value!r})")
        if self.min_tested_fraction > 1.0:
            raise ConfigError(f"{path} min_tested_fraction",
                              f"must be in [0, 1] (got {self.min_tested_fraction!r})")


def result(name: str, holds: bool | None, margin: float, worst_time: float, unit: str,
           counts: dict, **details) -> dict:
    """One certificate: ``status`` from ``holds`` (None: not applicable), non-finite numbers
    as None."""
    status = "not_applicable" if holds is None else ("pass" if holds else "fail")
    return {"name": name, "status": status, "holds": holds,
            "margin": _finite_or_none(margin), "margin_unit": unit,
            "worst_time": _finite_or_none(worst_time), "counts": counts, **details}


def _finite_or_none(value):
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def not_applicable(name: str, reason: str) -> dict:
    return result(name, None, math.nan, math.nan, "", {}, reason=reason)


def config_value(tree: dict, dotted: str):
    """``tree[a][b]...`` for ``dotted = "a.b..."``; a missing key is a ConfigError naming it."""
    value = tree
    for key in dotted.split("."):
        if not isinstance(value, dict) or key not in value:
            raise ConfigError(f"run.json:{dotted}", "key missing")
        value = value[key]
    return value


def weighted_norm(y: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``|y|_W = sqrt(y^T diag(W) y)`` per row of ``y`` (N, n): the law's own norm
    (:func:`mfi_drake.control.model_reaching.equations.weighted_norm`), row by row."""
    y, W = np.ascontiguousarray(y, dtype=float), np.ascontiguousarray(W, dtype=float)
    return np.array([_row_norm(row, W) for row in y], dtype=float).reshape(len(y))


def contact_debounce(cfg: dict) -> tuple[float, float]:
    """``(on, off)`` (s): how long after the physical contact change the estimator's logged
    ``in_contact`` flag changes (``contact_samples_on``/``_off`` samples of its period)."""
    est = cfg.get("estimator", {}) if isinstance(cfg.get("estimator"), dict) else {}
    period = float(est.get("period", 0.001))
    return (float(est.get("contact_samples_on", 0)) * period,
            float(est.get("contact_samples_off", 0)) * period)
