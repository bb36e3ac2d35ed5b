"""Certificates of the paper's guarantees on a logged run (DIGEST sections 4, 6, 8).

``certify_run(run_dir)`` (and ``mfi-drake certify RUN_DIR``) reads ``run.npz`` / ``run.json``
(the log contract of the README) and checks, numerically and sample by sample, whether the
conditions of the paper's results held during the run, and where they could not apply:

* ``theorem2``: ``V = 1/2 s^T M_O s`` (Theorem 2, eq. 29) with ``M_O = (J M^-1 J^T)^-1`` of the
  *true* plant (``panda.MakeControllerPlant("G")``, the simulated inertias) at the logged ``q``,
  ``J = [J_v; J_w]`` the 6x7 geometric Jacobian of the ``tool_tip`` frame in W with the rows in
  the order of ``s`` (translation first, mfi_drake/model_reaching.py). The bound
  ``V' <= -(2 lambda_min(K_s)/k_r'') V - eps sqrt(2/k_r'') sqrt(V)`` (29) is tested per 1 ms step
  with ``V' = (V_{k+1} - V_k)/T`` against the bound at ``(V_k + V_{k+1})/2``. ``k_r''`` is the
  largest eigenvalue of ``M_O`` over the run (Property 1 on the visited configurations) and
  ``eps`` is the config's ``epsilon`` times ``min(robust_axis_scale)`` (the weighted robust term,
  model_reaching docstring). Samples where the theorem's premises do not hold are reported as
  *not applicable*, with a count per reason, never dropped silently: ``boundary_layer``
  (``||s|| < phi``: the robust term is a linear damping there and the theorem only gives
  ultimate boundedness), ``torque_saturation`` (``|tau_i|`` at its limit), ``rate_saturation``
  (``|tau_k - tau_{k-1}|`` at ``tau_rate_max T``), ``reference_reset`` (c1: the steps across
  which the replanner re-anchors ``x_r, x_r'`` to the measurement, a jump of ``s`` outside the
  theorem's continuous reference; counted per step), ``contact_transient`` (within
  ``contact_transient`` s of a change of the estimator's contact flag: the measured ``F_ext``
  the law cancels lags the true contact force) and ``non_finite``. Model error is *not* a reason:
  with the default estimated model (``controller_model = "RL"``) eq. (27)'s bounds must cover the
  error, and a failure then is a finding, reported with its margin and worst time.
* ``theorem1``: ``V_theta = theta~^T Gamma^-1 theta~`` (14) of the estimator stays bounded.
  The log holds ``Ke_hat, De_hat, xe_hat`` but not ``Gamma``, so the run's estimator
  (mfi_drake/control/estimator, its config from run.json) is replayed on the logged ``x``,
  ``x' = J_v q'`` and ``F_ext``; the replay must reproduce the logged ``K^_e`` (to 1e-6 relative,
  reported as ``max_Ke_mismatch``), else the certificate is not applicable. ``V_theta`` is
  taken along the dominant axis of the surface normal in the estimator's own (normalised)
  coordinates ``theta = [K_e L, D_e L, b]``. The "true" parameters are approximations, stated
  in the output: ``K_e`` the probe-measured effective normal stiffness at the operating force
  (run.json ``environment.effective_stiffness``, times ``n_i^2``; the hydroelastic contact is
  not linear), ``D_e`` the Hunt-Crossley dissipation times the operating force
  (``F = K delta (1 + d delta')`` gives ``D ~ d F``) and ``x_e`` the undeformed surface, so
  ``b = K_e (x_latch - x_e)``. The bound is Theorem 1's least-squares argument made
  computable: from each contact onset ``k0`` the RLS estimate minimises the exponentially
  weighted cost ``J_k``, whose value at the true parameters is
  ``B_k = mu1^(k-k0) V_theta(k0) + sum_j mu2 mu1^(k-j) w_j^2`` (``w`` the residual of the true
  Kelvin-Voigt model on the measured force: noise plus the contact's nonlinearity), and
  ``V_theta = J_k(theta_true) - J_k(theta^) <= B_k``. The certificate holds while
  ``V_theta <= (1 + theorem1) B`` on every contact sample and every value is finite. ``B``
  itself is bounded while the data are (bounded force and deflection, forgetting
  ``mu1 < 1``), which is the theorem's statement; right after an onset ``J_k(theta^) ~ 0`` (a
  few samples are fitted exactly), so ``V_theta ~ B`` there and the margin is about
  ``1 - 1/(1 + theorem1)``. A violation means an estimate further from the true parameters
  than the least-squares fit of the data allows (a covariance freeze, counted, is the one
  place where the law is not exact least squares).
* ``passivity`` (Remark 6): ``M_d' - 2 D_d <= 0`` and ``K_d' <= 0`` elementwise, from forward
  differences of the logged diagonals, within ``passivity`` tolerance (units of ``K_d'``, N/m/s).
* ``energy_balance`` (Remark 6): ``V_e(t) - V_e(0) <= int_0^t P dt + tol`` with
  ``V_e = 1/2 e'^T M_d e' + 1/2 e^T K_d e`` and the port power ``P = e'^T (-K_f e_fr)`` on the
  translational axes (``e = x - x_r``, ``e' = J_v q' - x_r'`` with ``x_r'`` by finite
  differences, ``e_fr = F_ext - F_r``). The target model (17) holds only on ``s = 0``: off it
  (24) adds the reaching power ``e'^T M_d (s' - A s)`` to ``V_e'``, and c1's replanner re-anchors
  ``x_r`` to ``x`` every 5 ms (a reset of the storage). Both are part of the real closed loop,
  so the balance is checked *with* the reaching power as a supply: ``V_e(t) - V_e(0) <=
  int_0^t (P + R) dt + energy`` (J), summed over the steps where ``x_r`` moved continuously;
  steps where it jumps (re-anchoring) are left out of both sides and counted as not
  applicable. The plain balance without ``R`` is reported too (``plain_excess_max``).
* ``reaching``: the time after which ``||s||`` (6-D, as the boundary layer uses) stays below
  ``s_reach`` (default: the run's boundary layer ``phi``); holds when that happens at least
  ``reach_dwell`` s before the end.

Each certificate reports ``status`` (``pass``, ``fail`` or ``not_applicable`` when the
controller has no such signal, e.g. ``pd``), ``holds``, ``margin`` (>= 0 when it holds; the unit
is stated), ``worst_time`` (s), and ``counts``. The run holds when no certificate fails.
"""

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from mfi_drake.errors import ConfigError

