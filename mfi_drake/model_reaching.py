"""Robust model-reaching torque law (DIGEST section 8, eqs. 20, 25-30, Theorem 2).

Task coordinates are 6-D, translation first: ``x = [p_WT; orientation]`` of the tool point T
(frame ``tool_tip``), ``x' = J q'`` with ``J`` the geometric Jacobian ``[J_v; J_w]`` in W. The
orientation error is the axis-angle vector of ``R_WT R_d^T`` (on SO(3), Remark 1) and its rate is
the angular velocity ``w_WT`` (``R_d`` is fixed, the derivative of the log map is taken as the
identity: exact for small errors).

Per 1 ms step (all in W):

    e_pr  = [p - x_r; log(R R_d^T)],   e_pr' = [v - x_r'; w],   e_fr = [F_ext - F_r; M_ext]
    s     = e_pr' + F1 e_pr + F2 z                                               (20)
    x'_eq = [x_r'; 0] - F1 e_pr - F2 z,  x''_eq = [x_r''; 0] - F1 e_pr' - F2 z'  (26)
    d     = min(d_max, delta_MO |x''_eq| + delta_CO |x'_eq| + delta_GO + delta_F + epsilon)  (27)
    q'_eq = J+ x'_eq,  q''_eq = J+ (x''_eq - J' q'_eq)                          (30)
    tau   = M^ q''_eq + C^(q,q') q'_eq + G^ + tau^_f - J^T [F_ext; M_ext]
            - J^T (K_s s + d W s / max(|s|, phi)) + (I - J^T J+^T) tau_0           (30)

Sign. ``F_ext`` is the force ON the tool (CONTRIBUTING.md), so the plant reads
``M q'' + C q' + G + tau_f = tau + J^T F_ext`` and the law carries ``-F_ext``, i.e.
``T = M^_O x''_eq + C^_O x'_eq + G^_O + F^_f - F_ext - K_s s - d sat(s)`` (25); the paper prints
``+F_ext`` with its opposite convention. With the exact model and a non-redundant arm the
closed loop is ``M_O s' + C_O s = -K_s s - d W sat(s)`` and ``V = 1/2 s^T M_O s`` obeys
Theorem 2 (29). On the 7-DOF Panda the null-space velocity and the projected posture torque
(``(I - J^T J+^T)`` is not dynamically consistent) couple into ``s`` through ``J M^-1``; with
small null-space gains the effect is small (tests/test_model_reaching.py checks (29) on the
simulated arm, with ``M_O = (J M^-1 J^T)^-1``).

Choices the paper leaves open (physically consistent readings):

* ``C^(q, q') q'_eq``: Drake's bias term ``c(u) = C(q, u) u`` is a quadratic form whose symmetric
  bilinear form is the Christoffel ``C`` (the one with ``M' - 2C`` skew, Property 2), so by
  polarisation ``C(q, q') q'_eq = c((q' + q'_eq)/2) - c((q' - q'_eq)/2)`` exactly. We compute
  ``M^ q''_eq + C^ q'_eq = ID(q, (q'+q'_eq)/2, q''_eq) - c((q'-q'_eq)/2)`` with ``ID`` Drake's
  inverse dynamics without force elements: two O(n) evaluations, no mass matrix.
* ``J' q'_eq``: ``J'`` is the time derivative along the actual motion, ``J'(q, q')``, applied to
  ``q'_eq`` (the exact inverse of ``x'_eq = J q'_eq`` differentiated in time). With
  ``jdot_correction`` (default) the compiled path takes ``J'(q, q')`` exactly, analytically,
  from :func:`chain_dynamics.kinematics`. Drake gives only ``J' q'``
  (``CalcBiasSpatialAcceleration``), so the plant path (reference and fallback) takes it from
  a forward difference of ``J`` along ``q'`` (step ``1e-6 / max(|q'|, 1)`` s, relative error
  ~1e-6 of that term, one extra Jacobian): the same quantity, which the compiled path computes
  exactly (its torques differ from the difference's by ~1e-8 N m). Without the correction
  ``J' q'_eq ~ J' q'`` (Drake's bias acceleration, or ``J' q'`` exactly), an error
  ``J' (q' - q'_eq)`` that vanishes only on ``s = 0`` with no null-space motion.
* ``J+`` is the damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1`` with
  ``lambda^2 = (1 - (sigma_min/sigma_threshold)^2) lambda_max^2`` below the threshold, else 0.
* Robust term: ``s/|s|`` is replaced by ``s / max(|s|, phi)`` (boundary layer ``phi``; ``phi = 0``
  is the pure sign law, with ``sat(0) = 0``); the 6-D ``s`` mixes m/s and rad/s, so the term is
  weighted per axis by ``W = diag(robust_axis_scale)`` (Theorem 2's ``d`` then reads
  ``d min(W)``). Inside the layer the term is a linear damping of gain ``d W / phi``.
* Null space: ``tau_0 = -K_null (q - q_null) - D_null q'`` through ``I - J^T J+^T``.
* Safety (as libfranka does): a non-finite torque is never commanded (the previous torque is
  held and counted in the state); then the torque-rate limit ``|tau_k - tau_{k-1}| <=
  tau_rate_max period`` and the torque limits ``|tau| <= tau_max`` are applied.
* The commanded torque is discrete state (zero-order hold): the plant sees the torque computed at
  the previous sample, a one-sample delay as on the real robot. An initialization event sets it
  to the model's gravity torque ``G^(q_0)`` (the robot starts holding itself) and, with
  ``orientation_reference = "initial"``, latches ``R_d`` from the initial pose.

Implementation (issue 9: the step must cost tens of microseconds). When the model is a serial
chain of 7 revolute joints whose only force element is gravity (any Panda model here), the
1 kHz path is compiled (numba, :mod:`mfi_drake.robot.chain_dynamics` for the kinematics and the
RNEA): ``_motion_errors`` (pose, J, J', e_pr, e_pr') and ``_torque_law`` (everything from
(20) to the limits, with its own 6x6 Cholesky for ``J+``). The plain implementation stays as
the reference: the pure functions above and :meth:`compute_torque_reference` (Drake's
kinematics and inverse dynamics), which is also the path for any other 7-DOF model; tests
check the two agree to 1e-10 of the torque. The kernels hand two rare cases back to the
reference functions: an orientation error within 1e-3 rad of pi and a damped pseudo-inverse
(both exact). Per context, one ``motion`` cache entry (kinematics and e_pr, e_pr', s at the
state, references and z) serves the outputs e_pr, errors and the update (and s on the plant
path; on the compiled path s fills its own scratch, ``_calc_s``); the kinematics are kept when
the state has not changed (the loggers' evaluation at the end of a step sees the state of that
step's update). The ``errors`` output ``[e_pr; e_pr'; e_fr]`` feeds the compensator through a
C++ demultiplexer (:func:`unified.ConnectCompensatorLoop`).
"""

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ForceElementIndex, JacobianWrtVariable, MultibodyForces
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mfi_drake._jit import njit
from mfi_drake.errors import (
    check_diagonal,
    check_finite,
    check_interval,
    check_positive,
    check_vector,
    require,
)
from mfi_drake.robot import panda, panda_data

__all__ = [
    "ModelReachingConfig",
    "RobustModelReachingController",
    "apply_torque_limits",
    "damped_pseudo_inverse",
    "robust_gain",
    "rotation_error",
    "saturated_direction",
]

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

