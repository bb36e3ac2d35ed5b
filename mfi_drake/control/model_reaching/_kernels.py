"""The compiled 1 kHz path of the model-reaching law: two calls per step around the
equations of :mod:`.equations`.

:func:`motion_kernel` fills the motion record (kinematics, ``J+``, ``e_pr, e_pr'`` and ``s``
(20) at the state) that the ``errors`` output, the ``s`` output and the update share;
:func:`torque_step_kernel` is (30) (:func:`.equations.torque_law`) and the torque limits.
Structures go in as one-element structured arrays with named fields: the gains
(:data:`GAINS`), the motion record (:data:`MOTION`) and the chain
(:attr:`mfi_drake.robot.chain_dynamics.SerialChain.arrays`). The orientation error, the damped
pseudo-inverse and the torque limits are those of :mod:`mfi_drake.control.task_space`.
"""

import math

import numpy as np

from mfi_drake._jit import njit
from mfi_drake.control.model_reaching.equations import (
    cancellation_mask,
    contact_nulling_step,
    force_admission,
    sliding_variable,
    torque_law,
)
from mfi_drake.control.task_space import (
    apply_torque_limits,
    damped_pseudo_inverse,
    orientation_error,
)
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import kinematics

#: Status flags of the torque step.
OK, NONFINITE = 0, 1

#: The gains and limits record (:func:`pack_gains`).
GAINS = np.dtype([
    ("F1", "f8", 6), ("F2", "f8", 6), ("K_s", "f8", 6), ("W", "f8", 6), ("cancel", "f8", 6),
    ("K_null", "f8", 7), ("D_null", "f8", 7), ("q_null", "f8", 7), ("tau_max", "f8", 7),
    ("v_limit", "f8", 7), ("v_damping", "f8", 7), ("friction", "f8", (4, 7)),
    ("delta", "f8", 4), ("epsilon", "f8"), ("d_max", "f8"), ("boundary_layer", "f8"),
    ("layer_gain_max", "f8"), ("sigma_threshold", "f8"), ("lambda_damping", "f8"),
    ("max_step", "f8"),
    ("jdot_correction", "f8"), ("friction_compensation", "f8"), ("speed_guard", "f8"),
    ("Kf_force", "f8", 6), ("admits", "f8"), ("admitted_in_full", "f8"), ("null_rate", "f8"),
    ("period", "f8"),
], align=True)

#: The motion record: the state, the kinematics at it (``key``: the state they were computed
#: at, NaN: none), ``J+`` (once ``J_pinv_ready``: computed by the first torque step at the
#: state), the references and ``z``, and the errors.
MOTION = np.dtype([
    ("q", "f8", 7), ("v", "f8", 7), ("key", "f8", 14), ("R_WT", "f8", (3, 3)),
    ("p_WT", "f8", 3), ("J", "f8", (6, 7)), ("Jdot", "f8", (6, 7)), ("V", "f8", 6),
    ("J_pinv", "f8", (7, 6)), ("J_pinv_ready", "f8"), ("xd_r", "f8", 3), ("e_pr", "f8", 6),
    ("e_pr_dot", "f8", 6), ("s", "f8", 6), ("z", "f8", 6),
], align=True)


def pack_gains(config, d_bounds, force_axes=None, Kf_force=None,
               admitted_in_full=1.0) -> np.ndarray:
    """The gains record of a :class:`ModelReachingConfig`, the bounds ``(delta_MO, delta_CO,
    delta_GO, delta_F)`` of (27), ``force_axes`` (:func:`.equations.cancellation_mask`) and,
    for a law that admits the force with the target model's switch, ``Kf_force`` (6) and
    ``admitted_in_full`` (:func:`.equations.force_admission`)."""
    c = config
    gains = np.zeros(1, dtype=GAINS)
    g = gains[0]
    for name in ("F1", "F2", "K_s", "K_null", "D_null", "q_null", "tau_max", "epsilon",
                 "boundary_layer", "layer_gain_max", "sigma_threshold", "lambda_damping"):
        g[name] = getattr(c, name)
    g["W"] = c.robust_axis_scale
    g["cancel"] = cancellation_mask(c.external_force, force_axes)
    g["friction"] = panda.FRICTION
    g["delta"] = d_bounds
    g["d_max"] = math.inf if c.d_max == 0.0 else float(c.d_max)
    g["max_step"] = c.tau_rate_max * c.period
    g["jdot_correction"] = float(c.jdot_correction)
    g["friction_compensation"] = float(c.friction_compensation)
    g["speed_guard"] = float(c.joint_speed_limit > 0)
    if c.joint_speed_limit > 0:
        g["v_limit"] = c.joint_speed_limit * panda.V_MAX
    g["v_damping"] = c.joint_speed_damping
    if Kf_force is not None:
        g["Kf_force"] = Kf_force
        g["admits"] = 1.0
    g["admitted_in_full"] = admitted_in_full
    g["null_rate"] = c.contact_nulling_rate
    g["period"] = c.period
    return gains


