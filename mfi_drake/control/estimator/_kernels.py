"""Compiled kernels of the RLS environment estimator: the 1 kHz update in one call.

The scalar equations are ``njit`` of their numpy reference in
:mod:`mfi_drake.control.estimator.equations` (compiled from there, not written twice).
:func:`estimator_step_kernel` is :func:`~.equations.estimator_update_reference` followed by
:func:`~.equations.estimator_outputs_reference`, written in place on the packed state for
speed (one Python-to-numba call per step): the same operations in the same order, so the same
numbers (``tests/control/test_estimation.py`` compares them step by step to 1e-12). The config
travels as the packed vector :data:`PARAMETERS` (:func:`kernel_parameters`).
"""

import math

import numpy as np

from mfi_drake._jit import njit
from mfi_drake._packed import PackedLayout
from mfi_drake.control.estimator import equations
from mfi_drake.control.estimator.config import RlsConfig
from mfi_drake.control.estimator.equations import (
    _COUNT_OFF,
    _COUNT_ON,
    _FREEZE,
    _G_BB,
    _G_DB,
    _G_DD,
    _G_KB,
    _G_KD,
    _G_KK,
    _IN_CONTACT,
    _LAST_X,
    _NAN_EVENTS,
    _NUM_AXIS_FIELDS,
    _ONSETS,
    _PUSH,
    _RLS_STEPS,
    _SUM_F,
    _SUM_V,
    _SUM_X,
    _TH_B,
    _TH_D,
    _TH_K,
    _X_LATCH,
)

__all__ = ["PARAMETERS", "estimator_step_kernel", "kernel_parameters"]

#: The config as the float64 vector the compiled step reads.
PARAMETERS = PackedLayout("estimator.parameters", [
    ("mu1", 1), ("mu2", 1), ("rho_M", 1), ("inv_L", 1), ("L", 1),
    ("force_on", 1), ("force_off", 1), ("samples_on", 1), ("samples_off", 1),
    ("Gamma0_K", 1), ("Gamma0_D", 1), ("Gamma0_b", 1), ("push_threshold", 1),
    ("Ke_prior", 1), ("De_prior", 1), ("Ke_min", 1), ("De_min", 1), ("xe_max", 1),
    ("directional", 1),
])
(_P_MU1, _P_MU2, _P_RHO_M, _P_INV_L, _P_L, _P_FORCE_ON, _P_FORCE_OFF, _P_SAMPLES_ON,
 _P_SAMPLES_OFF, _P_GAMMA0_K, _P_GAMMA0_D, _P_GAMMA0_B, _P_PUSH_THRESHOLD, _P_KE_PRIOR,
 _P_DE_PRIOR, _P_KE_MIN, _P_DE_MIN, _P_XE_MAX, _P_DIRECTIONAL) = (
    PARAMETERS.offset(n) for n in PARAMETERS.names)


def kernel_parameters(cfg: RlsConfig) -> np.ndarray:
    """The config as the float64 vector the compiled step reads (:data:`PARAMETERS`)."""
    return PARAMETERS.pack(
        mu1=cfg.mu1, mu2=cfg.mu2, rho_M=cfg.rho_M, inv_L=1.0 / cfg.length_scale,
        L=cfg.length_scale, force_on=cfg.contact_force_on, force_off=cfg.contact_force_off,
        samples_on=cfg.contact_samples_on, samples_off=cfg.contact_samples_off,
        Gamma0_K=cfg.Gamma0[0], Gamma0_D=cfg.Gamma0[1], Gamma0_b=cfg.Gamma0_offset,
        push_threshold=cfg.push_sign_threshold, Ke_prior=cfg.Ke_prior, De_prior=cfg.De_prior,
        Ke_min=cfg.Ke_min, De_min=cfg.De_min, xe_max=cfg.xe_correction_max,
        directional=1.0 if cfg.forgetting == "directional" else 0.0)


rls_step_packed_kernel = njit(equations.rls_step_packed)
_contact_detector_step_kernel = njit(equations.contact_detector_step)
_xe_from_offset_kernel = njit(equations.xe_from_offset)