try:  # the compiled chain kinematics and dynamics (the plant path is the fallback)
    from mfi_drake.robot import chain_dynamics as _chain
except ImportError:  # pragma: no cover - a checkout without it
    _chain = None


@dataclass
class ModelReachingConfig:
    """Gains and limits of the robust model-reaching law (25)-(30); paper values where given."""

    K_s: list[float] = field(default_factory=lambda: [15.0, 15.0, 15.0, 15.0, 15.0, 1.0])
    """Reaching gain K_s (N s/m; N m s/rad), positive definite. The paper uses 15 I. About world
    z (the tool axis when it points down) our model's task inertia is only ~0.005 kg m^2 (link 7
    and tool, no rotor inertia in the URDF), and 15 N m s/rad there gives
    K_s T_s / M_O ~ 3 > 1 at 1 kHz with the one-sample torque delay: a limit cycle held only by
    the torque-rate limit. Hence 1 on that axis (K_s T_s / M_O ~ 0.2)."""
    F1: list[float] = field(default_factory=lambda: [0.1] * 6)
    """F1 of (20) (1/s); must equal the compensator's."""
    F2: list[float] = field(default_factory=lambda: [10.0] * 6)
    """F2 of (20) (1/s), non-singular; must equal the compensator's."""
    delta_MO: float = 0.5
    """Bound of the task inertia error |M^_O - M_O| (kg), eq. (27)."""
    delta_CO: float = 0.5
    """Bound of the Coriolis error |C^_O - C_O| (kg/s), eq. (27)."""
    delta_GO: float = 2.0
    """Bound of the gravity error |G^_O - G_O| (N), eq. (27)."""
    delta_F: float = 1.0
    """Bound of friction error plus disturbance |F^_f - F_f| + |F~| (N), eq. (27)."""
    epsilon: float = 0.5
    """Margin epsilon of (27) (N)."""
    d_max: float = 10.0
    """Cap on the robust gain d (N)."""
    robust_axis_scale: list[float] = field(
        default_factory=lambda: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01])
    """Per-axis weight W of the robust term (1; m for rotation: N -> N m)."""
    boundary_layer: float = 0.02
    """Boundary-layer width phi (|s| units, m/s); 0 = pure sign law."""
    controller_model: str = "RL"
    """Inertial set of the controller's model: "RL" (estimated) or "G" (the exact one)."""
    mass_scale: float = 1.0
    """Factor on every link's mass and inertia of the controller's model (model error, eq. 7)."""
    friction_compensation: bool = False
    """Add the [G] joint friction model tau^_f(q') to the torque. Only with a plant that has
    friction (station ``joint_friction``): against a frictionless plant the model's slope at
    q' = 0 (up to ~1.5 N m s/rad on joint 7) acts as negative damping."""
    jdot_correction: bool = True
    """Use J'(q,q') q'_eq instead of J' q' in q''_eq (exact on the compiled path, a forward
    difference of J on the plant path: module docstring)."""
    orientation_reference: str = "tool_down"
    """"tool_down": R_d = RollPitchYaw(pi, 0, tool_down_yaw); "initial": the initial pose."""
    tool_down_yaw: float = -np.pi / 4
    """Yaw of the tool-down reference (rad); -pi/4 is the tool orientation at Q_HOME."""
    K_null: list[float] = field(default_factory=lambda: [10.0] * 7)
    """Null-space posture stiffness (N m/rad)."""
    D_null: list[float] = field(default_factory=lambda: [2.0] * 7)
    """Null-space joint damping (N m s/rad)."""
    q_null: list[float] = field(default_factory=lambda: panda.Q_HOME.tolist())
    """Null-space posture (rad)."""
    sigma_threshold: float = 0.05
    """Smallest singular value of J below which damping starts (m/rad, mixed units)."""
    lambda_damping: float = 0.05
    """Largest damping lambda of the pseudo-inverse (at sigma_min = 0)."""
    tau_max: list[float] = field(default_factory=lambda: panda.TAU_MAX.tolist())
    """Joint torque limits (N m), PANDA_FACTS section 2."""
    tau_rate_max: float = panda.TAU_RATE_MAX
    """Torque-rate limit (N m/s)."""
    joint_speed_limit: float = 0.6
    """Joint-speed guard: above this fraction of the Panda's V_MAX a joint gets extra damping
    (a safety layer the paper leaves out: near a singularity eq. 30 asks for more joint speed
    than the arm has, and nothing else bounds it). 0 disables the guard."""
    joint_speed_damping: list[float] = field(
        default_factory=lambda: [40.0, 40.0, 40.0, 40.0, 10.0, 10.0, 10.0])
    """Damping of the guard (N m s/rad) on the speed in excess of the limit."""
    period: float = 0.001
    """Control period (s)."""

    def validate(self, path: str = "model_reaching") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        check_diagonal(self.K_s, f"{path}.K_s", 6, sign="positive")
        check_diagonal(self.F1, f"{path}.F1", 6, sign="any")
        check_diagonal(self.F2, f"{path}.F2", 6, sign="nonzero")
        for name in ("delta_MO", "delta_CO", "delta_GO", "delta_F", "epsilon", "d_max",
                     "boundary_layer", "lambda_damping"):
            check_positive(getattr(self, name), f"{path}.{name}", allow_zero=True)
        check_diagonal(self.robust_axis_scale, f"{path}.robust_axis_scale", 6,
                       sign="nonnegative")
        require(self.controller_model in panda.INERTIAL_SETS, f"{path}.controller_model",
                f"must be one of {list(panda.INERTIAL_SETS)} (got {self.controller_model!r})")
        require(0.1 <= check_positive(self.mass_scale, f"{path}.mass_scale") <= 10.0,
                f"{path}.mass_scale", f"must be in [0.1, 10] (got {self.mass_scale:g})")
        for name in ("friction_compensation", "jdot_correction"):
            require(isinstance(getattr(self, name), bool), f"{path}.{name}", "must be a bool")
        require(self.orientation_reference in ("tool_down", "initial"),
                f"{path}.orientation_reference",
                f"must be 'tool_down' or 'initial' (got {self.orientation_reference!r})")
        check_finite(self.tool_down_yaw, f"{path}.tool_down_yaw")
        check_diagonal(self.K_null, f"{path}.K_null", 7, sign="nonnegative")
        check_diagonal(self.D_null, f"{path}.D_null", 7, sign="nonnegative")
        q_null = check_vector(self.q_null, f"{path}.q_null", 7)
        require(bool(np.all(q_null >= panda.Q_MIN) and np.all(q_null <= panda.Q_MAX)),
                f"{path}.q_null", "must lie within the joint limits Q_MIN..Q_MAX")
        check_positive(self.sigma_threshold, f"{path}.sigma_threshold")
        tau_max = check_diagonal(self.tau_max, f"{path}.tau_max", 7, sign="positive")
        require(bool(np.all(tau_max <= panda.TAU_MAX)), f"{path}.tau_max",
                f"must not exceed the Panda's limits {panda.TAU_MAX.tolist()}")
        check_positive(self.tau_rate_max, f"{path}.tau_rate_max")
        check_interval(self.joint_speed_limit, f"{path}.joint_speed_limit", 0.0, 1.0)
        check_diagonal(self.joint_speed_damping, f"{path}.joint_speed_damping", 7,
                       sign="nonnegative")
        check_positive(self.period, f"{path}.period")


