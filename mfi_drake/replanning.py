"""MPC replanning of the reference pair (x_r, F_r) every T_sr (DIGEST section 5, eqs. 15-16).

At each replanning instant ``t0`` the replanner solves, per translational axis (all matrices of
(15-16) are diagonal, so the axes decouple),

    min  integral_t0^(t0+tp) 1/2 Q (x_r - x_d)^2 + 1/2 R (F_r - F_d)^2 dt                  (15)
    s.t. K^_e (x_r - x^_e) + D^_e x_r' = -F_r,   x_r(t0) = x(t0)                         (16)
         x'_min <= x_r' <= x'_max,  x''_min <= x_r'' <= x''_max,  F_min <= F_r <= F_max

Discretisation chosen here (the digest gives only the continuous problem):

- Knots ``t_k = t0 + k h``, ``h`` = the period, ``k = 0..N``, ``N = t_p / h``. The plan is a
  double integrator with piecewise-constant acceleration ``a_k`` on ``[t_k, t_k+1)``: ``x_r`` is
  C1 and piecewise quadratic, ``x_r'`` continuous piecewise linear, ``x_r''`` piecewise
  constant (consistent derivatives for the controller). Decision variables per axis: the knot
  positions and velocities ``x_1..x_N, v_1..v_N`` tied by the exact kinematics of a constant
  acceleration, ``x_k+1 = x_k + h (v_k + v_k+1) / 2`` (equality rows), with
  ``a_k = (v_k+1 - v_k) / h``. This sparse form converges in a handful of OSQP iterations; the
  condensed form (accelerations only, dense) needed hundreds to thousands when the
  acceleration bounds were active. The returned plan is re-integrated from the solved knot
  velocities, so its kinematics are exact whatever the solver's equality residual.
- Re-anchoring: ``x_r(t0) = x(t0)`` (the paper's condition, every period). The velocity
  anchor is a choice (``anchor_velocity``): ``"plan"`` continues the held plan's velocity,
  ``x_r'(t0) = x_r,prev'(t0)``, so the reference stays C1 across replans; ``"measured"``
  sets ``x_r'(t0) = x'(t0)``; ``"mismatch"`` (default) is measured on an axis whose measured
  velocity differs from the plan's by more than ``anchor_velocity_mismatch`` (0.02 m/s) and
  plan otherwise. Measured: anchoring the
  velocity to the measurement in free space feeds the robot's velocity back into its own
  reference every 5 ms; on the Panda (case1, c1) that gave a ~20 Hz limit cycle of +-10 Nm
  in the joint torques and 1.1 mm RMS tracking error, against 0.014 mm and smooth torques
  with the plan's velocity. At contact, though, the plan's velocity is the approach speed
  while the tool has stopped: continuing it drove the tool on into case2's stiff surface
  (peak 225 N and a bounce), whereas anchoring to the measured velocity once contact is
  seen gave 55 N and no bounce. Anchoring to the measured velocity for as long as contact
  lasts, on the other hand, closed the same loop in contact once the target model had become
  compliant (a growing +-1 N force oscillation on case1 after 1.5 s). Hence "mismatch": the
  measurement re-anchors the velocity only where it disagrees with the plan, which is what
  happens at the moment of contact (the digest: "re-anchoring removes the position/velocity
  mismatch at the moment of contact"), and never closes a loop on small tracking errors.
- ``F_r`` is not a decision variable: it is substituted from the environment equality (16),
  ``F_r(t) = -(K^_e (x_r(t) - x^_e) + D^_e x_r'(t))``. The equality then holds exactly (to
  rounding, at every t, not only at the knots) instead of to OSQP's primal tolerance, and the
  program stays small (2N variables per axis, 6N in all: one program for the three axes).
- The integral (15) is evaluated by 3-point Gauss-Legendre quadrature on each interval, exact
  for the quartic integrand when ``x_d`` is at most quadratic on the interval. (A sum over the
  knots only would leave the inter-knot motion free and the optimum rings with alternating
  accelerations.) Costs are normalised per axis by a positive constant before solving (the
  argmin is unchanged); the solver's variables are the deviations from the constant-velocity
  motion ``x0 + v0 (t - t0)``, in mm for positions and in mm per period for velocities, and
  the force rows are normalised, so OSQP's absolute tolerances (1e-3: about 1 um) are
  meaningful without its own (costly) equilibration.
- Bounds on ``x_r'`` and ``F_r`` are imposed at the knots ``k = 1..N`` (``x_r'`` is piecewise
  linear, so the velocity bound then holds on the whole horizon; ``F_r`` is quadratic between
  knots, so its bound holds at the knots); bounds on ``x_r''`` hold on every interval.
- Physically an environment is passive: negative stiffness or damping estimates (transients of
  the RLS estimator) are clamped at 0 before planning.

Beyond the program's horizon the held plan continues with zero acceleration from its end state.
"""


import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.solvers import (
    MathematicalProgram,
    MathematicalProgramResult,
    OsqpSolver,
    SolverOptions,
)
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake._jit import njit
from mfi_drake.errors import (
    ConfigError,
    check_bounds,
    check_diagonal,
    check_positive,
    check_vector,
    require,
)
from mfi_drake.trajectories import DesiredTrajectory

_AXES = ("x", "y", "z")
LENGTH_SCALE = 1e-3  # m: solver variables are in mm (OSQP tolerances then read in mm)
# 3-point Gauss-Legendre nodes and weights on [0, 1].
_GAUSS_NODES = 0.5 + 0.5 * np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
_GAUSS_WEIGHTS = 0.5 * np.array([5.0, 8.0, 5.0]) / 9.0


ANCHOR_VELOCITY_CHOICES = ("mismatch", "plan", "measured")


