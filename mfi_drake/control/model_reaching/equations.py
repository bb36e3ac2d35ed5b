"""The robust model-reaching law, (20) and (25)-(30), written once in the Python that numba
compiles: the 1 kHz path (:mod:`._kernels`), the Drake system and the tests all call these
functions (``f.py_func`` runs one in the interpreter). This is the file to change to try a
new idea.

Task coordinates are 6-D, translation first: ``x = [p_WT; orientation]`` of the tool point T,
``x' = J q'`` with ``J = [J_v; J_w]`` in W; the orientation error is the axis-angle vector of
``R_WT R_d^T`` (Remark 1, :func:`mfi_drake.control.task_space.orientation_error`) and its rate
the angular velocity ``w_WT``. Per 1 ms step, in W:

    e_pr  = [p - x_r; log(R R_d^T)],   e_pr' = [v - x_r'; w]
    s     = e_pr' + F1 e_pr + F2 z                                                  (20)
    x'_eq = [x_r'; 0] - F1 e_pr - F2 z,  x''_eq = [x_r''; 0] - F1 e_pr' - F2 z'     (26)
    d     = delta_MO |x''_eq|_W + delta_CO |x'_eq|_W + delta_GO + delta_F + epsilon  (27)
    phi   = max(boundary_layer, d / layer_gain_max)
    q'_eq = J+ x'_eq,  q''_eq = J+ (x''_eq - J' q'_eq)                             (30)
    tau   = M^ q''_eq + C^(q, q') q'_eq + G^ + tau^_f - J^T P [F_ext; M_ext]
            - J^T (K_s s + d W s / max(|s|_W, phi)) + (I - J^T J+^T) tau_0           (30)

``|y|_W = sqrt(y^T W y)`` with ``W = diag(robust_axis_scale)``: the robust term of (25) in
weighted task coordinates. ``P`` is the 0/1 diagonal of the axes whose measured force the law
cancels, ``tau_0 = -K_null (q - q_null) - D_null q'`` the null-space posture torque.
``F_ext`` is the force on the tool, hence ``-J^T P F_ext`` where the paper prints ``+``.
The readings the paper leaves open (units of the robust term, ``P``, the boundary layer,
``C^`` by polarisation, ``J'`` along the actual motion) and their measurements:
docs/design/model_reaching.md.

Array arguments are float64; ``g`` is the gains record (``_kernels.GAINS``) and ``m`` the
motion record (``_kernels.MOTION``: the state, the kinematics at it and the errors).
"""

import math

import numpy as np

from mfi_drake._jit import njit
from mfi_drake.control.target_model import force_admission, force_gain_at_force_control
from mfi_drake.robot.chain_dynamics import inverse_dynamics
from mfi_drake.robot.panda import joint_friction

__all__ = [
    "cancellation_mask",
    "contact_nulling_step",
    "equivalent_task_motion",
    "force_admission",
    "force_gain_at_force_control",
    "joint_equivalent_motion",
    "joint_speed_guard",
    "layer_width",
    "null_space_torque",
    "reaching_force",
    "rigid_body_torque",
    "robust_gain",
    "sliding_variable",
    "torque_law",
    "weighted_norm",
]


@njit
def _times(A, x):
    """``A x`` (summed in column order; ``_times(A.T, x)`` is ``A^T x`` summed in row order)."""
    out = np.empty(A.shape[0])
    for r in range(A.shape[0]):
        acc = 0.0
        for c in range(A.shape[1]):
            acc += A[r, c] * x[c]
        out[r] = acc
    return out


@njit
def sliding_variable(e_pr, e_pr_dot, z, F1, F2, s):
    """``s = e_pr' + F1 e_pr + F2 z`` (20) into ``s`` (6)."""
    for i in range(6):
        s[i] = e_pr_dot[i] + F1[i] * e_pr[i] + F2[i] * z[i]


@njit
def equivalent_task_motion(e_pr, e_pr_dot, z, z_dot, xd_r, xdd_r, F1, F2):
    """``(x'_eq, x''_eq)`` of (26): ``[x_r'; 0] - F1 e_pr - F2 z`` and
    ``[x_r''; 0] - F1 e_pr' - F2 z'`` (6 each; ``x_r', x_r''`` translational, 3)."""
    xd_eq = np.empty(6)
    xdd_eq = np.empty(6)
    for i in range(6):
        xd_eq[i] = -F1[i] * e_pr[i] - F2[i] * z[i]
        xdd_eq[i] = -F1[i] * e_pr_dot[i] - F2[i] * z_dot[i]
    for i in range(3):
        xd_eq[i] += xd_r[i]
        xdd_eq[i] += xdd_r[i]
    return xd_eq, xdd_eq