# -- pure math ---------------------------------------------------------------------------------
def joint_speed_guard(v: np.ndarray, v_limit: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """Damping torque on the joint speed in excess of ``v_limit``: ``-D (v - clip(v))``.

    Zero while every ``|v_i| <= v_limit_i``; it opposes only the excess, so it never acts in
    normal operation and bounds the energy that a singular task direction can pump in.
    """
    excess = v - np.minimum(np.maximum(v, -v_limit), v_limit)  # np.clip, without its wrappers
    return -damping * excess


def rotation_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad, in W) of ``R R_d^T``: the SO(3) orientation error (Remark 1)."""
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


def _norm(x: np.ndarray) -> float:
    return math.sqrt(float(x @ x))


def robust_gain(xdd_eq: np.ndarray, xd_eq: np.ndarray, delta_MO: float, delta_CO: float,
                delta_GO: float, delta_F: float, epsilon: float, d_max: float) -> float:
    """Eq. (27) at equality, capped: ``min(d_max, dMO |x''_eq| + dCO |x'_eq| + dGO + dF + eps)``."""
    d = delta_MO * _norm(xdd_eq) + delta_CO * _norm(xd_eq) + delta_GO + delta_F + epsilon
    return min(d, d_max)


def saturated_direction(s: np.ndarray, phi: float) -> np.ndarray:
    """``s / max(|s|, phi)``: the boundary-layer version of ``s/|s|`` (0 at s = 0 when phi = 0)."""
    denominator = max(_norm(s), phi)
    if denominator == 0.0:
        return np.zeros_like(s)
    return s / denominator


def apply_torque_limits(tau: np.ndarray, tau_previous: np.ndarray, tau_max: np.ndarray,
                        max_step: float) -> np.ndarray:
    """Torque-rate limit ``|tau - tau_previous| <= max_step``, then ``|tau| <= tau_max``."""
    tau = np.minimum(np.maximum(tau, tau_previous - max_step), tau_previous + max_step)
    return np.minimum(np.maximum(tau, -tau_max), tau_max)


class _Friction:
    """[G] joint friction, same formula as :func:`panda.joint_friction_torque`, with its
    coefficients converted to arrays once (the per-step cost matters at 1 kHz)."""

    def __init__(self):
        self.phi1 = np.asarray(panda_data.FRICTION_PHI1, float)
        self.phi2 = np.asarray(panda_data.FRICTION_PHI2, float)
        self.phi3 = np.asarray(panda_data.FRICTION_PHI3, float)
        self.offset = self.phi1 / (1.0 + np.exp(-self.phi2 * self.phi3))

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return self.phi1 / (1.0 + np.exp(-self.phi2 * (v + self.phi3))) - self.offset



# -- compiled kernels (the 1 kHz path) ---------------------------------------------------------
# The same equations as the pure functions above and as the plant-based reference
# ``RobustModelReachingController.compute_torque_reference``, in two compiled calls per step:
# ``_motion_errors`` (kinematics, e_pr, e_pr') and ``_torque_law`` (eqs. 20, 26, 27, 30, the null
# space, the speed guard and the limits). They take preallocated float64 C-contiguous arrays
# and the chain's arrays (:mod:`mfi_drake.robot.chain_dynamics`); the gains travel in one vector P
# laid out by the offsets below (see ``_gain_vector``). Cases the kernels hand back to the
# reference functions (return codes): the orientation error near pi (``rotation_error`` takes
# the axis from Drake's robust conversion) and a pseudo-inverse whose fast bound does not clear
# the threshold (``damped_pseudo_inverse``'s eigen-decomposition): both rare, both exact.
_P_F1, _P_F2, _P_KS, _P_W = 0, 6, 12, 18
_P_KNULL, _P_DNULL, _P_QNULL, _P_TAUMAX, _P_VLIM, _P_VDAMP = 24, 31, 38, 45, 52, 59
_P_PHI1, _P_PHI2, _P_PHI3, _P_FOFF = 66, 73, 80, 87
(_P_DMO, _P_DCO, _P_DGO, _P_DF, _P_EPS, _P_DMAX, _P_PHI, _P_THRSQ, _P_MAXSTEP, _P_JDOT,
 _P_FRICTION, _P_GUARD) = range(94, 106)
_P_SIZE = 106
_OK, _NEEDS_REFERENCE, _NONFINITE = 0, 1, 2
# The kernels take the chain's arrays packed in one vector (``_pack_chain``) and the motion
# entry's buffers as one vector (``_Motion.buf``): fewer arguments, less call overhead.
_M_Q, _M_V, _M_KEY, _M_R, _M_P, _M_J, _M_JDOT, _M_VEL = 0, 7, 14, 28, 37, 40, 82, 124
_M_XDR, _M_EPR, _M_EPRD, _M_S, _M_Z, _M_SIZE = 130, 133, 139, 145, 151, 157
_CHAIN_SHAPES = ((7, 3, 3), (7, 3), (7, 3), (7,), (7, 3), (7, 3, 3), (3, 3), (3,), (3,))
_CHAIN_SIZE = 211


def _pack_chain(arrays) -> np.ndarray:
    """``SerialChain.arrays`` (7 joints) as one float64 vector, in the order of
    :func:`_chain_views`."""
    assert tuple(a.shape for a in arrays) == _CHAIN_SHAPES
    return np.ascontiguousarray(np.concatenate([np.ravel(a) for a in arrays]), dtype=float)


@njit
def _chain_views(CH):
    """The chain's arrays (joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p,
    gravity) as views of the packed vector."""
    return (CH[0:63].reshape((7, 3, 3)), CH[63:84].reshape((7, 3)),
            CH[84:105].reshape((7, 3)), CH[105:112],
            CH[112:133].reshape((7, 3)), CH[133:196].reshape((7, 3, 3)),
            CH[196:205].reshape((3, 3)), CH[205:208],
            CH[208:211])


@njit
def _motion_views(M):
    """(key, q, v, R_WT, p_WT, J, Jdot, V, xd_r, e_pr, e_pr_dot, s, z) as views of M."""
    return (M[_M_KEY:_M_KEY + 14], M[_M_Q:_M_Q + 7],
            M[_M_V:_M_V + 7], M[_M_R:_M_R + 9].reshape((3, 3)),
            M[_M_P:_M_P + 3], M[_M_J:_M_J + 42].reshape((6, 7)),
            M[_M_JDOT:_M_JDOT + 42].reshape((6, 7)), M[_M_VEL:_M_VEL + 6],
            M[_M_XDR:_M_XDR + 3], M[_M_EPR:_M_EPR + 6],
            M[_M_EPRD:_M_EPRD + 6], M[_M_S:_M_S + 6],
            M[_M_Z:_M_Z + 6])


if _chain is not None:
    _chain_kinematics = _chain.kinematics
    _chain_inverse_dynamics = _chain.inverse_dynamics


@njit
def _motion_errors(x, x_r, xd_r, z, R_d, P, CH, M):
    """Kinematics at the state ``x`` (q, v, xd_r and z copied out), ``e_pr``, ``e_pr'`` (module
    docstring) and ``s`` (20). The kinematics are kept when ``x`` equals ``key`` (the state
    they were computed at; NaN: none), as at the loggers' evaluation, which sees the state of
    the last update. Returns _NEEDS_REFERENCE when the orientation error is within 1e-3 rad of
    pi (``e_pr[3:]`` and ``s`` are then left to :func:`rotation_error` and the caller), else
    _OK. ``CH``: the packed chain; ``M``: the motion buffers (``_Motion``), filled here."""
    joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p, gravity = _chain_views(CH)
    key, q, v, R_WT, p_WT, J, Jdot, V, xd_r_copy, e_pr, e_pr_dot, s, z_copy = _motion_views(M)
    same = True
    for i in range(14):
        if not x[i] == key[i]:
            same = False
            key[i] = x[i]
    if not same:
        for i in range(7):
            q[i] = x[i]
            v[i] = x[7 + i]
        _chain_kinematics(q, v, joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p,
                          gravity, R_WT, p_WT, J, Jdot, V)
    for i in range(3):
        e_pr[i] = p_WT[i] - x_r[i]
        e_pr_dot[i] = V[i] - xd_r[i]
        e_pr_dot[3 + i] = V[3 + i]
        xd_r_copy[i] = xd_r[i]
    # rotation_error(R_WT, R_d): Re = R_WT R_d^T, R_d row-major (9,)
    Re = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            Re[r, c] = (R_WT[r, 0] * R_d[3 * c] + R_WT[r, 1] * R_d[3 * c + 1]
                        + R_WT[r, 2] * R_d[3 * c + 2])
    cos_angle = 0.5 * (Re[0, 0] + Re[1, 1] + Re[2, 2] - 1.0)
    if cos_angle > 1.0:
        cos_angle = 1.0
    elif cos_angle < -1.0:
        cos_angle = -1.0
    wx, wy, wz = Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]
    angle = math.acos(cos_angle) if math.isfinite(cos_angle) else math.nan
    if angle < 1e-6:
        k = 0.5
    elif angle > math.pi - 1e-3:
        for i in range(6):
            z_copy[i] = z[i]
        return _NEEDS_REFERENCE  # the caller completes e_pr[3:] and s
    else:
        k = 0.5 * angle / math.sin(angle)
    e_pr[3] = k * wx
    e_pr[4] = k * wy
    e_pr[5] = k * wz
    for i in range(6):
        s[i] = e_pr_dot[i] + P[_P_F1 + i] * e_pr[i] + P[_P_F2 + i] * z[i]
        z_copy[i] = z[i]
    return _OK