@dataclass
class ReplannerConfig:
    """Configuration of the MPC replanner (DIGEST section 5 and section 9's values)."""

    period: float = 0.005  # s, T_sr, also the knot spacing
    # s, t_p, a positive multiple of the period. 0.05 s (10 knots) keeps the replan near
    # 0.3 ms on this machine (analysis/bench_replanner.py); 0.1 s costs about twice as much.
    horizon: float = 0.05
    # Weights of (15), diagonal: Q >= 0 on position errors (per m^2), R > 0 on force errors
    # (per N^2); paper Q = I, R = I / 2000^2.
    Q: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    R: list[float] = field(default_factory=lambda: [1.0 / 2000.0**2] * 3)
    xd_min: list[float] = field(default_factory=lambda: [-0.2] * 3)  # m/s
    xd_max: list[float] = field(default_factory=lambda: [0.2] * 3)  # m/s
    xdd_min: list[float] = field(default_factory=lambda: [-3.0] * 3)  # m/s^2
    xdd_max: list[float] = field(default_factory=lambda: [3.0] * 3)  # m/s^2
    F_min: list[float] = field(default_factory=lambda: [-50.0] * 3)  # N, force on the tool
    F_max: list[float] = field(default_factory=lambda: [50.0] * 3)  # N, force on the tool
    # OSQP settings (https://osqp.org/docs/interfaces/solver_settings.html).
    # Tolerances on the normalised program (variables in mm): 1e-3 = 1 um; polishing then
    # refines the solution on the detected active set.
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 1000  # caps a replan at a few ms; reaching it takes the fallback
    polish: bool = True
    check_termination: int = 5  # iterations between convergence checks
    adaptive_rho_interval: int = 25  # iterations between rho updates (multiple of the above)
    scaling: int = 0  # Ruiz equilibration iterations (0 = off: the program is pre-normalised)
    rho: float = 1.0  # ADMM step size (initial; adapted); 1 suits the normalised program
    # Re-anchoring (16): x_r(t0) = x(t0) always (the paper). The velocity anchor is
    # "measured" (x_r'(t0) = x'(t0)), "plan" (x_r'(t0) = the held plan's velocity at t0; the
    # desired velocity before the first plan) or "mismatch" (measured where an axis's
    # measured velocity differs from the plan's by more than anchor_velocity_mismatch, as at
    # the moment of contact; plan otherwise). See the module docstring.
    anchor_velocity: str = "mismatch"
    anchor_velocity_mismatch: float = 0.02  # m/s
    # Unilateral contact (module docstring): F_r never pulls against the environment's push
    # direction (push_sign input, else the sign of F_d); unilateral_reach (0..1] is the
    # fraction of the acceleration bound the plan must use to regain that sign when the
    # anchored state starts on the wrong side.
    unilateral: bool = True
    unilateral_reach: float = 0.5
    # N/m: with the optional Kd input (the target model's K_d), Q_i is scaled by
    # K_d,i / (K_d,i + Q_stiffness): a pure force axis (K_d,i = 0) has no position cost
    # (position_weights). 300 = the paper's free-space K_d: 1/2 in free space, 1/7 at the
    # contact K_d,z = 50 of case1/case2.
    Q_stiffness: float = 300.0

    def validate(self, path: str) -> None:
        period = check_positive(self.period, f"{path}.period")
        horizon = check_positive(self.horizon, f"{path}.horizon")
        ratio = horizon / period
        require(ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) < 1e-6, f"{path}.horizon",
                f"must be a positive multiple of the period {period:g} s (got {horizon:g} s)")
        check_diagonal(self.Q, f"{path}.Q", 3, sign="nonnegative")
        check_diagonal(self.R, f"{path}.R", 3, sign="positive")
        for low_name, high_name in (("xd_min", "xd_max"), ("xdd_min", "xdd_max"),
                                    ("F_min", "F_max")):
            low = check_vector(getattr(self, low_name), f"{path}.{low_name}", 3)
            high = check_vector(getattr(self, high_name), f"{path}.{high_name}", 3)
            for i in range(3):
                check_bounds(low[i], high[i], f"{path}.{low_name}")
        require(self.anchor_velocity in ANCHOR_VELOCITY_CHOICES, f"{path}.anchor_velocity",
                f"must be one of {list(ANCHOR_VELOCITY_CHOICES)} (got {self.anchor_velocity!r})")
        check_positive(self.anchor_velocity_mismatch, f"{path}.anchor_velocity_mismatch")
        require(isinstance(self.unilateral, bool), f"{path}.unilateral", "must be true or false")
        check_positive(self.Q_stiffness, f"{path}.Q_stiffness")
        reach = check_positive(self.unilateral_reach, f"{path}.unilateral_reach")
        require(reach <= 1.0, f"{path}.unilateral_reach", f"must be in (0, 1] (got {reach:g})")
        check_positive(self.eps_abs, f"{path}.eps_abs", allow_zero=True)
        check_positive(self.eps_rel, f"{path}.eps_rel", allow_zero=True)
        require(isinstance(self.max_iter, int) and self.max_iter >= 1, f"{path}.max_iter",
                f"must be an integer >= 1 (got {self.max_iter!r})")
        require(isinstance(self.polish, bool), f"{path}.polish", "must be true or false")
        for name in ("check_termination", "adaptive_rho_interval"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1, f"{path}.{name}",
                    f"must be an integer >= 1 (got {value!r})")
        require(isinstance(self.scaling, int) and self.scaling >= 0, f"{path}.scaling",
                f"must be an integer >= 0 (got {self.scaling!r})")
        check_positive(self.rho, f"{path}.rho")

    @property
    def num_intervals(self) -> int:
        """N = t_p / T_sr."""
        return int(round(self.horizon / self.period))


# ---------------------------------------------------------------------------------------------
# Pure math.


@dataclass(frozen=True)
class HorizonMatrices:
    """Constant maps of the piecewise-constant-acceleration plan of one axis over N intervals.

    Decision variables of one axis: ``X = [x_1..x_N, v_1..v_N]`` (knot positions and
    velocities; ``x_0 = x(t0)``, ``v_0 = x'(t0)`` are the anchored measurement). At the
    quadrature points ``t0 + t_quad`` (weights ``w_quad``, s, summing to the horizon):
    ``x = Ex X + ex0 x0 + ev0 v0`` and ``x' = Vx X + vv0 v0``. Constraint rows:
    ``Dyn X + dx0 x0 + dv0 v0 = 0`` (exact kinematics of a constant acceleration,
    ``x_k+1 = x_k + h (v_k + v_k+1) / 2``) and ``Acc X + av0 v0 = h a`` (``v_k+1 - v_k = h a_k``).

    The condensed maps (``Mx_quad``, ``Mv_quad``, ``mx_quad``, ``mv_quad``; knots ``Mx_knot``,
    ``mx_knot``: ``x = x0 + mx v0 + Mx v`` over the knot velocities ``v`` = ``X[N:]``) serve
    the closed-form solution and the plan reconstruction.
    """

    period: float
    num_intervals: int
    t_knot: np.ndarray
    t_quad: np.ndarray
    w_quad: np.ndarray
    Ex: np.ndarray
    ex0: np.ndarray
    ev0: np.ndarray
    Vx: np.ndarray
    vv0: np.ndarray
    Dyn: np.ndarray
    dx0: np.ndarray
    dv0: np.ndarray
    Acc: np.ndarray
    av0: np.ndarray
    Mx_quad: np.ndarray
    mx_quad: np.ndarray
    Mv_quad: np.ndarray
    mv_quad: np.ndarray
    Mx_knot: np.ndarray
    mx_knot: np.ndarray


def horizon_matrices(period: float, num_intervals: int) -> HorizonMatrices:
    """Builds the maps of the module docstring's discretisation.

    Inside interval i (``0 <= tau < h``) the plan is ``x = x_i + v_i tau + (v_i+1 - v_i)
    tau^2 / (2 h)``, ``x' = v_i + (v_i+1 - v_i) tau / h``, ``x'' = (v_i+1 - v_i) / h``.
    """
    h, n = float(period), int(num_intervals)
    nodes = _GAUSS_NODES
    nq = n * nodes.size
    Ex, Vx = np.zeros((nq, 2 * n)), np.zeros((nq, 2 * n))
    ex0, ev0, vv0 = np.zeros(nq), np.zeros(nq), np.zeros(nq)
    for i in range(n):
        for g, node in enumerate(nodes):
            q, tau = i * nodes.size + g, node * h
            c_now, c_next = tau - tau * tau / (2.0 * h), tau * tau / (2.0 * h)
            if i == 0:
                ex0[q], ev0[q], vv0[q] = 1.0, c_now, 1.0 - tau / h
            else:
                Ex[q, i - 1], Ex[q, n + i - 1], Vx[q, n + i - 1] = 1.0, c_now, 1.0 - tau / h
            Ex[q, n + i], Vx[q, n + i] = c_next, tau / h
    Dyn, Acc = np.zeros((n, 2 * n)), np.zeros((n, 2 * n))
    dx0, dv0, av0 = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):  # row k: interval k, from knot k to knot k+1
        Dyn[k, k], Dyn[k, n + k], Acc[k, n + k] = 1.0, -0.5 * h, 1.0
        if k == 0:
            dx0[k], dv0[k], av0[k] = -1.0, -0.5 * h, -1.0
        else:
            Dyn[k, k - 1], Dyn[k, n + k - 1], Acc[k, n + k - 1] = -1.0, -0.5 * h, -1.0
    # Condensed: x = x0 + mx v0 + Mx v from the kinematics rows (Dyn is invertible in x).
    Dx_inv = np.linalg.inv(Dyn[:, :n])
    Mx_knot = -Dx_inv @ Dyn[:, n:]
    mx_knot = -Dx_inv @ dv0
    # Knot positions from x0 are -Dx_inv @ dx0 = 1; substitute into the quadrature maps.
    Mx_quad = Ex[:, :n] @ Mx_knot + Ex[:, n:]
    mx_quad = Ex[:, :n] @ mx_knot + ev0
    t_quad = np.concatenate([(i + nodes) * h for i in range(n)])
    return HorizonMatrices(
        period=h, num_intervals=n, t_knot=h * np.arange(1, n + 1), t_quad=t_quad,
        w_quad=np.tile(_GAUSS_WEIGHTS * h, n), Ex=Ex, ex0=ex0, ev0=ev0, Vx=Vx, vv0=vv0,
        Dyn=Dyn, dx0=dx0, dv0=dv0, Acc=Acc, av0=av0, Mx_quad=Mx_quad, mx_quad=mx_quad,
        Mv_quad=Vx[:, n:], mv_quad=vv0, Mx_knot=Mx_knot, mx_knot=mx_knot)


