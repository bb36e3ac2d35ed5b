"""The RLS environment estimator's equations, (8) and (10)-(14) with Remarks 4-5: the one
implementation, compiled (``njit``) for the system's 1 kHz update and called as is by the
tests. The file to change to try an idea.

Per axis the environment (8) ``K_e (x - x_e) + D_e x' = F_e`` (``F_e = -F_ext``) is fitted as
``F_e = phi^T theta`` (10)-(11) with the regressor normalised by ``L`` (``length_scale``) and a
force offset ``b = K_e (x_latch - x_e)`` as a third parameter::

    phi = [(x - x_latch) / L, x' / L, 1],   theta = [K_e L, D_e L, b],
    x^_e = x_latch - b^ / K^_e                                   (Remark 4, refined)

and (13) is read at the update period as the discrete RLS whose information form is
``Gamma_k^-1 = mu1 Gamma_{k-1}^-1 + mu2 phi phi^T`` (exponential forgetting; the minimiser of
(12) with the weights ``mu2 mu1^(k - j)``), or with directional forgetting. The covariance is
frozen while ``lambda_max(Gamma) >= rho_M``. Why these readings, and what was measured:
``docs/design/estimator.md``.
"""

import math

import numpy as np

from mfi_drake._jit import njit
from mfi_drake._packed import PackedLayout
from mfi_drake.control.estimator.config import RlsConfig

__all__ = [
    "AXIS_STATE",
    "GLOBAL_STATE",
    "OUTPUT_NAMES",
    "PARAMETERS",
    "contact_detector_step",
    "covariance_frozen",
    "estimator_outputs",
    "estimator_step",
    "initial_state",
    "lambda_max_sym3",
    "latch",
    "lyapunov_v_theta",
    "pack_parameters",
    "rls_step",
    "rls_update",
    "xe_from_offset",
]

# ---------------------------------------------------------------------------------------------
# The packed vectors: the state (axis-major blocks of AXIS_STATE, then GLOBAL_STATE) and the
# config the compiled update reads (PARAMETERS).

AXIS_STATE = PackedLayout("estimator.axis_state", [
    ("theta", 3),                               # [K_e L, D_e L, b] (N, N s, N), (11)
    ("Gamma", (3, 3)),                          # covariance of theta, (13), symmetric
    ("x_latch", 1),                             # tool position at the latest onset (m)
    ("sum_x", 1), ("sum_v", 1), ("sum_F", 1),   # latch-window sums of x, x', F_e
    ("last_x", 1),                              # tool position at the last valid sample (m)
    ("freeze_steps", 1),                        # RLS steps with Gamma frozen (count)
    ("push_sign", 1),                           # push sign at the latest latch (-1, 0, 1)
])
GLOBAL_STATE = PackedLayout("estimator.global_state", [
    ("in_contact", 1), ("count_on", 1), ("count_off", 1), ("nan_events", 1),
    ("onsets", 1), ("rls_steps", 1),
])
PARAMETERS = PackedLayout("estimator.parameters", [
    ("mu1", 1), ("mu2", 1), ("rho_M", 1), ("directional", 1), ("L", 1),
    ("force_on", 1), ("force_off", 1), ("samples_on", 1), ("samples_off", 1),
    ("Gamma0", 3), ("push_threshold", 1), ("Ke_prior", 1), ("De_prior", 1),
    ("Ke_min", 1), ("De_min", 1), ("xe_max", 1),
])

#: The outputs, in port order (discrete-state groups 1-7): ``num_axes`` values each,
#: ``in_contact`` 1. :func:`estimator_outputs` fills a plain tuple of arrays in this order.
OUTPUT_NAMES = ("Ke_hat", "De_hat", "xe_hat", "in_contact", "Ke_last", "De_last", "push_sign")

# Offsets: module-level ints, compile-time constants in the kernels.
_AXIS = AXIS_STATE.size
_THETA, _GAMMA, _X_LATCH, _SUM_X, _SUM_V, _SUM_F, _LAST_X, _FREEZE, _PUSH = (
    AXIS_STATE.offset(name) for name in AXIS_STATE.names)
