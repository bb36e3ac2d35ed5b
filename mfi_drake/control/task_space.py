"""Task-space operations shared by the model-reaching law and the baselines, compiled once:
the orientation error of Remark 1, the damped pseudo-inverse and the torque limits.

The law's kernels (:mod:`mfi_drake.control.model_reaching._kernels`) call them compiled; the
baselines call the same functions from Python. Each writes into a preallocated output. The
Jacobian is the arm's (6, 7): fixed loop bounds let the compiler unroll the 1 kHz loops.
"""

import math

import numpy as np

from mfi_drake._jit import jitable, njit
from mfi_drake.robot.panda import NUM_JOINTS

__all__ = ["apply_torque_limits", "damped_pseudo_inverse", "orientation_error"]


@njit
def orientation_error(R, R_d, e):
    """The axis-angle vector of ``R R_d^T`` into ``e`` (3, rad, in W; Remark 1), ``R`` and
    ``R_d`` (3, 3): ``(angle / (2 sin angle)) vee(R R_d^T - R_d R^T)``. Within 1e-3 rad of a
    half turn, where ``sin angle -> 0``, the angle and axis come from the quaternion of
    ``R R_d^T`` instead (:func:`_half_turn_axis_angle`). NaN in: NaN out."""
    Re = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            Re[r, c] = R[r, 0] * R_d[c, 0] + R[r, 1] * R_d[c, 1] + R[r, 2] * R_d[c, 2]
    cos_angle = 0.5 * (Re[0, 0] + Re[1, 1] + Re[2, 2] - 1.0)
    if cos_angle > 1.0:
        cos_angle = 1.0
    elif cos_angle < -1.0:   # NaN stays NaN
        cos_angle = -1.0
    angle = math.acos(cos_angle) if math.isfinite(cos_angle) else math.nan
    if angle < 1e-6:
        k = 0.5
    elif angle > math.pi - 1e-3:
        _half_turn_axis_angle(Re, e)
        return
    else:
        k = 0.5 * angle / math.sin(angle)
    e[0] = k * (Re[2, 1] - Re[1, 2])
    e[1] = k * (Re[0, 2] - Re[2, 0])
    e[2] = k * (Re[1, 0] - Re[0, 1])


@jitable
def _half_turn_axis_angle(Re, e):
    """``angle axis`` of the rotation ``Re`` (trace < 0) into ``e`` by its unit quaternion
    ``(w, u)``: ``u`` from the largest diagonal entry (Eigen's conversion, as Drake's
    ``RotationMatrix.ToAngleAxis``), ``angle = 2 atan2(|u|, |w|)``, axis ``sign(w) u / |u|``."""
    i = 0
    if Re[1, 1] > Re[0, 0]:
        i = 1
    if Re[2, 2] > Re[i, i]:
        i = 2
    j = (i + 1) % 3
    k = (j + 1) % 3
    t = math.sqrt(Re[i, i] - Re[j, j] - Re[k, k] + 1.0)
    e[i] = 0.5 * t
    t = 0.5 / t
    w = (Re[k, j] - Re[j, k]) * t
    e[j] = (Re[j, i] + Re[i, j]) * t
    e[k] = (Re[k, i] + Re[i, k]) * t
    norm_u = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    scale = 2.0 * math.atan2(norm_u, abs(w)) / norm_u
    if w < 0.0:
        scale = -scale
    for r in range(3):
        e[r] *= scale