@njit
def _maximum_kernel(value, floor):
    """``np.maximum(value, floor)`` on scalars (NaN propagates)."""
    return value if (value >= floor or value != value) else floor


@njit
def _rls_axis_kernel(s, o, p0, p1, p2, y, mu1, mu2, rho_M, directional):
    """:func:`~.equations.rls_step_packed` (compiled) on the axis block at ``s[o:]``, in place (held
    on a numerical breakdown; the freeze counter incremented when frozen)."""
    out = rls_step_packed_kernel(s[o + _TH_K], s[o + _TH_D], s[o + _TH_B], s[o + _G_KK],
                              s[o + _G_DD], s[o + _G_BB], s[o + _G_KD], s[o + _G_KB],
                              s[o + _G_DB], p0, p1, p2, y, mu1, mu2, rho_M, directional)
    if out is None:
        return
    t0, t1, t2, a, b, c, d, e, f, _, frozen = out
    s[o + _TH_K], s[o + _TH_D], s[o + _TH_B] = t0, t1, t2
    s[o + _G_KK], s[o + _G_DD], s[o + _G_BB] = a, b, c
    s[o + _G_KD], s[o + _G_KB], s[o + _G_DB] = d, e, f
    if frozen:
        s[o + _FREEZE] += 1.0


@njit
def _outputs_kernel(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign):
    """:func:`~.equations.estimator_outputs_reference` of the main state ``s`` into the
    output arrays."""
    g = _NUM_AXIS_FIELDS * n
    in_contact = s[g + _IN_CONTACT] > 0.5
    no_onset = s[g + _ONSETS] < 0.5
    L, xe_max = p[_P_L], p[_P_XE_MAX]
    holds = not no_onset
    if holds and not in_contact:
        push_sq = 0.0
        for i in range(n):
            o = _NUM_AXIS_FIELDS * i
            Ke = _maximum_kernel(s[o + _TH_K] / L, 0.0)
            xe = _xe_from_offset_kernel(s[o + _X_LATCH], Ke, s[o + _TH_B], xe_max)
            push = _maximum_kernel(-Ke * (s[o + _LAST_X] - xe) * s[o + _PUSH], 0.0)
            push_sq += push * push
        holds = math.sqrt(push_sq) <= p[_P_FORCE_ON]
    for i in range(n):
        o = _NUM_AXIS_FIELDS * i
        Ke = s[o + _TH_K] / L
        De = s[o + _TH_D] / L
        Ke_out = _maximum_kernel(Ke, p[_P_KE_MIN])
        De_out = _maximum_kernel(De, p[_P_DE_MIN])
        Ke_hat[i] = Ke_out if in_contact else p[_P_KE_PRIOR]
        De_hat[i] = De_out if in_contact else p[_P_DE_PRIOR]
        if not in_contact and no_onset:
            xe_hat[i] = s[o + _LAST_X]
        else:
            xe_hat[i] = _xe_from_offset_kernel(s[o + _X_LATCH], Ke, s[o + _TH_B], xe_max)
        Ke_last[i] = Ke_out if holds else p[_P_KE_PRIOR]
        De_last[i] = De_out if holds else p[_P_DE_PRIOR]
        push_sign[i] = s[o + _PUSH]
    contact[0] = 1.0 if in_contact else 0.0


