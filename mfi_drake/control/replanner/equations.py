"""The MPC replanner's equations (15)-(16), each written once and compiled.

Per axis and replanning instant ``t0``: a double integrator with piecewise-constant
acceleration over N intervals of the period, in the solver variables ``Y`` (knot positions and
velocities less the constant-velocity motion, in mm and mm per period), ``F_r`` substituted
from (16), (15) by 3-point Gauss-Legendre quadrature. Choices: ``docs/design/replanner.md``.
"""
import collections
from dataclasses import dataclass

import numpy as np

from mfi_drake._jit import jitable, njit
from mfi_drake._packed import PackedLayout
from mfi_drake.control.replanner.config import ANCHOR_VELOCITY_CHOICES, LENGTH_SCALE

# 3-point Gauss-Legendre nodes and weights on [0, 1].
GAUSS_NODES = 0.5 + 0.5 * np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
GAUSS_WEIGHTS = 0.5 * np.array([5.0, 8.0, 5.0]) / 9.0

#: One replan: anchor (16) ``x_r(t0) = x0``, ``x_r'(t0) = v0`` (m, m/s); the environment
#: estimate of (16), ``K^_e`` (N/m) and ``D^_e`` (N s/m) clamped at 0, ``x^_e`` (m); the
#: unilateral push direction (-1, 0, +1; 0 = none); the weights ``Q``, ``R`` of (15).
PROBLEM = PackedLayout("replanner.problem", [
    ("x0", 3), ("v0", 3), ("K_e", 3), ("D_e", 3), ("x_e", 3), ("push_sign", 3), ("Q", 3),
    ("R", 3)])
_X0, _V0, _K_E, _D_E, _X_E, _PUSH, _Q, _R = (PROBLEM.offset(name) for name in (
    "x0", "v0", "K_e", "D_e", "x_e", "push_sign", "Q", "R"))

#: The bounds of (15)-(16): ``x'`` (m/s), ``x''`` (m/s^2), ``F_r`` (N, force on the tool), and
#: the fraction of the acceleration bound the unilateral bound asks for (:func:`force_bound`).
BOUNDS = PackedLayout("replanner.bounds", [
    ("xd_min", 3), ("xd_max", 3), ("xdd_min", 3), ("xdd_max", 3), ("F_min", 3), ("F_max", 3),
    ("reach", 1)])
_XD_MIN, _XD_MAX, _XDD_MIN, _XDD_MAX, _F_MIN, _F_MAX, _REACH = (BOUNDS.offset(name) for name in (
    "xd_min", "xd_max", "xdd_min", "xdd_max", "F_min", "F_max", "reach"))

_ANCHOR_MISMATCH, _ANCHOR_PLAN, _ANCHOR_MEASURED = (
    ANCHOR_VELOCITY_CHOICES.index(name) for name in ("mismatch", "plan", "measured"))

#: The constant maps of one horizon (N intervals of ``period`` s, NQ = 3N quadrature points):
#: ``t_knot`` (N), ``t_quad``, ``w_quad`` (NQ) from ``t0`` (s); over ``X = [x_1..x_N,
#: v_1..v_N]`` the kinematics ``Dyn`` (``x_k+1 - x_k - h (v_k + v_k+1) / 2``) and ``Acc``
#: (``v_k+1 - v_k``), (N, 2N); ``Mx_knot`` (N, N): knot positions from knot velocities (less
#: the constant-velocity motion); ``col`` (2N): ``X - X_free = col Y``. With ``W`` the weights
#: and ``Ex``, ``Vx`` the maps from ``X`` to ``x_r``, ``x_r'`` at the quadrature points: ``ExTW
#: = col Ex^T W``, ``VxTW = col Vx^T W`` (2N, NQ); ``stacked`` (3, 2N, 2N): ``col Ex^T W Ex
#: col``, ``col (Ex^T W Vx + Vx^T W Ex) col``, ``col Vx^T W Vx col``; ``diagonals``: theirs.
Horizon = collections.namedtuple("Horizon", [
    "period", "t_knot", "t_quad", "w_quad", "Dyn", "Acc", "Mx_knot", "col", "ExTW", "VxTW",
    "stacked", "diagonals"])

#: What one replan writes into the program (:func:`program_coefficients`): ``scale`` (3, the
#: cost normalisation), ``hessians`` (3, 2N, 2N), ``g`` (6N), the velocity box ``box_lb``,
#: ``box_ub`` (3N), the force rows' entries ``force_k``, ``force_d`` (3) and bounds ``lb_F``,
#: ``ub_F`` (3N).
Coefficients = collections.namedtuple("Coefficients", [
    "scale", "hessians", "g", "box_lb", "box_ub", "force_k", "force_d", "lb_F", "ub_F"])


