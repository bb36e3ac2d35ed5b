"""Theorem 2: ``V = 1/2 s^T M_O s`` against the bound (29), step by step.

The law's weighted task coordinates (``W = S^2 = robust_axis_scale``) are those of
:mod:`mfi_drake.control.model_reaching.equations`; inside the boundary layer the step is tested
against the layer bound of the same proof. Derivations: docs/design/certify.md.
"""

import math
from dataclasses import dataclass

import numpy as np

from mfi_drake.control.model_reaching.bounds import BOUND_NAMES
from mfi_drake.control.model_reaching.equations import layer_width, robust_gain
from mfi_drake.run.evidence import finite_rows
from mfi_drake.tools.certify.common import config_value, contact_debounce, result, weighted_norm
from mfi_drake.tools.certify.remark6 import reference_resets

__all__ = ["BoundaryLayer", "Theorem2Constants", "lyapunov_v", "operational_space_kinematics",
           "theorem2_bound_rate", "theorem2_certificate", "theorem2_layer_bound_rate",
           "theorem2_on_run"]


@dataclass(frozen=True)
class Theorem2Constants:
    """The constants of (29) in the weighted coordinates: ``lambda_min(K_s,w) = min K_s,i /
    W_i`` (kg/s), ``k_r''`` the largest eigenvalue of ``S^-1 M_O S^-1`` over the run (kg) and
    ``eps`` of (27) (N); (29) reads ``V' <= -a V - b sqrt(V)``."""

    lambda_min_Ks: float
    k_r2: float
    epsilon: float

    @property
    def a(self) -> float:
        return 2.0 * self.lambda_min_Ks / self.k_r2

    @property
    def b(self) -> float:
        return self.epsilon * math.sqrt(2.0 / self.k_r2)


@dataclass(frozen=True)
class BoundaryLayer:
    """The law's boundary layer per sample: ``|s|_W`` (m/s), ``d`` of (27) (N) and the width
    ``phi = max(boundary_layer, d / layer_gain_max)`` (m/s; a number or per sample)."""

    s_w: np.ndarray
    d: np.ndarray
    phi: np.ndarray | float


def operational_space_kinematics(q: np.ndarray, v: np.ndarray, plant=None):
    """``(M_O, x_dot, x_twist)`` per sample: ``M_O = (J M^-1 J^T)^-1`` (6x6, rows ``[v; w]`` as
    ``s``) of the true plant (Property 1), the tool-point velocity ``J_v q'`` (m/s) and the 6-D
    ``x' = J q'`` (rows ``[v; w]``)."""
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
    return M_O, x_dot, x_twist


def lyapunov_v(s: np.ndarray, M_O: np.ndarray) -> np.ndarray:
    """Theorem 2's ``V = 1/2 s^T M_O s`` per sample (J)."""
    return 0.5 * np.einsum("ni,nij,nj->n", s, M_O, s)


def theorem2_bound_rate(V: np.ndarray, constants: Theorem2Constants) -> np.ndarray:
    """Right-hand side of (29): ``-(2 lambda_min(K_s)/k_r'') V - eps sqrt(2/k_r'') sqrt(V)``
    (W)."""
    V = np.maximum(np.asarray(V, float), 0.0)
    return -constants.a * V - constants.b * np.sqrt(V)


