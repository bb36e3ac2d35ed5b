"""Compiled kernels of the replanner's 1 kHz / 200 Hz path; each has a numpy equal in
:mod:`mfi_drake.control.replanner.equations` and a tier-2 test that they agree. Change the
equations there first."""

import numpy as np

from mfi_drake._jit import njit


@njit
def _program_coefficients_kernel(t_quad, t_knot, h, L, ExTW, VxTW, stacked, diagonals, x0, v0,
                                 x_d, F_d, K_in, D_in, x_e, Q, R, xd_bounds, xdd_bounds,
                                 F_bounds, push, reach, with_hessians, scale, hessians, g,
                                 box_lb, box_ub, force_k, force_d, lb_F, ub_F):
    """:func:`program_coefficients` compiled, filling the given arrays (no allocation but two
    (NQ,) work vectors). ``scale`` and ``hessians`` are written only when ``with_hessians``
    (they depend on K^_e, D^_e, Q, R only); ``scale`` is read either way."""
    nq = t_quad.shape[0]
    n = t_knot.shape[0]
    n2 = 2 * n
    u = np.empty(nq)
    w = np.empty(nq)
    for i in range(3):
        K = max(K_in[i], 0.0)
        D = max(D_in[i], 0.0)
        alpha = Q[i] + R[i] * (K * K)
        beta = R[i] * K * D
        gamma = R[i] * (D * D)
        if with_hessians:
            peak = -np.inf
            for j in range(n2):
                value = alpha * diagonals[0, j] + beta * diagonals[1, j] + gamma * diagonals[2, j]
                if value > peak:
                    peak = value
            scale[i] = 1.0 / max(peak, 1e-300)
            c0, c1, c2 = alpha * scale[i], beta * scale[i], gamma * scale[i]
            for r in range(n2):
                for c in range(n2):
                    hessians[i, r, c] = (c0 * stacked[0, r, c] + c1 * stacked[1, r, c]
                                         + c2 * stacked[2, r, c])
        s = scale[i]
        qs, rk, rd = Q[i] * s, R[i] * s * K, R[i] * s * D
        for q in range(nq):
            x_free = x0[i] + t_quad[q] * v0[i]
            r_F = -(K * (x_free - x_e[i]) + D * v0[i]) - F_d[q, i]
            u[q] = qs * (x_free - x_d[q, i]) - rk * r_F
            w[q] = rd * r_F
        for j in range(n2):
            acc_u = 0.0
            acc_w = 0.0
            for q in range(nq):
                acc_u += ExTW[j, q] * u[q]
                acc_w += VxTW[j, q] * w[q]
            g[n2 * i + j] = acc_u - acc_w
        low_v = h * (xd_bounds[0, i] - v0[i]) / L
        high_v = h * (xd_bounds[1, i] - v0[i]) / L
        k_col = K * L
        d_col = D * L / h
        peak_F = max(k_col, d_col)
        row_scale = 1.0 / (peak_F if peak_F > 0.0 else 1.0)
        force_k[i] = -row_scale * k_col
        force_d[i] = -row_scale * d_col
        sign = push[i]
        a_max = -xdd_bounds[0, i] if sign > 0.0 else xdd_bounds[1, i]
        for k in range(n):
            box_lb[n * i + k] = low_v
            box_ub[n * i + k] = high_v
            t = t_knot[k]
            F_free = -(K * (x0[i] + t * v0[i] - x_e[i]) + D * v0[i])
            low, high = F_bounds[0, i], F_bounds[1, i]
            if sign != 0.0:
                gain = reach * (K * 0.5 * t * t + D * t) * a_max
                level = min(0.0, sign * F_free + gain)
                if sign > 0.0:
                    low = min(level, high)
                else:
                    high = max(-level, low)
            lb_F[n * i + k] = row_scale * (low - F_free)
            ub_F[n * i + k] = row_scale * (high - F_free)


@njit
def _guess_kernel(velocities, first, v0, Mx_knot, col_x, col_v, out):
    """The initial guess in solver variables ``Y`` (6N) from knot velocities: guess row ``k``
    is ``velocities[min(first + k, M - 1)]`` (``velocities`` (M, 3)); positions follow from
    the kinematics, ``dx = Mx_knot dv`` (:meth:`TrajectoryReplanner._to_solver`). With a held
    plan's ``v`` (N+1, 3) and ``first = shift + 1`` this is :meth:`~TrajectoryReplanner.
    _warm_start`: the previous knot velocities shifted by the elapsed intervals."""
    n = Mx_knot.shape[0]
    last = velocities.shape[0] - 1
    dv = np.empty(n)
    for i in range(3):
        base = 2 * n * i
        for k in range(n):
            dv[k] = velocities[min(first + k, last), i] - v0[i]
            out[base + n + k] = dv[k] / col_v
        for r in range(n):
            acc = 0.0
            for k in range(n):
                acc += Mx_knot[r, k] * dv[k]
            out[base + r] = acc / col_x