_IN_CONTACT, _COUNT_ON, _COUNT_OFF, _NAN_EVENTS, _ONSETS, _RLS_STEPS = (
    GLOBAL_STATE.offset(name) for name in GLOBAL_STATE.names)
(_MU1, _MU2, _RHO_M, _DIRECTIONAL, _L, _FORCE_ON, _FORCE_OFF, _SAMPLES_ON, _SAMPLES_OFF,
 _GAMMA0, _PUSH_THRESHOLD, _KE_PRIOR, _DE_PRIOR, _KE_MIN, _DE_MIN, _XE_MAX) = (
    PARAMETERS.offset(name) for name in PARAMETERS.names)


def pack_parameters(cfg: RlsConfig) -> np.ndarray:
    """The config as the :data:`PARAMETERS` vector the compiled functions read."""
    return PARAMETERS.pack(
        mu1=cfg.mu1, mu2=cfg.mu2, rho_M=cfg.rho_M, L=cfg.length_scale,
        directional=1.0 if cfg.forgetting == "directional" else 0.0,
        force_on=cfg.contact_force_on, force_off=cfg.contact_force_off,
        samples_on=cfg.contact_samples_on, samples_off=cfg.contact_samples_off,
        Gamma0=[cfg.Gamma0[0], cfg.Gamma0[1], cfg.Gamma0_offset],
        push_threshold=cfg.push_sign_threshold, Ke_prior=cfg.Ke_prior, De_prior=cfg.De_prior,
        Ke_min=cfg.Ke_min, De_min=cfg.De_min, xe_max=cfg.xe_correction_max)


def initial_state(cfg: RlsConfig, num_axes: int) -> np.ndarray:
    """The state before any sample: the prior ``theta``, ``Gamma(0)``, counters 0."""
    L = cfg.length_scale
    block = AXIS_STATE.pack(theta=[cfg.Ke_prior * L, cfg.De_prior * L, 0.0],
                            Gamma=np.diag([cfg.Gamma0[0], cfg.Gamma0[1], cfg.Gamma0_offset]))
    return np.concatenate([np.tile(block, num_axes), GLOBAL_STATE.zeros()])


@njit(inline="always")
def _theta(axis):
    """``theta`` (3,) of an axis block of :data:`AXIS_STATE` (a view)."""
    return axis[_THETA:_THETA + 3]


@njit(inline="always")
def _Gamma(axis):
    """``Gamma`` of an axis block of :data:`AXIS_STATE`: the 3x3 covariance as 9 values, row
    major (a view)."""
    return axis[_GAMMA:_GAMMA + 9]