@njit
def _fast_pseudo_inverse(J, thr_sq, J_pinv):
    """``damped_pseudo_inverse``'s fast path: ``J^T (J J^T)^-1`` by a Cholesky factorisation
    of ``A = J J^T`` when ``1 / |A^-1|_F >= thr_sq`` (then lambda = 0). Returns False (J_pinv
    unspecified) when A is not numerically positive definite or the bound does not clear."""
    A = np.empty((6, 6))
    for i in range(6):
        for j in range(i + 1):
            acc = 0.0
            for k in range(7):
                acc += J[i, k] * J[j, k]
            A[i, j] = acc
            A[j, i] = acc
    L = np.zeros((6, 6))                       # A = L L^T
    for j in range(6):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:                      # also catches NaN
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, 6):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    Li = np.zeros((6, 6))                      # L^-1 (lower triangular)
    for j in range(6):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, 6):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * Li[k, j]
            Li[i, j] = acc / L[i, i]
    A_inv = np.empty((6, 6))                   # A^-1 = L^-T L^-1
    norm_sq = 0.0
    for i in range(6):
        for j in range(i + 1):
            acc = 0.0
            for k in range(i, 6):
                acc += Li[k, i] * Li[k, j]
            A_inv[i, j] = acc
            A_inv[j, i] = acc
            norm_sq += acc * acc if i == j else 2.0 * acc * acc
    if not (math.isfinite(norm_sq) and 1.0 / math.sqrt(norm_sq) >= thr_sq):
        return False
    for r in range(7):
        for c in range(6):
            acc = 0.0
            for k in range(6):
                acc += J[k, r] * A_inv[k, c]
            J_pinv[r, c] = acc
    return True


