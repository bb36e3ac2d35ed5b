"""Remark 6: passivity of the varying target model (17) and the energy balance of ``V_e``."""

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mfi_drake.control.target_model import (
    TargetModelConfig,
    admitted_in_full_at,
    switching_force_gain,
)
from mfi_drake.run.evidence import logged
from mfi_drake.tools.certify.common import (
    config_value,
    contact_debounce,
    not_applicable,
    result,
)

__all__ = ["TargetModelLog", "energy_balance_certificate", "passivity_certificate",
           "piecewise_derivative", "reference_resets", "remark6_on_run",
           "unadmitted_force_steps"]


@dataclass(frozen=True)
class TargetModelLog:
    """Diagonals of the target model (17) per sample, (N, axes): ``M_d`` (kg), ``K_d`` (N/m),
    ``K_f`` (1) and ``D_d`` (kg/s; None: zero)."""

    Md: np.ndarray
    Kd: np.ndarray
    Kf: np.ndarray
    Dd: np.ndarray | None = None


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
        return not_applicable("passivity", "no (finite) target model in the log")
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
    return result("passivity", margin >= -tolerance, margin, float(t[worst[0]]),
                  "kg/s | N/m/s", counts, damping_margin=m_d, stiffness_margin=m_k,
                  worst_axis=int(worst[1]), tolerance=tolerance,
                  stiffness_increase_time=(float(t[worst_stiffness[0]])
                                           if m_k < -tolerance else None))


def energy_balance_certificate(t: np.ndarray, e: np.ndarray, e_dot: np.ndarray,
                               e_f: np.ndarray, model: TargetModelLog,
                               reaching_power: np.ndarray | None = None,
                               jumps: np.ndarray | None = None,
                               tolerance: float = 1e-3,
                               axes_not_applicable: dict[str, np.ndarray] | None = None) -> dict:
    """The closed loop's energy balance of the target model (17), Remark 6:
    ``V_e(t) - V_e(0) <= int_0^t (P + S) dt + tolerance``, margin ``tolerance - max_t E`` (J).

    ``V_e = 1/2 e'^T M_d e' + 1/2 e^T K_d e``, the port power ``P = e'^T (-K_f e_f)`` and the
    schedule terms ``S = 1/2 e'^T (M_d' - 2 D_d) e' + 1/2 e^T K_d' e`` (``e, e', e_f`` (N, 3);
    ``M_d', K_d'`` by forward differences), integrated by the trapezoidal rule; ``E(t)`` is
    the accumulated excess ``dV_e - (P + S) dt``. The integral of the reaching term of (24),
    ``reaching_power = e'^T M_d (s' - A s)`` (W), is reported beside it, not judged. Steps
    flagged in ``jumps`` (N-1, storage resets) are not tested (``storage_reset``), nor are
    steps with a non-finite sample (``non_finite``).

    The matrices are diagonal, so the balance is a sum over axes. ``axes_not_applicable``
    maps a reason to an (N-1, axes) mask of the (step, axis) pairs where (24) is not claimed
    (:func:`remark6_on_run`); those terms are left out of ``E`` and their reaching energy is
    reported per reason."""
    t = np.asarray(t, float)
    Md, Kd, Kf = (np.asarray(a, float) for a in (model.Md, model.Kd, model.Kf))
    Dd = np.zeros_like(Md) if model.Dd is None else np.asarray(model.Dd, float)
    n = len(t)
    if n < 2 or not (np.all(np.isfinite(Md)) and np.all(np.isfinite(Kd))
                     and np.all(np.isfinite(Kf)) and np.all(np.isfinite(Dd))):
        return not_applicable("energy_balance", "no (finite) target model in the log")
    V_e, dV, port, schedule, reaching = _balance_terms(
        t, *(np.asarray(a, float) for a in (e, e_dot, e_f)), Md, Kd, Kf, Dd, reaching_power)
    resets = np.zeros(n - 1, bool) if jumps is None else np.asarray(jumps, bool)
    non_finite = ~np.all(np.isfinite(dV) & np.isfinite(port + schedule), axis=1) & ~resets
    ok = np.repeat(~(resets | non_finite)[:, None], dV.shape[1], axis=1)
    counts = {"steps": n - 1, "steps_tested": int(np.count_nonzero(ok[:, 0])),
              "not_applicable": {"storage_reset": int(np.count_nonzero(resets)),
                                 "non_finite": int(np.count_nonzero(non_finite))}}
    masked_reaching = {}
    for reason, mask in (axes_not_applicable or {}).items():
        mask = np.asarray(mask, bool).reshape(n - 1, -1) & ok
        counts["not_applicable"][reason] = int(np.count_nonzero(np.any(mask, axis=1)))
        masked_reaching[reason] = float(np.sum(np.where(mask & np.isfinite(reaching),
                                                        reaching, 0.0)))
        ok &= ~mask
    counts["axis_steps_tested_fraction"] = float(np.count_nonzero(ok)) / ok.size
    if not np.any(ok):
        return result("energy_balance", None, np.nan, np.nan, "J", counts,
                      reason="no step with finite samples to test")
    E = np.concatenate([[0.0], np.cumsum(np.sum(np.where(ok, dV - port - schedule, 0.0), 1))])
    worst = int(np.argmax(E))
    margin = tolerance - float(E[worst])
    return result("energy_balance", margin >= 0.0, margin, float(t[worst]), "J", counts,
                  excess_max=float(E[worst]), excess_final=float(E[-1]),
                  port_energy=float(np.sum(port[ok])),
                  schedule_energy=float(np.sum(schedule[ok])),
                  reaching_energy=float(np.sum(reaching[ok & np.isfinite(reaching)])),
                  reaching_energy_not_applicable=masked_reaching,
                  storage_change=float(np.sum(dV[ok])), V_e_max=float(np.nanmax(V_e.sum(1))),
                  tolerance=tolerance)