@njit(inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


# ---------------------------------------------------------------------------------------------
# (12)-(13): one RLS step per axis, and the covariance bound rho_M.


@njit(inline="always")
def lambda_max_sym3(Gamma) -> float:
    """Largest eigenvalue of a symmetric 3x3 ``Gamma`` (9 values, row major) in closed form
    (trigonometric solution of the characteristic cubic)."""
    a, b, c = Gamma[0], Gamma[4], Gamma[8]
    d, e, f = Gamma[1], Gamma[2], Gamma[5]
    off = d * d + e * e + f * f
    if off == 0.0:
        return max(a, b, c)
    q = (a + b + c) / 3.0
    p = math.sqrt(((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * off) / 6.0)
    ia, ib, ic = (a - q) / p, (b - q) / p, (c - q) / p
    idd, ie, iff = d / p, e / p, f / p
    r = 0.5 * (ia * (ib * ic - iff * iff) - idd * (idd * ic - iff * ie)
               + ie * (idd * iff - ib * ie))
    r = min(1.0, max(-1.0, r))
    return q + 2.0 * p * math.cos(math.acos(r) / 3.0)


@njit(inline="always")
def covariance_frozen(Gamma, rho_M: float) -> bool:
    """The wind-up bound of (13): ``lambda_max(Gamma) >= rho_M`` for a PSD 3x3 ``Gamma`` (9
    values, row major; ``max(diag) <= lambda_max <= trace``: the closed form only near the
    bound)."""
    if Gamma[0] + Gamma[4] + Gamma[8] < rho_M:
        return False
    if Gamma[0] >= rho_M or Gamma[4] >= rho_M or Gamma[8] >= rho_M:
        return True
    return lambda_max_sym3(Gamma) >= rho_M


@njit(inline="always")
def _step_scalars(eps: float, r: float, frozen: bool, p):
    """``(gain, w, scale)`` of one step of (13) for ``eps`` and ``r = phi^T Gamma phi``:
    ``theta_k = theta + gain Gamma phi``, ``Gamma_k = (Gamma - w Gamma phi phi^T Gamma) scale``.

    - frozen (``lambda_max(Gamma) >= rho_M``): ``Gamma_k = Gamma`` and the a-posteriori form
      ``gain = eps / (1 / mu2 + r)``;
    - exponential forgetting, ``Gamma_k^-1 = mu1 Gamma^-1 + mu2 phi phi^T``:
      ``gain = w = 1 / s``, ``s = mu1 / mu2 + r``, ``scale = 1 / mu1``;
    - directional forgetting (Kulhavy), ``Gamma_k^-1 = Gamma^-1 + beta phi phi^T``,
      ``beta = mu2 - (1 - mu1) / r``: ``gain = mu2 eps / (mu1 + mu2 r)``,
      ``w = beta / (mu1 + mu2 r)``; nothing changes when ``r = 0``.
    """
    mu1, mu2 = p[_MU1], p[_MU2]
    if frozen:
        return eps / (1.0 / mu2 + r), 0.0, 1.0
    if p[_DIRECTIONAL] > 0.5:
        if r <= 0.0:  # Gamma phi = 0 (Gamma PSD): nothing to learn or forget
            return 0.0, 0.0, 1.0
        inv_den = 1.0 / (mu1 + mu2 * r)
        return mu2 * eps * inv_den, (mu2 - (1.0 - mu1) / r) * inv_den, 1.0
    inv_s = 1.0 / (mu1 / mu2 + r)
    return eps * inv_s, inv_s, 1.0 / mu1


@njit(inline="always")
def rls_update(theta, Gamma, phi, F_e: float, p, theta_new, Gamma_new):
    """One step of the RLS law (12)-(13) on one axis, with forgetting and the bound ``rho_M``.

    Args:
        theta (3,), Gamma (9,): before the step (read only); ``Gamma`` is the symmetric PSD
            3x3 covariance, row major.
        phi: the regressor (11), 3 values; F_e: the measured force on the environment (N).
        p: :data:`PARAMETERS` (``mu1``, ``mu2``, ``rho_M``, ``directional`` are read).
        theta_new, Gamma_new: receive the step (:func:`_step_scalars`); on a numerical
            breakdown (a non-finite value or a negative variance; never seen) ``theta`` and
            ``Gamma``, so the axis holds.

    Returns:
        ``(eps, frozen)``: the a-priori error ``eps = F_e - phi^T theta`` (N) of (13), and
        whether ``Gamma`` was frozen (False on a breakdown).
    """
    eps = F_e - _dot(phi, theta)
    Gamma_phi = (_dot(Gamma[0:3], phi), _dot(Gamma[3:6], phi), _dot(Gamma[6:9], phi))
    frozen = covariance_frozen(Gamma, p[_RHO_M])
    gain, w, scale = _step_scalars(eps, _dot(phi, Gamma_phi), frozen, p)
    total = 0.0
    for i in range(3):
        theta_new[i] = theta[i] + Gamma_phi[i] * gain
        total += theta_new[i]
        for j in range(3):
            ij = 3 * i + j
            if frozen:
                Gamma_new[ij] = Gamma[ij]
            else:
                Gamma_new[ij] = (Gamma[ij] - Gamma_phi[i] * Gamma_phi[j] * w) * scale
            total += Gamma_new[ij]
    variances = Gamma_new[0] >= 0.0 and Gamma_new[4] >= 0.0 and Gamma_new[8] >= 0.0
    if variances and math.isfinite(total):
        return eps, frozen
    theta_new[:] = theta
    Gamma_new[:] = Gamma
    return eps, False


def rls_step(theta, Gamma, phi, F_e: float, mu1: float, mu2: float, rho_M: float, *,
             directional: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`rls_update` on new arrays (for analyses and tests): returns
    ``(theta, Gamma, eps)`` after one step of (13)."""
    p = PARAMETERS.pack(mu1=mu1, mu2=mu2, rho_M=rho_M, directional=float(directional))
    theta_new, Gamma_new = np.empty(3), np.empty(9)
    eps, _ = rls_update(np.array(theta, dtype=float), np.array(Gamma, dtype=float).ravel(),
                        tuple(float(value) for value in phi), float(F_e), p, theta_new,
                        Gamma_new)
    return theta_new, Gamma_new.reshape(3, 3), eps


def lyapunov_v_theta(theta_hat: np.ndarray, Gamma: np.ndarray, theta_true: np.ndarray) -> float:
    """(14): ``V_theta = theta~^T Gamma^-1 theta~``, ``theta~ = theta_hat - theta_true``, on the
    estimated parameters (those whose row of ``Gamma`` is not zero; an analysis, not compiled).
    """
    theta_err = np.asarray(theta_hat, dtype=float) - np.asarray(theta_true, dtype=float)
    Gamma = np.asarray(Gamma, dtype=float)
    active = np.diag(Gamma) > 0.0
    err = theta_err[active]
    return float(err @ np.linalg.solve(Gamma[np.ix_(active, active)], err))


# ---------------------------------------------------------------------------------------------
# Remark 4: the contact detector, the latch and the rest position.


@njit(inline="always")
def contact_detector_step(in_contact: bool, count_on: int, count_off: int, force_norm: float,
                          p) -> tuple[bool, int, int]:
    """Force-norm threshold with hysteresis and debounce (Remark 4's contact).

    Out of contact, ``count_on`` counts consecutive samples with ``force_norm > force_on``;
    contact is made when it reaches ``samples_on``. In contact, ``count_off`` counts
    consecutive samples with ``force_norm < force_off``; contact breaks at ``samples_off``
    (:data:`PARAMETERS`). Returns ``(in_contact, count_on, count_off)`` after the sample (both
    counters 0 after a transition)."""
    if not in_contact:
        count_on = count_on + 1 if force_norm > p[_FORCE_ON] else 0
        if count_on >= p[_SAMPLES_ON]:
            return True, 0, 0
        return False, count_on, 0
    count_off = count_off + 1 if force_norm < p[_FORCE_OFF] else 0
    if count_off >= p[_SAMPLES_OFF]:
        return False, 0, 0
    return True, 0, count_off


@njit(inline="always")
def _accumulate_latch_window(axis, x: float, v: float, F_e: float, first: bool) -> None:
    """The latch window of an axis block: ``x_latch`` is the position at the first sample above
    ``force_on``; the sums of ``x``, ``x'``, ``F_e`` over the window initialise ``b``."""
    if first:
        axis[_X_LATCH] = x
        axis[_SUM_X] = 0.0
        axis[_SUM_V] = 0.0
        axis[_SUM_F] = 0.0
    axis[_SUM_X] += x
    axis[_SUM_V] += v
    axis[_SUM_F] += F_e


@njit(inline="always")
def latch(axis, p) -> None:
    """Contact made, on an axis block: ``b`` from the window means,
    ``b0 = F_e - D^_e x' - K^_e (x - x_latch)`` with the current (warm-started) ``K^_e``,
    ``D^_e`` (0 with ``Gamma0_offset = 0``, the paper's two parameters), ``Gamma = Gamma(0)``,
    and the push sign of the mean force on the tool (0 below ``push_threshold``)."""
    count, inv_L = p[_SAMPLES_ON], 1.0 / p[_L]
    mean_x, mean_v, mean_F = axis[_SUM_X] / count, axis[_SUM_V] / count, axis[_SUM_F] / count
    push = -mean_F  # the force on the tool, F_ext = -F_e
    axis[_PUSH] = math.copysign(1.0, push) if abs(push) > p[_PUSH_THRESHOLD] else 0.0
    theta = _theta(axis)
    if p[_GAMMA0 + 2] > 0.0:
        theta[2] = (mean_F - theta[1] * (mean_v * inv_L)
                    - theta[0] * ((mean_x - axis[_X_LATCH]) * inv_L))
    else:
        theta[2] = 0.0
    Gamma = _Gamma(axis)
    for i in range(3):
        for j in range(3):
            Gamma[3 * i + j] = p[_GAMMA0 + i] if i == j else 0.0


@njit(inline="always")
def xe_from_offset(x_latch: float, Ke: float, b: float, correction_max: float) -> float:
    """The rest position of (8) that makes ``K^_e (x - x^_e) + D^_e x' = phi^T theta^``:
    ``x^_e = x_latch - b / K^_e`` (m), ``|b / K^_e|`` clipped to ``correction_max``;
    ``x_latch`` when ``K^_e <= 0``."""
    if Ke <= 0.0:
        return x_latch
    return x_latch - min(correction_max, max(-correction_max, b / Ke))


# ---------------------------------------------------------------------------------------------
# The outputs and the periodic update.


@njit(inline="always")
def _last_estimate_holds(s, p, n: int) -> bool:
    """Whether the last contact's estimate still describes the world: in contact, or after a
    release while the tool is not where that estimate predicts a push (norm over the axes of
    ``push_sign``) above ``force_on``; False before the first contact."""
    if s[_AXIS * n + _ONSETS] < 0.5:
        return False
    if s[_AXIS * n + _IN_CONTACT] > 0.5:
        return True
    push_sq = 0.0
    for o in range(0, _AXIS * n, _AXIS):
        Ke = max(s[o + _THETA] / p[_L], 0.0)
        xe = xe_from_offset(s[o + _X_LATCH], Ke, s[o + _THETA + 2], p[_XE_MAX])
        push = max(-Ke * (s[o + _LAST_X] - xe) * s[o + _PUSH], 0.0)
        push_sq += push * push
    return math.sqrt(push_sq) <= p[_FORCE_ON]


@njit(inline="always")
def estimator_outputs(s, p, out) -> None:
    """The outputs of the state ``s`` into ``out`` (arrays, :data:`OUTPUT_NAMES`): in contact
    ``K^_e``, ``D^_e`` clamped below at ``Ke_min``, ``De_min``, else the prior; ``x^_e`` of
    :func:`xe_from_offset` (the tool position before the first contact); ``Ke_last``,
    ``De_last`` the last contact's estimate while it holds (:func:`_last_estimate_holds`),
    else the prior; the push signs."""
    Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign = out
    n = Ke_hat.shape[0]
    in_contact = s[_AXIS * n + _IN_CONTACT] > 0.5
    no_onset = s[_AXIS * n + _ONSETS] < 0.5
    holds = _last_estimate_holds(s, p, n)
    for i in range(n):
        o = _AXIS * i
        Ke, De = s[o + _THETA] / p[_L], s[o + _THETA + 1] / p[_L]
        Ke_out, De_out = max(Ke, p[_KE_MIN]), max(De, p[_DE_MIN])
        Ke_hat[i] = Ke_out if in_contact else p[_KE_PRIOR]
        De_hat[i] = De_out if in_contact else p[_DE_PRIOR]
        if not in_contact and no_onset:
            xe_hat[i] = s[o + _LAST_X]
        else:
            xe_hat[i] = xe_from_offset(s[o + _X_LATCH], Ke, s[o + _THETA + 2], p[_XE_MAX])
        Ke_last[i] = Ke_out if holds else p[_KE_PRIOR]
        De_last[i] = De_out if holds else p[_DE_PRIOR]
        push_sign[i] = s[o + _PUSH]
    contact[0] = 1.0 if in_contact else 0.0


@njit(inline="always")
def _update_state(state, x, v, F_ext, force_norm: float, p, s) -> None:
    """One sample of finite inputs, from ``state`` into ``s`` (a copy of it on entry): the
    contact detector; out of contact the latch window and, at contact, the latch; in contact
    (and ``force_norm >= force_off``: a leaving tool gives no Kelvin-Voigt data) one step of
    (13) per axis with ``phi = [(x - x_latch) / L, x' / L, 1]``."""
    n = x.shape[0]
    g = _AXIS * n
    was_in_contact = s[g + _IN_CONTACT] > 0.5
    in_contact, count_on, count_off = contact_detector_step(
        was_in_contact, int(s[g + _COUNT_ON]), int(s[g + _COUNT_OFF]), force_norm, p)
    inv_L = 1.0 / p[_L]
    for i in range(n):
        o = _AXIS * i
        if not was_in_contact:
            if force_norm > p[_FORCE_ON]:
                _accumulate_latch_window(s[o:o + _AXIS], x[i], v[i], -F_ext[i],
                                         s[g + _COUNT_ON] < 0.5)
            if in_contact:
                latch(s[o:o + _AXIS], p)
        elif in_contact and force_norm >= p[_FORCE_OFF]:
            old, new = state[o:o + _AXIS], s[o:o + _AXIS]
            phi = ((x[i] - old[_X_LATCH]) * inv_L, v[i] * inv_L, 1.0)
            _, frozen = rls_update(_theta(old), _Gamma(old), phi, -F_ext[i], p, _theta(new),
                                   _Gamma(new))
            if frozen:
                new[_FREEZE] += 1.0
        s[o + _LAST_X] = x[i]
    if not was_in_contact and in_contact:
        s[g + _ONSETS] += 1.0
    elif was_in_contact and in_contact and force_norm >= p[_FORCE_OFF]:
        s[g + _RLS_STEPS] += 1.0
    s[g + _IN_CONTACT] = 1.0 if in_contact else 0.0
    s[g + _COUNT_ON] = float(count_on)
    s[g + _COUNT_OFF] = float(count_off)


@njit
def estimator_step(state, x, v, F_ext, force_norm: float, p, s, out) -> bool:
    """The periodic update: the new state from ``state`` and the inputs (m, m/s, N, ``num_axes``
    each) into ``s``, and its outputs into ``out`` (:func:`estimator_outputs`). A sample with a
    non-finite input is skipped (only ``nan_events`` grows).

    ``force_norm`` is ``math.hypot(*F_ext)``, or negative: then ``sqrt(sum F_ext^2)`` is used
    (within a few ulps of ``hypot``), unless it lies within a relative 1e-9 of a detector
    threshold; there nothing is written and False is returned, for the caller to pass the
    exact ``hypot``. Returns True when the update is done."""
    n = x.shape[0]
    sum_x, sum_v, sum_F = 0.0, 0.0, 0.0
    for i in range(n):
        sum_x += x[i]
        sum_v += v[i]
        sum_F += -F_ext[i]
    finite = math.isfinite(sum_x + sum_v + sum_F)  # one sum catches any NaN or inf
    if finite and force_norm < 0.0:
        squares = 0.0
        for i in range(n):
            squares += F_ext[i] * F_ext[i]
        force_norm = math.sqrt(squares)
        force_on, force_off = p[_FORCE_ON], p[_FORCE_OFF]
        if (abs(force_norm - force_on) <= 1e-9 * force_on
                or abs(force_norm - force_off) <= 1e-9 * force_off):
            return False
    s[:] = state
    if finite:
        _update_state(state, x, v, F_ext, force_norm, p, s)
    else:
        s[_AXIS * n + _NAN_EVENTS] += 1.0
    estimator_outputs(s, p, out)
    return True

