"""Remark 6: passivity of the varying target model and the energy balance of ``V_e``."""

import numpy as np

from mfi_drake.tools.certify.common import _not_applicable, _result

__all__ = ["energy_balance_certificate", "passivity_certificate", "piecewise_derivative",
           "reference_resets"]


def passivity_certificate(t: np.ndarray, Md: np.ndarray, Dd: np.ndarray, Kd: np.ndarray,
                          tolerance: float = 1e-6) -> dict:
    """Remark 6: ``M_d' - 2 D_d <= 0`` and ``K_d' <= 0`` on every axis, from forward
    differences of the logged diagonals (N, 6). Margin: ``min(2 D_d - M_d', -K_d')`` (mixed
    units: kg/s and N/m/s), at least ``-tolerance`` to hold. A target model with any NaN or
    infinite sample is not applicable (``certify_arrays`` names the count of such rows)."""
    t = np.asarray(t, float)
    Md, Dd, Kd = (np.asarray(a, float) for a in (Md, Dd, Kd))
    counts = {"samples": len(t)}
    if len(t) < 2 or not np.all(np.isfinite(Md)) or not np.all(np.isfinite(Kd)) \
            or not np.all(np.isfinite(Dd)):
        return _not_applicable("passivity", "no (finite) target model in the log")
    dt = np.diff(t)[:, None]
    Md_dot = np.diff(Md, axis=0) / dt
    Kd_dot = np.diff(Kd, axis=0) / dt
    damping = 2.0 * Dd[:-1] - Md_dot
    stiffness = -Kd_dot
    worst_damping = np.unravel_index(int(np.argmin(damping)), damping.shape)
    worst_stiffness = np.unravel_index(int(np.argmin(stiffness)), stiffness.shape)
    counts["steps_violating_damping"] = int(np.count_nonzero(np.any(damping < -tolerance, 1)))
    counts["steps_violating_stiffness"] = int(np.count_nonzero(
        np.any(stiffness < -tolerance, 1)))
    m_d, m_k = float(damping[worst_damping]) + 0.0, float(stiffness[worst_stiffness]) + 0.0
    worst = worst_damping if m_d < m_k else worst_stiffness
    margin = min(m_d, m_k) + 0.0  # + 0.0: no "-0" for a constant schedule
    return _result("passivity", margin >= -tolerance, margin, float(t[worst[0]]),
                   "kg/s | N/m/s", counts, damping_margin=m_d, stiffness_margin=m_k,
                   worst_axis=int(worst[1]), tolerance=tolerance,
                   stiffness_increase_time=(float(t[worst_stiffness[0]])
                                            if m_k < -tolerance else None))