__all__ = [
    "CertifyTolerances",
    "CERTIFICATES",
    "add_subcommand",
    "certify_arrays",
    "certify_run",
    "energy_balance_certificate",
    "load_run",
    "lyapunov_v",
    "operational_space_kinematics",
    "passivity_certificate",
    "piecewise_derivative",
    "reaching_certificate",
    "reference_resets",
    "replay_estimator",
    "rls_residual_bound",
    "theorem1_certificate",
    "theorem2_bound_rate",
    "theorem2_certificate",
]

CERTIFICATES = ("theorem2", "theorem1", "passivity", "energy_balance", "reaching")
EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


@dataclass
class CertifyTolerances:
    """Numeric tolerances of the certificates (settable with ``--tolerance NAME=VALUE``)."""

    theorem2: float = 1e-4
    """Allowed excess of V' over the bound (29) per step (W = J/s)."""
    theorem1: float = 0.05
    """Relative tolerance on Theorem 1's bound: V_theta <= (1 + theorem1) B."""
    passivity: float = 1e-6
    """Allowed positive part of M_d' - 2 D_d (kg/s) and of K_d' (N/m/s, N m/rad/s)."""
    energy: float = 1e-3
    """Allowed accumulated excess of the energy balance (J)."""
    s_reach: float = 0.0
    """Reaching tolerance on ||s|| (6-D norm, m/s and rad/s mixed as in the boundary layer);
    0 = the run's boundary layer ``model_reaching.boundary_layer`` (0.02 if that is 0): the
    sliding manifold counts as reached once ``s`` stays inside the layer."""
    reach_dwell: float = 0.1
    """||s|| must stay below s_reach for at least this long before the end (s)."""
    contact_transient: float = 0.05
    """Window after a contact change where Theorem 2 does not apply (s)."""

    def validate(self, path: str = "--tolerance") -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"{path} {f.name}", f"must be a finite number >= 0 "
                                                      f"(got {value!r})")


# -- results -----------------------------------------------------------------------------------
def _result(name: str, holds: bool | None, margin: float, worst_time: float, unit: str,
            counts: dict, **details) -> dict:
    status = "not_applicable" if holds is None else ("pass" if holds else "fail")
    return {"name": name, "status": status, "holds": holds,
            "margin": _finite_or_none(margin), "margin_unit": unit,
            "worst_time": _finite_or_none(worst_time), "counts": counts, **details}


def _finite_or_none(value):
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _not_applicable(name: str, reason: str) -> dict:
    return _result(name, None, math.nan, math.nan, "", {}, reason=reason)


# -- Theorem 2 (eq. 29) ------------------------------------------------------------------------
def operational_space_kinematics(q: np.ndarray, v: np.ndarray, plant=None):
    """``(M_O, x_dot)`` per sample: ``M_O = (J M^-1 J^T)^-1`` (6x6, rows ``[v; w]`` as ``s``) of
    the true plant (section 1, Property 1) and the tool-point velocity ``J_v q'`` (3)."""
    from pydrake.multibody.tree import JacobianWrtVariable

    from mfi_drake import panda

    plant = plant if plant is not None else panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    world = plant.world_frame()
    rows = [3, 4, 5, 0, 1, 2]  # Drake's [w; v] -> [v; w]
    n = q.shape[0]
    M_O = np.full((n, 6, 6), np.nan)
    x_dot = np.full((n, 3), np.nan)
    for k in range(n):
        if not (np.all(np.isfinite(q[k])) and np.all(np.isfinite(v[k]))):
            continue
        plant.SetPositions(context, q[k])
        J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame,
                                              np.zeros(3), world, world)[rows]
        M = plant.CalcMassMatrix(context)
        Lambda_inv = J @ np.linalg.solve(M, J.T)
        M_O[k] = np.linalg.inv(0.5 * (Lambda_inv + Lambda_inv.T))
        x_dot[k] = J[:3] @ v[k]
    return M_O, x_dot


def lyapunov_v(s: np.ndarray, M_O: np.ndarray) -> np.ndarray:
    """Theorem 2's ``V = 1/2 s^T M_O s`` per sample."""
    return 0.5 * np.einsum("ni,nij,nj->n", s, M_O, s)