@dataclass
class AxisQP:
    """One axis' program over ``X = [x_1..x_N, v_1..v_N]``:
    ``min 1/2 X^T H X + g^T X`` s.t. ``Dyn X = b_dyn`` (kinematics), ``lb_v <= v <= ub_v``,
    ``lb_a <= Acc X <= ub_a`` (velocity increments = h times the acceleration bounds) and
    ``lb_F <= A_F X <= ub_F`` (knot forces from eq. 16)."""

    H: np.ndarray
    g: np.ndarray
    b_dyn: np.ndarray
    lb_v: np.ndarray
    ub_v: np.ndarray
    lb_a: np.ndarray
    ub_a: np.ndarray
    A_F: np.ndarray
    lb_F: np.ndarray
    ub_F: np.ndarray


def environment_force(x, xd, K_e, D_e, x_e):
    """Eq. (8)/(16): the force on the tool of the Kelvin-Voigt estimate, ``-(K (x-x_e) + D x')``."""
    return -(K_e * (np.asarray(x) - x_e) + D_e * np.asarray(xd))


def axis_qp(m: HorizonMatrices, x0: float, v0: float, x_d_quad: np.ndarray,
            F_d_quad: np.ndarray, K_e: float, D_e: float, x_e: float, Q: float, R: float,
            xd_bounds: tuple[float, float], xdd_bounds: tuple[float, float],
            F_bounds: tuple[float, float]) -> AxisQP:
    """The QP of one axis for eqs. (15-16), unnormalised (cost in the units of (15)).

    ``x_d_quad``, ``F_d_quad``: desired position and force at ``t0 + m.t_quad``. Negative
    ``K_e``, ``D_e`` are clamped at 0 (passive environment).
    """
    K_e, D_e = max(K_e, 0.0), max(D_e, 0.0)
    n, h, w = m.num_intervals, m.period, m.w_quad
    c_x = m.ex0 * x0 + m.ev0 * v0  # position at the quadrature points = c_x + Ex X
    c_F = -(K_e * (c_x - x_e) + D_e * m.vv0 * v0)  # F_r = c_F + S_F X
    S_F = -(K_e * m.Ex + D_e * m.Vx)
    H = Q * m.Ex.T @ (w[:, None] * m.Ex) + R * S_F.T @ (w[:, None] * S_F)
    g = Q * m.Ex.T @ (w * (c_x - x_d_quad)) + R * S_F.T @ (w * (c_F - F_d_quad))
    ones = np.ones(n)
    A_F = np.hstack([-K_e * np.eye(n), -D_e * np.eye(n)])
    return AxisQP(H=H, g=g, b_dyn=-(m.dx0 * x0 + m.dv0 * v0),
                  lb_v=xd_bounds[0] * ones, ub_v=xd_bounds[1] * ones,
                  lb_a=h * xdd_bounds[0] * ones - m.av0 * v0,
                  ub_a=h * xdd_bounds[1] * ones - m.av0 * v0,
                  A_F=A_F, lb_F=(F_bounds[0] - K_e * x_e) * ones,
                  ub_F=(F_bounds[1] - K_e * x_e) * ones)


@dataclass(frozen=True)
class ScaledGrams:
    """Precomputed products for :func:`scaled_qp_coefficients`, in the solver variables
    ``Y = (X - X_free) / col``: the deviation from the constant-velocity motion
    ``X_free = [x0 + v0 t_k, v0]``, with ``col = L`` for positions and ``L / h`` for velocities
    (``L`` = 1 mm), so every variable is O(1) and moves the cost on a comparable scale."""

    col: np.ndarray
    Gxx: np.ndarray  # col Ex^T W Ex col
    Gxv: np.ndarray  # col (Ex^T W Vx + Vx^T W Ex) col
    Gvv: np.ndarray  # col Vx^T W Vx col
    ExTW: np.ndarray  # col Ex^T W
    VxTW: np.ndarray  # col Vx^T W
    diagonals: np.ndarray  # (3, 2N): the diagonals of Gxx, Gxv, Gvv
    stacked: np.ndarray  # (3, 2N, 2N): Gxx, Gxv, Gvv


def scaled_grams(m: HorizonMatrices) -> ScaledGrams:
    """The constant parts of H and g of :func:`axis_qp`, column-scaled."""
    n, h = m.num_intervals, m.period
    col = LENGTH_SCALE * np.concatenate([np.ones(n), np.full(n, 1.0 / h)])
    Ex, Vx, w = m.Ex * col, m.Vx * col, m.w_quad[:, None]
    cross = Ex.T @ (w * Vx)
    Gxx, Gxv, Gvv = Ex.T @ (w * Ex), cross + cross.T, Vx.T @ (w * Vx)
    return ScaledGrams(col=col, Gxx=Gxx, Gxv=Gxv, Gvv=Gvv, ExTW=Ex.T * m.w_quad,
                       VxTW=Vx.T * m.w_quad,
                       diagonals=np.array([np.diag(Gxx), np.diag(Gxv), np.diag(Gvv)]),
                       stacked=np.array([Gxx, Gxv, Gvv]))


def cost_scale(grams: ScaledGrams, K_e, D_e, Q, R) -> np.ndarray:
    """Per axis, 1 / (largest diagonal entry of H_Y): the normalisation of the cost (3,)."""
    alpha, beta, gamma = Q + R * K_e**2, R * K_e * D_e, R * D_e**2
    peak = np.max(np.stack([alpha, beta, gamma], axis=1) @ grams.diagonals, axis=1)
    return 1.0 / np.maximum(peak, 1e-300)


def scaled_hessians(grams: ScaledGrams, K_e, D_e, Q, R, scale) -> np.ndarray:
    """``scale_i col H_i col`` for the three axes, (3, 2N, 2N); H of :func:`axis_qp`."""
    coefficients = np.stack([Q + R * K_e**2, R * K_e * D_e, R * D_e**2], axis=1) * scale[:, None]
    return np.tensordot(coefficients, grams.stacked, axes=1)


def scaled_gradients(m: HorizonMatrices, grams: ScaledGrams, x0, v0, x_d_quad, F_d_quad, K_e,
                     D_e, x_e, Q, R, scale) -> np.ndarray:
    """``scale_i col (g_i + H_i X_free)`` for the three axes, (3, 2N); see
    :func:`scaled_qp_coefficients`."""
    x_free = x0 + m.t_quad[:, None] * v0  # constant-velocity motion at the quadrature points
    r_F = -(K_e * (x_free - x_e) + D_e * v0) - F_d_quad
    g = grams.ExTW @ ((Q * scale) * (x_free - x_d_quad) - (R * scale * K_e) * r_F) \
        - grams.VxTW @ ((R * scale * D_e) * r_F)
    return g.T


def scaled_qp_coefficients(m: HorizonMatrices, grams: ScaledGrams, x0, v0, x_d_quad, F_d_quad,
                           K_e, D_e, x_e, Q, R, normalise: bool = False):
    """Vectorised over the three axes: the cost of :func:`axis_qp` in the solver variables
    ``Y = (X - X_free) / col`` (:class:`ScaledGrams`): ``H_Y = col H col`` and
    ``g_Y = col (g + H X_free)``, arrays (3, 2N, 2N) and (3, 2N). ``x0``... are 3-vectors,
    ``x_d_quad``, ``F_d_quad`` (NQ, 3). With ``normalise`` each axis' cost is divided by the
    largest diagonal entry of its H (argmin unchanged)."""
    K_e, D_e = np.maximum(K_e, 0.0), np.maximum(D_e, 0.0)
    scale = cost_scale(grams, K_e, D_e, Q, R) if normalise else np.ones(3)
    return (scaled_hessians(grams, K_e, D_e, Q, R, scale),
            scaled_gradients(m, grams, x0, v0, x_d_quad, F_d_quad, K_e, D_e, x_e, Q, R, scale))