@njit
def _torque_law(M, xdd_r, F_ext, M_ext, z_dot, P, CH, J_pinv, pinv_given, tau_previous,
                limit, tau_raw, tau_out):
    """Eq. (30) with the robust term (27), null space and speed guard into ``tau_raw``; with
    ``limit``, and when ``tau_raw`` is finite, the rate and torque limits into ``tau_out``.

    ``J_pinv`` is computed here (fast path) unless ``pinv_given``. Returns _OK,
    _NEEDS_REFERENCE (the pseudo-inverse needs the reference's eigen-decomposition: nothing
    else done) or _NONFINITE (``tau_raw`` or the state not finite: ``tau_out`` untouched).
    ``M``: the motion buffers (state, kinematics, errors, z: ``_Motion``); ``CH``: the chain."""
    joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p, gravity = _chain_views(CH)
    (_key, q, v, _R_WT, _p_WT, J, Jdot, _V, xd_r, e_pr, e_pr_dot, _s,
     z) = _motion_views(M)
    state_sum = 0.0
    for i in range(7):
        state_sum += q[i] + v[i]
    if not math.isfinite(state_sum):
        for i in range(7):
            tau_raw[i] = math.nan
        return _NONFINITE
    if not pinv_given and not _fast_pseudo_inverse(J, P[_P_THRSQ], J_pinv):
        return _NEEDS_REFERENCE
    s = np.empty(6)
    xd_eq = np.empty(6)
    xdd_eq = np.empty(6)
    for i in range(6):                                                      # (20), (26)
        F1, F2 = P[_P_F1 + i], P[_P_F2 + i]
        F2z = F2 * z[i]
        s[i] = e_pr_dot[i] + F1 * e_pr[i] + F2z
        xd_eq[i] = -F1 * e_pr[i] - F2z
        xdd_eq[i] = -F1 * e_pr_dot[i] - F2 * z_dot[i]
    for i in range(3):
        xd_eq[i] += xd_r[i]
        xdd_eq[i] += xdd_r[i]
    qd_eq = np.empty(7)
    for r in range(7):
        acc = 0.0
        for c in range(6):
            acc += J_pinv[r, c] * xd_eq[c]
        qd_eq[r] = acc
    w = qd_eq if P[_P_JDOT] != 0.0 else v            # J'(q, q') q'_eq exactly, or J' q'
    rhs = np.empty(6)
    for r in range(6):
        acc = 0.0
        for c in range(7):
            acc += Jdot[r, c] * w[c]
        rhs[r] = xdd_eq[r] - acc
    qdd_eq = np.empty(7)
    for r in range(7):                                                      # (30)
        acc = 0.0
        for c in range(6):
            acc += J_pinv[r, c] * rhs[c]
        qdd_eq[r] = acc
    # M^ q''_eq + C^(q, q') q'_eq + G^ by polarisation (module docstring): two RNEA calls.
    # One call site for both (half the compile time): pass 0 is ID(q, (q'+q'_eq)/2, q''_eq)
    # with gravity into tau_raw, pass 1 the bias c((q'-q'_eq)/2) into ``bias``.
    u = np.empty(7)
    bias = np.empty(7)
    zero = np.zeros(7)
    for k in range(2):
        sign = 1.0 if k == 0 else -1.0
        for i in range(7):
            u[i] = 0.5 * (v[i] + sign * qd_eq[i])
        _chain_inverse_dynamics(q, u, qdd_eq if k == 0 else zero, k == 0, joint_R, joint_p,
                                axis, mass, com, inertia, tool_R, tool_p, gravity,
                                tau_raw if k == 0 else bias)
    for i in range(7):
        tau_raw[i] -= bias[i]
    if P[_P_FRICTION] != 0.0:                                   # tau^_f(q'), [G] friction
        for i in range(7):
            tau_raw[i] += (P[_P_PHI1 + i] / (1.0 + math.exp(-P[_P_PHI2 + i]
                                                           * (v[i] + P[_P_PHI3 + i])))
                           - P[_P_FOFF + i])
    n_xdd = 0.0
    n_xd = 0.0
    n_s = 0.0
    for i in range(6):
        n_xdd += xdd_eq[i] * xdd_eq[i]
        n_xd += xd_eq[i] * xd_eq[i]
        n_s += s[i] * s[i]
    d = (P[_P_DMO] * math.sqrt(n_xdd) + P[_P_DCO] * math.sqrt(n_xd) + P[_P_DGO] + P[_P_DF]
         + P[_P_EPS])                                                       # (27)
    if P[_P_DMAX] < d:
        d = P[_P_DMAX]
    n_s = math.sqrt(n_s)
    denominator = P[_P_PHI] if P[_P_PHI] > n_s else n_s   # max(|s|, phi), NaN kept
    task = np.empty(6)
    for i in range(6):
        sat = 0.0 if denominator == 0.0 else s[i] / denominator
        task[i] = P[_P_KS + i] * s[i] + (d * P[_P_W + i]) * sat
    for i in range(3):
        task[i] += F_ext[i]
        task[3 + i] += M_ext[i]
    tau_0 = np.empty(7)
    for i in range(7):
        tau_0[i] = -P[_P_KNULL + i] * (q[i] - P[_P_QNULL + i]) - P[_P_DNULL + i] * v[i]
    for c in range(6):                         # task + J+^T tau_0
        acc = 0.0
        for r in range(7):
            acc += J_pinv[r, c] * tau_0[r]
        task[c] += acc
    total = 0.0
    for r in range(7):                         # tau_0 - J^T (task + J+^T tau_0), the guard
        acc = 0.0
        for c in range(6):
            acc += J[c, r] * task[c]
        tau_raw[r] += tau_0[r] - acc
        if P[_P_GUARD] != 0.0:
            lim = P[_P_VLIM + r]
            clipped = min(max(v[r], -lim), lim)
            tau_raw[r] += -P[_P_VDAMP + r] * (v[r] - clipped)
        total += tau_raw[r]
    if not math.isfinite(total):
        return _NONFINITE
    if limit:                                  # apply_torque_limits
        step = P[_P_MAXSTEP]
        for i in range(7):
            t = min(max(tau_raw[i], tau_previous[i] - step), tau_previous[i] + step)
            tau_out[i] = min(max(t, -P[_P_TAUMAX + i]), P[_P_TAUMAX + i])
    return _OK


@njit
def _error_vector(e_pr, e_pr_dot, F_ext, F_r, M_ext, errors):
    """``errors = [e_pr; e_pr'; F_ext - F_r; M_ext]`` (18) into ``errors``."""
    for i in range(6):
        errors[i] = e_pr[i]
        errors[6 + i] = e_pr_dot[i]
    for i in range(3):
        errors[12 + i] = F_ext[i] - F_r[i]
        errors[15 + i] = M_ext[i]


# -- the system --------------------------------------------------------------------------------
def _serial_chain(plant: MultibodyPlant):
    """The plant's :class:`chain_dynamics.SerialChain` when the compiled path applies: a serial
    chain of 7 revolute joints carrying the tool frame, whose only force element is gravity
    (joint damping is left out by both paths: the reference's inverse dynamics applies no
    force element but gravity); else None (the plant path)."""
    if _chain is None or plant.num_positions() != 7 or plant.num_velocities() != 7:
        return None
    if not (plant.num_force_elements() == 1 and isinstance(
            plant.get_force_element(ForceElementIndex(0)), type(plant.gravity_field()))):
        return None
    try:
        chain = _chain.SerialChain.from_plant(plant, tool_frame=panda.TOOL_TIP_FRAME)
    except (ValueError, RuntimeError):
        return None
    return chain if chain.n == 7 else None


class _Motion:
    """Value of the controller's ``motion`` cache entry (one per context): the kinematics at
    the state and the errors ``e_pr, e_pr'`` and ``s`` at the state, the references and z,
    filled in place by one evaluation that the outputs e_pr, errors (and s on the plant path)
    and the update share. All in one vector ``buf`` (offsets ``_M_*``), the attributes are its
    views."""

    def __init__(self):
        self.buf = np.zeros(_M_SIZE)
        self.buf[_M_KEY:_M_KEY + 14] = np.nan  # the state of the kinematics (NaN: none yet)
        b = self.buf
        self.key = b[_M_KEY:_M_KEY + 14]
        self.q = b[_M_Q:_M_Q + 7]
        self.v = b[_M_V:_M_V + 7]
        self.R_WT = b[_M_R:_M_R + 9].reshape(3, 3)
        self.p_WT = b[_M_P:_M_P + 3]
        self.J = b[_M_J:_M_J + 42].reshape(6, 7)
        self.Jdot = b[_M_JDOT:_M_JDOT + 42].reshape(6, 7)
        self.V = b[_M_VEL:_M_VEL + 6]
        self.xd_r = b[_M_XDR:_M_XDR + 3]
        self.e_pr = b[_M_EPR:_M_EPR + 6]
        self.e_pr_dot = b[_M_EPRD:_M_EPRD + 6]
        self.s = b[_M_S:_M_S + 6]
        self.z = b[_M_Z:_M_Z + 6]

    def __deepcopy__(self, memo):  # a context clone: a new buffer (the views follow it)
        copy = _Motion()
        copy.buf[:] = self.buf
        return copy

    __copy__ = __deepcopy__


class _Scratch:
    """Pure-Python scratch space: one plant context (and one for the J' difference) plus the
    kinematics last computed from it, keyed on the state. Holds nothing that evolves.

    ``key``: the state (bytes) whose kinematics ``position, rotation, J`` hold; ``context_key``:
    the state ``context`` is at (None while the torque law has moved its velocities).
    ``gravity_forces``: when the model's only force element is gravity and no joint has damping,
    ``CalcForceElementsContribution`` fills it with gravity and one inverse dynamics call gives
    ``M q'' + c + G`` (cheaper than a separate ``CalcGravityGeneralizedForces``); else None."""

    def __init__(self, plant: MultibodyPlant):
        self.context = plant.CreateDefaultContext()
        self.context_fd = plant.CreateDefaultContext()
        self.forces = MultibodyForces(plant)
        gravity_only = plant.num_force_elements() == 1 and isinstance(
            plant.get_force_element(ForceElementIndex(0)),
            type(plant.gravity_field())) and all(
            not np.any(plant.get_joint(i).default_damping_vector())
            for i in plant.GetJointIndices())
        self.gravity_forces = MultibodyForces(plant) if gravity_only else None
        self.key = None
        self.context_key = None
        self.position = None
        self.rotation = None
        self.J = None