def theorem2_layer_bound_rate(V: np.ndarray, s_w: np.ndarray, d: np.ndarray, phi,
                              constants: Theorem2Constants) -> np.ndarray:
    """The bound on ``V'`` inside the boundary layer (``|s_w| < phi``):
    ``-(2 lambda_min(K_s,w)/k_r'') V - (d/phi) |s_w|^2 + (d - eps) |s_w|`` (W), from the
    closed loop with ``|dF_w| <= d - eps`` (the premise of (27)); outside the layer the same
    inequality is (29)."""
    V = np.maximum(np.asarray(V, float), 0.0)
    n = np.asarray(s_w, float)
    d = np.asarray(d, float)
    phi = np.broadcast_to(np.asarray(phi, float), d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(phi > 0.0, d / phi, 0.0)
    return -constants.a * V - gain * n * n + (d - constants.epsilon) * n


def _sample_exclusions(not_applicable_masks: dict | None, V: np.ndarray):
    """The per-sample masks, the samples of each (counted under their first reason), and the
    union."""
    masks = {reason: np.asarray(mask, bool)
             for reason, mask in (not_applicable_masks or {}).items()}
    masks["non_finite"] = ~np.isfinite(V)
    counts, excluded = {}, np.zeros(len(V), bool)
    for reason, mask in masks.items():
        counts[reason] = int(np.count_nonzero(mask & ~excluded))
        excluded |= mask
    return masks, counts, excluded


def _step_exclusions(excluded: np.ndarray, steps_not_applicable: dict | None):
    """The steps to test, those with neither end excluded, the count of each step mask, and
    the union of the step masks."""
    step_ok = ~(excluded[:-1] | excluded[1:])
    sample_ok = step_ok.copy()
    counts, step_masked = {}, np.zeros(len(excluded) - 1, bool)
    for reason, mask in (steps_not_applicable or {}).items():
        mask = np.asarray(mask, bool)
        counts[reason] = int(np.count_nonzero(mask & step_ok))
        step_ok &= ~mask
        step_masked |= mask
    return step_ok, sample_ok, counts, step_masked


def _rate_excess(t, V, constants: Theorem2Constants, layer: BoundaryLayer | None):
    """``V'`` per step, its excess over (29) or the layer bound at the step's mean ``V``, the
    steps in the layer and those with a non-finite layer bound."""
    n = len(t)
    in_layer = bad_d = np.zeros(n - 1, bool)
    with np.errstate(invalid="ignore"):
        V_dot = np.diff(V) / np.diff(t)
        V_mid = 0.5 * (V[:-1] + V[1:])
        bound = theorem2_bound_rate(V_mid, constants)
        if layer is not None:
            s_w = np.asarray(layer.s_w, float)
            phi = np.broadcast_to(np.asarray(layer.phi, float), s_w.shape)
            in_layer = (s_w[:-1] < phi[:-1]) | (s_w[1:] < phi[1:])
            layer_bound = theorem2_layer_bound_rate(
                V_mid, 0.5 * (s_w[:-1] + s_w[1:]), np.asarray(layer.d, float)[:-1],
                phi[:-1], constants)
            bound = np.where(in_layer, layer_bound, bound)
            bad_d = in_layer & ~np.isfinite(layer_bound)
        excess = V_dot - bound
    return V_dot, excess, in_layer, bad_d


def _boundary_layer_counts(masks, V, V_dot, sample_ok, step_masked, a, tolerance) -> dict:
    """For information: the steps excluded by ``boundary_layer`` only, and how many satisfy
    the exponential part of (29), ``V' <= -a V``."""
    others = np.zeros(len(V), bool)
    for reason, mask in masks.items():
        if reason != "boundary_layer":
            others |= mask
    inside = np.flatnonzero(~(others[:-1] | others[1:]) & ~sample_ok & ~step_masked)
    exponential = V_dot[inside] + a * 0.5 * (V[:-1] + V[1:])[inside]
    return {"boundary_layer_steps": int(inside.size),
            "boundary_layer_steps_decaying": int(np.count_nonzero(exponential <= tolerance))}


def _coverage(phases: dict | None, step_ok: np.ndarray, min_tested_fraction: float):
    """The tested fraction of each phase's steps (by their first sample), and the phases
    below ``min_tested_fraction``."""
    fractions, short = {}, []
    for phase, mask in (phases or {}).items():
        in_phase = np.asarray(mask, bool)[:-1]
        if np.any(in_phase):
            fractions[phase] = float(np.count_nonzero(step_ok & in_phase)
                                     / np.count_nonzero(in_phase))
            if fractions[phase] < min_tested_fraction:
                short.append(phase)
    return fractions, short


def theorem2_certificate(t: np.ndarray, V: np.ndarray, constants: Theorem2Constants,
                         not_applicable_masks: dict[str, np.ndarray] | None = None,
                         tolerance: float = 1e-4, *,
                         steps_not_applicable: dict[str, np.ndarray] | None = None,
                         phases: dict[str, np.ndarray] | None = None,
                         min_tested_fraction: float = 0.0,
                         layer: BoundaryLayer | None = None) -> dict:
    """(29) on every step ``k -> k+1`` where it applies (Theorem 2); margin (W):
    ``min (bound - V')`` over the tested steps.

    A step is tested when neither end is in a per-sample mask of ``not_applicable_masks``
    (reason -> N flags; a non-finite ``V`` is ``non_finite``) and no step mask of
    ``steps_not_applicable`` (reason -> N-1 flags) drops it. With ``layer``, steps with either
    end inside it are tested against :func:`theorem2_layer_bound_rate`. Coverage: a phase of
    ``phases`` (name -> N flags) tested on fewer than ``min_tested_fraction`` of its steps,
    with no violation, makes the certificate not applicable; a violation fails whatever the
    coverage.
    """
    t = np.asarray(t, float)
    V = np.asarray(V, float)
    n = len(t)
    masks, reason_counts, excluded = _sample_exclusions(not_applicable_masks, V)
    counts = {"samples": n, "not_applicable": reason_counts}
    if n < 2:
        return result("theorem2", None, math.nan, math.nan, "W", counts,
                      reason="fewer than two samples")
    step_ok, sample_ok, step_counts, step_masked = _step_exclusions(excluded,
                                                                    steps_not_applicable)
    if step_counts:
        counts["steps_not_applicable"] = step_counts
    V_dot, excess, in_layer, bad_d = _rate_excess(t, V, constants, layer)
    step_ok &= ~bad_d
    if np.any(bad_d):
        counts.setdefault("steps_not_applicable", {})["non_finite_d"] = int(
            np.count_nonzero(bad_d))
    tested = np.flatnonzero(step_ok)
    if layer is not None:
        counts["steps_tested_layer"] = int(np.count_nonzero(step_ok & in_layer))
        counts["steps_tested_outside_layer"] = int(np.count_nonzero(step_ok & ~in_layer))
    if "boundary_layer" in masks:
        counts.update(_boundary_layer_counts(masks, V, V_dot, sample_ok, step_masked,
                                             constants.a, tolerance))
    counts.update({"steps_tested": int(tested.size),
                   "steps_violating": int(np.count_nonzero(excess[tested] > tolerance))})
    fractions, short = _coverage(phases, step_ok, min_tested_fraction)
    details = {"k_r2": constants.k_r2, "lambda_min_Ks": constants.lambda_min_Ks,
               "epsilon": constants.epsilon, "tolerance": tolerance,
               "tested_fraction": fractions, "min_tested_fraction": min_tested_fraction,
               "steps_total": n - 1}
    if tested.size == 0:
        return result("theorem2", None, math.nan, math.nan, "W", counts, vacuous=True,
                      insufficient_coverage=True, reason="no step tested", **details)
    worst = tested[int(np.argmax(excess[tested]))]
    margin = -float(excess[worst])
    violating = tested[excess[tested] > tolerance]
    details["first_violation_time"] = float(t[violating[0]]) if violating.size else None
    if short and margin >= -tolerance:
        text = ", ".join(f"{p} {100 * fractions[p]:.0f} %" for p in short)
        return result("theorem2", None, margin, float(t[worst]), "W", counts, vacuous=False,
                      insufficient_coverage=True,
                      reason=f"tested fraction below {100 * min_tested_fraction:.0f} %: {text}",
                      **details)
    return result("theorem2", margin >= -tolerance, margin, float(t[worst]), "W", counts,
                  vacuous=False, insufficient_coverage=bool(short), **details)


# -- on a logged run ---------------------------------------------------------------------------
def _exclusion_masks(t, log, cfg, controller, tol, layer_tested: bool):
    """Per-sample masks where Theorem 2 does not apply, by reason in counting order (the
    layer only when it is not tested by its own bound), and the contact flags."""
    mr = config_value(cfg, "model_reaching")
    tau = np.asarray(log["tau"], float)
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5
    tau_max = np.asarray(mr["tau_max"], float)
    step = float(mr["tau_rate_max"]) * float(mr["period"])
    dtau = np.abs(np.diff(tau, axis=0, prepend=tau[:1]))
    reasons = {"non_finite_log": ~finite_rows(log, ("q", "v", "s", "tau")),
               "torque_saturation": np.any(np.abs(tau) >= tau_max - 1e-9, axis=1),
               "rate_saturation": np.any(dtau >= step - 1e-9, axis=1),
               "contact_transient": _contact_transient(t, contact, cfg, tol)}
    if not layer_tested:
        s_norm = weighted_norm(np.asarray(log["s"], float), _weights(mr))
        reasons["boundary_layer"] = s_norm < float(mr["boundary_layer"])
    return reasons, contact


def _contact_transient(t, contact, cfg, tol) -> np.ndarray:
    """From the physical contact change (the logged flag is debounced by the estimator) to
    ``contact_transient`` s after the logged one."""
    lag_on, lag_off = contact_debounce(cfg)
    transient = np.zeros(len(t), bool)
    for k in np.flatnonzero(np.diff(contact.astype(int)) != 0) + 1:
        lag = lag_on if contact[k] else lag_off
        transient |= (t >= t[k] - lag) & (t < t[k] + tol.contact_transient)
    return transient


def _weights(mr: dict) -> np.ndarray:
    """The metric ``W`` of the weighted task coordinates (``robust_axis_scale``)."""
    return np.asarray(mr["robust_axis_scale"], float)


def _bounds_of_run(run: dict, mr: dict) -> dict:
    """The bounds of (27) the run used (run.json metrics; older runs: the config's)."""
    reported = run.get("metrics", {}).get("controller", {}).get("model_error_bounds")
    if isinstance(reported, dict):
        return reported
    return {"delta_MO": mr.get("delta_MO"), "delta_CO": mr.get("delta_CO"),
            "delta_GO": mr.get("delta_GO"), "delta_F": mr.get("delta_F"),
            "source": "fixed (run.json without model_error_bounds)"}


def _measured_bounds(cfg: dict, mr: dict):
    """The bounds of (27) measured again from the run's models (None without the fields)."""
    from mfi_drake.control.model_reaching.bounds import (
        measure_model_error_bounds,
        sensor_error_bound,
    )

    try:
        plant = cfg["scenario"]["station"]["plant"]
        sensor = cfg["scenario"]["station"].get("sensor")
        return measure_model_error_bounds(
            mr["controller_model"], float(mr["mass_scale"]), bool(mr["friction_compensation"]),
            plant["inertials"], bool(plant["joint_friction"]), cfg["scenario"]["q0"],
            samples=int(mr.get("bounds_samples", 48)),
            q_spread=float(mr.get("bounds_q_spread", 0.2)),
            v_max_fraction=float(mr.get("bounds_v_fraction", 0.6)),
            sigma_threshold=float(mr.get("sigma_threshold", 0.05)),
            axis_weight=_weights(mr),
            sensor_error=None if sensor is None else sensor_error_bound(sensor))
    except (KeyError, TypeError, ValueError):
        return None


def _layer_series(t, s, x_twist, W, bounds, mr) -> BoundaryLayer | None:
    """The law's layer rebuilt from the log: ``d`` of (27) with ``x'_eq = x' - s`` (by (20) and
    (26)) and ``x''_eq`` its forward difference. None without the bounds, or for the sign law
    (``phi = 0``)."""
    phi = float(mr.get("boundary_layer", 0.0) or 0.0)
    try:
        delta = [float(bounds[name]) for name in BOUND_NAMES]
    except (KeyError, TypeError, ValueError):
        return None
    gain = float(mr.get("layer_gain_max", 0.0) or 0.0)
    if not all(map(math.isfinite, delta)) or (phi <= 0.0 and not gain > 0.0):
        return None
    xd_eq = x_twist - s
    dt = np.diff(t, append=2 * t[-1] - t[-2])
    xdd_eq = np.diff(xd_eq, axis=0, append=xd_eq[-1:]) / dt[:, None]
    d_max = float(mr.get("d_max", 0.0) or 0.0)
    cap, delta = (d_max if d_max > 0.0 else math.inf), np.asarray(delta, dtype=float)
    norms = zip(weighted_norm(xdd_eq, W), weighted_norm(xd_eq, W), strict=True)
    d = np.array([robust_gain(a, b, delta, float(mr["epsilon"]), cap) for a, b in norms],
                 dtype=float)
    phi_k = np.array([layer_width(value, phi, gain) if math.isfinite(value) else math.nan
                      for value in d], dtype=float)
    return BoundaryLayer(weighted_norm(s, W), d, phi_k)


def _premise_at_rest(bounds: dict, premise_bounds: dict, epsilon: float) -> dict | None:
    """The premise of (27) at rest: ``d = delta_GO + delta_F + eps`` against the model error
    ``delta_GO + delta_F``."""
    try:
        at_rest = float(premise_bounds["delta_GO"]) + float(premise_bounds["delta_F"])
        d_rest = float(bounds["delta_GO"]) + float(bounds["delta_F"]) + epsilon
    except (KeyError, TypeError, ValueError):
        return None
    return {"model_error_bound": at_rest, "d": d_rest, "holds": bool(d_rest > at_rest)}


def _run_details(result_: dict, t, reasons, bounds, cfg, mr) -> None:
    """The samples where the robust gain was not realisable, the bounds measured again and
    the premise of (27)."""
    limited = reasons["torque_saturation"] | reasons["rate_saturation"]
    result_["counts"]["robust_gain_unrealisable"] = {
        "samples": int(np.count_nonzero(limited)),
        "torque_saturation": int(np.count_nonzero(reasons["torque_saturation"])),
        "rate_saturation": int(np.count_nonzero(reasons["rate_saturation"])),
        "first_time": float(t[np.argmax(limited)]) if np.any(limited) else None}
    measured = _measured_bounds(cfg, mr)
    if measured is not None:
        result_["model_error_bounds_measured"] = measured
        result_["bounds_cover_model_error"] = bool(all(
            float(bounds[n]) >= float(measured[n]) - 1e-9 for n in BOUND_NAMES))
    result_["premise_27_at_rest"] = _premise_at_rest(
        bounds, measured if measured is not None else bounds, float(mr["epsilon"]))


def theorem2_on_run(t, log, run: dict, kinematics, controller: str, tol):
    """Theorem 2 on a logged c1 or c2 run: ``(certificate, plot series)``; ``kinematics``
    from :func:`operational_space_kinematics`."""
    cfg = run["config"]
    mr = config_value(cfg, "model_reaching")
    s = np.asarray(log["s"], float)
    M_O, _, x_twist = kinematics
    V = lyapunov_v(s, M_O)
    W = _weights(mr)
    S_inv = 1.0 / np.sqrt(W)
    finite = np.all(np.isfinite(M_O), axis=(1, 2))
    k_r2 = float(np.max(np.linalg.eigvalsh(M_O[finite] * np.outer(S_inv, S_inv))[:, -1]))
    constants = Theorem2Constants(float(np.min(np.asarray(mr["K_s"], float) / W)), k_r2,
                                  float(mr["epsilon"]))
    bounds = _bounds_of_run(run, mr)
    layer = _layer_series(t, s, x_twist, W, bounds, mr)
    reasons, contact = _exclusion_masks(t, log, cfg, controller, tol, layer is not None)
    resets = reference_resets(t, float(config_value(cfg, "replanner.period"))
                              if controller == "c1" else None)
    out = theorem2_certificate(
        t, V, constants, reasons, tol.theorem2, steps_not_applicable={"reference_reset": resets},
        phases={"contact_free": ~contact, "contact": contact},
        min_tested_fraction=tol.min_tested_fraction, layer=layer)
    out.update(controller_model=mr["controller_model"], mass_scale=mr.get("mass_scale"),
               V_max=float(np.nanmax(V)), model_error_bounds=bounds, d_max=mr.get("d_max"))
    _run_details(out, t, reasons, bounds, cfg, mr)
    out["axis_weight"] = W.tolist()
    out["boundary_layer"] = float(mr["boundary_layer"])
    if layer is not None:
        out["d_range"] = [float(np.nanmin(layer.d)), float(np.nanmax(layer.d))]
        out["phi_range"] = [float(np.nanmin(layer.phi)), float(np.nanmax(layer.phi))]
        out["layer_gain_max"] = mr.get("layer_gain_max")
    series = {"V": V, "reasons": reasons, "constants": constants,
              "layer": None if layer is None else layer.s_w < layer.phi,
              "phi": None if layer is None else layer.phi}
    return out, series
