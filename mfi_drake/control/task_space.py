"""Task-space helpers shared by the model-reaching law and the baselines: the SO(3)
orientation error, the damped pseudo-inverse and the torque (rate) limits. One copy each."""

import math

import numpy as np
from pydrake.math import RotationMatrix

__all__ = ["apply_torque_limits", "damped_pseudo_inverse", "rotation_error"]

try:  # numpy's LAPACK inverse without np.linalg.inv's errstate context: half the cost at 6x6
    from numpy.linalg import _umath_linalg

    def _inverse(A: np.ndarray) -> np.ndarray:
        """Inverse of a square float matrix; non-finite entries where A is singular."""
        return _umath_linalg.inv(A, signature="d->d")
except ImportError:  # pragma: no cover - another numpy layout
    def _inverse(A: np.ndarray) -> np.ndarray:
        try:
            return np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return np.full_like(A, np.nan)


def rotation_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad, in W) of ``R R_d^T``: the SO(3) orientation error (Remark 1).

    Closed form ``(angle / (2 sin angle)) vee(R R_d^T - R_d R^T)``; within 1e-3 rad of a half
    turn (``sin -> 0``) the axis comes from Drake's robust conversion."""
    Re = R @ R_d.T
    cos_angle = min(max(0.5 * (Re[0, 0] + Re[1, 1] + Re[2, 2] - 1.0), -1.0), 1.0)
    vee = np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
    angle = math.acos(cos_angle) if math.isfinite(cos_angle) else math.nan
    if angle < 1e-6:
        return 0.5 * vee
    if angle > math.pi - 1e-3:  # sin -> 0: take the axis from Drake's robust conversion
        angle_axis = RotationMatrix(Re).ToAngleAxis()
        return angle_axis.angle() * angle_axis.axis()
    return (0.5 * angle / math.sin(angle)) * vee


def damped_pseudo_inverse(J: np.ndarray, sigma_threshold: float,
                          lambda_max: float) -> tuple[np.ndarray, float]:
    """Singular-value-damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1`` and ``lambda^2``.

    ``lambda^2 = (1 - (sigma_min / sigma_threshold)^2) lambda_max^2`` when the smallest singular
    value ``sigma_min`` is below ``sigma_threshold``, else 0 (the exact pseudo-inverse). Fast
    path: ``sigma_min^2 = lambda_min(J J^T) >= 1 / |(J J^T)^-1|_F``, so when that bound clears the
    threshold no eigen-decomposition is needed.
    """
    A = np.dot(J, J.T)
    thr_sq = sigma_threshold * sigma_threshold
    A_inv = _inverse(A)
    norm_sq = float(np.vdot(A_inv, A_inv))  # NaN or inf when A is singular: eigh below
    if math.isfinite(norm_sq) and 1.0 / math.sqrt(norm_sq) >= thr_sq:
        return np.dot(J.T, A_inv), 0.0
    w, U = np.linalg.eigh(A)
    sigma_min_sq = max(float(w[0]), 0.0)
    lam_sq = 0.0 if sigma_min_sq >= thr_sq else (1.0 - sigma_min_sq / thr_sq) * lambda_max ** 2
    return (J.T @ U) @ (U.T / (np.maximum(w, 0.0) + lam_sq)[:, None]), lam_sq


def apply_torque_limits(tau: np.ndarray, tau_previous: np.ndarray, tau_max: np.ndarray,
                        max_step: float) -> np.ndarray:
    """Torque-rate limit ``|tau - tau_previous| <= max_step``, then ``|tau| <= tau_max``."""
    tau = np.minimum(np.maximum(tau, tau_previous - max_step), tau_previous + max_step)
    return np.minimum(np.maximum(tau, -tau_max), tau_max)