class RobustModelReachingController(LeafSystem):
    """The robust model-reaching controller, eqs. (20), (26), (27), (30), Theorem 2.

    .. pydrake_system::

        name: RobustModelReachingController
        input_ports:
        - state
        - x_r
        - xd_r
        - xdd_r
        - F_r
        - F_ext
        - M_ext
        - z
        - z_dot
        output_ports:
        - tau
        - e_pr
        - s
        - errors

    Inputs: ``state`` (14, q and v of the robot), ``x_r, xd_r, xdd_r`` (3 each, translational
    reference of the replanner, m, m/s, m/s^2), ``F_r`` (3, N), ``F_ext`` (3, N, force on the tool
    at T, W), ``M_ext`` (3, N m, torque on the tool about T, W), ``z`` and ``z_dot`` (6 each, the
    DynamicCompensator's). Outputs: ``tau`` (7, N m, discrete state: the torque computed at the
    last 1 ms update), ``e_pr`` (6), ``s`` (6, eq. 20), ``errors`` (18, ``[e_pr; e_pr_dot;
    e_fr]``, ``e_pr_dot = [v - x_r'; w]``, ``e_fr = [F_ext - F_r; M_ext]``: the compensator's
    feed, split by a demultiplexer in :func:`unified.ConnectCompensatorLoop`).
    ``e_pr, errors`` depend on neither ``z`` nor ``z_dot`` and ``s`` not on ``z_dot``, so the
    loop through the compensator is not algebraic. Discrete state: ``tau``
    (7), ``status`` (1: number of non-finite torques rejected), ``R_d`` (9, the orientation
    reference, row-major).
    """

    def __init__(self, config: ModelReachingConfig | None = None,
                 plant: MultibodyPlant | None = None, *, q0=None, rpy_d=None):
        """``config`` (validated here), ``plant`` (the controller's model; default
        ``panda.MakeControllerPlant(config.controller_model)``), ``q0`` (7, rad: the expected
        initial configuration; sets the default torque state to ``G^(q0)`` and, with
        ``orientation_reference = "initial"``, the default ``R_d``), ``rpy_d`` (3, rad: a fixed
        tool orientation reference ``R_d = RollPitchYaw(rpy_d)``, replacing the config's
        ``tool_down`` one; ``"initial"`` still latches the initial pose at initialization)."""
        super().__init__()
        self._config = config = config if config is not None else ModelReachingConfig()
        config.validate("model_reaching")
        self._plant = plant if plant is not None else panda.MakeControllerPlant(
            config.controller_model, config.mass_scale)
        require(self._plant.is_finalized() and self._plant.num_velocities() == 7,
                "model_reaching.plant", "must be a finalized plant of the 7-joint arm alone")
        self._frame_T = self._plant.GetFrameByName(panda.TOOL_TIP_FRAME)
        self._frame_W = self._plant.world_frame()
        self._scratch = _Scratch(self._plant)
        c = config
        self._F1 = np.asarray(c.F1, float)
        self._F2 = np.asarray(c.F2, float)
        self._K_s = np.asarray(c.K_s, float)
        self._W_robust = np.asarray(c.robust_axis_scale, float)
        self._K_null = np.asarray(c.K_null, float)
        self._D_null = np.asarray(c.D_null, float)
        self._q_null = np.asarray(c.q_null, float)
        self._tau_max = np.asarray(c.tau_max, float)
        self._max_step = c.tau_rate_max * c.period
        self._speed_limit = (c.joint_speed_limit * panda.V_MAX if c.joint_speed_limit > 0
                             else None)
        self._speed_damping = np.asarray(c.joint_speed_damping, float)
        self._friction = _Friction()
        self._zero3 = np.zeros(3)
        self._zero7 = np.zeros(7)
        self._chain = _serial_chain(self._plant)
        self._chain_packed = (_pack_chain(self._chain.arrays) if self._chain is not None
                              else None)
        self._gains = self._gain_vector()
        self._J_pinv = np.zeros((7, 6))  # scratch of the torque kernel
        self._tau_raw = np.zeros(7)
        self._s_scratch = _Motion()  # the s output's evaluation (compiled path)
        if rpy_d is not None:
            rpy = check_vector(rpy_d, "model_reaching.rpy_d", 3)
            R_d0 = RollPitchYaw(rpy).ToRotationMatrix().matrix()
        else:
            R_d0 = RollPitchYaw(np.pi, 0.0, c.tool_down_yaw).ToRotationMatrix().matrix()
        tau0 = np.zeros(7)
        if q0 is not None:
            q0 = check_vector(q0, "model_reaching.q0", 7)
            plant_context = self._scratch.context
            self._plant.SetPositions(plant_context, q0)
            tau0 = np.clip(-self._plant.CalcGravityGeneralizedForces(plant_context),
                           -self._tau_max, self._tau_max)
            if c.orientation_reference == "initial":
                R_d0 = self._frame_T.CalcPoseInWorld(plant_context).rotation().matrix()

        self._state_port = self.DeclareVectorInputPort("state", 14)
        self._x_r_port = self.DeclareVectorInputPort("x_r", 3)
        self._xd_r_port = self.DeclareVectorInputPort("xd_r", 3)
        self._xdd_r_port = self.DeclareVectorInputPort("xdd_r", 3)
        self._F_r_port = self.DeclareVectorInputPort("F_r", 3)
        self._F_ext_port = self.DeclareVectorInputPort("F_ext", 3)
        self._M_ext_port = self.DeclareVectorInputPort("M_ext", 3)
        self._z_port = self.DeclareVectorInputPort("z", 6)
        self._z_dot_port = self.DeclareVectorInputPort("z_dot", 6)

        self._tau_index = self.DeclareDiscreteState(tau0)
        self._status_index = self.DeclareDiscreteState(1)
        self._R_d_index = self.DeclareDiscreteState(R_d0.reshape(-1))
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=c.period, offset_sec=0.0, update=self._update)
        self.DeclareInitializationDiscreteUpdateEvent(update=self._initialize)

        def tickets(*ports):
            return {self.input_port_ticket(p.get_index()) for p in ports}

        R_d_ticket = {self.discrete_state_ticket(self._R_d_index)}
        self._motion_entry = self.DeclareCacheEntry(
            "motion", ValueProducer(allocate=lambda: AbstractValue.Make(_Motion()),
                                    calc=self._calc_motion),
            tickets(self._state_port, self._x_r_port, self._xd_r_port, self._z_port)
            | R_d_ticket)
        self._tau_port = self.DeclareStateOutputPort("tau", self._tau_index)
        self._e_pr_port = self.DeclareVectorOutputPort(
            "e_pr", 6, self._calc_e_pr,
            prerequisites_of_calc=tickets(self._state_port, self._x_r_port) | R_d_ticket)
        self._s_port = self.DeclareVectorOutputPort(
            "s", 6, self._calc_s,
            prerequisites_of_calc=tickets(self._state_port, self._x_r_port, self._xd_r_port,
                                          self._z_port) | R_d_ticket)
        self._errors_port = self.DeclareVectorOutputPort(
            "errors", 18, self._calc_errors,
            prerequisites_of_calc=tickets(self._state_port, self._x_r_port, self._xd_r_port,
                                          self._F_ext_port, self._F_r_port, self._M_ext_port)
            | R_d_ticket)

    def _gain_vector(self) -> np.ndarray:
        """The gains and limits as the kernels' parameter vector P (offsets ``_P_*``)."""
        c, P = self._config, np.zeros(_P_SIZE)
        for offset, value in ((_P_F1, self._F1), (_P_F2, self._F2), (_P_KS, self._K_s),
                              (_P_W, self._W_robust), (_P_KNULL, self._K_null),
                              (_P_DNULL, self._D_null), (_P_QNULL, self._q_null),
                              (_P_TAUMAX, self._tau_max), (_P_VDAMP, self._speed_damping),
                              (_P_PHI1, self._friction.phi1), (_P_PHI2, self._friction.phi2),
                              (_P_PHI3, self._friction.phi3), (_P_FOFF, self._friction.offset)):
            P[offset:offset + len(value)] = value
        if self._speed_limit is not None:
            P[_P_VLIM:_P_VLIM + 7] = self._speed_limit
        P[_P_DMO:_P_SIZE] = (c.delta_MO, c.delta_CO, c.delta_GO, c.delta_F, c.epsilon, c.d_max,
                             c.boundary_layer, c.sigma_threshold ** 2, self._max_step,
                             float(c.jdot_correction), float(c.friction_compensation),
                             float(self._speed_limit is not None))
        return P

    # -- accessors -----------------------------------------------------------------------------
    @property
    def plant(self) -> MultibodyPlant:
        """The controller's model plant (continuous, arm alone)."""
        return self._plant

    @property
    def uses_compiled_kernels(self) -> bool:
        """True when the model is a serial revolute chain with gravity as its only force
        element: the 1 kHz path is then the compiled kernels on :mod:`chain_dynamics`;
        otherwise it is the plant-based reference (:meth:`compute_torque_reference`)."""
        return self._chain is not None

    def nonfinite_count(self, context) -> int:
        """How many updates produced a non-finite torque (and held the previous one)."""
        return int(context.get_discrete_state(self._status_index).GetAtIndex(0))

    def run_metrics(self, context) -> dict:
        """Counters for run.json: torques rejected as non-finite (the previous one was held)."""
        return {"rejected_torques": self.nonfinite_count(context)}

    # -- kinematics (scratch, plant path) ------------------------------------------------------
    def _kinematics(self, x: np.ndarray):
        """(p_WT, R_WT, J = [J_v; J_w]) at the state x from the plant, memoised on x."""
        sc = self._scratch
        key = x.tobytes()
        if key != sc.key:
            sc.key = None
            self._context_at(x, key)
            X_WT = self._frame_T.CalcPoseInWorld(sc.context)
            J = self._plant.CalcJacobianSpatialVelocity(
                sc.context, JacobianWrtVariable.kV, self._frame_T, self._zero3,
                self._frame_W, self._frame_W)
            sc.position = X_WT.translation()
            sc.rotation = X_WT.rotation().matrix()
            sc.J = np.concatenate((J[3:], J[:3]))  # Drake's [w; v] -> our [v; w]
            sc.key = key
        return sc.position, sc.rotation, sc.J

    def _context_at(self, x: np.ndarray, key: bytes) -> None:
        """Puts the scratch context at the state x (a no-op when it is there already)."""
        sc = self._scratch
        if sc.context_key != key:
            sc.context_key = None
            self._plant.SetPositionsAndVelocities(sc.context, x)
            sc.context_key = key

    # -- the shared motion evaluation and the output callbacks ---------------------------------
    def _calc_motion(self, context, value):
        """The ``motion`` cache entry: kinematics and ``e_pr, e_pr'``, s once per context."""
        self._fill_motion(context, value.get_value())

    def _fill_motion(self, context, m: _Motion) -> None:
        x = self._state_port.Eval(context)
        x_r = self._x_r_port.Eval(context)
        xd_r = self._xd_r_port.Eval(context)
        z = self._z_port.Eval(context)
        # Read directly: a cache entry on R_d would be recomputed every step anyway (each
        # discrete update rewrites, so invalidates, every discrete state group).
        R_d = context.get_discrete_state(self._R_d_index).get_value()
        if self._chain is not None:
            if _motion_errors(x, x_r, xd_r, z, R_d, self._gains, self._chain_packed,
                              m.buf) == _OK:
                return
            # orientation error near pi: the kernel left e_pr[3:] and s to the reference
        else:
            p, R, J = self._kinematics(x)
            m.q[:] = x[:7]
            m.v[:] = x[7:]
            m.p_WT[:] = p
            m.R_WT[:] = R
            m.J[:] = J
            m.e_pr[:3] = p - x_r
            m.e_pr_dot[:] = J @ x[7:]
            m.e_pr_dot[:3] -= xd_r
            m.xd_r[:] = xd_r
            m.z[:] = z
        m.e_pr[3:] = rotation_error(m.R_WT, R_d.reshape(3, 3))
        m.s[:] = m.e_pr_dot + self._F1 * m.e_pr + self._F2 * z                  # (20)

    def _calc_e_pr(self, context, output: BasicVector):
        output.SetFromVector(self._motion_entry.Eval(context).e_pr)

    def _calc_errors(self, context, output: BasicVector):
        m = self._motion_entry.Eval(context)
        _error_vector(m.e_pr, m.e_pr_dot, self._F_ext_port.Eval(context),
                      self._F_r_port.Eval(context), self._M_ext_port.Eval(context),
                      output.get_mutable_value())

    def _calc_s(self, context, output: BasicVector):
        if self._chain is None:
            output.SetFromVector(self._motion_entry.Eval(context).s)
            return
        # Compiled path: its own evaluation in a scratch buffer, not the shared entry. In the
        # loop s is asked for only by the loggers, at the end of a step, where nothing else
        # needs the motion entry (the update and the errors ask at the next step's state);
        # this skips the entry's evaluation overhead. The scratch holds nothing between calls
        # but kinematics keyed on the whole state.
        self._fill_motion(context, self._s_scratch)
        output.SetFromVector(self._s_scratch.s)

    # -- the torque law ------------------------------------------------------------------------
    def compute_torque(self, context) -> np.ndarray:
        """Eq. (30) at the current inputs, before the safety stage (may be non-finite)."""
        if self._chain is None:
            return self.compute_torque_reference(context)
        tau = np.empty(7)
        self._torque(context, self._motion_entry.Eval(context), None, tau, None)
        return tau

    def _torque(self, context, m: _Motion, tau_previous, tau_raw, tau_out) -> int:
        """The compiled torque law (eq. 30 and, with ``tau_out``, the limits); returns the
        kernel's status. The reference pseudo-inverse is used where the fast bound fails."""
        args = (m.buf, self._xdd_r_port.Eval(context), self._F_ext_port.Eval(context),
                self._M_ext_port.Eval(context), self._z_dot_port.Eval(context), self._gains,
                self._chain_packed, self._J_pinv)
        limit = tau_out is not None
        if tau_previous is None:
            tau_previous = self._zero7
        if tau_out is None:
            tau_out = tau_raw
        status = _torque_law(*args, False, tau_previous, limit, tau_raw, tau_out)
        if status == _NEEDS_REFERENCE:
            c = self._config
            try:
                self._J_pinv[:] = damped_pseudo_inverse(m.J, c.sigma_threshold,
                                                        c.lambda_damping)[0]
            except np.linalg.LinAlgError:
                tau_raw[:] = np.nan
                return _NONFINITE
            status = _torque_law(*args, True, tau_previous, limit, tau_raw, tau_out)
        return status

    def compute_torque_reference(self, context, jdot: np.ndarray | None = None) -> np.ndarray:
        """Eq. (30) through the plant (Drake's kinematics and inverse dynamics) and numpy: the
        reference implementation, and the path for a model that is not a serial revolute
        chain. ``jdot`` (6, 7): an exact ``J'(q, q')`` to use for ``J' q'_eq`` instead of the
        forward difference (tests compare the compiled kernels with it)."""
        c = self._config
        plant, sc = self._plant, self._scratch
        x = self._state_port.Eval(context)
        if not math.isfinite(float(x.sum())):
            return np.full(7, np.nan)
        q, v = x[:7], x[7:]
        m = self._motion_entry.Eval(context)
        e_pr, e_pr_dot = m.e_pr, m.e_pr_dot
        F2z = self._F2 * self._z_port.Eval(context)
        key = x.tobytes()
        J = self._kinematics(x)[2]
        self._context_at(x, key)
        F1 = self._F1

        s = e_pr_dot + F1 * e_pr + F2z                                             # (20)
        xd_eq = -F1 * e_pr - F2z                                                   # (26)
        xd_eq[:3] += self._xd_r_port.Eval(context)
        xdd_eq = -F1 * e_pr_dot - self._F2 * self._z_dot_port.Eval(context)
        xdd_eq[:3] += self._xdd_r_port.Eval(context)

        J_pinv, _ = damped_pseudo_inverse(J, c.sigma_threshold, c.lambda_damping)
        qd_eq = J_pinv @ xd_eq
        if c.jdot_correction and jdot is not None:                # J'(q, q') q'_eq, exact
            Jdot_qd_eq = jdot @ qd_eq
        elif c.jdot_correction:                                   # J'(q, q') q'_eq
            Jdot_qd_eq = self._jacobian_derivative_times(q, v, J, qd_eq)
        else:                                                     # J'(q, q') q' (Drake bias)
            bias = plant.CalcBiasSpatialAcceleration(
                sc.context, JacobianWrtVariable.kV, self._frame_T, self._zero3,
                self._frame_W, self._frame_W)
            Jdot_qd_eq = np.empty(6)
            Jdot_qd_eq[:3] = bias.translational()
            Jdot_qd_eq[3:] = bias.rotational()
        qdd_eq = J_pinv @ (xdd_eq - Jdot_qd_eq)                                    # (30)

        # M^ q''_eq + C^(q, q') q'_eq by polarisation of the bias term (module docstring), plus
        # G^ (Drake's gravity force is on the right-hand side: G = -tau_g). The scratch context
        # leaves (q, q') here; the kinematics memo (position, rotation, J) stays valid.
        sc.context_key = None
        plant.SetVelocities(sc.context, 0.5 * (v + qd_eq))
        if sc.gravity_forces is not None:  # ID = M q'' + c - tau_g in one call
            plant.CalcForceElementsContribution(sc.context, sc.gravity_forces)
            tau = plant.CalcInverseDynamics(sc.context, qdd_eq, sc.gravity_forces)
        else:
            tau = (plant.CalcInverseDynamics(sc.context, qdd_eq, sc.forces)
                   - plant.CalcGravityGeneralizedForces(sc.context))
        plant.SetVelocities(sc.context, 0.5 * (v - qd_eq))
        tau -= plant.CalcBiasTerm(sc.context)
        if c.friction_compensation:
            tau += self._friction(v)

        d = robust_gain(xdd_eq, xd_eq, c.delta_MO, c.delta_CO, c.delta_GO, c.delta_F,
                        c.epsilon, c.d_max)                                         # (27)
        task_force = self._K_s * s + (d * self._W_robust) * saturated_direction(
            s, c.boundary_layer)
        task_force[:3] += self._F_ext_port.Eval(context)
        task_force[3:] += self._M_ext_port.Eval(context)
        tau_0 = -self._K_null * (q - self._q_null) - self._D_null * v
        # - J^T (F_ext + K_s s + d W sat(s)) + (I - J^T J+^T) tau_0
        tau += tau_0 - J.T @ (task_force + J_pinv.T @ tau_0)
        if self._speed_limit is not None:
            tau += joint_speed_guard(v, self._speed_limit, self._speed_damping)
        return tau

    def _jacobian_derivative_times(self, q: np.ndarray, v: np.ndarray, J: np.ndarray,
                                   w: np.ndarray) -> np.ndarray:
        """``J'(q, q') w`` with ``J'`` by a forward difference of J along q' (step <= 1e-6 rad)."""
        speed = _norm(v)
        if speed < 1e-12:
            return np.zeros(6)
        h = 1e-6 / max(speed, 1.0)
        sc = self._scratch
        self._plant.SetPositions(sc.context_fd, q + h * v)
        J_h = self._plant.CalcJacobianSpatialVelocity(
            sc.context_fd, JacobianWrtVariable.kV, self._frame_T, self._zero3,
            self._frame_W, self._frame_W)
        dJ_w = np.dot(J_h, w)
        dJ_w = np.concatenate((dJ_w[3:], dJ_w[:3])) - np.dot(J, w)  # [w; v] rows -> [v; w]
        return dJ_w / h

    # -- events --------------------------------------------------------------------------------
    def _update(self, context, discrete_state):
        if self._chain is not None:
            # discrete_state holds the current (previous) torque on entry: the kernel reads it
            # and, on _OK, overwrites it with the limited new one, element by element.
            tau = discrete_state.get_mutable_value(self._tau_index)
            status = self._torque(context, self._motion_entry.Eval(context), tau,
                                  self._tau_raw, tau)
            if status != _OK:
                count = context.get_discrete_state(self._status_index).GetAtIndex(0)
                discrete_state.get_mutable_vector(self._status_index).SetAtIndex(0, count + 1.0)
            return  # on _OK the kernel wrote the limited torque; else the previous one holds
        tau_previous = context.get_discrete_state(self._tau_index).get_value()
        try:
            tau = self.compute_torque_reference(context)
        except (np.linalg.LinAlgError, RuntimeError, ValueError):
            tau = np.full(7, np.nan)
        if not math.isfinite(float(tau.sum())):
            count = context.get_discrete_state(self._status_index).GetAtIndex(0)
            discrete_state.get_mutable_vector(self._status_index).SetAtIndex(0, count + 1.0)
            return  # hold the previous torque
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(
            apply_torque_limits(tau, tau_previous, self._tau_max, self._max_step))

    def _initialize(self, context, discrete_state):
        x = self._state_port.Eval(context)
        if not np.all(np.isfinite(x)):
            return
        R = self._kinematics(x)[1]
        self._context_at(x, x.tobytes())
        if self._config.orientation_reference == "initial":
            discrete_state.get_mutable_vector(self._R_d_index).SetFromVector(R.reshape(-1))
        tau_g = -self._plant.CalcGravityGeneralizedForces(self._scratch.context)
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(
            np.clip(tau_g, -self._tau_max, self._tau_max))
