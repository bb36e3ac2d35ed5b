"""Theorem 1: the estimator's ``V_theta`` (14) against its bound, and the least-squares check.

The bounds are derived in docs/design/certify.md ("Theorem 1 against the truth").
"""

import math
from dataclasses import fields

import numpy as np

from mfi_drake.errors import ConfigError
from mfi_drake.run.evidence import logged
from mfi_drake.tools.certify.common import config_value, not_applicable, result

__all__ = ["estimator_on_run", "least_squares_on_run", "replay_estimator",
           "rls_residual_bound", "rls_truth_bound", "theorem1_certificate", "theorem1_on_run"]


def _from_onsets(V: np.ndarray, onset: np.ndarray, updated: np.ndarray, step) -> np.ndarray:
    """``B_k0 = V(k0)`` at each contact onset ``k0``, then ``B_{k+1} = step(B_k, k)`` after each
    sample ``k`` where the RLS (13) stepped; NaN before the first onset."""
    B = np.full(len(V), np.nan)
    bound = math.nan
    for k in range(len(V)):
        if onset[k]:
            bound = float(V[k])
        B[k] = bound
        if updated[k] and math.isfinite(bound):
            bound = step(bound, k)
    return B


def rls_residual_bound(V: np.ndarray, w: np.ndarray, onset: np.ndarray, updated: np.ndarray,
                       frozen: np.ndarray, mu1: float, mu2: float) -> np.ndarray:
    """Theorem 1's bound on ``V_theta`` (14) in least-squares form, per sample: the RLS (13)
    estimate minimises the exponentially weighted cost (12) ``J_k``, so ``V_theta(k) <=
    J_k(theta_true) = B_k`` with ``B_{k+1} = mu1 B_k + mu2 w_k^2`` (``B_k + mu2 w_k^2`` with
    ``Gamma`` frozen), ``w_k`` the residual of the true model (N)."""

    def step(bound, k):
        wk = float(w[k])
        if not math.isfinite(wk):
            return bound
        return (bound if frozen[k] else mu1 * bound) + mu2 * wk ** 2

    return _from_onsets(V, onset, updated, step)


def rls_truth_bound(V: np.ndarray, w: np.ndarray, drift: np.ndarray, onset: np.ndarray,
                    updated: np.ndarray, frozen: np.ndarray, mu1: float,
                    mu2: float) -> np.ndarray:
    """Theorem 1's bound on ``V_theta(k) = |theta_k - theta*_k|^2_{Gamma_k^-1}`` for the
    implemented law and a drifting truth, per sample: ``B_{k+1} = mu1 (sqrt(B_k) + |Delta_k|)^2
    + mu2 w_k^2``, and ``(sqrt(B_k) + |Delta_k| + sqrt(mu2) |w_k| / 2)^2`` with ``Gamma``
    frozen; ``drift[k] = |Delta_k|_{Gamma_k^-1}`` with ``Delta_k = theta*_{k+1} - theta*_k``,
    ``w_k`` the truth's residual (N)."""

    def step(bound, k):
        r = math.sqrt(max(bound, 0.0)) + float(drift[k])
        wk = float(w[k])
        if not math.isfinite(r + wk):
            return math.inf
        if frozen[k]:
            return (r + 0.5 * math.sqrt(mu2) * abs(wk)) ** 2
        return mu1 * r * r + mu2 * wk * wk

    return _from_onsets(V, onset, updated, step)


def _estimator(run: dict):
    """The run's estimator config and a fresh :class:`RlsEnvironmentEstimator` of it."""
    from mfi_drake.control.estimator import RlsConfig, RlsEnvironmentEstimator

    data = dict(config_value(run["config"], "estimator"))
    unknown = sorted(set(data) - {f.name for f in fields(RlsConfig)})
    if unknown:
        raise ConfigError("RUN_DIR", f"run.json estimator config has unknown keys {unknown} "
                                     "(a run of another version)")
    try:
        config = RlsConfig(**data)
        return config, RlsEnvironmentEstimator(config)
    except (TypeError, ValueError) as error:
        raise ConfigError("RUN_DIR", f"run.json estimator config is invalid ({error})") from None


