"""Theorem 2 (eq. 29): ``V = 1/2 s^T M_O s`` against its bound, sample by sample."""

import math

import numpy as np

from mfi_drake.tools.certify.common import _result

__all__ = ["lyapunov_v", "operational_space_kinematics", "theorem2_bound_rate",
           "theorem2_certificate", "theorem2_layer_bound_rate"]


def operational_space_kinematics(q: np.ndarray, v: np.ndarray, plant=None,
                                 twist: bool = False):
    """``(M_O, x_dot)`` per sample: ``M_O = (J M^-1 J^T)^-1`` (6x6, rows ``[v; w]`` as ``s``) of
    the true plant (section 1, Property 1) and the tool-point velocity ``J_v q'`` (3); with
    ``twist``, also the 6-D ``x' = J q'`` (rows ``[v; w]``) as a third element."""
    from pydrake.multibody.tree import JacobianWrtVariable

    from mfi_drake.robot import panda

    plant = plant if plant is not None else panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    world = plant.world_frame()
    rows = [3, 4, 5, 0, 1, 2]  # Drake's [w; v] -> [v; w]
    n = q.shape[0]
    M_O = np.full((n, 6, 6), np.nan)
    x_dot = np.full((n, 3), np.nan)
    x_twist = np.full((n, 6), np.nan)
    for k in range(n):
        if not (np.all(np.isfinite(q[k])) and np.all(np.isfinite(v[k]))):
            continue
        plant.SetPositions(context, q[k])
        J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame,
                                              np.zeros(3), world, world)[rows]
        M = plant.CalcMassMatrix(context)
        Lambda_inv = J @ np.linalg.solve(M, J.T)
        M_O[k] = np.linalg.inv(0.5 * (Lambda_inv + Lambda_inv.T))
        x_twist[k] = J @ v[k]
        x_dot[k] = x_twist[k, :3]
    return (M_O, x_dot, x_twist) if twist else (M_O, x_dot)


def lyapunov_v(s: np.ndarray, M_O: np.ndarray) -> np.ndarray:
    """Theorem 2's ``V = 1/2 s^T M_O s`` per sample."""
    return 0.5 * np.einsum("ni,nij,nj->n", s, M_O, s)


def theorem2_bound_rate(V: np.ndarray, lambda_min_Ks: float, k_r2: float,
                        epsilon: float) -> np.ndarray:
    """Right-hand side of (29): ``-(2 lambda_min(K_s)/k_r'') V - eps sqrt(2/k_r'') sqrt(V)``."""
    V = np.maximum(np.asarray(V, float), 0.0)
    return -(2.0 * lambda_min_Ks / k_r2) * V - epsilon * math.sqrt(2.0 / k_r2) * np.sqrt(V)