def empty_coefficients(num_intervals: int) -> Coefficients:
    """Zeroed :class:`Coefficients` for ``num_intervals`` intervals."""
    n = int(num_intervals)
    return Coefficients(np.ones(3), np.zeros((3, 2 * n, 2 * n)), np.zeros(6 * n),
                        np.zeros(3 * n), np.zeros(3 * n), np.zeros(3), np.zeros(3),
                        np.zeros(3 * n), np.zeros(3 * n))


# ---------------------------------------------------------------------------------------------
# The horizon (built once per system).


def _plan_maps(h: float, n: int):
    """``Ex``, ``Vx`` (NQ, 2N): ``x_r``, ``x_r'`` at the quadrature points from ``X`` (the
    anchor's ``x_0``, ``v_0`` are not variables and are left out). Inside interval i,
    ``x = x_i + v_i tau + (v_i+1 - v_i) tau^2 / (2 h)``, ``x' = v_i + (v_i+1 - v_i) tau / h``."""
    nodes = GAUSS_NODES
    nq = n * nodes.size
    Ex, Vx = np.zeros((nq, 2 * n)), np.zeros((nq, 2 * n))
    for i in range(n):
        for g, node in enumerate(nodes):
            q, tau = i * nodes.size + g, node * h
            c_now, c_next = tau - tau * tau / (2.0 * h), tau * tau / (2.0 * h)
            if i > 0:
                Ex[q, i - 1], Ex[q, n + i - 1], Vx[q, n + i - 1] = 1.0, c_now, 1.0 - tau / h
            Ex[q, n + i], Vx[q, n + i] = c_next, tau / h
    return Ex, Vx


def _kinematic_rows(h: float, n: int):
    """``Dyn``, ``Acc`` (N, 2N): row k is interval k, from knot k to knot k+1."""
    Dyn, Acc = np.zeros((n, 2 * n)), np.zeros((n, 2 * n))
    for k in range(n):
        Dyn[k, k], Dyn[k, n + k], Acc[k, n + k] = 1.0, -0.5 * h, 1.0
        if k > 0:
            Dyn[k, k - 1], Dyn[k, n + k - 1], Acc[k, n + k - 1] = -1.0, -0.5 * h, -1.0
    return Dyn, Acc


def horizon_matrices(period: float, num_intervals: int) -> Horizon:
    """The :class:`Horizon` of ``num_intervals`` intervals of ``period`` s (run once per
    system, in numpy)."""
    h, n = float(period), int(num_intervals)
    Ex, Vx = _plan_maps(h, n)
    Dyn, Acc = _kinematic_rows(h, n)
    Mx_knot = -np.linalg.inv(Dyn[:, :n]) @ Dyn[:, n:]  # Dyn X = 0 solved for the positions
    w_quad = np.tile(GAUSS_WEIGHTS * h, n)
    col = LENGTH_SCALE * np.concatenate([np.ones(n), np.full(n, 1.0 / h)])
    Ex, Vx, w = Ex * col, Vx * col, w_quad[:, None]
    cross = Ex.T @ (w * Vx)
    Gxx, Gxv, Gvv = Ex.T @ (w * Ex), cross + cross.T, Vx.T @ (w * Vx)
    return Horizon(
        period=h, t_knot=h * np.arange(1, n + 1),
        t_quad=np.concatenate([(i + GAUSS_NODES) * h for i in range(n)]), w_quad=w_quad,
        Dyn=Dyn, Acc=Acc, Mx_knot=Mx_knot, col=col, ExTW=Ex.T * w_quad, VxTW=Vx.T * w_quad,
        stacked=np.array([Gxx, Gxv, Gvv]),
        diagonals=np.array([np.diag(Gxx), np.diag(Gxv), np.diag(Gvv)]))


# ---------------------------------------------------------------------------------------------
# One replan's inputs.


@njit
def pack_problem(x0, v0, K_e, D_e, x_e, push_sign, Q, R, out):
    """Fills ``out`` (:data:`PROBLEM`) from 3-vectors; ``K^_e``, ``D^_e`` are clamped at 0
    (an environment is passive; NaN stays NaN)."""
    for i in range(3):
        out[_X0 + i] = x0[i]
        out[_V0 + i] = v0[i]
        out[_K_E + i] = 0.0 if K_e[i] <= 0.0 else K_e[i]
        out[_D_E + i] = 0.0 if D_e[i] <= 0.0 else D_e[i]
        out[_X_E + i] = x_e[i]
        out[_PUSH + i] = push_sign[i]
        out[_Q + i] = Q[i]
        out[_R + i] = R[i]