@njit
def joint_equivalent_motion(J_pinv, Jdot, v, xd_eq, xdd_eq, jdot_correction):
    """``(q'_eq, q''_eq)`` of (30): ``q'_eq = J+ x'_eq``, ``q''_eq = J+ (x''_eq - J' w)`` with
    ``J' = J'(q, q')`` along the actual motion and ``w = q'_eq`` (``jdot_correction``) or
    ``w = q'`` (the paper's ``J' q'``)."""
    qd_eq = _times(J_pinv, xd_eq)
    if jdot_correction:
        Jdot_w = _times(Jdot, qd_eq)
    else:
        Jdot_w = _times(Jdot, v)
    return qd_eq, _times(J_pinv, xdd_eq - Jdot_w)


@njit
def rigid_body_torque(chain, q, v, qd_eq, qdd_eq):
    """``M^(q) q''_eq + C^(q, q') q'_eq + G^(q)`` of (30) (N m) on the model ``chain``, by
    polarisation of the bias term ``c(u) = C(q, u) u``:
    ``ID(q, (q' + q'_eq)/2, q''_eq) + G^ - c((q' - q'_eq)/2)``, exact."""
    tau = np.empty(q.shape[0])
    bias = np.empty(q.shape[0])
    inverse_dynamics(q, 0.5 * (v + qd_eq), qdd_eq, True, chain, tau)
    inverse_dynamics(q, 0.5 * (v - qd_eq), np.zeros(q.shape[0]), False, chain, bias)
    return tau - bias


@njit
def weighted_norm(y, W):
    """``|y|_W = sqrt(y^T W y)`` (``W`` diagonal, as a vector)."""
    acc = 0.0
    for i in range(y.shape[0]):
        acc += W[i] * y[i] * y[i]
    return math.sqrt(acc)


@njit
def robust_gain(xdd_eq_norm, xd_eq_norm, delta, epsilon, d_max):
    """The robust gain of (27) at equality (N), capped at ``d_max`` (inf: no cap):
    ``delta_MO |x''_eq|_W + delta_CO |x'_eq|_W + delta_GO + delta_F + epsilon``, ``delta``
    the four bounds ``(delta_MO, delta_CO, delta_GO, delta_F)``."""
    delta_MO, delta_CO, delta_GO, delta_F = delta[0], delta[1], delta[2], delta[3]
    d = delta_MO * xdd_eq_norm + delta_CO * xd_eq_norm + delta_GO + delta_F + epsilon
    if d_max < d:
        d = d_max
    return d


@njit
def layer_width(d, phi_min, gain_max):
    """The boundary layer's width ``phi = max(phi_min, d / gain_max)`` (m/s on ``|s|_W``;
    ``gain_max = 0``: the fixed ``phi_min``), so that the layer's damping ``d / phi`` never
    exceeds ``gain_max``."""
    if gain_max > 0.0:
        wide = d / gain_max
        if wide > phi_min:
            return wide
    return phi_min


@njit
def reaching_force(s, d, phi, K_s, W):
    """``K_s s + d W s / max(|s|_W, phi)`` (6, N and N m): the reaching and robust terms of
    (25) with the boundary layer ``phi`` (0 with ``s = 0``: no force)."""
    n_s = weighted_norm(s, W)
    denominator = phi if phi > n_s else n_s   # max(|s|_W, phi), NaN kept
    force = np.empty(6)
    for i in range(6):
        sat = 0.0 if denominator == 0.0 else s[i] / denominator
        force[i] = K_s[i] * s[i] + (d * W[i]) * sat
    return force


@njit
def null_space_torque(q, v, K_null, D_null, q_null):
    """``tau_0 = -K_null (q - q_null) - D_null q'`` (N m), projected by (30)."""
    tau_0 = np.empty(q.shape[0])
    for i in range(q.shape[0]):
        tau_0[i] = -K_null[i] * (q[i] - q_null[i]) - D_null[i] * v[i]
    return tau_0