def theorem2_bound_rate(V: np.ndarray, lambda_min_Ks: float, k_r2: float,
                        epsilon: float) -> np.ndarray:
    """Right-hand side of (29): ``-(2 lambda_min(K_s)/k_r'') V - eps sqrt(2/k_r'') sqrt(V)``."""
    V = np.maximum(np.asarray(V, float), 0.0)
    return -(2.0 * lambda_min_Ks / k_r2) * V - epsilon * math.sqrt(2.0 / k_r2) * np.sqrt(V)


def theorem2_certificate(t: np.ndarray, V: np.ndarray, lambda_min_Ks: float, k_r2: float,
                         epsilon: float, not_applicable: dict[str, np.ndarray] | None = None,
                         tolerance: float = 1e-4,
                         steps_not_applicable: dict[str, np.ndarray] | None = None) -> dict:
    """Eq. (29) per step on the samples where it applies (Theorem 2).

    ``not_applicable`` maps a reason to a boolean mask per sample; a step k -> k+1 is tested
    only if neither end is masked; ``steps_not_applicable`` maps a reason to a mask over the
    N-1 steps (e.g. a re-anchored reference between two samples). Margin (W):
    ``min (bound - V')`` over tested steps.
    For information (not part of the verdict) the steps excluded only by ``boundary_layer``
    are counted, and how many of them still satisfy the exponential part
    ``V' <= -(2 lambda_min(K_s)/k_r'') V`` (inside the layer the robust term is a linear
    damping ``d W s / phi`` instead of the ``eps`` term).
    """
    t = np.asarray(t, float)
    V = np.asarray(V, float)
    n = len(t)
    masks = {reason: np.asarray(mask, bool) for reason, mask in (not_applicable or {}).items()}
    masks["non_finite"] = ~np.isfinite(V)
    reason_counts, excluded = {}, np.zeros(n, bool)
    for reason, mask in masks.items():  # counted in order: each sample under its first reason
        new = mask & ~excluded
        reason_counts[reason] = int(np.count_nonzero(new))
        excluded |= mask
    counts = {"samples": n, "not_applicable": reason_counts}
    if n < 2:
        return _result("theorem2", None, math.nan, math.nan, "W", counts,
                       reason="fewer than two samples")
    step_ok = ~(excluded[:-1] | excluded[1:])
    sample_ok = step_ok.copy()
    step_counts, step_masked = {}, np.zeros(n - 1, bool)
    for reason, mask in (steps_not_applicable or {}).items():
        mask = np.asarray(mask, bool)
        step_counts[reason] = int(np.count_nonzero(mask & step_ok))
        step_ok &= ~mask
        step_masked |= mask
    if step_counts:
        counts["steps_not_applicable"] = step_counts
    dt = np.diff(t)
    with np.errstate(invalid="ignore"):
        V_dot = np.diff(V) / dt
        bound = theorem2_bound_rate(0.5 * (V[:-1] + V[1:]), lambda_min_Ks, k_r2, epsilon)
        excess = V_dot - bound
    tested = np.flatnonzero(step_ok)
    if "boundary_layer" in masks:  # informative only: inside the layer (eps term dropped)
        others = np.zeros(n, bool)
        for reason, mask in masks.items():
            if reason != "boundary_layer":
                others |= mask
        inside = np.flatnonzero(~(others[:-1] | others[1:]) & ~sample_ok & ~step_masked)
        exponential = V_dot[inside] + (2.0 * lambda_min_Ks / k_r2) * 0.5 * (
            V[:-1] + V[1:])[inside]
        counts["boundary_layer_steps"] = int(inside.size)
        counts["boundary_layer_steps_decaying"] = int(np.count_nonzero(
            exponential <= tolerance))
    counts.update({"steps_tested": int(tested.size),
                   "steps_violating": int(np.count_nonzero(excess[tested] > tolerance))})
    details = {"k_r2": k_r2, "lambda_min_Ks": lambda_min_Ks, "epsilon": epsilon,
               "tolerance": tolerance}
    if tested.size == 0:
        return _result("theorem2", True, math.inf, math.nan, "W", counts, vacuous=True,
                       **details)
    worst = tested[int(np.argmax(excess[tested]))]
    margin = -float(excess[worst])
    return _result("theorem2", margin >= -tolerance, margin, float(t[worst]), "W", counts,
                   vacuous=False, **details)


# -- Theorem 1 (eq. 14) ------------------------------------------------------------------------
def rls_residual_bound(V: np.ndarray, w: np.ndarray, onset: np.ndarray, updated: np.ndarray,
                       frozen: np.ndarray, mu1: float, mu2: float) -> np.ndarray:
    """Theorem 1's bound on ``V_theta`` (14) in least-squares form, per sample.

    From a contact onset ``k0`` the discrete RLS (13) estimate ``theta_k`` minimises
    ``J_k(theta) = mu1^(k-k0) |theta - theta_k0|^2_{Gamma_k0^-1} + sum_j mu2 mu1^(k-j)
    (F_e,j - phi_j^T theta)^2`` (module docstring of mfi_drake/control/estimator), a quadratic
    with Hessian ``2 Gamma_k^-1``, hence ``V_theta(k) = J_k(theta_true) - J_k(theta_k) <=
    J_k(theta_true) = B_k``: ``B_k0 = V_theta(k0)`` and, after a step of (13) at sample ``k``
    with the residual ``w_k = F_e,k - phi_k^T theta_true`` of the true model,
    ``B_{k+1} = mu1 B_k + mu2 w_k^2`` (``B_k + mu2 w_k^2`` with ``Gamma`` frozen: no
    forgetting). ``V`` gives the onset values; NaN before the first onset.
    """
    n = len(V)
    B = np.full(n, np.nan)
    bound = math.nan
    for k in range(n):
        if onset[k]:
            bound = float(V[k])
        B[k] = bound
        if updated[k] and math.isfinite(bound) and math.isfinite(float(w[k])):
            bound = (bound if frozen[k] else mu1 * bound) + mu2 * float(w[k]) ** 2
    return B