@njit
def anchor_velocity(planned, measured, mode, threshold, out):
    """The velocity anchor ``x_r'(t0)`` per axis (16): ``mode`` is the index of
    ``ANCHOR_VELOCITY_CHOICES``: the measured velocity (``"measured"``), the held plan's
    (``"plan"``), or the measured one on an axis where it differs from the plan's by more
    than ``threshold`` m/s (``"mismatch"``)."""
    for i in range(3):
        if mode == _ANCHOR_MEASURED:
            out[i] = measured[i]
        elif mode == _ANCHOR_PLAN:
            out[i] = planned[i]
        else:
            out[i] = measured[i] if abs(measured[i] - planned[i]) > threshold else planned[i]


@njit
def unilateral_push_sign(estimated, F_d, K_e, out):
    """Per axis, the direction (-1, 0, +1) in which the environment may push the tool: the
    sign of the estimator's push sign ``estimated`` where non-zero (zeros when unknown), else
    that of the desired force ``F_d(t0)``; 0 where ``K^_e <= 0`` (free space: no contact
    side)."""
    for i in range(3):
        sign = np.sign(F_d[i])
        estimate = np.sign(estimated[i])
        if estimate != 0.0:
            sign = estimate
        out[i] = sign if K_e[i] > 0.0 else 0.0


@njit
def position_weights(Q, Kd, Q_stiffness, out):
    """The position weights of (15) on the target model's axes, ``Q_i K_d,i / (K_d,i +
    Q_stiffness)`` with ``K_d`` (17) clamped at 0 (``Kd``: at least 3 entries, N/m): no
    position cost on a pure force axis (``K_d,i = 0``)."""
    for i in range(3):
        kd = Kd[i] if not Kd[i] <= 0.0 else 0.0
        out[i] = Q[i] * kd / (kd + Q_stiffness)


# ---------------------------------------------------------------------------------------------
# The program's coefficients (15)-(16).


@jitable
def cost_hessians(horizon, problem, scale, hessians):
    """Per axis, the Hessian of (15) with (16) substituted, in the solver variables ``Y``,
    divided by its largest diagonal entry (``scale`` = 1 / that entry; the argmin is
    unchanged): ``H = (Q + R K^2) Gxx + R K D Gxv + R D^2 Gvv`` (:class:`Horizon`)."""
    diagonals, stacked = horizon.diagonals, horizon.stacked
    n2 = stacked.shape[1]
    for i in range(3):
        K, D = problem[_K_E + i], problem[_D_E + i]
        R = problem[_R + i]
        alpha = problem[_Q + i] + R * (K * K)
        beta = R * K * D
        gamma = R * (D * D)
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


@jitable
def cost_gradient(horizon, problem, x_d, F_d, scale, g):
    """The linear term of (15) in ``Y`` (axis after axis, 2N each), scaled by ``scale``: at the
    quadrature points the constant-velocity motion ``x_free = x0 + v0 t`` leaves the position
    error ``x_free - x_d`` and the force error ``r_F = -(K^_e (x_free - x^_e) + D^_e v0) -
    F_d`` (16); ``g = scale (col Ex^T W Q (x_free - x_d) - col (K Ex + D Vx)^T W R r_F)``.
    ``x_d``, ``F_d`` (NQ, 3): the desired position (m) and force (N) at ``t0 + t_quad``."""
    t_quad, ExTW, VxTW = horizon.t_quad, horizon.ExTW, horizon.VxTW
    nq = t_quad.shape[0]
    n2 = ExTW.shape[0]
    u = np.empty(nq)
    w = np.empty(nq)
    for i in range(3):
        K, D = problem[_K_E + i], problem[_D_E + i]
        x0, v0, x_e = problem[_X0 + i], problem[_V0 + i], problem[_X_E + i]
        s = scale[i]
        qs, rk, rd = problem[_Q + i] * s, problem[_R + i] * s * K, problem[_R + i] * s * D
        for q in range(nq):
            x_free = x0 + t_quad[q] * v0
            r_F = -(K * (x_free - x_e) + D * v0) - F_d[q, i]
            u[q] = qs * (x_free - x_d[q, i]) - rk * r_F
            w[q] = rd * r_F
        for j in range(n2):
            acc_u = 0.0
            acc_w = 0.0
            for q in range(nq):
                acc_u += ExTW[j, q] * u[q]
                acc_w += VxTW[j, q] * w[q]
            g[n2 * i + j] = acc_u - acc_w