@njit
def damped_pseudo_inverse(J, sigma_threshold, lambda_max, J_pinv):
    """The damped pseudo-inverse ``J+ = J^T (J J^T + lambda^2 I)^-1`` of the Jacobian ``J``
    (6, 7) into ``J_pinv`` (7, 6); returns ``lambda^2``.

    ``lambda^2 = (1 - (sigma_min / sigma_threshold)^2) lambda_max^2`` when the smallest
    singular value ``sigma_min`` of ``J`` is below ``sigma_threshold``, else 0 (the exact
    pseudo-inverse). Fast path: ``sigma_min^2 = lambda_min(J J^T) >= 1 / |(J J^T)^-1|_F``, so
    when that bound clears ``sigma_threshold^2`` the Cholesky inverse of ``J J^T`` is used as
    it is; otherwise ``lambda`` comes from :func:`_damping`. ``J_pinv`` is NaN where ``J`` is
    not finite or ``J J^T + lambda^2 I`` is singular (``lambda_max = 0`` at a singularity)."""
    A = _gram(J)
    thr_sq = sigma_threshold * sigma_threshold
    L = np.zeros((6, 6))
    lam_sq = 0.0
    if _cholesky(A, 0.0, L):
        A_inv, norm_sq = _inverse_from_cholesky(L)
        if math.isfinite(norm_sq) and 1.0 / math.sqrt(norm_sq) >= thr_sq:
            _transpose_times_matrix(J, A_inv, J_pinv)
            return lam_sq
    lam_sq = _damping(A, thr_sq, lambda_max, L)
    if _cholesky(A, lam_sq, L):
        _transpose_times_matrix(J, _inverse_from_cholesky(L)[0], J_pinv)
    else:
        J_pinv[:] = math.nan
    return lam_sq


@jitable
def _damping(A, thr_sq, lambda_max, L):
    """``lambda^2`` of :func:`damped_pseudo_inverse` for ``A = J J^T``: 0 when
    ``lambda_min(A) >= thr_sq``, else ``(1 - lambda_min(A) / thr_sq) lambda_max^2`` with
    ``lambda_min(A)`` bisected on ``[0, thr_sq]`` to 2^-60 of it (``A - mu I`` has a Cholesky
    factor iff ``mu < lambda_min(A)``). ``L``: scratch."""
    if _cholesky(A, -thr_sq, L):
        return 0.0
    lo, hi = 0.0, thr_sq
    for _ in range(60):
        mu = 0.5 * (lo + hi)
        if _cholesky(A, -mu, L):
            lo = mu
        else:
            hi = mu
    return (1.0 - lo / thr_sq) * lambda_max * lambda_max


@jitable
def _gram(J):
    """``J J^T`` (6, 6)."""
    A = np.empty((6, 6))
    for i in range(6):
        for j in range(i + 1):
            acc = 0.0
            for k in range(NUM_JOINTS):
                acc += J[i, k] * J[j, k]
            A[i, j] = acc
            A[j, i] = acc
    return A


@jitable
def _cholesky(A, shift, L):
    """``A + shift I = L L^T`` into the lower triangle of ``L`` (the rest untouched); False where
    ``A + shift I`` is not numerically positive definite (or not finite). 6 x 6."""
    n = 6
    for j in range(n):
        acc = A[j, j] + shift
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:                      # also catches NaN
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    return True


@jitable
def _inverse_from_cholesky(L):
    """``(A^-1, |A^-1|_F^2)`` of ``A = L L^T`` (``L`` lower triangular, 6 x 6)."""
    n = 6
    Li = np.zeros((n, n))                      # L^-1 (lower triangular)
    for j in range(n):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * Li[k, j]
            Li[i, j] = acc / L[i, i]
    A_inv = np.empty((n, n))                   # A^-1 = L^-T L^-1
    norm_sq = 0.0
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(i, n):
                acc += Li[k, i] * Li[k, j]
            A_inv[i, j] = acc
            A_inv[j, i] = acc
            norm_sq += acc * acc if i == j else 2.0 * acc * acc
    return A_inv, norm_sq


@jitable
def _transpose_times_matrix(J, B, out):
    """``out = J^T B`` (``J`` (6, 7), ``B`` (6, 6))."""
    for r in range(NUM_JOINTS):
        for c in range(6):
            acc = 0.0
            for k in range(6):
                acc += J[k, r] * B[k, c]
            out[r, c] = acc


@njit
def apply_torque_limits(tau, tau_previous, tau_max, max_step, tau_out):
    """The torque-rate limit ``|tau - tau_previous| <= max_step``, then ``|tau| <= tau_max``
    (N m), into ``tau_out`` (which may be ``tau_previous`` itself)."""
    for i in range(tau.shape[0]):
        t = min(max(tau[i], tau_previous[i] - max_step), tau_previous[i] + max_step)
        tau_out[i] = min(max(t, -tau_max[i]), tau_max[i])
