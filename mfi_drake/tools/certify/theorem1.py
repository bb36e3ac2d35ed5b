"""Theorem 1 (eq. 14): the estimator's ``V_theta`` against its bound."""

import math
from dataclasses import fields

import numpy as np

from mfi_drake.errors import ConfigError
from mfi_drake.tools.certify.common import _get, _not_applicable, _result

__all__ = ["least_squares_on_run", "replay_estimator", "rls_residual_bound",
           "rls_truth_bound", "theorem1_certificate", "theorem1_on_run"]


def rls_residual_bound(V: np.ndarray, w: np.ndarray, onset: np.ndarray, updated: np.ndarray,
                       frozen: np.ndarray, mu1: float, mu2: float) -> np.ndarray:
    """Theorem 1's bound on ``V_theta`` (14) in least-squares form, per sample.

    From a contact onset ``k0`` the discrete RLS (13) estimate ``theta_k`` minimises
    ``J_k(theta) = mu1^(k-k0) |theta - theta_k0|^2_{Gamma_k0^-1} + sum_j mu2 mu1^(k-j)
    (F_e,j - phi_j^T theta)^2`` (module docstring of mfi_drake/estimation.py), a quadratic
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
    """Replays the run's RLS estimator (mfi_drake/estimation.py, section 4) on the logged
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


def rls_truth_bound(V: np.ndarray, w: np.ndarray, drift: np.ndarray, onset: np.ndarray,
                    updated: np.ndarray, frozen: np.ndarray, mu1: float,
                    mu2: float) -> np.ndarray:
    """Theorem 1's bound on ``V_theta(k) = |theta_k - theta*_k|^2_{Gamma_k^-1}`` for the
    implemented law and a true parameter ``theta*_k`` that may vary, per sample.

    Derivation. With ``P = Gamma^-1``, an update of (13) at sample k is
    ``P_{k+1} = mu1 P_k + mu2 phi phi^T``, ``P_{k+1} theta_{k+1} = mu1 P_k theta_k + mu2 phi y``
    and the data are ``y = phi^T theta*_{k+1} + w_k`` (``w`` the residual of the truth: noise
    and whatever the Kelvin-Voigt model does not hold), so ``u = P theta~`` obeys
    ``u_{k+1} = mu1 P_k (theta~_k - Delta_k) + mu2 phi w_k``, ``Delta_k = theta*_{k+1} -
    theta*_k``. The matrix-fractional function ``f(u, P) = u^T P^-1 u`` is jointly convex and
    positively homogeneous, hence subadditive: with ``mu1 P_k`` and ``mu2 phi phi^T`` as the
    two parts, ``V_{k+1} <= mu1 |theta~_k - Delta_k|^2_{P_k} + mu2 w_k^2``, so

        B_{k+1} = mu1 (sqrt(B_k) + |Delta_k|_{P_k})^2 + mu2 w_k^2,     B_k0 = V(k0)

    bounds ``V`` from each contact onset ``k0``. With ``Gamma`` frozen (``lambda_max >= rho_M``)
    the step ``theta + Gamma phi eps / (1/mu2 + phi^T Gamma phi)`` is a contraction in the
    ``P`` norm and moves the error by at most ``sqrt(mu2) |w| / 2`` there:
    ``B_{k+1} = (sqrt(B_k) + |Delta_k|_{P_k} + sqrt(mu2) |w_k| / 2)^2``. ``B`` is bounded while
    ``w`` and the drift are and ``mu1 < 1``: Theorem 1's statement. ``drift[k]`` is
    ``|Delta_k|_{P_k}``; NaN before the first onset.
    """
    n = len(V)
    B = np.full(n, np.nan)
    bound = math.nan
    for k in range(n):
        if onset[k]:
            bound = float(V[k])
        B[k] = bound
        if updated[k] and math.isfinite(bound):
            r = math.sqrt(max(bound, 0.0)) + float(drift[k])
            wk = float(w[k])
            if not math.isfinite(r + wk):
                bound = math.inf
            elif frozen[k]:
                bound = (r + 0.5 * math.sqrt(mu2) * abs(wk)) ** 2
            else:
                bound = mu1 * r * r + mu2 * wk * wk
    return B