@jitable
def force_bound(sign, F_free, t, K, D, a_max, reach, low, high):
    """The bounds ``(low, high)`` (N) on ``F_r`` of (16) at a knot ``t`` s after ``t0``, with
    the unilateral contact condition: a contact only pushes, so where ``sign != 0`` the plan
    keeps ``sign F_r >= 0``, relaxed to what accelerating towards the surface at ``reach``
    times the acceleration bound ``a_max`` gives over the constant-velocity motion's force
    ``F_free``: ``sign F_r >= min(0, sign F_free + reach (K t^2 / 2 + D t) a_max)``. This
    replaces the pull side of ``[low, high]``; ``sign = 0`` keeps ``[low, high]``."""
    if sign != 0.0:
        gain = reach * (K * 0.5 * t * t + D * t) * a_max
        level = min(0.0, sign * F_free + gain)
        if sign > 0.0:
            low = min(level, high)
        else:
            high = max(-level, low)
    return low, high


@jitable
def bound_rows(horizon, problem, bounds, out):
    """The velocity box ``h (x'_min - v0) / L <= Y_v <= h (x'_max - v0) / L`` and the force
    rows (16), ``F_r,k - F_free,k = -K^_e L Y_x,k - D^_e (L / h) Y_v,k`` divided by their
    largest entry (``out.force_k``, ``out.force_d``), within :func:`force_bound`."""
    h, t_knot = horizon.period, horizon.t_knot
    n = t_knot.shape[0]
    L = LENGTH_SCALE
    for i in range(3):
        K, D = problem[_K_E + i], problem[_D_E + i]
        x0, v0, x_e = problem[_X0 + i], problem[_V0 + i], problem[_X_E + i]
        low_v = h * (bounds[_XD_MIN + i] - v0) / L
        high_v = h * (bounds[_XD_MAX + i] - v0) / L
        k_col = K * L
        d_col = D * L / h
        peak = max(k_col, d_col)
        row_scale = 1.0 / (peak if peak > 0.0 else 1.0)
        out.force_k[i] = -row_scale * k_col
        out.force_d[i] = -row_scale * d_col
        sign = problem[_PUSH + i]
        # To raise sign F = -sign (K x + D x') the plan accelerates by -sign.
        a_max = -bounds[_XDD_MIN + i] if sign > 0.0 else bounds[_XDD_MAX + i]
        for k in range(n):
            out.box_lb[n * i + k] = low_v
            out.box_ub[n * i + k] = high_v
            t = t_knot[k]
            F_free = -(K * (x0 + t * v0 - x_e) + D * v0)
            low, high = force_bound(sign, F_free, t, K, D, a_max, bounds[_REACH],
                                    bounds[_F_MIN + i], bounds[_F_MAX + i])
            out.lb_F[n * i + k] = row_scale * (low - F_free)
            out.ub_F[n * i + k] = row_scale * (high - F_free)


@njit
def program_coefficients(horizon, problem, bounds, x_d, F_d, with_hessians, out):
    """The coefficients of (15)-(16) at one replan into ``out`` (:class:`Coefficients`):
    :func:`cost_hessians` if ``with_hessians`` (else ``out.scale`` is read), :func:`cost_gradient`
    and :func:`bound_rows`; ``x_d``, ``F_d`` (NQ, 3) at ``t0 + horizon.t_quad``."""
    if with_hessians:
        cost_hessians(horizon, problem, out.scale, out.hessians)
    cost_gradient(horizon, problem, x_d, F_d, out.scale, out.g)
    bound_rows(horizon, problem, bounds, out)


@njit
def warm_start(Mx_knot, col, velocities, first, v0, out):
    """The initial guess in ``Y`` (6N): knot velocities ``velocities[min(first + k, M - 1)]``
    (``velocities`` (M, 3), m/s) less the anchor ``v0``, positions ``dx = Mx_knot dv``; ``Mx_knot``
    and ``col`` of the :class:`Horizon` (two arrays: a cheaper call than the namedtuple). A
    held plan's ``v`` with ``first = shift + 1``: that plan shifted by ``shift`` intervals."""
    n = Mx_knot.shape[0]
    col_x, col_v = col[0], col[n]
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


# ---------------------------------------------------------------------------------------------
# The held plan.