def unconstrained_solution(m: HorizonMatrices, x0: float, v0: float, x_d_quad: np.ndarray,
                           F_d_quad: np.ndarray, K_e: float, D_e: float, x_e: float, Q: float,
                           R: float) -> np.ndarray:
    """Closed-form minimiser (knot velocities v_1..v_N) of (15) with the kinematics and (16)
    substituted and without the inequality bounds: the weighted least-squares problem
    ``min sum_q w_q (Q (x_q - x_d,q)^2 + R (F_q - F_d,q)^2) / 2`` by ``numpy.linalg.lstsq``."""
    K_e, D_e = max(K_e, 0.0), max(D_e, 0.0)
    c_x = x0 + v0 * m.mx_quad
    c_F = -(K_e * (c_x - x_e) + D_e * v0 * m.mv_quad)
    S_F = -(K_e * m.Mx_quad + D_e * m.Mv_quad)
    sq = np.sqrt(m.w_quad)
    A = np.vstack([np.sqrt(Q) * sq[:, None] * m.Mx_quad, np.sqrt(R) * sq[:, None] * S_F])
    b = np.concatenate([np.sqrt(Q) * sq * (x_d_quad - c_x), np.sqrt(R) * sq * (F_d_quad - c_F)])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def accelerations_from_velocities(h: float, v0, v) -> np.ndarray:
    """Interval accelerations ``a_k = (v_k+1 - v_k) / h`` from the knot velocities ``v`` (N, ...)
    and the anchored ``v0``."""
    v = np.asarray(v, dtype=float)
    return np.diff(np.concatenate([np.asarray(v0, dtype=float)[None], v]), axis=0) / h


@dataclass(frozen=True)
class HeldPlan:
    """A plan held between replans (the replanner's abstract state). Never mutated.

    ``kind == "qp"``: knots ``t0 + k h`` with positions ``x`` (N+1, 3), velocities ``v``
    (N+1, 3), interval accelerations ``a`` (N, 3) and the environment estimate used
    (``K_e``, ``D_e``, ``x_e``, 3 each); ``F_r`` follows from (16).
    ``kind == "desired"``: no adaptation, ``x_r = x_d`` and ``F_r = F_d`` (the paper's C2);
    used before the first successful solve and when a held plan has run out.
    """

    kind: str
    t0: float = 0.0
    h: float = 0.0
    x: np.ndarray | None = None
    v: np.ndarray | None = None
    a: np.ndarray | None = None
    K_e: np.ndarray | None = None
    D_e: np.ndarray | None = None
    x_e: np.ndarray | None = None
    push_sign: np.ndarray | None = None  # unilateral contact: F_r clipped (evaluate_plan)

    def __copy__(self) -> "HeldPlan":
        return self

    def __deepcopy__(self, memo) -> "HeldPlan":
        """The plan itself: it is never mutated (the replanner's plans hold read-only arrays),
        so a copy would be equal in every use. Drake copies abstract state with deepcopy at
        every unrestricted update (the event's state argument and its write-back); sharing
        the object saves about 16 us per copy."""
        return self

    @property
    def t_end(self) -> float:
        """End of the planned horizon (s); +inf for the desired-trajectory plan."""
        if self.kind != "qp":
            return np.inf
        return self.t0 + self.h * self.a.shape[0]


def plan_from_accelerations(t0: float, h: float, x0, v0, a, K_e, D_e, x_e,
                            push_sign=None) -> HeldPlan:
    """Integrates the piecewise-constant accelerations ``a`` (N, 3) from ``(x0, v0)``."""
    a = np.asarray(a, dtype=float)
    v = np.vstack([v0, np.asarray(v0, dtype=float) + h * np.cumsum(a, axis=0)])
    dx = h * v[:-1] + 0.5 * h * h * a
    x = np.vstack([x0, np.asarray(x0, dtype=float) + np.cumsum(dx, axis=0)])
    return HeldPlan("qp", float(t0), float(h), x, v, a, np.maximum(K_e, 0.0),
                    np.maximum(D_e, 0.0), np.asarray(x_e, dtype=float).copy(),
                    None if push_sign is None else np.asarray(push_sign, dtype=float).copy())


def position_weights(Q, Kd, Q_stiffness: float) -> np.ndarray:
    """The position weights of (15) on the target model's axes:
    ``Q_i K_d,i / (K_d,i + Q_stiffness)``.

    (15) trades the position error ``x_r - x_d`` against the force error ``F_r - F_d`` through
    the environment (16). Where the target model (17) has ``K_d,i = 0`` (a pure force axis, the
    paper's Fig. 8 y and z in contact) the controller gives the position on that axis no
    stiffness at all: (17) itself says the position there is free and only the force is
    specified. Keeping ``Q_i`` there makes (16) turn the desired *motion* into a force
    reference: on the incline, sliding along the slope moves ``x_d,y`` and ``x_d,z`` and the
    per-axis model (8) reads that as a deeper push in y and a pull in z (``F_r,z`` to -8 N),
    force references no frictionless plane can give, so the tool slid off. With the weight
    scheduled like ``K_d`` the program on a pure force axis reduces to ``F_r -> F_d``
    (``x_r`` the position at which the estimated environment gives ``F_d``).

    ``Q_stiffness`` = 300 N/m (the paper's free-space K_d) halves ``Q`` in free space, where
    with ``K^_e = 0`` the force term of (15) vanishes and the argmin does not depend on the
    scale of ``Q``; at the contact ``K_d,z = 50`` of case1/case2 it gives ``Q / 7``: same
    peaks (25.7 N, 54.7 N), steady force 10.06 N instead of 10.4-10.3 N over the last 0.5 s
    of 3 s. A small ``Q_stiffness`` (1 N/m, ``Q`` unchanged but on the force axes) kept the
    full position weight during the 1 s switch of the target model, and the incline's tool
    slid off the slope when the desired slide began within that switch (dwell 0.5 s)."""
    Kd = np.maximum(np.asarray(Kd, dtype=float), 0.0)
    return np.asarray(Q, dtype=float) * Kd / (Kd + Q_stiffness)


def unilateral_push_sign(estimated, F_d) -> np.ndarray:
    """Per axis, the direction (-1, 0, +1) in which the environment may push the tool: the
    estimator's ``push_sign`` where it is non-zero (the sign of the force measured at contact
    onset), else the sign of the desired force ``F_d(t0)`` (a desired contact force is a push),
    else 0 (no unilateral bound on that axis). ``estimated`` may be None (port unconnected)."""
    sign = np.sign(np.asarray(F_d, dtype=float))
    if estimated is not None:
        est = np.sign(np.asarray(estimated, dtype=float))
        sign = np.where(est != 0.0, est, sign)
    return sign


def unilateral_force(force, push_sign) -> np.ndarray:
    """Eq. (16) for a unilateral contact: the Kelvin-Voigt force where it pushes along
    ``push_sign`` (``s F >= 0``), 0 where the plan is off the estimated surface (``s F < 0``, a
    pull no contact can exert); unchanged on axes with ``push_sign = 0``. The program bounds
    ``s F_r`` at the knots (:func:`unilateral_force_bounds`); this clip is the output when a
    plan that starts off the surface (relaxed bound) or between knots would pull: the force
    loop of (17) tracking a pull had lifted the tool further off (a runaway, 50 cm on the
    incline)."""
    force = np.asarray(force, dtype=float)
    s = np.asarray(push_sign, dtype=float)
    return np.where(s * force < 0.0, 0.0, force)