def _balance_terms(t, e, e_dot, e_f, Md, Kd, Kf, Dd, reaching_power):
    """Per (sample, axis) ``V_e`` (N, axes) and per (step, axis) (N-1, axes) its change, the
    port's and the schedule's energy and the reaching term's, by the trapezoidal rule.
    ``reaching_power`` per axis (N, axes), or a total (N,) kept on axis 0, or None."""
    V_e = 0.5 * Md * e_dot**2 + 0.5 * Kd * e**2
    P = e_dot * (-Kf * e_f)
    dt = np.diff(t)[:, None]
    Md_dot = np.diff(Md, axis=0) / dt
    Kd_dot = np.diff(Kd, axis=0) / dt
    Md_dot = np.vstack([Md_dot, Md_dot[-1:]])
    Kd_dot = np.vstack([Kd_dot, Kd_dot[-1:]])
    S = 0.5 * (Md_dot - 2.0 * Dd) * e_dot**2 + 0.5 * Kd_dot * e**2
    R = np.zeros_like(e)
    if reaching_power is not None:
        R_in = np.asarray(reaching_power, float)
        if R_in.ndim == 1:
            R[:, 0] = R_in
        else:
            R[:] = R_in

    def trapezoid(y):
        return 0.5 * (y[:-1] + y[1:]) * dt

    return V_e, np.diff(V_e, axis=0), trapezoid(P), trapezoid(S), trapezoid(R)