@njit
def _evaluate_plan_kernel(t, t0, h, x, v, a, K_e, D_e, x_e, push_sign, has_push, out):
    """:func:`evaluate_plan` of a ``"qp"`` plan compiled: ``out`` (4, 3) = x_r, x_r', x_r'',
    F_r at ``t``."""
    n = a.shape[0]
    s = (t - t0) / h
    k = min(max(int(np.floor(s)), 0), n - 1)
    for i in range(3):
        if s >= n:
            tau = t - (t0 + h * n)
            acc = 0.0
            vel = v[n, i]
            pos = x[n, i] + vel * tau
        else:
            tau = t - (t0 + k * h)
            acc = a[k, i]
            vel = v[k, i] + acc * tau
            pos = x[k, i] + v[k, i] * tau + 0.5 * acc * tau * tau
        force = -(K_e[i] * (pos - x_e[i]) + D_e[i] * vel)
        if has_push and push_sign[i] * force < 0.0:
            force = 0.0
        out[0, i] = pos
        out[1, i] = vel
        out[2, i] = acc
        out[3, i] = force


@njit
def _event_inputs_kernel(planned, measured, mode, threshold, has_estimate, estimated, F_d, K_e,
                         has_Kd, Kd, Q, Q_stiffness, v0_out, push_out, Q_out):
    """The replan's inputs compiled: ``v0_out`` = :func:`anchor_velocity` (``mode`` 0
    "mismatch", 1 "plan", 2 "measured"); ``push_out`` = :func:`unilateral_push_sign` of the
    estimate (if ``has_estimate``) and ``F_d(t0)``, zeroed where ``K_e <= 0`` (free space, see
    ``_replan``); ``Q_out`` = :func:`position_weights` of ``Kd[:3]`` (if ``has_Kd``)."""
    for i in range(3):
        if mode == 2:
            v0_out[i] = measured[i]
        elif mode == 1:
            v0_out[i] = planned[i]
        else:
            mismatch = abs(measured[i] - planned[i]) > threshold
            v0_out[i] = measured[i] if mismatch else planned[i]
        # np.sign (nan stays nan) of F_d, replaced by the estimate's where that is non-zero
        f = F_d[i]
        sign = 1.0 if f > 0.0 else (-1.0 if f < 0.0 else (0.0 if f == 0.0 else f))
        if has_estimate:
            e = estimated[i]
            estimate = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else (0.0 if e == 0.0 else e))
            if estimate != 0.0:
                sign = estimate
        push_out[i] = sign if K_e[i] > 0.0 else 0.0
        if has_Kd:
            kd = Kd[i] if not Kd[i] <= 0.0 else 0.0  # np.maximum(Kd, 0): nan stays nan
            Q_out[i] = Q[i] * kd / (kd + Q_stiffness)


@njit
def _held_plan_kernel(h, x0, v0, v, K_e, D_e, x_e, push, out):
    """A held plan's arrays in one block ``out`` (3N + 6, 3): :func:`accelerations_from_velocities`
    and :func:`plan_from_accelerations`' integration from the anchor ``(x0, v0)`` and the solved
    knot velocities ``v`` (N, 3): rows ``0..N`` the knot positions x, ``N+1..2N+1`` the knot
    velocities, ``2N+2..3N+1`` the interval accelerations; then K_e and D_e clamped at 0, x_e
    and push_sign."""
    n = v.shape[0]
    for i in range(3):
        previous = v0[i]
        out[0, i] = x0[i]
        out[n + 1, i] = v0[i]
        velocity_sum = 0.0
        position_sum = 0.0
        for k in range(n):
            a = (v[k, i] - previous) / h
            previous = v[k, i]
            out[2 * n + 2 + k, i] = a
            velocity_sum += a
            out[n + 2 + k, i] = v0[i] + h * velocity_sum
            position_sum += h * out[n + 1 + k, i] + 0.5 * h * h * a
            out[1 + k, i] = x0[i] + position_sum
    for i in range(3):
        out[3 * n + 2, i] = K_e[i] if not K_e[i] <= 0.0 else 0.0
        out[3 * n + 3, i] = D_e[i] if not D_e[i] <= 0.0 else 0.0
        out[3 * n + 4, i] = x_e[i]
        out[3 * n + 5, i] = push[i]