def unilateral_force_bounds(F_bounds, F_free, t_knot, K_e, D_e, xdd_bounds, push_sign,
                            reach: float):
    """Knot bounds (N, 3) on F_r of (16) with the unilateral contact condition.

    Eq. (16) is a Kelvin-Voigt line, bilateral: a plan leaving the estimated surface gets a
    *pulling* F_r (``K^_e (x_r - x^_e) > 0`` in the push direction), which the force loop of
    (17) then tracks by lifting the tool off. A contact can only push, so where
    ``push_sign = s != 0`` the plan must satisfy ``s F_r >= 0``. When the anchored state
    (16: ``x_r(t0) = x(t0)``) starts on the wrong side, ``s F_r >= 0`` is not reachable at once;
    the bound is then relaxed to what accelerating towards the surface at ``reach`` times the
    acceleration bound achieves over the constant-velocity motion ``F_free``:
    ``s F_r,k >= min(0, s F_free,k + reach (K^_e t_k^2 / 2 + D^_e t_k) a_max)`` (a plan that
    heads back to the surface, feasible within the acceleration bound). On a signed axis this
    bound replaces the pull side of ``[F_min, F_max]`` (``F_min`` for ``s > 0``), which would
    otherwise make a tool far off the surface (a large planned pull) infeasible. ``F_bounds``:
    (2, 3) [F_min; F_max]; returns ``(low, high)``."""
    F_free = np.asarray(F_free, dtype=float)
    low = np.broadcast_to(np.asarray(F_bounds[0], float), F_free.shape).copy()
    high = np.broadcast_to(np.asarray(F_bounds[1], float), F_free.shape).copy()
    s = np.asarray(push_sign, dtype=float)
    t = np.asarray(t_knot, dtype=float)[:, None]
    # To raise s F = -s (K x + D x') the plan accelerates by -s: |xdd_min| for s > 0.
    a_max = np.where(s > 0.0, -np.asarray(xdd_bounds[0], float), np.asarray(xdd_bounds[1], float))
    gain = reach * (np.maximum(K_e, 0.0) * 0.5 * t * t + np.maximum(D_e, 0.0) * t) * a_max
    level = np.minimum(0.0, s * F_free + gain)  # required s F_r,k
    pos, neg = s > 0.0, s < 0.0
    # On a signed axis the unilateral bound replaces the pull bound (F_min for s > 0).
    low[:, pos] = np.minimum(level[:, pos], high[:, pos])
    high[:, neg] = np.maximum(-level[:, neg], low[:, neg])
    return low, high


def program_coefficients(m: HorizonMatrices, grams: ScaledGrams, x0, v0, x_d_quad, F_d_quad,
                         K_e, D_e, x_e, Q, R, xd_bounds, xdd_bounds, F_bounds, push_sign,
                         reach: float) -> dict:
    """Reference (plain numpy) of every coefficient the replanner writes into its program at one
    replan, in the solver variables ``Y`` (:meth:`TrajectoryReplanner._build_program`):

    - ``scale`` (3): :func:`cost_scale`; ``hessians`` (3, 2N, 2N): :func:`scaled_hessians`;
    - ``g`` (6N): :func:`scaled_gradients`, axis after axis;
    - ``box_lb``, ``box_ub`` (3N): velocity bounds on ``Y_v = h (v - v0) / L``;
    - ``force_k``, ``force_d`` (3): the entries of the force rows (``-K^_e dx - D^_e dv`` with
      ``dx = L Y_x``, ``dv = (L / h) Y_v``, each axis' rows divided by their largest entry);
    - ``lb_F``, ``ub_F`` (3N): the knot-force bounds (:func:`unilateral_force_bounds`) less the
      constant-velocity motion's force ``F_free,k = -(K^_e (x0 + v0 t_k - x^_e) + D^_e v0)``.

    ``K_e``, ``D_e`` are clamped at 0; ``push_sign`` (3) is 0 on axes without a unilateral
    bound. :func:`_program_coefficients_kernel` is the compiled equal (tests: 1e-12)."""
    n, h, L = m.num_intervals, m.period, LENGTH_SCALE
    K_e, D_e = np.maximum(K_e, 0.0), np.maximum(D_e, 0.0)
    scale = cost_scale(grams, K_e, D_e, Q, R)
    hessians = scaled_hessians(grams, K_e, D_e, Q, R, scale)
    g = scaled_gradients(m, grams, x0, v0, x_d_quad, F_d_quad, K_e, D_e, x_e, Q, R, scale)
    k_col, d_col = K_e * L, D_e * L / h
    peak = np.maximum(k_col, d_col)
    row_scale = 1.0 / np.where(peak > 0.0, peak, 1.0)
    F_free = -(K_e * (x0 + m.t_knot[:, None] * v0 - x_e) + D_e * v0)  # (N, 3)
    F_low, F_high = unilateral_force_bounds(F_bounds, F_free, m.t_knot, K_e, D_e, xdd_bounds,
                                            push_sign, reach)
    return {"scale": scale, "hessians": hessians, "g": g.ravel(),
            "box_lb": np.repeat(h * (xd_bounds[0] - v0) / L, n),
            "box_ub": np.repeat(h * (xd_bounds[1] - v0) / L, n),
            "force_k": -row_scale * k_col, "force_d": -row_scale * d_col,
            "lb_F": (row_scale * (F_low - F_free)).T.ravel(),
            "ub_F": (row_scale * (F_high - F_free)).T.ravel()}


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


def anchor_velocity(config: "ReplannerConfig", planned: np.ndarray,
                    measured: np.ndarray) -> np.ndarray:
    """The velocity anchor ``x_r'(t0)`` (per axis) for ``config.anchor_velocity``."""
    if config.anchor_velocity == "measured":
        return np.asarray(measured, dtype=float)
    if config.anchor_velocity == "plan":
        return np.asarray(planned, dtype=float)
    mismatch = np.abs(np.asarray(measured) - planned) > config.anchor_velocity_mismatch
    return np.where(mismatch, measured, planned)


def evaluate_plan(plan: HeldPlan, t: float, trajectory: DesiredTrajectory | None = None):
    """``(x_r, x_r', x_r'', F_r)`` of a held plan at time ``t`` (each a 3-vector).

    Within the horizon: the exact piecewise quadratic; before ``t0`` the first interval is
    extrapolated; after the horizon: zero acceleration from the end state. ``F_r`` from (16).
    """
    if plan.kind != "qp":
        x, v, a = trajectory.motion(t)
        return x, v, a, trajectory.force(t)
    n = plan.a.shape[0]
    s = (t - plan.t0) / plan.h
    k = min(max(int(np.floor(s)), 0), n - 1)
    if s >= n:
        tau = t - plan.t_end
        acc = np.zeros(3)
        vel = plan.v[n].copy()
        pos = plan.x[n] + vel * tau
    else:
        tau = t - (plan.t0 + k * plan.h)
        acc = plan.a[k].copy()
        vel = plan.v[k] + acc * tau
        pos = plan.x[k] + plan.v[k] * tau + 0.5 * acc * tau * tau
    force = environment_force(pos, vel, plan.K_e, plan.D_e, plan.x_e)
    if plan.push_sign is not None:  # a contact only pushes: no pull where off the surface
        force = unilateral_force(force, plan.push_sign)
    return pos, vel, acc, force


# ---------------------------------------------------------------------------------------------
# Instrumentation.


class SolveTimeStats:
    """Wall and OSQP times of every solve. Instrumentation only: kept on the system, NOT part of
    the simulation state (it does not influence any output and is not restored with a Context).
    """

    def __init__(self):
        self.wall = []  # s, perf_counter around coefficient update + Solve
        self.cpu = []  # s, thread_time around the same (the thread's CPU time)
        self.osqp_setup = []  # s, OsqpSolverDetails.setup_time (workspace, factorisation)
        self.osqp_solve = []  # s, OsqpSolverDetails.solve_time (iterations)
        self.osqp_polish = []  # s, OsqpSolverDetails.polish_time
        self.osqp_run = []  # s, OsqpSolverDetails.run_time (setup + solve + polish)
        self.iterations = []

    def record(self, wall: float, details, cpu: float = float("nan")) -> None:
        self.wall.append(wall)
        self.cpu.append(cpu)
        self.osqp_setup.append(details.setup_time)
        self.osqp_solve.append(details.solve_time)
        self.osqp_polish.append(details.polish_time)
        self.osqp_run.append(details.run_time)
        self.iterations.append(details.iter)

    def clear(self) -> None:
        self.__init__()

    def summary(self) -> dict:
        """Median / p99 / count in seconds (None when nothing was recorded)."""
        def stats(values):
            if not values:
                return {"median": None, "p99": None, "count": 0}
            arr = np.asarray(values, dtype=float)
            return {"median": float(np.median(arr)), "p99": float(np.percentile(arr, 99)),
                    "count": int(arr.size)}
        return {"wall_s": stats(self.wall), "cpu_s": stats(self.cpu),
                "osqp_setup_s": stats(self.osqp_setup), "osqp_solve_s": stats(self.osqp_solve),
                "osqp_polish_s": stats(self.osqp_polish), "osqp_run_s": stats(self.osqp_run),
                "iterations": stats(self.iterations)}