@njit
def joint_speed_guard(v, v_limit, damping, tau):
    """Adds ``-D (q' - clip(q', -v_limit, v_limit))`` to ``tau`` (N m): damping of the joint
    speed in excess of ``v_limit`` only (a safety layer beside (30))."""
    for i in range(v.shape[0]):
        clipped = min(max(v[i], -v_limit[i]), v_limit[i])
        tau[i] += -damping[i] * (v[i] - clipped)


@njit
def torque_law(chain, m, g, xdd_r, z_dot, F_ext, M_ext, F_null, tau):
    """Eq. (30) into ``tau`` (7, N m), before the torque limits: the model terms, friction
    ``tau^_f(q')`` (``g.friction_compensation``), ``-J^T (P [F_ext; M_ext] + (I - P) [F_null;
    0] + K_s s + d W sat(s))`` with ``d`` of (27), the projected null-space torque and the
    speed guard. ``F_null`` (3, N): on the translational axes whose measured force is not
    cancelled, the push the law takes back from a held contact (:func:`contact_nulling_step`).
    ``m``: the motion record (state, ``J, J', J+``, ``e_pr, e_pr', s, z, x_r'``), ``g``: the
    gains."""
    xd_eq, xdd_eq = equivalent_task_motion(m.e_pr, m.e_pr_dot, m.z, z_dot, m.xd_r, xdd_r,
                                           g.F1, g.F2)                                # (26)
    qd_eq, qdd_eq = joint_equivalent_motion(m.J_pinv, m.Jdot, m.v, xd_eq, xdd_eq,
                                            g.jdot_correction != 0.0)
    tau[:] = rigid_body_torque(chain, m.q, m.v, qd_eq, qdd_eq)
    if g.friction_compensation != 0.0:
        for i in range(7):
            tau[i] += joint_friction(g.friction, i, m.v[i])
    d = robust_gain(weighted_norm(xdd_eq, g.W), weighted_norm(xd_eq, g.W), g.delta,
                    g.epsilon, g.d_max)                                               # (27)
    phi = layer_width(d, g.boundary_layer, g.layer_gain_max)
    task = reaching_force(m.s, d, phi, g.K_s, g.W)                                    # (25)
    for i in range(3):
        task[i] += g.cancel[i] * F_ext[i] + (1.0 - g.cancel[i]) * F_null[i]
        task[3 + i] += g.cancel[3 + i] * M_ext[i]
    tau_0 = null_space_torque(m.q, m.v, g.K_null, g.D_null, g.q_null)
    task += _times(m.J_pinv.T, tau_0)
    tau += tau_0 - _times(m.J.T, task)       # tau_0 - J^T (task + J+^T tau_0)
    if g.speed_guard != 0.0:
        joint_speed_guard(m.v, g.v_limit, g.v_damping, tau)


@njit
def contact_nulling_step(F_null, F_ext, cancel, rate, period, in_contact):
    """One period of the contact nulling on the translational axes the law does not cancel
    (``cancel = 0``): in contact ``F_null <- F_null - rate T F_ext``, so that at a held
    contact, where the environment force is minus the law's push plus the model error, the
    measured force there decays as ``exp(-rate t)``; out of contact ``F_null`` decays at the
    same rate, ``F_null <- (1 - rate T) F_null``. Elsewhere ``F_null`` stays 0. A
    non-finite sample (a sensor dropout) leaves ``F_null`` as it is."""
    for i in range(3):
        if not math.isfinite(F_ext[i]):
            return
    for i in range(3):
        if cancel[i] != 0.0:
            F_null[i] = 0.0
        elif in_contact:
            F_null[i] -= rate * period * F_ext[i]
        else:
            F_null[i] *= 1.0 - rate * period


def cancellation_mask(external_force: str, force_axes=None) -> np.ndarray:
    """``P`` of (25)/(30) as 6 floats: 1 on the axes whose measured ``[F_ext; M_ext]`` the law
    cancels. ``external_force``: "force_axes" (the axes ``force_axes``, 6 bools: where the
    target model has ``K_f != 0``, :func:`mfi_drake.control.target_model.force_controlled_axes`)
    or "all" (the paper's literal law). ``force_axes`` None (a law used without a target
    model): every axis."""
    if external_force == "all" or force_axes is None:
        return np.ones(6)
    mask = np.asarray(force_axes, dtype=bool)
    if mask.shape != (6,):
        raise ValueError(f"force_axes must have 6 entries (got shape {mask.shape})")
    return mask.astype(float)