def theorem2_layer_bound_rate(V: np.ndarray, s_w: np.ndarray, d: np.ndarray, phi: float,
                              lambda_min_Ks: float, k_r2: float, epsilon: float) -> np.ndarray:
    """Theorem 2 with the boundary layer, the bound on ``V'`` where ``|s_w| < phi``.

    Derivation (weighted coordinates, :mod:`mfi_drake.control.model_reaching.equations`). The
    closed loop is ``M_O,w s_w' + C_O,w s_w = -K_s,w s_w - d s_w / max(|s_w|, phi) + dF_w``
    with ``|dF_w| <= d - eps`` (the premise of (27)), so with Property 2

        V' = -s_w^T K_s,w s_w - d min(1, |s_w|/phi) |s_w| + s_w^T dF_w
           <= -(2 lambda_min(K_s,w)/k_r'') V - d min(1, |s_w|/phi) |s_w| + (d - eps) |s_w|.

    Outside the layer this is (29) (``|s_w| >= sqrt(2V/k_r'')``); inside it is
    ``-(2 lambda_min/k_r'') V - (d/phi) |s_w|^2 + (d - eps) |s_w|`` (this function), negative
    once ``|s_w| > phi (1 - eps/d)``: ``s`` is ultimately bounded by the layer,
    ``V <= 1/2 k_r'' phi^2``. It fails when the model error exceeds ``d - eps`` (bounds too
    small: with ``d = eps`` it asks ``V`` to decay) or the reaching term is missing."""
    V = np.maximum(np.asarray(V, float), 0.0)
    n = np.asarray(s_w, float)
    d = np.asarray(d, float)
    phi = np.broadcast_to(np.asarray(phi, float), d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(phi > 0.0, d / phi, 0.0)
    return -(2.0 * lambda_min_Ks / k_r2) * V - gain * n * n + (d - epsilon) * n


def theorem2_certificate(t: np.ndarray, V: np.ndarray, lambda_min_Ks: float, k_r2: float,
                         epsilon: float, not_applicable: dict[str, np.ndarray] | None = None,
                         tolerance: float = 1e-4,
                         steps_not_applicable: dict[str, np.ndarray] | None = None,
                         phases: dict[str, np.ndarray] | None = None,
                         min_tested_fraction: float = 0.0, layer: dict | None = None) -> dict:
    """Eq. (29) per step on the samples where it applies (Theorem 2).

    ``layer`` (``{"s_w": |s|_W per sample, "d": the law's d per sample, "phi": width, a
    number or per sample}``): the
    boundary-layer version. A step with either end inside the layer (``|s_w| < phi``) is then
    tested against :func:`theorem2_layer_bound_rate` (at the step's mean ``V``, ``|s_w|`` and
    its first sample's ``d``) instead of (29) (``counts.steps_tested_layer``); without it
    the caller masks the layer as ``boundary_layer`` (not applicable).

    ``not_applicable`` maps a reason to a boolean mask per sample; a step k -> k+1 is tested
    only if neither end is masked; ``steps_not_applicable`` maps a reason to a mask over the
    N-1 steps (e.g. a re-anchored reference between two samples). Margin (W):
    ``min (bound - V')`` over tested steps.
    For information (not part of the verdict) the steps excluded only by ``boundary_layer``
    are counted, and how many of them still satisfy the exponential part
    ``V' <= -(2 lambda_min(K_s)/k_r'') V`` (inside the layer the robust term is a linear
    damping ``d W s / phi`` instead of the ``eps`` term).

    Coverage: ``phases`` maps a phase name (``contact_free``, ``contact``) to a per-sample mask;
    a step belongs to the phase of its first sample. When a phase that has steps has fewer
    than ``min_tested_fraction`` of them tested and no tested step violates (29), the
    certificate is *not applicable* (``insufficient_coverage``: too little was tested to call
    it a pass); a violation on tested steps is a failure whatever the coverage.

    Bad evidence: a sample whose ``V`` is NaN or infinite is masked (``non_finite``);
    ``certify_arrays`` also masks the samples where ``q, v, s`` or ``tau`` is not finite
    (``non_finite_log``, first) and, with any such sample, turns a pass into *not applicable*
    with the count per signal (a violation on the finite steps still fails).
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
    in_layer = np.zeros(n - 1, bool)
    with np.errstate(invalid="ignore"):
        V_dot = np.diff(V) / dt
        V_mid = 0.5 * (V[:-1] + V[1:])
        bound = theorem2_bound_rate(V_mid, lambda_min_Ks, k_r2, epsilon)
        if layer is not None:
            s_w = np.asarray(layer["s_w"], float)
            phi = np.broadcast_to(np.asarray(layer["phi"], float), s_w.shape)
            in_layer = (s_w[:-1] < phi[:-1]) | (s_w[1:] < phi[1:])
            d = np.asarray(layer["d"], float)[:-1]
            layer_bound = theorem2_layer_bound_rate(
                V_mid, 0.5 * (s_w[:-1] + s_w[1:]), d, phi[:-1], lambda_min_Ks, k_r2, epsilon)
            bound = np.where(in_layer, layer_bound, bound)
            bad_d = in_layer & ~np.isfinite(layer_bound)
            step_ok &= ~bad_d
            if np.any(bad_d):
                counts.setdefault("steps_not_applicable", {})["non_finite_d"] = int(
                    np.count_nonzero(bad_d))
        excess = V_dot - bound
    tested = np.flatnonzero(step_ok)
    if layer is not None:
        counts["steps_tested_layer"] = int(np.count_nonzero(step_ok & in_layer))
        counts["steps_tested_outside_layer"] = int(np.count_nonzero(step_ok & ~in_layer))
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
    fractions, short = {}, []
    for phase, mask in (phases or {}).items():
        in_phase = np.asarray(mask, bool)[:-1]
        if np.any(in_phase):
            fractions[phase] = float(np.count_nonzero(step_ok & in_phase)
                                     / np.count_nonzero(in_phase))
            if fractions[phase] < min_tested_fraction:
                short.append(phase)
    details.update(tested_fraction=fractions, min_tested_fraction=min_tested_fraction,
                   steps_total=n - 1)
    if tested.size == 0:
        return _result("theorem2", None, math.nan, math.nan, "W", counts, vacuous=True,
                       insufficient_coverage=True, reason="no step tested", **details)
    worst = tested[int(np.argmax(excess[tested]))]
    margin = -float(excess[worst])
    violating = tested[excess[tested] > tolerance]
    details["first_violation_time"] = float(t[violating[0]]) if violating.size else None
    if short and margin >= -tolerance:  # a violation on tested steps fails whatever the coverage
        text = ", ".join(f"{p} {100 * fractions[p]:.0f} %" for p in short)
        return _result("theorem2", None, margin, float(t[worst]), "W", counts, vacuous=False,
                       insufficient_coverage=True,
                       reason=f"tested fraction below {100 * min_tested_fraction:.0f} %: {text}",
                       **details)
    return _result("theorem2", margin >= -tolerance, margin, float(t[worst]), "W", counts,
                   vacuous=False, insufficient_coverage=bool(short), **details)