def _switch_progress(Kf: np.ndarray, Kf_force: np.ndarray,
                     full: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(w, axes)``: per sample and axis ``K_f / (K_f^force full)`` clipped to [0, 1]
    (:func:`mfi_drake.control.target_model.force_admission`, over a log), 0 where
    ``K_f^force = 0``; and the axes (1, axes) with ``K_f^force != 0``."""
    Kf = np.asarray(Kf, float)
    Kf_force = np.asarray(Kf_force, float).reshape(1, -1)
    axes = Kf_force != 0.0
    return np.where(axes, np.clip(Kf / np.where(axes, Kf_force * full, 1.0), 0.0, 1.0),
                    0.0), axes


def unadmitted_force_steps(Kf: np.ndarray, Kf_force: np.ndarray,
                           contact: np.ndarray, full: float = 1.0) -> np.ndarray:
    """The (step, axis) pairs (N-1, axes) where a law with ``force_admission:
    target_model`` leaves (24): in contact (``contact``, N) with the admitted fraction
    ``w_i = K_f,i / (K_f,i^force full)`` below 1 at either end of the step, on the axes with
    ``K_f^force != 0`` (``full``: the progress at which the force is admitted in full,
    :func:`mfi_drake.control.target_model.admitted_in_full_at`). There the part
    ``(1 - w_i)`` of the measured force is not cancelled: it is a disturbance of (7) that the
    reaching law resists (Theorem 2), not a port of (17)."""
    w, axes = _switch_progress(Kf, Kf_force, full)
    partial = axes & (w < 1.0 - 1e-9) & np.asarray(contact, bool)[:, None]
    return partial[:-1] | partial[1:]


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


#: Theorem 2's per-sample reasons that also leave (24) unclaimed: the torque law is not
#: applied as computed (saturation), or the impact exceeds the robust gain's premise.
THEOREM2_REASONS = ("torque_saturation", "rate_saturation", "contact_transient")


def remark6_on_run(t, log, cfg: dict, x_dot: np.ndarray, controller: str, tol,
                   theorem2_masks: dict | None = None) -> tuple:
    """``(passivity, energy_balance)`` certificates of a logged run: the errors to c1's
    reference ``x_r`` (its derivative one-sided, never across a re-anchoring step) and the
    reaching term of (24) with the compensator's ``A``.

    The balance is judged where (24) is claimed. Left out, per (step, axis) pair: the samples
    Theorem 2 does not apply to (``theorem2_masks``, per sample, the reasons of
    :data:`THEOREM2_REASONS`: there ``s`` is not kept near 0, so the reaching term is not
    small); the force not admitted in step with the switch (``force_admission:
    target_model``, ``force_not_admitted``); and the held integration on the motion axes
    (``integration_held``)."""
    Md, Dd, Kd, Kf = (np.asarray(log[k], float) for k in ("Md", "Dd", "Kd", "Kf"))
    passivity = passivity_certificate(t, Md, Dd, Kd, tol.passivity)
    if not (logged(log, "Md") and logged(log, "x_r")):
        return passivity, not_applicable("energy_balance", "no target model")
    resets = reference_resets(t, float(config_value(cfg, "replanner.period"))
                              if controller == "c1" else None)
    x_r = np.asarray(log["x_r"], float)
    e = np.asarray(log["x"], float) - x_r
    e_dot = x_dot - piecewise_derivative(t, x_r, resets)
    e_f = np.asarray(log["F_ext"], float) - np.asarray(log["F_r"], float)
    A = np.asarray(config_value(cfg, "compensator.A"), float)[:3]
    s3 = np.asarray(log["s"], float)[:, :3]
    reaching_power = e_dot * Md[:, :3] * (piecewise_derivative(t, s3, resets) - A * s3)
    model = TargetModelLog(Md[:, :3], Kd[:, :3], Kf[:, :3], Dd[:, :3])
    masks = {}
    for reason in THEOREM2_REASONS:
        if theorem2_masks is not None and reason in theorem2_masks:
            sample = np.asarray(theorem2_masks[reason], bool)
            masks[reason] = np.repeat((sample[:-1] | sample[1:])[:, None], 3, axis=1)
    Kf_force = _switching_force_gain(cfg, controller)
    if Kf_force is not None and _config_choice(cfg, "model_reaching", "force_admission",
                                               "full") == "target_model" \
            and _config_choice(cfg, "model_reaching", "external_force",
                               "force_axes") == "force_axes":
        contact = _physical_contact(t, np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5,
                                    cfg)
        masks["force_not_admitted"] = unadmitted_force_steps(Kf[:, :3], Kf_force[:3], contact,
                                                             _admitted_in_full(cfg))
    if Kf_force is not None and _config_choice(cfg, "compensator", "contact_hold",
                                               "none") == "motion_axes":
        masks["integration_held"] = held_integration_steps(Kf[:, :6], Kf_force)
    energy = energy_balance_certificate(t, e, e_dot, e_f, model, reaching_power, resets,
                                        tol.energy, axes_not_applicable=masks)
    return passivity, energy


def held_integration_steps(Kf: np.ndarray, Kf_force: np.ndarray) -> np.ndarray:
    """The (step, axis) pairs (N-1, 3) where the compensator's integration (19) is held
    (``compensator.contact_hold: motion_axes``): the translational axes with ``K_f^force = 0``
    while the switch is under way or done (``w = max_i K_f,i / K_f,i^force > 0``). There
    ``z`` is frozen, so (24) does not hold by design (``docs/design/compensator.md``)."""
    w, axes = _switch_progress(Kf, Kf_force)
    held = (np.max(w, axis=1) > 0.0)[:, None] & ~axes[:, :3]
    return held[:-1] | held[1:]


def _config_choice(cfg: dict, section: str, key: str, default: str) -> str:
    """A string choice of the run's config (``default`` for a run recorded before it)."""
    part = cfg.get(section, {})
    return part.get(key, default) if isinstance(part, dict) else default


def _admitted_in_full(cfg: dict) -> float:
    """The switch's progress at which the run's law admitted the force in full
    (:func:`mfi_drake.control.target_model.admitted_in_full_at`; in step with the switch
    for a run recorded before ``model_reaching.force_admission_time``)."""
    time = cfg.get("model_reaching", {}).get("force_admission_time", math.inf)
    fields = {f.name for f in dataclasses.fields(TargetModelConfig)}
    tm = TargetModelConfig(**{k: v for k, v in cfg.get("target_model", {}).items()
                              if k in fields})
    return admitted_in_full_at(float(time), tm)


def _switching_force_gain(cfg: dict, controller: str) -> np.ndarray | None:
    """``K_f^force`` (6) of a c1/c2 run whose target model switches, else None
    (:func:`mfi_drake.control.target_model.switching_force_gain`)."""
    tm = cfg.get("target_model", {})
    if controller not in ("c1", "c2") or not isinstance(tm, dict):
        return None
    return switching_force_gain(tm["Kf"], tm["Kf_contact"])


def _physical_contact(t: np.ndarray, contact: np.ndarray, cfg: dict) -> np.ndarray:
    """The logged contact flag extended back by the estimator's debounce at each onset (the
    flag is raised ``contact_samples_on`` samples after the touch)."""
    lag = contact_debounce(cfg)[0]
    out = contact.copy()
    for k in np.flatnonzero(np.diff(contact.astype(int)) > 0) + 1:
        out |= (t >= t[k] - lag - 1e-12) & (t < t[k])
    return out