def energy_balance_certificate(t: np.ndarray, e: np.ndarray, e_dot: np.ndarray,
                               Md: np.ndarray, Kd: np.ndarray, Kf: np.ndarray,
                               e_f: np.ndarray, reaching_power: np.ndarray | None = None,
                               jumps: np.ndarray | None = None,
                               tolerance: float = 1e-3, Dd: np.ndarray | None = None) -> dict:
    """The closed loop's energy balance of the target model (17), Remark 6:
    ``V_e(t) - V_e(0) <= int_0^t (P + S) dt + tolerance``.

    ``V_e = 1/2 e'^T M_d e' + 1/2 e^T K_d e``, the port power ``P = e'^T (-K_f e_f)`` and the
    schedule terms ``S = 1/2 e'^T (M_d' - 2 D_d) e' + 1/2 e^T K_d' e`` (arrays (N, 3), diagonals
    (N, 3); ``M_d', K_d'`` by forward differences; ``D_d`` None: zero), integrated by the
    trapezoidal rule. On the target model ``V_e' = P + S`` exactly; what the closed loop adds
    is the reaching term of (24), ``R = e'^T M_d (s' - A s)``, so the excess
    ``E(t) = sum over steps (dV_e - (P + S) dt)`` measures energy the loop put into the target
    model's storage beyond what its ports and schedule supply. The verdict is on
    ``max_t E <= tolerance``; ``int R dt`` (``reaching_power``, zeros if None) is reported beside
    it (``reaching_energy``: E should match it) and does not enter the verdict. Steps flagged in
    ``jumps`` (N-1, storage resets such as a re-anchored reference) are left out of both sides
    and counted as not applicable (``storage_reset``). Steps with a NaN or infinite sample
    (bad evidence, not a reset) are left out too but counted apart (``non_finite``); a run with
    any is never a pass (:func:`mfi_drake.tools.certify.run.certify_arrays` makes a passing
    balance not applicable, a failing one stays failed). Margin ``tolerance - max_t E`` (J)."""
    t = np.asarray(t, float)
    e, e_dot, Md, Kd, Kf, e_f = (np.asarray(a, float) for a in (e, e_dot, Md, Kd, Kf, e_f))
    Dd = np.zeros_like(Md) if Dd is None else np.asarray(Dd, float)
    n = len(t)
    if n < 2 or not (np.all(np.isfinite(Md)) and np.all(np.isfinite(Kd))
                     and np.all(np.isfinite(Kf)) and np.all(np.isfinite(Dd))):
        return _not_applicable("energy_balance", "no (finite) target model in the log")
    V_e = 0.5 * np.sum(Md * e_dot**2, 1) + 0.5 * np.sum(Kd * e**2, 1)
    P = np.sum(e_dot * (-Kf * e_f), 1)
    dt = np.diff(t)
    Md_dot = np.diff(Md, axis=0) / dt[:, None]
    Kd_dot = np.diff(Kd, axis=0) / dt[:, None]
    Md_dot = np.vstack([Md_dot, Md_dot[-1:]])
    Kd_dot = np.vstack([Kd_dot, Kd_dot[-1:]])
    S = 0.5 * np.sum((Md_dot - 2.0 * Dd) * e_dot**2, 1) + 0.5 * np.sum(Kd_dot * e**2, 1)
    R = np.zeros(n) if reaching_power is None else np.asarray(reaching_power, float)
    port = 0.5 * (P[:-1] + P[1:]) * dt
    schedule = 0.5 * (S[:-1] + S[1:]) * dt
    reaching = 0.5 * (R[:-1] + R[1:]) * dt
    dV = np.diff(V_e)
    resets = np.zeros(n - 1, bool) if jumps is None else np.asarray(jumps, bool)
    non_finite = ~(np.isfinite(dV) & np.isfinite(port + schedule)) & ~resets
    ok = ~(resets | non_finite)
    counts = {"steps": n - 1, "steps_tested": int(np.count_nonzero(ok)),
              "not_applicable": {"storage_reset": int(np.count_nonzero(resets)),
                                 "non_finite": int(np.count_nonzero(non_finite))}}
    if not np.any(ok):
        return _result("energy_balance", None, np.nan, np.nan, "J", counts,
                       reason="no step with finite samples to test")
    E = np.concatenate([[0.0], np.cumsum(np.where(ok, dV - port - schedule, 0.0))])
    worst = int(np.argmax(E))
    margin = tolerance - float(E[worst])
    reaching_ok = ok & np.isfinite(reaching)
    return _result("energy_balance", margin >= 0.0, margin, float(t[worst]), "J", counts,
                   excess_max=float(E[worst]), excess_final=float(E[-1]),
                   port_energy=float(np.sum(port[ok])),
                   schedule_energy=float(np.sum(schedule[ok])),
                   reaching_energy=float(np.sum(reaching[reaching_ok])),
                   storage_change=float(np.sum(dV[ok])), V_e_max=float(np.nanmax(V_e)),
                   tolerance=tolerance)


def reference_resets(t: np.ndarray, replan_period: float | None) -> np.ndarray:
    """Steps ``k -> k+1`` (N-1 flags) across which the replanner re-anchored ``x_r``: ``t_k`` a
    multiple of its period (the log shows the new plan from ``t_k + T`` on). None: no resets."""
    t = np.asarray(t, float)
    if replan_period is None:
        return np.zeros(len(t) - 1, bool)
    phase = t[:-1] / replan_period
    return np.abs(phase - np.round(phase)) < 1e-6


def piecewise_derivative(t: np.ndarray, y: np.ndarray, resets: np.ndarray) -> np.ndarray:
    """Time derivative of ``y`` (N, ...) by one-sided differences that never cross a reset
    step: forward at each sample, backward where the forward step is a reset (or the end)."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    dt = np.diff(t).reshape((-1,) + (1,) * (y.ndim - 1))
    forward = np.diff(y, axis=0) / dt
    out = np.empty_like(y)
    out[:-1] = forward
    out[-1] = forward[-1]
    bad = np.flatnonzero(np.asarray(resets, bool))
    for k in bad:
        out[k] = forward[k - 1] if k >= 1 and not resets[k - 1] else np.nan
    return out