# ---------------------------------------------------------------------------------------------
# The system.


class TrajectoryReplanner(LeafSystem):
    """MPC replanner of eqs. (15-16): holds a plan, re-solved every ``period``.

    .. pydrake_system::

        name: TrajectoryReplanner
        input_ports:
        - tool_position
        - tool_velocity
        - Ke_hat
        - De_hat
        - xe_hat
        output_ports:
        - x_r
        - xd_r
        - xdd_r
        - F_r

    Inputs (3 each, world): measured tool position (m) and velocity (m/s); the RLS estimate of
    the environment per axis: stiffness ``Ke_hat`` (N/m), damping ``De_hat`` (N s/m), rest
    position ``xe_hat`` (m). Outputs (3 each): ``x_r`` (m), ``xd_r`` (m/s), ``xdd_r`` (m/s^2),
    ``F_r`` (N, force on the tool), evaluated from the held plan at the context time; they
    depend on time and state only (no direct feedthrough).

    State: abstract state 0 holds the ``HeldPlan``; discrete state 0 holds
    ``[fallback_count, solve_count]``. A periodic unrestricted update (offset 0), an
    initialization event and a forced event (``CalcForcedUnrestrictedUpdate``) run the
    replanning.

    One MathematicalProgram (6N variables: knot positions and velocities of the three axes) is
    built once in the constructor; each period only the coefficients and bounds of its bindings
    are updated, and OSQP gets the previous plan shifted by the elapsed intervals as its
    initial guess (Drake passes it to OSQP as a primal warm start). With the Simulator, the
    initialization event and the periodic event at t = 0 both solve (two solves at t = 0).

    Cost (issue 9; ``analysis/bench_replanner.py``): the coefficients, the desired samples,
    the warm start, the plan integration and the plan sample are compiled kernels, each the
    equal of a numpy reference (:func:`program_coefficients`, ``evaluate_plan``...; for the
    desired samples ``DesiredTrajectory.samples_into``, equal to its ``position_samples`` /
    ``force_samples``; tier-2 tests);
    ``Solve`` fills one reused ``MathematicalProgramResult``; held plans are read-only and
    shared, not deep-copied, by Drake's state copies. What remains of a replan is Drake's
    ``Solve``: its parse and OSQP setup every call (Drake 1.51 keeps no workspace) and
    OSQP's iterations and polish. Measured and not taken: one QuadraticCost for the three axes,
    or the velocity bounds merged into the force rows (both slower to parse and set up); the
    velocity-only program (knot positions eliminated: OSQP 30 % faster, but with no active
    inequality OSQP skips the polish and the plan is then only within tolerance, up to 9 mm/s
    from the polished one); ``polishing`` off, another ``rho`` or ``check_termination``
    (plans up to 1.2e-2 m/s apart on seeded problems where the active set differs).

    Inputs read by the event: the measured state anchors the plan; ``Ke_hat``, ``De_hat`` below
    0 are clamped to 0. ``solve_time_stats()`` reports the instrumentation (``self.stats``,
    not simulation state).

    Fallback: when OSQP does not report success (infeasible bounds, iteration limit), the
    previous plan is kept (it is indexed by absolute time, so it continues shifted in time) if
    its horizon covers the next period; otherwise the plan becomes the desired trajectory
    (``x_r = x_d``, ``F_r = F_d``). Every fallback increments ``fallback_count``; the simulation
    never stops for it.
    """

    def __init__(self, config: ReplannerConfig, trajectory: DesiredTrajectory,
                 path: str = "replanner"):
        super().__init__()
        config.validate(path)
        if not isinstance(trajectory, DesiredTrajectory):
            raise ConfigError("trajectory", "must be a DesiredTrajectory")
        self._config = config
        self._trajectory = trajectory
        self._n = config.num_intervals
        self._period = float(config.period)
        self._mats = horizon_matrices(self._period, self._n)
        self._grams = scaled_grams(self._mats)
        self._Q = np.asarray(config.Q, dtype=float)
        self._R = np.asarray(config.R, dtype=float)
        self._xd_bounds = np.array([config.xd_min, config.xd_max], dtype=float)
        self._xdd_bounds = np.array([config.xdd_min, config.xdd_max], dtype=float)
        self._F_bounds = np.array([config.F_min, config.F_max], dtype=float)
        self._build_program()
        self.stats = SolveTimeStats()
        self._memo = None
        self._sample = np.zeros((4, 3))  # the memoised plan sample (_evaluate)

        self._position_port = self.DeclareVectorInputPort("tool_position", 3)
        self._velocity_port = self.DeclareVectorInputPort("tool_velocity", 3)
        self._Ke_port = self.DeclareVectorInputPort("Ke_hat", 3)
        self._De_port = self.DeclareVectorInputPort("De_hat", 3)
        self._xe_port = self.DeclareVectorInputPort("xe_hat", 3)
        # Optional (may stay unconnected): the estimator's push_sign (unilateral contact).
        self._push_port = self.DeclareVectorInputPort("push_sign", 3)
        # Optional: the target model's K_d diagonal (6), scheduling Q (position_weights).
        self._Kd_port = self.DeclareVectorInputPort("Kd", 6)

        self._plan_index = self.DeclareAbstractState(AbstractValue.Make(HeldPlan("desired")))
        self._counts_index = self.DeclareDiscreteState(2)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._replan)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._replan)
        self.DeclareForcedUnrestrictedUpdateEvent(self._replan)  # for one-step tests

        depends = {self.time_ticket(), self.abstract_state_ticket(self._plan_index)}
        self._output_ports = [
            self.DeclareVectorOutputPort(name, 3, self._make_output_calc(i),
                                         prerequisites_of_calc=depends)
            for i, name in enumerate(("x_r", "xd_r", "xdd_r", "F_r"))]

    # --- program ------------------------------------------------------------------------------

    def _build_program(self) -> None:
        """One program for the three axes, built once. Variables ``Y`` (6N), axis after axis,
        ``Y_i = ([x_1..x_N, v_1..v_N] - X_free) / col`` (:class:`ScaledGrams`): the deviation
        from the constant-velocity motion, in mm (positions) and mm per h (velocities), O(1).
        Per axis: a quadratic cost (H_i), the kinematics (homogeneous in Y: constant), the
        acceleration rows (constant) and the force rows; one linear cost holds all g_i and one
        bounding box the velocity bounds. The force-row matrix of an axis depends only on that
        axis' (K^_e, D^_e), H_i on (K^_e, D^_e, Q_i): each is rewritten only when those change
        (a coefficient update costs far more in the next Solve than a bound update: Drake
        rebuilds its sparse copies). Every period: the linear cost, the velocity bounds and the
        force-row bounds. The program is a solver workspace on the system, not simulation
        state: what it holds is a function of the current inputs alone, whether or not an
        update was skipped."""
        n, m, h = self._n, self._mats, self._period
        col, L = self._grams.col, LENGTH_SCALE
        prog = MathematicalProgram()
        Y = prog.NewContinuousVariables(6 * n, "Y")
        self._blocks = [slice(2 * n * i, 2 * n * (i + 1)) for i in range(3)]
        self._velocity_index = np.concatenate([np.arange(2 * n * i + n, 2 * n * (i + 1))
                                               for i in range(3)])
        self._box = prog.AddBoundingBoxConstraint(
            -np.ones(3 * n), np.ones(3 * n), Y[self._velocity_index]).evaluator()
        acc_lb = h * h * self._xdd_bounds[0] / L
        acc_ub = h * h * self._xdd_bounds[1] / L
        self._linear_cost = prog.AddLinearCost(np.zeros(6 * n), 0.0, Y).evaluator()
        self._costs = []
        self._written_KD = None  # (K, D) whose force rows are in the program
        self._written_KDQ = None  # (K, D, Q) whose H_i are in the program
        self._A_F = np.zeros((3 * n, 6 * n))  # the force rows, rewritten on K/D changes
        self._force_row_index = np.arange(3 * n)
        self._force_x_cols = np.concatenate([2 * n * i + np.arange(n) for i in range(3)])
        for i in range(3):
            self._A_F[n * i:n * (i + 1), 2 * n * i:2 * n * (i + 1)] = np.hstack(
                [np.eye(n), np.eye(n)])
        self._zeros = np.zeros(2 * n)
        self._no_push = np.zeros(3)
        self._no_push_held = np.zeros(3)  # read-only like a held plan's push_sign
        self._no_push_held.flags.writeable = False
        self._buffers = {"scale": np.ones(3), "hessians": np.zeros((3, 2 * n, 2 * n)),
                         "g": np.zeros(6 * n), "box_lb": np.zeros(3 * n),
                         "box_ub": np.zeros(3 * n), "force_k": np.zeros(3),
                         "force_d": np.zeros(3), "lb_F": np.zeros(3 * n),
                         "ub_F": np.zeros(3 * n), "guess": np.zeros(6 * n),
                         "x_d": np.zeros((3 * n, 3)), "F_d": np.zeros((3 * n, 3))}
        # Constant rows, one binding: per axis the kinematics (equalities, homogeneous in Y)
        # and h (dv_k+1 - dv_k) = h^2 a_k in mm (the acceleration bounds).
        constant = np.zeros((6 * n, 6 * n))
        constant_lb, constant_ub = np.zeros(6 * n), np.zeros(6 * n)
        for i, block in enumerate(self._blocks):
            Y_i = Y[block]
            self._costs.append(prog.AddQuadraticCost(np.eye(2 * n), np.zeros(2 * n), Y_i,
                                                     is_convex=True).evaluator())
            constant[2 * n * i:2 * n * i + n, block] = m.Dyn * col / L
            constant[2 * n * i + n:2 * n * (i + 1), block] = h * m.Acc * col / L
            constant_lb[2 * n * i + n:2 * n * (i + 1)] = acc_lb[i]
            constant_ub[2 * n * i + n:2 * n * (i + 1)] = acc_ub[i]
        prog.AddLinearConstraint(constant, constant_lb, constant_ub, Y)
        # Force rows of the three axes, one binding (block diagonal, 2 entries per row).
        self._force_rows = prog.AddLinearConstraint(self._A_F, -np.ones(3 * n), np.ones(3 * n),
                                                    Y).evaluator()
        self._prog = prog
        self._solver = OsqpSolver()
        self._result = MathematicalProgramResult()  # reused by every Solve (cheaper: 20 us)
        self._options = SolverOptions()
        sid = OsqpSolver.id()
        for name, value in (("eps_abs", float(self._config.eps_abs)),
                            ("eps_rel", float(self._config.eps_rel)),
                            ("max_iter", int(self._config.max_iter)),
                            ("polishing", int(bool(self._config.polish))),
                            ("check_termination", int(self._config.check_termination)),
                            ("adaptive_rho_interval", int(self._config.adaptive_rho_interval)),
                            ("scaling", int(self._config.scaling)),
                            ("rho", float(self._config.rho)),
                            ("verbose", 0)):
            self._options.SetOption(sid, name, value)

    def _update_program(self, t0, x0, v0, Ke, De, xe, push_sign=None, Q=None,
                        reference: bool = False) -> None:
        """Writes the coefficients and bounds of the program at ``t0`` (:func:`axis_qp` per
        axis, in the solver variables, vectorised); ``push_sign`` (3, or None): the unilateral
        force bounds of :func:`unilateral_force_bounds`; ``Q`` (3, or None = the configured
        Q): the position weights of (15), :func:`position_weights`. The coefficients come from
        the compiled :func:`_program_coefficients_kernel`, or with ``reference`` from the numpy
        :func:`program_coefficients` (the tests compare the two)."""
        m, n = self._mats, self._n
        Q = self._Q if Q is None else np.asarray(Q, dtype=float)
        times = t0 + m.t_quad
        buffers = self._buffers
        if reference:
            x_d = self._trajectory.position_samples(times)
            F_d = self._trajectory.force_samples(times)
        else:
            x_d, F_d = buffers["x_d"], buffers["F_d"]
            self._trajectory.samples_into(times, x_d, F_d)
        push = self._no_push if push_sign is None else np.asarray(push_sign, dtype=float)
        Ke, De = np.maximum(Ke, 0.0), np.maximum(De, 0.0)
        KD = (Ke[0], Ke[1], Ke[2], De[0], De[1], De[2])
        KDQ = KD + (Q[0], Q[1], Q[2])
        new_cost = KDQ != self._written_KDQ
        if reference:
            coefficients = program_coefficients(
                m, self._grams, x0, v0, x_d, F_d, Ke, De, xe, Q, self._R, self._xd_bounds,
                self._xdd_bounds, self._F_bounds, push, self._config.unilateral_reach)
            for name, value in coefficients.items():
                if new_cost or name not in ("scale", "hessians"):
                    buffers[name][...] = value
        else:
            grams = self._grams
            _program_coefficients_kernel(
                m.t_quad, m.t_knot, self._period, LENGTH_SCALE, grams.ExTW, grams.VxTW,
                grams.stacked, grams.diagonals, x0, v0, x_d, F_d, Ke, De, xe, Q, self._R,
                self._xd_bounds, self._xdd_bounds, self._F_bounds, push,
                float(self._config.unilateral_reach), new_cost, buffers["scale"],
                buffers["hessians"], buffers["g"], buffers["box_lb"], buffers["box_ub"],
                buffers["force_k"], buffers["force_d"], buffers["lb_F"], buffers["ub_F"])
        self._box.set_bounds(buffers["box_lb"], buffers["box_ub"])
        self._linear_cost.UpdateCoefficients(buffers["g"], 0.0)
        if new_cost:
            hessians, old = buffers["hessians"], self._written_KDQ
            for i in range(3):
                if old is None or KDQ[i] != old[i] or KDQ[3 + i] != old[3 + i] \
                        or KDQ[6 + i] != old[6 + i]:
                    self._costs[i].UpdateCoefficients(hessians[i], self._zeros, 0.0,
                                                      is_convex=True)
            self._written_KDQ = KDQ
        if KD != self._written_KD:
            rows, cols = self._force_row_index, self._force_x_cols
            self._A_F[rows, cols] = np.repeat(buffers["force_k"], n)
            self._A_F[rows, cols + n] = np.repeat(buffers["force_d"], n)
            self._force_rows.UpdateCoefficients(self._A_F, buffers["lb_F"], buffers["ub_F"])
            self._written_KD = KD
        else:
            self._force_rows.set_bounds(buffers["lb_F"], buffers["ub_F"])

    def solve(self, t0: float, x0, v0, Ke, De, xe, initial_guess=None, push_sign=None,
              Q=None):
        """Updates and solves the program at ``t0``; returns ``(success, v)`` with the knot
        velocities ``v`` = v_1..v_N (N, 3) (None on failure).

        ``initial_guess``: (N, 3) knot velocities (positions follow from the kinematics).
        Records the wall time and OSQP's times in ``self.stats``. Does not touch any Context
        (used by the update event, the tests and the benchmark)."""
        guess = None
        if initial_guess is not None:  # read-only, as a held plan's (one compiled variant)
            velocities = np.array(initial_guess, dtype=float)
            velocities.flags.writeable = False
            guess = (velocities, 0)
        return self._solve(t0, x0, v0, Ke, De, xe, guess, push_sign, Q)

    def _solve(self, t0, x0, v0, Ke, De, xe, guess, push_sign, Q):
        """:meth:`solve` with ``guess`` = None or ``(velocities, first)`` of
        :func:`_guess_kernel`."""
        start, start_cpu = time.perf_counter(), time.thread_time()
        n = self._n
        x0, v0 = np.asarray(x0, dtype=float), np.asarray(v0, dtype=float)
        self._update_program(t0, x0, v0, np.asarray(Ke, dtype=float),
                             np.asarray(De, dtype=float), np.asarray(xe, dtype=float),
                             push_sign, Q)
        Y0 = None
        if guess is not None:
            Y0 = self._buffers["guess"]
            col = self._grams.col
            _guess_kernel(guess[0], guess[1], v0, self._mats.Mx_knot, col[0], col[n], Y0)
        result = self._result
        self._solver.Solve(self._prog, Y0, self._options, result)
        wall, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
        self.stats.record(wall, result.get_solver_details(), cpu)
        if not result.is_success():
            return False, None
        Y = result.get_x_val().reshape(3, 2, n)  # [dx_x, dv_x, dx_y, dv_y, dx_z, dv_z] scaled
        # C order, as every other (N, 3) array: one compiled variant of _held_plan_kernel
        return True, v0 + np.ascontiguousarray(Y[:, 1, :].T) * self._grams.col[n]

    def _to_solver(self, dx, dv) -> np.ndarray:
        """Solver variables Y from deviations (N, 3) of knot positions and velocities."""
        col = self._grams.col
        return np.stack([dx.T / col[0], dv.T / col[self._n]], axis=1).ravel()

    # --- events and outputs -------------------------------------------------------------------

    def _replan(self, context, state) -> None:
        t0 = context.get_time()
        x0 = self._position_port.Eval(context)
        Ke, De, xe = (p.Eval(context) for p in (self._Ke_port, self._De_port, self._xe_port))
        previous = context.get_abstract_state(self._plan_index).get_value()
        v0, push, Q = self._event_inputs(
            self._evaluate_plan(previous, t0)[1], self._velocity_port.Eval(context),
            self._push_port.Eval(context) if self._push_port.HasValue(context) else None,
            self._trajectory.force(t0), Ke,
            self._Kd_port.Eval(context) if self._Kd_port.HasValue(context) else None)
        guess = None
        if previous.kind == "qp":  # _warm_start, compiled: the previous plan, shifted
            guess = (previous.v, max(int(round((t0 - previous.t0) / self._period)), 0) + 1)
        ok, v = self._solve(t0, x0, v0, Ke, De, xe, guess, push, Q)
        counts = context.get_discrete_state(self._counts_index).get_value().copy()
        if ok:
            plan = self._plan(t0, x0, v0, v, Ke, De, xe, push)
            counts[1] += 1
        else:
            counts[0] += 1
            keep = previous.kind == "qp" and previous.t_end >= t0 + self._period - 1e-12
            plan = previous if keep else HeldPlan("desired")
        state.get_mutable_abstract_state(self._plan_index).set_value(plan)
        state.get_mutable_discrete_state(self._counts_index).SetFromVector(counts)

    def _event_inputs(self, planned, measured, estimated_push, F_d, Ke, Kd, reference=False):
        """``(v0, push, Q)`` of a replan: the velocity anchor (:func:`anchor_velocity`), the
        unilateral push signs (:func:`unilateral_push_sign`; None when ``unilateral`` is off)
        and the position weights (:func:`position_weights`; None without the Kd input).
        Push signs only where an environment is estimated: in free space (K^_e = 0) the
        "force" of (16) is the prior damping's -D^_e x_r' (1e-3 N s/m), and a sign bound on it
        would forbid the reference from moving against the push direction (0.22 mm RMS
        free-space error instead of 0.01 mm on case1). Compiled
        (:func:`_event_inputs_kernel`), or with ``reference`` the numpy functions (tests)."""
        config = self._config
        if reference:
            v0 = anchor_velocity(config, np.array(planned, dtype=float), measured)
            push = None
            if config.unilateral:
                push = np.where(np.asarray(Ke) > 0.0,
                                unilateral_push_sign(estimated_push, F_d), 0.0)
            Q = None if Kd is None else position_weights(self._Q, Kd[:3], config.Q_stiffness)
            return v0, push, Q
        v0, push, Q = np.empty(3), np.empty(3), np.empty(3)
        _event_inputs_kernel(
            np.asarray(planned, dtype=float), np.asarray(measured, dtype=float),
            ANCHOR_VELOCITY_CHOICES.index(config.anchor_velocity),
            float(config.anchor_velocity_mismatch), estimated_push is not None,
            self._no_push if estimated_push is None else np.asarray(estimated_push, float),
            np.asarray(F_d, dtype=float), np.asarray(Ke, dtype=float), Kd is not None,
            self._no_push if Kd is None else np.asarray(Kd, dtype=float), self._Q,
            float(config.Q_stiffness), v0, push, Q)
        return v0, push if config.unilateral else None, None if Kd is None else Q

    def _warm_start(self, previous: HeldPlan, t0: float):
        """Previous knot velocities shifted by the intervals elapsed (last one repeated)."""
        if previous.kind != "qp":
            return None
        shift = max(int(round((t0 - previous.t0) / self._period)), 0)
        v = previous.v[1:]
        n = v.shape[0]
        return np.vstack([v[min(shift, n):], np.repeat(v[-1:], min(shift, n), axis=0)])

    def _plan(self, t0, x0, v0, v, Ke, De, xe, push) -> HeldPlan:
        """:func:`plan_from_accelerations` of :func:`accelerations_from_velocities`, the
        integration compiled (:func:`_held_plan_kernel`; tests: equal to the numpy pair)."""
        n = self._n
        block = np.empty((3 * n + 6, 3))
        _held_plan_kernel(self._period, np.asarray(x0, dtype=float), v0, v,
                          np.asarray(Ke, dtype=float), np.asarray(De, dtype=float),
                          np.asarray(xe, dtype=float),
                          self._no_push if push is None else np.asarray(push, dtype=float),
                          block)
        block.flags.writeable = False  # shared, never copied (HeldPlan.__deepcopy__): views
        return HeldPlan("qp", float(t0), self._period, block[0:n + 1], block[n + 1:2 * n + 2],
                        block[2 * n + 2:3 * n + 2], block[3 * n + 2], block[3 * n + 3],
                        block[3 * n + 4], None if push is None else block[3 * n + 5])

    def _evaluate_plan(self, plan: HeldPlan, t: float) -> np.ndarray:
        """:func:`evaluate_plan` as one (4, 3) array (rows x_r, x_r', x_r'', F_r), compiled:
        :func:`_evaluate_plan_kernel` for a ``"qp"`` plan, ``DesiredTrajectory.sample_into``
        (the numbers of ``motion`` and ``force``) for the desired one. The array is this
        system's scratch buffer: read it (or copy it) before the next evaluation."""
        out = self._sample
        self._memo = None  # the buffer is about to change
        if plan.kind == "qp":
            push = plan.push_sign
            _evaluate_plan_kernel(t, plan.t0, plan.h, plan.x, plan.v, plan.a, plan.K_e, plan.D_e,
                                  plan.x_e, self._no_push_held if push is None else push,
                                  push is not None, out)
        else:
            self._trajectory.sample_into(t, out)
        return out

    def _evaluate(self, context):
        """The plan sample at the context time (:meth:`_evaluate_plan`), memoised on (plan
        object, time) so the four outputs of one step cost one evaluation. The memo is a pure
        function of its key (the plan is immutable and held by the memo, so its identity cannot
        be reused): not state."""
        plan = context.get_abstract_state(self._plan_index).get_value()
        t = context.get_time()
        memo = self._memo
        if memo is not None and memo[0] is plan and memo[1] == t:
            return self._sample
        value = self._evaluate_plan(plan, t)
        self._memo = (plan, t)
        return value

    def _make_output_calc(self, which: int):
        def calc(context, output: BasicVector) -> None:
            output.SetFromVector(self._evaluate(context)[which])
        return calc

    # --- accessors ----------------------------------------------------------------------------

    def get_plan(self, context) -> HeldPlan:
        """The plan held in ``context`` (this system's context)."""
        return context.get_abstract_state(self._plan_index).get_value()

    def get_fallback_count(self, context) -> int:
        """Number of replans that took the fallback path."""
        return int(context.get_discrete_state(self._counts_index).get_value()[0])

    def get_solve_count(self, context) -> int:
        """Number of successful replans."""
        return int(context.get_discrete_state(self._counts_index).get_value()[1])

    def run_metrics(self, context) -> dict:
        """Counters and solve times for run.json (``metrics.run_metrics`` looks for this)."""
        return {"solve_count": self.get_solve_count(context),
                "fallback_count": self.get_fallback_count(context),
                "solve_time": self.solve_time_stats()}

    def solve_time_stats(self) -> dict:
        """Median / p99 / count of wall and OSQP times (s) of every solve so far (run.json)."""
        return self.stats.summary()

    @property
    def horizon(self) -> HorizonMatrices:
        return self._mats

    @property
    def config(self) -> ReplannerConfig:
        return self._config