@njit
def estimator_step_kernel(state, x, v, f, force_norm, p, s, Ke_hat, De_hat, xe_hat, contact,
                      Ke_last, De_last, push_sign):
    """:func:`~.equations.estimator_update_reference` of the main state ``state`` into ``s``,
    and the outputs of the new state (:func:`~.equations.estimator_outputs_reference`) into the
    output arrays; ``p`` is :func:`kernel_parameters`.

    ``force_norm`` is ``math.hypot(*F_ext)``, or negative: then the kernel computes it as
    ``sqrt(sum F_ext^2)`` (within a few ulps of hypot), which decides the contact detector's
    comparisons as hypot does unless it lies within a relative 1e-9 of a threshold; there it
    returns False having done nothing, for the caller to pass the exact hypot. Returns True
    when the update is done."""
    n = x.shape[0]
    g = _NUM_AXIS_FIELDS * n
    force_on, force_off = p[_P_FORCE_ON], p[_P_FORCE_OFF]
    sum_x, sum_v, sum_F = 0.0, 0.0, 0.0
    for i in range(n):
        sum_x += x[i]
        sum_v += v[i]
        sum_F += -f[i]
    finite = math.isfinite(sum_x + sum_v + sum_F)
    if finite and force_norm < 0.0:
        squares = 0.0
        for i in range(n):
            squares += f[i] * f[i]
        force_norm = math.sqrt(squares)
        if (abs(force_norm - force_on) <= 1e-9 * force_on
                or abs(force_norm - force_off) <= 1e-9 * force_off):
            return False
    s[:] = state
    if not finite:
        s[g + _NAN_EVENTS] += 1.0
        _outputs_kernel(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign)
        return True
    inv_L = p[_P_INV_L]
    was_in_contact = s[g + _IN_CONTACT] > 0.5
    in_contact, count_on, count_off = _contact_detector_step_kernel(
        was_in_contact, int(s[g + _COUNT_ON]), int(s[g + _COUNT_OFF]), force_norm, force_on,
        force_off, int(p[_P_SAMPLES_ON]), int(p[_P_SAMPLES_OFF]))
    if not was_in_contact:
        if force_norm > force_on:
            first = s[g + _COUNT_ON] < 0.5
            for i in range(n):
                o = _NUM_AXIS_FIELDS * i
                if first:
                    s[o + _X_LATCH] = x[i]
                    s[o + _SUM_X] = 0.0
                    s[o + _SUM_V] = 0.0
                    s[o + _SUM_F] = 0.0
                s[o + _SUM_X] += x[i]
                s[o + _SUM_V] += v[i]
                s[o + _SUM_F] += -f[i]
        if in_contact:
            count = p[_P_SAMPLES_ON]
            for i in range(n):
                o = _NUM_AXIS_FIELDS * i
                mean_x = s[o + _SUM_X] / count
                mean_v = s[o + _SUM_V] / count
                mean_F = s[o + _SUM_F] / count
                push = -mean_F
                s[o + _PUSH] = (math.copysign(1.0, push) if abs(push) > p[_P_PUSH_THRESHOLD]
                                else 0.0)
                if p[_P_GAMMA0_B] > 0.0:
                    s[o + _TH_B] = (mean_F - s[o + _TH_D] * (mean_v * inv_L)
                                    - s[o + _TH_K] * ((mean_x - s[o + _X_LATCH]) * inv_L))
                else:
                    s[o + _TH_B] = 0.0
                s[o + _G_KK] = p[_P_GAMMA0_K]
                s[o + _G_DD] = p[_P_GAMMA0_D]
                s[o + _G_BB] = p[_P_GAMMA0_B]
                s[o + _G_KD] = 0.0
                s[o + _G_KB] = 0.0
                s[o + _G_DB] = 0.0
            s[g + _ONSETS] += 1.0
    elif in_contact and force_norm >= force_off:
        mu1, mu2, rho_M = p[_P_MU1], p[_P_MU2], p[_P_RHO_M]
        directional = p[_P_DIRECTIONAL] > 0.5
        for i in range(n):
            o = _NUM_AXIS_FIELDS * i
            _rls_axis_kernel(s, o, (x[i] - s[o + _X_LATCH]) * inv_L, v[i] * inv_L, 1.0, -f[i],
                         mu1, mu2, rho_M, directional)
        s[g + _RLS_STEPS] += 1.0
    s[g + _IN_CONTACT] = 1.0 if in_contact else 0.0
    s[g + _COUNT_ON] = float(count_on)
    s[g + _COUNT_OFF] = float(count_off)
    for i in range(n):
        s[_NUM_AXIS_FIELDS * i + _LAST_X] = x[i]
    _outputs_kernel(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign)
    return True