def new_motion() -> np.ndarray:
    """An empty motion record (no kinematics held: ``key`` NaN)."""
    motion = np.zeros(1, dtype=MOTION)
    motion[0]["key"] = np.nan
    return motion


@njit
def motion_kernel(x, x_r, xd_r, z, R_d, gains, chain, motion):
    """The motion record at the state ``x`` (14): ``q, v`` and the kinematics (kept when ``x``
    equals ``key``), ``e_pr``, ``e_pr'`` and ``s`` (20), ``x_r'`` and ``z`` copied. ``R_d``
    row-major (9,)."""
    m, g = motion[0], gains[0]
    if not _same_state(x, m.key):
        for i in range(7):
            m.q[i] = x[i]
            m.v[i] = x[7 + i]
        kinematics(m.q, m.v, chain, m.R_WT, m.p_WT, m.J, m.Jdot, m.V)
        m.J_pinv_ready = 0.0
    for i in range(3):
        m.e_pr[i] = m.p_WT[i] - x_r[i]
        m.e_pr_dot[i] = m.V[i] - xd_r[i]
        m.e_pr_dot[3 + i] = m.V[3 + i]
        m.xd_r[i] = xd_r[i]
    for i in range(6):
        m.z[i] = z[i]
    orientation_error(m.R_WT, R_d.reshape((3, 3)), m.e_pr[3:])
    sliding_variable(m.e_pr, m.e_pr_dot, m.z, g.F1, g.F2, m.s)


@njit
def _same_state(x, key):
    """Whether ``x`` equals ``key``; ``key <- x`` where not."""
    same = True
    for i in range(x.shape[0]):
        if not x[i] == key[i]:
            same = False
            key[i] = x[i]
    return same


@njit
def _finite_sum(x):
    total = 0.0
    for i in range(x.shape[0]):
        total += x[i]
    return math.isfinite(total)


@njit
def torque_step_kernel(motion, xdd_r, F_ext, M_ext, Kf, z_dot, gains, chain, F_null,
                       nulling, tau_previous, tau_raw, tau_out):
    """Eq. (30) (:func:`.equations.torque_law`) into ``tau_raw`` and, when it is finite, the
    torque-rate and torque limits from ``tau_previous`` into ``tau_out`` (which may be
    ``tau_previous`` itself). ``J+`` is the damped pseudo-inverse, computed on the first step
    at a state. The measured wrench enters as far as the target model's ``Kf`` (6) has
    admitted it (:func:`.equations.force_admission`, where ``gains.admits``), the contact
    nulling's ``F_null`` (3) as it is; then, with ``nulling`` 1 (in contact) or 2 (out of
    contact), ``F_null`` takes its step in place (:func:`.equations.contact_nulling_step`;
    0: read only). Returns OK or NONFINITE (the state or ``tau_raw`` not finite:
    ``tau_out`` untouched)."""
    g = gains[0]
    status = _torque_step(motion, xdd_r, F_ext, M_ext, Kf, z_dot, g, chain, F_null,
                          tau_previous, tau_raw, tau_out)
    if nulling != 0:
        contact_nulling_step(F_null, F_ext, g.cancel, g.null_rate, g.period, nulling == 1)
    return status


@njit
def _torque_step(motion, xdd_r, F_ext, M_ext, Kf, z_dot, g, chain, F_null, tau_previous,
                 tau_raw, tau_out):
    m = motion[0]
    if not (_finite_sum(m.q) and _finite_sum(m.v)):
        tau_raw[:] = math.nan
        return NONFINITE
    if m.J_pinv_ready == 0.0:
        damped_pseudo_inverse(m.J, g.sigma_threshold, g.lambda_damping, m.J_pinv)
        m.J_pinv_ready = 1.0
    F, M = F_ext, M_ext
    if g.admits != 0.0:
        w = force_admission(Kf, g.Kf_force, g.admitted_in_full)
        F, M = np.empty(3), np.empty(3)
        for i in range(3):
            F[i] = w[i] * F_ext[i]
            M[i] = w[3 + i] * M_ext[i]
    torque_law(chain, m, g, xdd_r, z_dot, F, M, F_null, tau_raw)
    if not _finite_sum(tau_raw):
        return NONFINITE
    apply_torque_limits(tau_raw, tau_previous, g.tau_max, g.max_step, tau_out)
    return OK


@njit
def error_vector_kernel(motion, F_ext, F_r, M_ext, errors):
    """``errors = [e_pr; e_pr'; F_ext - F_r; M_ext]`` (18), the compensator's feed."""
    m = motion[0]
    for i in range(6):
        errors[i] = m.e_pr[i]
        errors[6 + i] = m.e_pr_dot[i]
    for i in range(3):
        errors[12 + i] = F_ext[i] - F_r[i]
        errors[15 + i] = M_ext[i]