def replay_estimator(log: dict, run: dict, x_dot: np.ndarray) -> dict:
    """The run's RLS estimator replayed on the logged ``x``, ``x' = J_v q'`` and ``F_ext``, its
    state recorded *before* each sample's update (as the log records outputs); ``Gamma`` is not
    in the log. The update at sample ``k`` is fed ``x[k+1], x'[k+1], F_ext[k]``, the alignment
    that reproduces the logged ``K^_e`` to rounding.

    Returns ``theta`` (N, axes, 3) normalised ``[K_e L, D_e L, b]``, ``Gamma`` (N, axes, 3, 3),
    ``x_latch`` (N, axes), ``in_contact``, ``updated`` (an RLS step ran at that sample),
    ``frozen`` (N, axes), ``Ke_hat`` (N, axes) and ``config``.
    """
    config, estimator = _estimator(run)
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
        for port, value in zip(ports, (x[k + 1], x_dot[k + 1], F_ext[k]), strict=True):
            port.FixValue(context, value)
        context.SetTime(float(log["t"][k]))
        state.SetFrom(estimator.EvalUniquePeriodicDiscreteUpdate(context))
        out["updated"][k] = estimator.get_rls_step_count(context) > steps
        out["frozen"][k] = estimator.get_freeze_counts(context) > freezes
    return out


def theorem1_certificate(t: np.ndarray, V_theta: np.ndarray, bound: np.ndarray,
                         in_contact: np.ndarray, tolerance: float = 0.05) -> dict:
    """Theorem 1 on the contact samples: ``V_theta`` finite and ``<= (1 + tolerance) B``.
    Margin: ``1 - max V_theta / ((1 + tol) B)``."""
    t = np.asarray(t, float)
    V = np.asarray(V_theta, float)
    B = np.asarray(bound, float)
    contact = np.asarray(in_contact, float) > 0.5
    onsets = np.flatnonzero(contact & ~np.concatenate([[False], contact[:-1]]))
    counts = {"samples": len(t), "contact_samples": int(np.count_nonzero(contact)),
              "contact_segments": int(onsets.size)}
    if onsets.size == 0:
        return result("theorem1", None, math.nan, math.nan, "1", counts,
                      reason="no contact: the estimator never ran")
    non_finite = contact & ~(np.isfinite(V) & np.isfinite(B))
    counts["non_finite"] = int(np.count_nonzero(non_finite))
    if np.any(non_finite):
        k = int(np.flatnonzero(non_finite)[0])
        return result("theorem1", False, -math.inf, float(t[k]), "1", counts,
                      tolerance=tolerance)
    onset_mask = np.zeros(len(t), bool)
    onset_mask[onsets] = True
    idx = np.flatnonzero(contact & ~onset_mask)  # the onsets define B (V = B there)
    if idx.size == 0:
        return result("theorem1", True, 1.0 - 1.0 / (1.0 + tolerance), float(t[onsets[0]]),
                      "1", counts, tolerance=tolerance)
    limit = (1.0 + tolerance) * np.maximum(B[idx], np.finfo(float).tiny)
    ratio = V[idx] / limit
    worst = idx[int(np.argmax(ratio))]
    margin = 1.0 - float(np.max(ratio))
    counts["samples_above_bound"] = int(np.count_nonzero(ratio > 1.0))
    return result("theorem1", margin >= 0.0, margin, float(t[worst]), "1", counts,
                  tolerance=tolerance, V_theta_max=float(np.max(V[idx])),
                  V_theta_onset=float(V[onsets[0]]), V_theta_final=float(V[idx[-1]]),
                  bound_final=float(B[idx[-1]]))