def replay_estimator(log: dict, run: dict, x_dot: np.ndarray) -> dict:
    """Replays the run's RLS estimator (mfi_drake/control/estimator, section 4) on the logged
    ``x``, ``x' = J_v q'`` and ``F_ext``, recording its state *before* each sample's update (as
    the log records outputs). ``Gamma`` is not in the log; the replay gives it exactly when
    its inputs are the estimator's (``max_Ke_mismatch`` says how well the replayed ``K^_e``
    matches the logged one).

    Alignment: the update at log sample ``k`` is fed ``x[k+1], x'[k+1], F_ext[k]`` (the
    plant's state is logged after the step that the force sample precedes); this reproduces
    the logged ``K^_e`` to rounding, and a replay that does not (another estimator version) is
    reported by :func:`certify_arrays` as not applicable.

    Returns arrays: ``theta`` (N, axes, 3) normalised ``[K_e L, D_e L, b]``, ``Gamma``
    (N, axes, 3, 3), ``x_latch`` (N, axes), ``in_contact``, ``updated`` (an RLS step ran at
    that sample), ``frozen`` (N, axes), ``Ke_hat`` (N, axes), and ``config``.
    """
    from mfi_drake.control.estimator import RlsConfig, RlsEnvironmentEstimator

    data = dict(_get(run["config"], "estimator"))
    names = {f.name for f in fields(RlsConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError("RUN_DIR", f"run.json estimator config has unknown keys {unknown} "
                                     "(a run of another version)")
    try:
        config = RlsConfig(**data)
        estimator = RlsEnvironmentEstimator(config)
    except (TypeError, ValueError) as error:
        raise ConfigError("RUN_DIR", f"run.json estimator config is invalid ({error})") from None
    context = estimator.CreateDefaultContext()
    x = np.asarray(log["x"], float)
    F_ext = np.asarray(log["F_ext"], float)
    n = len(x)
    ports = [estimator.GetInputPort(name) for name in ("tool_position", "tool_velocity",
                                                       "F_ext")]
    out = {"theta": np.zeros((n, 3, 3)), "Gamma": np.zeros((n, 3, 3, 3)),
           "x_latch": np.zeros((n, 3)), "in_contact": np.zeros(n, bool),
           "updated": np.zeros(n, bool), "frozen": np.zeros((n, 3), bool),
           "Ke_hat": np.zeros((n, 3)), "config": config}
    state = context.get_mutable_discrete_state()
    for k in range(n):
        out["theta"][k] = estimator.get_normalised_theta(context)
        out["Gamma"][k] = estimator.get_covariances(context)
        out["x_latch"][k] = estimator.get_latched_position(context)
        out["in_contact"][k] = estimator.is_in_contact(context)
        out["Ke_hat"][k] = (np.maximum(out["theta"][k, :, 0] / config.length_scale,
                                       config.Ke_min) if out["in_contact"][k]
                            else config.Ke_prior)  # the Ke_hat output rule
        steps = estimator.get_rls_step_count(context)
        freezes = estimator.get_freeze_counts(context)
        if k + 1 == n:
            break
        # The alignment that reproduces the logged estimate (to rounding): the update at
        # sample k sees the kinematics logged at k + 1 and the force logged at k.
        for port, value in zip(ports, (x[k + 1], x_dot[k + 1], F_ext[k]), strict=True):
            port.FixValue(context, value)
        context.SetTime(float(log["t"][k]))
        state.SetFrom(estimator.EvalUniquePeriodicDiscreteUpdate(context))
        out["updated"][k] = estimator.get_rls_step_count(context) > steps
        out["frozen"][k] = estimator.get_freeze_counts(context) > freezes
    return out


def theorem1_certificate(t: np.ndarray, V_theta: np.ndarray, bound: np.ndarray,
                         in_contact: np.ndarray, tolerance: float = 0.05) -> dict:
    """Theorem 1 on the contact samples: ``V_theta`` finite and ``<= (1 + tolerance) B`` with
    ``B`` the bound of :func:`v_theta_series`. Margin: ``1 - max V_theta / ((1 + tol) B)``."""
    t = np.asarray(t, float)
    V = np.asarray(V_theta, float)
    B = np.asarray(bound, float)
    contact = np.asarray(in_contact, float) > 0.5
    onsets = np.flatnonzero(contact & ~np.concatenate([[False], contact[:-1]]))
    counts = {"samples": len(t), "contact_samples": int(np.count_nonzero(contact)),
              "contact_segments": int(onsets.size)}
    if onsets.size == 0:
        return _result("theorem1", None, math.nan, math.nan, "1", counts,
                       reason="no contact: the estimator never ran")
    non_finite = contact & ~(np.isfinite(V) & np.isfinite(B))
    counts["non_finite"] = int(np.count_nonzero(non_finite))
    if np.any(non_finite):
        k = int(np.flatnonzero(non_finite)[0])
        return _result("theorem1", False, -math.inf, float(t[k]), "1", counts,
                       tolerance=tolerance)
    onset_mask = np.zeros(len(t), bool)
    onset_mask[onsets] = True
    idx = np.flatnonzero(contact & ~onset_mask)  # the onsets define B (V = B there)
    if idx.size == 0:
        return _result("theorem1", True, 1.0 - 1.0 / (1.0 + tolerance), float(t[onsets[0]]),
                       "1", counts, tolerance=tolerance)
    limit = (1.0 + tolerance) * np.maximum(B[idx], np.finfo(float).tiny)
    ratio = V[idx] / limit
    worst = idx[int(np.argmax(ratio))]
    margin = 1.0 - float(np.max(ratio))
    counts["samples_above_bound"] = int(np.count_nonzero(ratio > 1.0))
    return _result("theorem1", margin >= 0.0, margin, float(t[worst]), "1", counts,
                   tolerance=tolerance, V_theta_max=float(np.max(V[idx])),
                   V_theta_onset=float(V[onsets[0]]), V_theta_final=float(V[idx[-1]]),
                   bound_final=float(B[idx[-1]]))


# -- Remark 6 ----------------------------------------------------------------------------------
def passivity_certificate(t: np.ndarray, Md: np.ndarray, Dd: np.ndarray, Kd: np.ndarray,
                          tolerance: float = 1e-6) -> dict:
    """Remark 6: ``M_d' - 2 D_d <= 0`` and ``K_d' <= 0`` on every axis, from forward
    differences of the logged diagonals (N, 6). Margin: ``min(2 D_d - M_d', -K_d')`` (mixed
    units: kg/s and N/m/s), at least ``-tolerance`` to hold."""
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
                               tolerance: float = 1e-3) -> dict:
    """Remark 6's balance ``V_e(t) - V_e(0) <= int_0^t (P + R) dt + tolerance``.

    ``V_e = 1/2 e'^T M_d e' + 1/2 e^T K_d e``, ``P = e'^T (-K_f e_f)`` (the port power; arrays
    (N, 3) and diagonals (N, 3)), ``R`` the reaching power of (24) (zeros if None), both
    integrated by the trapezoidal rule. Steps flagged in ``jumps`` (N-1, storage resets such
    as a re-anchored reference) are left out of both sides and counted as not applicable.
    The excess ``E(t) = sum over steps (dV_e - (P + R) dt)`` equals
    ``int (1/2 e'^T (M_d' - 2 D_d) e' + 1/2 e^T K_d' e) dt`` and is <= 0 for a passive
    target model; margin = ``tolerance - max_t E(t)`` (J), worst time = its argmax."""
    t = np.asarray(t, float)
    e, e_dot, Md, Kd, Kf, e_f = (np.asarray(a, float) for a in (e, e_dot, Md, Kd, Kf, e_f))
    n = len(t)
    if n < 2 or not (np.all(np.isfinite(Md)) and np.all(np.isfinite(Kd))
                     and np.all(np.isfinite(Kf))):
        return _not_applicable("energy_balance", "no (finite) target model in the log")
    V_e = 0.5 * np.sum(Md * e_dot**2, 1) + 0.5 * np.sum(Kd * e**2, 1)
    P = np.sum(e_dot * (-Kf * e_f), 1)
    R = np.zeros(n) if reaching_power is None else np.asarray(reaching_power, float)
    dt = np.diff(t)
    supply = 0.5 * (P[:-1] + P[1:]) * dt
    supply_R = supply + 0.5 * (R[:-1] + R[1:]) * dt
    dV = np.diff(V_e)
    skip = np.zeros(n - 1, bool) if jumps is None else np.asarray(jumps, bool)
    skip = skip | ~np.isfinite(dV) | ~np.isfinite(supply_R)
    ok = ~skip
    E = np.concatenate([[0.0], np.cumsum(np.where(ok, dV - supply_R, 0.0))])
    E_plain = np.concatenate([[0.0], np.cumsum(np.where(ok, dV - supply, 0.0))])
    worst = int(np.argmax(E))
    counts = {"steps": n - 1, "not_applicable": {"storage_reset": int(np.count_nonzero(skip))}}
    margin = tolerance - float(E[worst])
    return _result("energy_balance", margin >= 0.0, margin, float(t[worst]), "J", counts,
                   excess_max=float(E[worst]), excess_final=float(E[-1]),
                   plain_excess_max=float(np.max(E_plain)),
                   port_energy=float(np.sum(supply[ok])),
                   reaching_energy=float(np.sum((supply_R - supply)[ok])),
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


# -- reaching ----------------------------------------------------------------------------------
def reaching_certificate(t: np.ndarray, s_norm: np.ndarray, tolerance: float,
                         dwell: float = 0.1) -> dict:
    """Time after which ``||s||`` stays below ``tolerance``; holds if that is at least ``dwell``
    s before the end. Margin: ``tolerance - max ||s||`` after that time (negative, from the last
    sample, when it never settles)."""
    t = np.asarray(t, float)
    s_norm = np.asarray(s_norm, float)
    if not np.any(np.isfinite(s_norm)):
        return _not_applicable("reaching", "no switching function s in the log")
    above = ~(s_norm < tolerance)  # NaN counts as above
    counts = {"samples": len(t), "samples_above": int(np.count_nonzero(above))}
    if not np.any(above):
        return _result("reaching", True, tolerance - float(np.max(s_norm)), float(t[0]), "",
                       counts, reach_time=float(t[0]), tolerance=tolerance)
    last = int(np.flatnonzero(above)[-1])
    if last == len(t) - 1 or t[-1] - t[last + 1] < dwell:
        return _result("reaching", False, tolerance - float(np.nan_to_num(s_norm[-1], nan=np.inf)),
                       float(t[last]), "", counts, reach_time=None, tolerance=tolerance)
    reach = float(t[last + 1])
    margin = tolerance - float(np.max(s_norm[last + 1:]))
    return _result("reaching", True, margin, float(t[last]), "", counts, reach_time=reach,
                   tolerance=tolerance)


# -- a whole run -------------------------------------------------------------------------------
def load_run(run_dir) -> tuple[dict, dict]:
    """(log arrays, run.json) of a run folder; ConfigError on a missing/malformed one."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError("RUN_DIR", f"{run_dir} is not a directory")
    try:
        with np.load(run_dir / "run.npz") as data:
            log = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, KeyError) as error:
        raise ConfigError("RUN_DIR", f"cannot read {run_dir / 'run.npz'} ({error})") from None
    try:
        run = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError) as error:
        raise ConfigError("RUN_DIR", f"cannot read {run_dir / 'run.json'} ({error})") from None
    required = {"t": None, "q": 7, "v": 7, "tau": 7, "x": 3, "x_r": 3, "F_ext": 3, "F_r": 3,
                "Ke_hat": 3, "De_hat": 3, "xe_hat": 3, "in_contact": None, "s": 6, "Md": 6,
                "Dd": 6, "Kd": 6, "Kf": 6}
    n = None
    for name, width in required.items():
        if name not in log:
            raise ConfigError("RUN_DIR", f"run.npz has no array {name!r} (log contract)")
        array = log[name]
        n = len(log["t"]) if n is None else n
        shape_ok = array.shape[0] == n and (array.ndim == 1 if width is None
                                            else array.shape[1:] == (width,))
        if not shape_ok:
            raise ConfigError("RUN_DIR", f"run.npz array {name!r} has shape {array.shape}")
    if n < 2:
        raise ConfigError("RUN_DIR", "run.npz holds fewer than two samples")
    if not isinstance(run, dict) or "config" not in run or "environment" not in run:
        raise ConfigError("RUN_DIR", "run.json has no 'config' or 'environment'")
    return log, run


def _get(tree: dict, dotted: str):
    value = tree
    for key in dotted.split("."):
        if not isinstance(value, dict) or key not in value:
            raise ConfigError("RUN_DIR", f"run.json has no {dotted!r}")
        value = value[key]
    return value


def _theorem1_on_run(log, run, x_dot, axis, normal, tolerance) -> dict:
    """Theorem 1 along the surface normal's dominant axis, from the replayed estimator."""
    from mfi_drake.control.estimator import lyapunov_v_theta

    env, cfg = run["environment"], run["config"]
    replay = replay_estimator(log, run, x_dot)
    config = replay["config"]
    L = config.length_scale
    K_true = float(env["effective_stiffness"]) * normal[axis] ** 2
    d_hc = float(_get(cfg, "scenario.station.surface.hunt_crossley_dissipation"))
    D_true = d_hc * float(env.get("operating_force", 0.0))
    point = np.asarray(env["surface_point"], float)
    x = np.asarray(log["x"], float)
    contact = replay["in_contact"]
    onset = contact & ~np.concatenate([[False], contact[:-1]])
    x_latch = replay["x_latch"][:, axis]
    # x_e: the undeformed plane along ``axis`` through the latch point (the true rest position)
    latch_point = x.copy()
    latch_point[:, axis] = x_latch
    x_e = x_latch - ((latch_point - point) @ normal) / normal[axis]
    offset_estimated = config.Gamma0_offset > 0.0
    b_true = K_true * (x_latch - x_e) if offset_estimated else np.zeros(len(x))
    theta_true = np.column_stack([np.full(len(x), K_true * L), np.full(len(x), D_true * L),
                                  b_true])
    V = np.full(len(x), np.nan)
    for k in np.flatnonzero(contact):
        V[k] = lyapunov_v_theta(replay["theta"][k, axis], replay["Gamma"][k, axis],
                                theta_true[k])
    x_next = np.concatenate([x[1:, axis], [np.nan]])   # the replay's alignment
    xd_next = np.concatenate([x_dot[1:, axis], [np.nan]])
    phi = np.column_stack([(x_next - x_latch) / L, xd_next / L, np.ones(len(x))])
    F_e = -np.asarray(log["F_ext"], float)[:, axis]
    w = F_e - np.sum(phi * theta_true, axis=1)
    B = rls_residual_bound(V, w, onset, replay["updated"], replay["frozen"][:, axis],
                           config.mu1, config.mu2)
    logged = np.asarray(log["Ke_hat"], float)[:, axis]
    mismatch = np.abs(replay["Ke_hat"][:, axis] - logged)
    faithful = float(np.nanmax(mismatch)) <= 1e-6 * max(1.0, float(np.nanmax(np.abs(logged))))
    if faithful:
        result = theorem1_certificate(np.asarray(log["t"], float), V, B, contact, tolerance)
    else:
        result = _not_applicable("theorem1", "replaying the estimator does not reproduce the "
                                             "logged Ke_hat (a run of another estimator "
                                             "version?): Gamma is unknown")
    result.setdefault("counts", {})
    result["counts"]["frozen_samples"] = int(np.count_nonzero(replay["frozen"][:, axis]))
    result["counts"]["rls_steps"] = int(np.count_nonzero(replay["updated"]))
    final = np.flatnonzero(contact)
    result.update({
        "axis": axis, "K_true": K_true, "D_true": D_true, "length_scale": L,
        "max_Ke_mismatch": float(np.nanmax(mismatch)),
        "Ke_final": float(logged[final[-1]]),
        "Ke_relative_error_final": float(logged[final[-1]] / K_true - 1.0),
        "approximation": "K_true = probe effective stiffness at the operating force (n_i^2 "
                         "share on the axis); D_true = Hunt-Crossley dissipation x operating "
                         "force; x_e = the undeformed surface; Gamma from replaying the "
                         "estimator on the logged x, J_v q', F_ext"})
    return result


def certify_arrays(log: dict, run: dict, tolerances: CertifyTolerances | None = None,
                   kinematics=None) -> dict:
    """All certificates of one run (log arrays + run.json dict); see the module docstring."""
    tol = tolerances if tolerances is not None else CertifyTolerances()
    tol.validate()
    cfg = run["config"]
    t = np.asarray(log["t"], float)
    q, v, tau, s = (np.asarray(log[k], float) for k in ("q", "v", "tau", "s"))
    M_O, x_dot = kinematics if kinematics is not None else operational_space_kinematics(q, v)
    results = {}
    controller = run.get("controller", cfg.get("controller"))
    has_s = bool(np.any(np.isfinite(s)))
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5

    # Theorem 2
    if has_s and controller in ("c1", "c2"):
        mr = _get(cfg, "model_reaching")
        s_norm = np.linalg.norm(s, axis=1)
        V = lyapunov_v(s, M_O)
        eig_max = np.linalg.eigvalsh(M_O[np.all(np.isfinite(M_O), axis=(1, 2))])[:, -1]
        k_r2 = float(np.max(eig_max))
        tau_max = np.asarray(mr["tau_max"], float)
        step = float(mr["tau_rate_max"]) * float(mr["period"])
        tau_sat = np.any(np.abs(tau) >= tau_max - 1e-9, axis=1)
        dtau = np.abs(np.diff(tau, axis=0, prepend=tau[:1]))
        rate_sat = np.any(dtau >= step - 1e-9, axis=1)
        change = np.flatnonzero(np.diff(contact.astype(int)) != 0) + 1
        transient = np.zeros(len(t), bool)
        for k in change:
            transient |= (t >= t[k]) & (t < t[k] + tol.contact_transient)
        reasons = {"torque_saturation": tau_sat, "rate_saturation": rate_sat,
                   "contact_transient": transient,
                   "boundary_layer": s_norm < float(mr["boundary_layer"])}
        eps = float(mr["epsilon"]) * float(np.min(mr["robust_axis_scale"]))
        resets = reference_resets(t, float(_get(cfg, "replanner.period"))
                                  if controller == "c1" else None)
        results["theorem2"] = theorem2_certificate(
            t, V, float(np.min(mr["K_s"])), k_r2, eps, reasons, tol.theorem2,
            {"reference_reset": resets})
        results["theorem2"]["controller_model"] = mr["controller_model"]
        results["theorem2"]["V_max"] = float(np.nanmax(V))
    else:
        results["theorem2"] = _not_applicable("theorem2", "no switching function s")

    # Theorem 1
    env = run["environment"]
    normal = np.asarray(env.get("surface_normal", [0, 0, 1]), float)
    axis = int(np.argmax(np.abs(normal)))
    logged_Ke = np.asarray(log["Ke_hat"], float)
    if np.any(np.isfinite(logged_Ke)) and np.any(contact):
        try:
            results["theorem1"] = _theorem1_on_run(log, run, x_dot, axis, normal,
                                                   tol.theorem1)
        except ConfigError as error:  # e.g. a run of an older estimator: Gamma is unknown
            results["theorem1"] = _not_applicable("theorem1", f"cannot replay the estimator "
                                                              f"({error})")
    else:
        results["theorem1"] = _not_applicable("theorem1", "no estimator or no contact in the log")

    # Remark 6
    Md, Dd, Kd, Kf = (np.asarray(log[k], float) for k in ("Md", "Dd", "Kd", "Kf"))
    results["passivity"] = passivity_certificate(t, Md, Dd, Kd, tol.passivity)
    x = np.asarray(log["x"], float)
    x_r = np.asarray(log["x_r"], float)
    if np.all(np.isfinite(Md)) and np.all(np.isfinite(x_r)):
        resets = reference_resets(t, float(_get(cfg, "replanner.period"))
                                  if controller == "c1" else None)
        xd_r = piecewise_derivative(t, x_r, resets)
        e, e_dot = x - x_r, x_dot - xd_r
        e_f = np.asarray(log["F_ext"], float) - np.asarray(log["F_r"], float)
        A = np.asarray(_get(cfg, "compensator.A"), float)[:3]
        s3 = s[:, :3]
        reaching_power = np.sum(
            e_dot * Md[:, :3] * (piecewise_derivative(t, s3, resets) - A * s3), 1)
        results["energy_balance"] = energy_balance_certificate(
            t, e, e_dot, Md[:, :3], Kd[:, :3], Kf[:, :3], e_f, reaching_power, resets,
            tol.energy)
    else:
        results["energy_balance"] = _not_applicable("energy_balance", "no target model")

    s_reach = tol.s_reach
    if s_reach == 0.0:
        phi = float(cfg.get("model_reaching", {}).get("boundary_layer", 0.0) or 0.0)
        s_reach = phi if phi > 0.0 else 0.02
    results["reaching"] = reaching_certificate(t, np.linalg.norm(s, axis=1), s_reach,
                                               tol.reach_dwell)
    failed = [name for name in CERTIFICATES if results[name]["status"] == "fail"]
    return {"run": {"scenario": run.get("scenario"), "controller": controller,
                    "status": run.get("status"), "duration": float(t[-1] - t[0])},
            "holds": not failed, "failed": failed,
            "tolerances": {f.name: getattr(tol, f.name) for f in fields(tol)},
            "certificates": results}


def certify_run(run_dir, out: Path | None = None, tolerances: CertifyTolerances | None = None,
                plot: bool = True) -> dict:
    """Certifies ``run_dir``; writes ``certificate.json`` (or ``out``) and ``certificate.png``
    beside it. Returns the certificate dict."""
    run_dir = Path(run_dir)
    log, run = load_run(run_dir)
    t = np.asarray(log["t"], float)
    kinematics = operational_space_kinematics(np.asarray(log["q"], float),
                                              np.asarray(log["v"], float))
    certificate = certify_arrays(log, run, tolerances, kinematics)
    out = Path(out) if out is not None else run_dir / "certificate.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    if plot:
        png = out.with_suffix(".png")
        _plot(png, t, log, run, kinematics, certificate)
        certificate["plot"] = png.name
    certificate["run_dir"] = str(run_dir)
    out.write_text(json.dumps(certificate, indent=2, default=_json_default) + "\n")
    return certificate


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _plot(path: Path, t, log, run, kinematics, certificate) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = certificate["certificates"]
    s = np.asarray(log["s"], float)
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    V = lyapunov_v(s, kinematics[0]) if np.any(np.isfinite(s)) else np.full(len(t), np.nan)
    axes[0].semilogy(t, np.maximum(V, 1e-16), label="V = 1/2 s^T M_O s")
    axes[0].set_title(f"Theorem 2: {results['theorem2']['status']}")
    axes[1].plot(t, np.linalg.norm(s, axis=1), label="||s||")
    s_reach = results["reaching"].get("tolerance")
    if s_reach is not None:
        axes[1].axhline(s_reach, color="k", ls="--", label="s_reach")
    axes[1].set_title(f"reaching: {results['reaching']['status']}")
    Kd = np.asarray(log["Kd"], float)
    axes[2].plot(t, Kd[:, :3], label=["Kd x", "Kd y", "Kd z"])
    axes[2].set_title(f"Remark 6 passivity: {results['passivity']['status']}, "
                      f"energy balance: {results['energy_balance']['status']}")
    axes[3].plot(t, np.asarray(log["Ke_hat"], float), label=["Ke x", "Ke y", "Ke z"])
    K_true = results["theorem1"].get("K_true")
    if K_true is not None:
        axes[3].axhline(K_true, color="k", ls="--", label="K_e (probe)")
    axes[3].set_title(f"Theorem 1 (estimator): {results['theorem1']['status']}")
    axes[3].set_xlabel("t (s)")
    for name, ax in zip(("theorem2", "reaching", "passivity", "theorem1"), axes, strict=True):
        worst = results[name].get("worst_time")
        if worst is not None and results[name]["status"] == "fail":
            ax.axvline(worst, color="r", ls=":", label="worst sample")
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# -- CLI ---------------------------------------------------------------------------------------
def _parse_tolerances(items: list[str]) -> CertifyTolerances:
    tol = CertifyTolerances()
    names = {f.name for f in fields(tol)}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise ConfigError("--tolerance", f"expected NAME=VALUE with NAME one of "
                                             f"{sorted(names)} (got {item!r})")
        try:
            setattr(tol, name, float(raw))
        except ValueError:
            raise ConfigError(f"--tolerance {name}", f"not a number: {raw!r}") from None
    tol.validate()
    return tol


def _cmd_certify(args) -> int:
    tolerances = _parse_tolerances(args.tolerance)
    certificate = certify_run(args.run_dir, args.out, tolerances)
    for name in CERTIFICATES:
        result = certificate["certificates"][name]
        margin = result["margin"]
        margin_text = "n/a" if margin is None else f"{margin:.4g} {result['margin_unit']}"
        worst = result["worst_time"]
        worst_text = "" if worst is None else f", worst at t = {worst:.3f} s"
        reason = f" ({result['reason']})" if result.get("reason") else ""
        print(f"{name:15s} {result['status']:15s} margin {margin_text}{worst_text}{reason}")
    out = args.out or str(Path(args.run_dir) / "certificate.json")
    print(f"{'holds' if certificate['holds'] else 'FAILS'}; wrote {out}")
    return EXIT_OK if certificate["holds"] else EXIT_FAIL


def add_subcommand(subparsers) -> None:
    """Registers ``mfi-drake certify RUN_DIR [--out FILE] [--tolerance NAME=VALUE ...]``."""
    parser = subparsers.add_parser(
        "certify", help="check Theorems 1-2 and Remark 6 on a logged run")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="folder with run.npz and run.json")
    parser.add_argument("--out", default=None,
                        help="certificate JSON to write (default RUN_DIR/certificate.json; "
                             "the plot goes beside it as .png)")
    names = ", ".join(f.name for f in fields(CertifyTolerances))
    parser.add_argument("--tolerance", action="append", default=[], metavar="NAME=VALUE",
                        help=f"override one tolerance ({names}); repeatable")
    parser.set_defaults(func=_cmd_certify)