@njit
def integrate_plan(h, problem, v, x_out, v_out, a_out):
    """The plan of knot velocities ``v`` (N, 3; m/s) from the anchor of ``problem``: the
    accelerations ``a_k = (v_k+1 - v_k) / h`` (``a_out`` (N, 3)) integrated exactly into the knot
    velocities ``v_out`` and positions ``x_out`` (N+1, 3)."""
    n = v.shape[0]
    for i in range(3):
        x0, v0 = problem[_X0 + i], problem[_V0 + i]
        previous = v0
        x_out[0, i] = x0
        v_out[0, i] = v0
        velocity_sum = 0.0
        position_sum = 0.0
        for k in range(n):
            a = (v[k, i] - previous) / h
            previous = v[k, i]
            a_out[k, i] = a
            velocity_sum += a
            v_out[k + 1, i] = v0 + h * velocity_sum
            position_sum += h * v_out[k, i] + 0.5 * h * h * a
            x_out[k + 1, i] = x0 + position_sum


@jitable
def environment_force(x, xd, K, D, x_e, push_sign):
    """(16): the force on the tool of the Kelvin-Voigt estimate, ``-(K (x - x_e) + D x')``
    (N), 0 where it would pull against ``push_sign`` (``push_sign F < 0``: no contact pulls);
    ``push_sign = 0``: no clip."""
    force = -(K * (x - x_e) + D * xd)
    if push_sign * force < 0.0:
        return 0.0
    return force


@njit
def evaluate_plan(t, t0, h, x, v, a, problem, out):
    """``out`` (4, 3) = ``x_r`` (m), ``x_r'`` (m/s), ``x_r''`` (m/s^2), ``F_r`` (N, (16)) at
    ``t`` of the plan ``x``, ``v`` (N+1, 3), ``a`` (N, 3) made at ``t0``; before ``t0`` the first
    interval extrapolated, after the horizon zero acceleration."""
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
        out[0, i] = pos
        out[1, i] = vel
        out[2, i] = acc
        out[3, i] = environment_force(pos, vel, problem[_K_E + i], problem[_D_E + i],
                                      problem[_X_E + i], problem[_PUSH + i])


@dataclass(frozen=True)
class HeldPlan:
    """A plan held between replans (the replanner's abstract state), never mutated.

    ``kind == "qp"``: made at ``t0``, intervals of ``h`` s, knot positions ``x`` and velocities
    ``v`` (N+1, 3), interval accelerations ``a`` (N, 3), and the :data:`PROBLEM` it solved.
    ``kind == "desired"``: ``x_r = x_d``, ``F_r = F_d`` (the paper's C2), before the first
    solve and when a held plan has run out.
    """

    kind: str
    t0: float = 0.0
    h: float = 0.0
    x: np.ndarray | None = None
    v: np.ndarray | None = None
    a: np.ndarray | None = None
    problem: np.ndarray | None = None

    def __deepcopy__(self, memo) -> "HeldPlan":
        """The plan itself: it is never mutated and its arrays are read-only, so Drake's
        copies of the abstract state share it."""
        return self

    @property
    def t_end(self) -> float:
        """End of the planned horizon (s); +inf for the desired-trajectory plan."""
        if self.kind != "qp":
            return np.inf
        return self.t0 + self.h * self.a.shape[0]

    def sample(self, t: float, trajectory=None) -> np.ndarray:
        """``[x_r; x_r'; x_r''; F_r]`` (4, 3) at ``t``: :func:`evaluate_plan`, or the desired
        trajectory's ``x_d``, ``x_d'``, ``x_d''``, ``F_d`` for a ``"desired"`` plan."""
        out = np.empty((4, 3))
        if self.kind == "qp":
            evaluate_plan(float(t), self.t0, self.h, self.x, self.v, self.a, self.problem, out)
        else:
            trajectory.sample_into(float(t), out)
        return out


def held_plan(t0: float, h: float, problem: np.ndarray, v: np.ndarray) -> HeldPlan:
    """The :class:`HeldPlan` of the solved knot velocities ``v`` (N, 3) of ``problem``
    (:func:`integrate_plan`). Its arrays are made read-only (``problem`` too): plans are
    shared, not copied."""
    n = v.shape[0]
    block = np.empty((3 * n + 2, 3))
    integrate_plan(h, problem, v, block[:n + 1], block[n + 1:2 * n + 2], block[2 * n + 2:])
    block.flags.writeable = False
    problem.flags.writeable = False
    return HeldPlan("qp", float(t0), float(h), block[:n + 1], block[n + 1:2 * n + 2],
                    block[2 * n + 2:], problem)
