"""Task-space operations shared by the model-reaching law and the baselines, compiled once:
the orientation error of Remark 1, the damped pseudo-inverse and the torque limits.

The law's kernels (:mod:`mfi_drake.control.model_reaching._kernels`) call them compiled; the
baselines call the same functions from Python. Each writes into a preallocated output.
"""

import math

import numpy as np

from mfi_drake._jit import jitable, njit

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
    """The damped pseudo-inverse ``J+ = J^T (J J^T + lambda^2 I)^-1`` of ``J`` (n, m), n <= m,
    into ``J_pinv`` (m, n); returns ``lambda^2``.

    ``lambda^2 = (1 - (sigma_min / sigma_threshold)^2) lambda_max^2`` when the smallest
    singular value ``sigma_min`` of ``J`` is below ``sigma_threshold``, else 0 (the exact
    pseudo-inverse). Fast path: ``sigma_min^2 = lambda_min(J J^T) >= 1 / |(J J^T)^-1|_F``, so
    when that bound clears ``sigma_threshold^2`` the Cholesky inverse of ``J J^T`` is used as
    it is; otherwise ``sigma_min^2`` comes from Jacobi rotations (:func:`_smallest_eigenvalue`)
    and ``J J^T + lambda^2 I`` is inverted. ``J_pinv`` is NaN where ``J`` is not finite or
    ``J J^T + lambda^2 I`` is singular (``lambda_max = 0`` at a singularity)."""
    A = _gram(J)
    thr_sq = sigma_threshold * sigma_threshold
    L = np.zeros(A.shape)
    if _cholesky(A, L):
        A_inv, norm_sq = _inverse_from_cholesky(L)
        if math.isfinite(norm_sq) and 1.0 / math.sqrt(norm_sq) >= thr_sq:
            _transpose_times_matrix(J, A_inv, J_pinv)
            return 0.0
    if not math.isfinite(np.sum(A)):
        J_pinv[:] = math.nan
        return math.nan
    sigma_min_sq = max(_smallest_eigenvalue(A), 0.0)
    lam_sq = 0.0
    if sigma_min_sq < thr_sq:
        lam_sq = (1.0 - sigma_min_sq / thr_sq) * lambda_max * lambda_max
    for i in range(A.shape[0]):
        A[i, i] += lam_sq
    if not _cholesky(A, L):
        J_pinv[:] = math.nan
        return lam_sq
    _transpose_times_matrix(J, _inverse_from_cholesky(L)[0], J_pinv)
    return lam_sq


@jitable
def _gram(J):
    """``J J^T`` (n, n)."""
    n = J.shape[0]
    A = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(J.shape[1]):
                acc += J[i, k] * J[j, k]
            A[i, j] = acc
            A[j, i] = acc
    return A


@jitable
def _cholesky(A, L):
    """``A = L L^T`` into the lower triangle of ``L`` (zeros above); False where ``A`` is not
    numerically positive definite (or not finite)."""
    n = A.shape[0]
    for j in range(n):
        acc = A[j, j]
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
    """``(A^-1, |A^-1|_F^2)`` of ``A = L L^T`` (``L`` lower triangular)."""
    n = L.shape[0]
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
    """``out = J^T B`` (``J`` (n, m), ``B`` (n, n))."""
    for r in range(J.shape[1]):
        for c in range(B.shape[1]):
            acc = 0.0
            for k in range(J.shape[0]):
                acc += J[k, r] * B[k, c]
            out[r, c] = acc


@jitable
def _smallest_eigenvalue(A):
    """The smallest eigenvalue of the finite symmetric ``A`` by cyclic Jacobi rotations,
    swept until the off-diagonal part is below ``1e-16 |A|_F``."""
    n = A.shape[0]
    B = A.copy()
    scale = np.sum(B * B)
    for _ in range(50):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += B[p, q] * B[p, q]
        if off <= 1e-32 * scale:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if B[p, q] != 0.0:
                    _jacobi_rotation(B, p, q)
    smallest = B[0, 0]
    for i in range(1, n):
        smallest = min(smallest, B[i, i])
    return smallest


@jitable
def _jacobi_rotation(B, p, q):
    """``B <- G^T B G`` with the plane rotation ``G`` (p, q) that zeroes ``B[p, q]``."""
    theta = (B[q, q] - B[p, p]) / (2.0 * B[p, q])
    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
    if theta < 0.0:
        t = -t
    c = 1.0 / math.sqrt(t * t + 1.0)
    s = t * c
    for k in range(B.shape[0]):
        b_kp, b_kq = B[k, p], B[k, q]
        B[k, p] = c * b_kp - s * b_kq
        B[k, q] = s * b_kp + c * b_kq
    for k in range(B.shape[0]):
        b_pk, b_qk = B[p, k], B[q, k]
        B[p, k] = c * b_pk - s * b_qk
        B[q, k] = s * b_pk + c * b_qk


@njit
def apply_torque_limits(tau, tau_previous, tau_max, max_step, tau_out):
    """The torque-rate limit ``|tau - tau_previous| <= max_step``, then ``|tau| <= tau_max``
    (N m), into ``tau_out`` (which may be ``tau_previous`` itself)."""
    for i in range(tau.shape[0]):
        t = min(max(tau[i], tau_previous[i] - max_step), tau_previous[i] + max_step)
        tau_out[i] = min(max(t, -tau_max[i]), tau_max[i])