def _v_theta(replay: dict, axis: int, theta_true: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``V_theta`` (14) of the replayed estimate at ``theta_true`` on the samples of ``mask``
    (NaN elsewhere)."""
    from mfi_drake.control.estimator import lyapunov_v_theta

    V = np.full(len(theta_true), np.nan)
    for k in np.flatnonzero(mask):
        V[k] = lyapunov_v_theta(replay["theta"][k, axis], replay["Gamma"][k, axis],
                                theta_true[k])
    return V


def _residual(log, x_dot, axis, x_latch, L, theta) -> np.ndarray:
    """``w_k = F_e,k - phi_k^T theta_k`` (N) with the replay's alignment (``x[k+1]``,
    ``x'[k+1]``)."""
    x = np.asarray(log["x"], float)
    x_next = np.concatenate([x[1:, axis], [np.nan]])
    xd_next = np.concatenate([x_dot[1:, axis], [np.nan]])
    phi = np.column_stack([(x_next - x_latch) / L, xd_next / L, np.ones(len(x))])
    F_e = -np.asarray(log["F_ext"], float)[:, axis]
    return F_e - np.sum(phi * theta, axis=1)


def _truth_theta(log, truth, replay, axis):
    """``theta* = [K_e L, D_e L, b]`` per sample from the logged truth (``b = K_e (x_latch -
    x_e)`` when the offset is estimated) and the contact samples that have it; None without
    the truth's ``x_e`` where the offset is estimated."""
    config = replay["config"]
    L = config.length_scale
    K_true = np.asarray(log["Ke_true"], float)[:, axis]
    D_true = np.asarray(log["De_true"], float)[:, axis]
    usable = replay["in_contact"] & np.isfinite(K_true) & np.isfinite(D_true)
    x_e = truth.get("x_e")
    if config.Gamma0_offset > 0.0 and x_e is None:
        return None, usable
    b_true = (K_true * (replay["x_latch"][:, axis] - float(np.asarray(x_e, float)[axis]))
              if config.Gamma0_offset > 0.0 else np.zeros(len(K_true)))
    return np.column_stack([K_true * L, D_true * L, b_true]), usable


def theorem1_on_run(log, run, x_dot, axis, tolerance, replay=None) -> dict:
    """Theorem 1 against the run's ground truth (``Ke_true, De_true`` in run.npz and
    ``environment.truth`` in run.json) along ``axis``, with :func:`rls_truth_bound`; also the
    parameter error and the bound it implies, ``|theta~| <= sqrt(lambda_max(Gamma) B)``."""
    from mfi_drake.control.estimator import lyapunov_v_theta

    truth = run.get("environment", {}).get("truth")
    if "Ke_true" not in log or "De_true" not in log or not isinstance(truth, dict):
        return not_applicable("theorem1", "no ground truth (run.npz has no Ke_true/De_true "
                                          "or run.json no environment.truth)")
    replay = replay if replay is not None else replay_estimator(log, run, x_dot)
    config = replay["config"]
    L = config.length_scale
    theta_true, usable = _truth_theta(log, truth, replay, axis)
    if not np.any(usable):
        return not_applicable("theorem1", "no contact sample with a ground truth")
    if theta_true is None:
        return not_applicable("theorem1", "the truth has no x_e for the estimated offset")
    n = len(theta_true)
    V = _v_theta(replay, axis, theta_true, usable)
    drift = np.zeros(n)
    for k in np.flatnonzero(usable[:-1] & usable[1:]):
        drift[k] = math.sqrt(max(lyapunov_v_theta(theta_true[k + 1], replay["Gamma"][k, axis],
                                                  theta_true[k]), 0.0))
    theta_next = np.vstack([theta_true[1:], theta_true[-1:]])
    w = _residual(log, x_dot, axis, replay["x_latch"][:, axis], L, theta_next)
    onset = usable & ~np.concatenate([[False], usable[:-1]])
    B = rls_truth_bound(V, w, drift, onset, replay["updated"] & usable,
                        replay["frozen"][:, axis], config.mu1, config.mu2)
    error_bound = np.full(n, np.nan)
    for k in np.flatnonzero(usable):
        lam = float(np.linalg.eigvalsh(replay["Gamma"][k, axis])[-1])
        error_bound[k] = math.sqrt(max(lam * B[k], 0.0)) / L
    out = theorem1_certificate(np.asarray(log["t"], float), V, B, usable, tolerance)
    K_true = np.asarray(log["Ke_true"], float)[:, axis]
    K_hat = replay["theta"][:, axis, 0] / L
    final = np.flatnonzero(usable)[-1]
    out.update({"axis": axis, "truth_kind": truth.get("kind"), "length_scale": L,
                "K_true_final": float(K_true[final]), "Ke_final": float(K_hat[final]),
                "Ke_error_max": float(np.nanmax(np.abs(K_hat - K_true)[usable])),
                "Ke_error_bound_max": float(np.nanmax(error_bound)),
                "Ke_error_final": float(abs(K_hat[final] - K_true[final])),
                "Ke_error_bound_final": float(error_bound[final]),
                "drift_max": float(np.max(drift))})
    return out


def least_squares_on_run(log, run, x_dot, axis, normal, tolerance, replay=None) -> dict:
    """The estimator is least squares: ``V_theta(theta*) <= J_k(theta*)``
    (:func:`rls_residual_bound`) for the probe's approximate ``theta*`` (the effective
    stiffness, the Hunt-Crossley damping at the operating force, the undeformed surface).
    Any ``theta*`` satisfies it for an exact RLS: it tests the implementation. Not applicable
    with directional forgetting, whose estimate is not the minimiser of (12)."""
    env, cfg = run["environment"], run["config"]
    forgetting = config_value(cfg, "estimator").get("forgetting", "exponential")
    if forgetting != "exponential":
        return not_applicable("least_squares", f"estimator.forgetting is {forgetting!r}: the "
                              "least-squares bound is that of exponential forgetting (12)")
    replay = replay if replay is not None else replay_estimator(log, run, x_dot)
    config = replay["config"]
    L = config.length_scale
    K_true = float(env["effective_stiffness"]) * normal[axis] ** 2
    d_hc = float(config_value(cfg, "scenario.station.surface.hunt_crossley_dissipation"))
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
    b_true = K_true * (x_latch - x_e) if config.Gamma0_offset > 0.0 else np.zeros(len(x))
    theta_true = np.column_stack([np.full(len(x), K_true * L), np.full(len(x), D_true * L),
                                  b_true])
    V = _v_theta(replay, axis, theta_true, contact)
    w = _residual(log, x_dot, axis, x_latch, L, theta_true)
    B = rls_residual_bound(V, w, onset, replay["updated"], replay["frozen"][:, axis],
                           config.mu1, config.mu2)
    logged_Ke = np.asarray(log["Ke_hat"], float)[:, axis]
    mismatch = np.abs(replay["Ke_hat"][:, axis] - logged_Ke)
    if float(np.nanmax(mismatch)) <= 1e-6 * max(1.0, float(np.nanmax(np.abs(logged_Ke)))):
        out = theorem1_certificate(np.asarray(log["t"], float), V, B, contact, tolerance)
        out["name"] = "least_squares"
    else:
        out = not_applicable("least_squares", "replaying the estimator does not reproduce the "
                             "logged Ke_hat (a run of another estimator version?): Gamma is "
                             "unknown")
    out.setdefault("counts", {})
    out["counts"]["frozen_samples"] = int(np.count_nonzero(replay["frozen"][:, axis]))
    out["counts"]["rls_steps"] = int(np.count_nonzero(replay["updated"]))
    final = np.flatnonzero(contact)[-1]
    out.update({
        "axis": axis, "K_true": K_true, "D_true": D_true, "length_scale": L,
        "max_Ke_mismatch": float(np.nanmax(mismatch)), "Ke_final": float(logged_Ke[final]),
        "Ke_relative_error_final": float(logged_Ke[final] / K_true - 1.0),
        "approximation": "K_true = probe effective stiffness at the operating force (n_i^2 "
                         "share on the axis); D_true = Hunt-Crossley dissipation x operating "
                         "force; x_e = the undeformed surface; Gamma from replaying the "
                         "estimator on the logged x, J_v q', F_ext"})
    return out


def estimator_on_run(log, run, x_dot, contact, tolerance) -> dict:
    """``{"theorem1": ..., "least_squares": ...}`` of a logged run, along the axis of the
    surface normal; not applicable without an estimator or contact, or when the run's
    estimator cannot be replayed."""
    names = ("theorem1", "least_squares")
    if not (logged(log, "Ke_hat") and np.any(contact)):
        return {name: not_applicable(name, "no estimator or no contact in the log")
                for name in names}
    normal = np.asarray(run["environment"].get("surface_normal", [0, 0, 1]), float)
    axis = int(np.argmax(np.abs(normal)))
    try:
        replay = replay_estimator(log, run, x_dot)
        return {"theorem1": theorem1_on_run(log, run, x_dot, axis, tolerance, replay),
                "least_squares": least_squares_on_run(log, run, x_dot, axis, normal, tolerance,
                                                      replay)}
    except ConfigError as error:  # e.g. a run of an older estimator: Gamma is unknown
        return {name: not_applicable(name, f"cannot replay the estimator ({error})")
                for name in names}