def theorem1_on_run(log, run, x_dot, axis, tolerance, replay=None) -> dict:
    """Theorem 1 against the ground truth of the run (``Ke_true, De_true`` in run.npz and
    ``environment.truth`` in run.json), along ``axis``; not applicable ("no ground truth")
    without them. ``theta* = [K_e L, D_e L, b]`` with ``b = K_e (x_latch - x_e)`` (the truth's
    ``x_e``), per sample; :func:`rls_truth_bound` gives the bound. Bad evidence (NaN or
    infinite rows in ``x, q, v, F_ext, Ke_hat, in_contact``; the truth is NaN off contact by
    design and only its finite contact rows are used): the replay
    is fed them as logged, a non-finite ``V_theta`` in contact fails, and ``certify_arrays``
    makes any pass not applicable with the count per signal."""
    from mfi_drake.control.estimator import lyapunov_v_theta

    truth = run.get("environment", {}).get("truth")
    if "Ke_true" not in log or "De_true" not in log or not isinstance(truth, dict):
        return _not_applicable("theorem1", "no ground truth (run.npz has no Ke_true/De_true "
                                           "or run.json no environment.truth)")
    replay = replay if replay is not None else replay_estimator(log, run, x_dot)
    config = replay["config"]
    L = config.length_scale
    contact = replay["in_contact"]
    K_true = np.asarray(log["Ke_true"], float)[:, axis]
    D_true = np.asarray(log["De_true"], float)[:, axis]
    usable = contact & np.isfinite(K_true) & np.isfinite(D_true)
    if not np.any(usable):
        return _not_applicable("theorem1", "no contact sample with a ground truth")
    x = np.asarray(log["x"], float)
    x_latch = replay["x_latch"][:, axis]
    x_e = truth.get("x_e")
    if config.Gamma0_offset > 0.0 and x_e is None:
        return _not_applicable("theorem1", "the truth has no x_e for the estimated offset")
    b_true = (K_true * (x_latch - float(np.asarray(x_e, float)[axis]))
              if config.Gamma0_offset > 0.0 else np.zeros(len(x)))
    theta_true = np.column_stack([K_true * L, D_true * L, b_true])
    n = len(x)
    V = np.full(n, np.nan)
    drift = np.zeros(n)
    error_bound = np.full(n, np.nan)
    for k in np.flatnonzero(usable):
        Gamma = replay["Gamma"][k, axis]
        V[k] = lyapunov_v_theta(replay["theta"][k, axis], Gamma, theta_true[k])
        if k + 1 < n and usable[k + 1]:
            drift[k] = math.sqrt(max(lyapunov_v_theta(theta_true[k + 1], Gamma,
                                                      theta_true[k]), 0.0))
    x_next = np.concatenate([x[1:, axis], [np.nan]])   # the replay's alignment
    xd_next = np.concatenate([x_dot[1:, axis], [np.nan]])
    phi = np.column_stack([(x_next - x_latch) / L, xd_next / L, np.ones(n)])
    theta_next = np.vstack([theta_true[1:], theta_true[-1:]])
    F_e = -np.asarray(log["F_ext"], float)[:, axis]
    w = F_e - np.sum(phi * theta_next, axis=1)
    onset = usable & ~np.concatenate([[False], usable[:-1]])
    B = rls_truth_bound(V, w, drift, onset, replay["updated"] & usable,
                        replay["frozen"][:, axis], config.mu1, config.mu2)
    for k in np.flatnonzero(usable):                   # |theta~| <= sqrt(lambda_max(Gamma) B)
        lam = float(np.linalg.eigvalsh(replay["Gamma"][k, axis])[-1])
        error_bound[k] = math.sqrt(max(lam * B[k], 0.0)) / L
    result = theorem1_certificate(np.asarray(log["t"], float), V, B, usable, tolerance)
    K_hat = replay["theta"][:, axis, 0] / L
    final = np.flatnonzero(usable)[-1]
    result.update({"axis": axis, "truth_kind": truth.get("kind"), "length_scale": L,
                   "K_true_final": float(K_true[final]), "Ke_final": float(K_hat[final]),
                   "Ke_error_max": float(np.nanmax(np.abs(K_hat - K_true)[usable])),
                   "Ke_error_bound_max": float(np.nanmax(error_bound)),
                   "Ke_error_final": float(abs(K_hat[final] - K_true[final])),
                   "Ke_error_bound_final": float(error_bound[final]),
                   "drift_max": float(np.max(drift))})
    return result


def least_squares_on_run(log, run, x_dot, axis, normal, tolerance, replay=None) -> dict:
    """The estimator is least squares: ``V_theta(theta*) <= J_k(theta*)`` for the probe's
    approximate ``theta*`` (any ``theta*`` satisfies it for an exact RLS, so this checks the
    implementation, not that the error is bounded: the check Theorem 1 used to be). Bad
    evidence as :func:`theorem1_on_run`: never a pass with a non-finite sample it needs.

    Not applicable with directional forgetting (``estimator.forgetting: directional``, the
    default since 0.2): :func:`rls_residual_bound` is the recursion of the exponentially
    weighted cost (12); directional forgetting discounts only the excited direction, so its
    estimate is not that cost's minimiser and the bound does not apply to it."""
    from mfi_drake.control.estimator import lyapunov_v_theta

    env, cfg = run["environment"], run["config"]
    forgetting = _get(cfg, "estimator").get("forgetting", "exponential")
    if forgetting != "exponential":
        return _not_applicable("least_squares", f"estimator.forgetting is {forgetting!r}: the "
                               "least-squares bound is that of exponential forgetting (12)")
    replay = replay if replay is not None else replay_estimator(log, run, x_dot)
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
        result["name"] = "least_squares"
    else:
        result = _not_applicable("least_squares", "replaying the estimator does not reproduce the "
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
