"""Certificates of a whole logged run: :func:`certify_run` (``mfi-drake certify RUN_DIR``)."""

import json
import math
from dataclasses import fields
from pathlib import Path

import numpy as np

from mfi_drake.control.model_reaching.bounds import BOUND_NAMES
from mfi_drake.errors import ConfigError
from mfi_drake.run.evidence import (
    finite_rows,
    load_run_folder,
    logged,
    nonfinite_counts,
    require_keys,
)
from mfi_drake.tools.certify.common import CertifyTolerances, _get, _not_applicable
from mfi_drake.tools.certify.reaching import reaching_certificate
from mfi_drake.tools.certify.remark6 import (
    energy_balance_certificate,
    passivity_certificate,
    piecewise_derivative,
    reference_resets,
)
from mfi_drake.tools.certify.theorem1 import (
    least_squares_on_run,
    replay_estimator,
    theorem1_on_run,
)
from mfi_drake.tools.certify.theorem2 import (
    lyapunov_v,
    operational_space_kinematics,
    theorem2_certificate,
)

__all__ = ["CERTIFICATES", "NEEDS", "REQUIRED_ARRAYS", "certify_arrays", "certify_run",
           "load_run"]

CERTIFICATES = ("theorem2", "theorem1", "least_squares", "passivity", "energy_balance",
                "reaching")


#: The log arrays certify reads (the log contract); a missing one is exit 2.
REQUIRED_ARRAYS = ("t", "q", "v", "tau", "x", "x_r", "F_ext", "F_r", "Ke_hat", "De_hat",
                   "xe_hat", "in_contact", "s", "Md", "Dd", "Kd", "Kf")

#: Per check, the logged signals it reads: a NaN or infinite row in one that is logged (not
#: NaN throughout, see :func:`mfi_drake.run.evidence.logged`) is bad evidence for it. The
#: truth (``Ke_true``, ``De_true``) is NaN off contact by design: theorem1 uses its finite rows.
NEEDS = {
    "theorem2": ("t", "q", "v", "s", "tau", "in_contact"),
    "theorem1": ("t", "x", "q", "v", "F_ext", "Ke_hat", "in_contact"),
    "least_squares": ("t", "x", "q", "v", "F_ext", "Ke_hat", "in_contact"),
    "passivity": ("t", "Md", "Dd", "Kd"),
    "energy_balance": ("t", "x", "x_r", "q", "v", "s", "F_ext", "F_r", "Md", "Dd", "Kd", "Kf"),
    "reaching": ("t", "s"),
}

_MODEL_REACHING_KEYS = ("tau_max", "tau_rate_max", "period", "boundary_layer", "epsilon",
                        "robust_axis_scale", "K_s", "controller_model")


def _controller(run: dict) -> str | None:
    return run.get("controller", run.get("config", {}).get("controller"))


def _required_keys(log: dict, run: dict) -> list[str]:
    """The dotted run.json keys the checks that apply to this log read."""
    controller = _controller(run)
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5
    keys = []
    theorem2 = logged(log, "s") and controller in ("c1", "c2")
    energy = logged(log, "Md") and logged(log, "x_r")
    if theorem2:
        keys += [f"config.model_reaching.{name}" for name in _MODEL_REACHING_KEYS]
    if controller == "c1" and (theorem2 or energy):
        keys.append("config.replanner.period")
    if energy:
        keys.append("config.compensator.A")
    if logged(log, "Ke_hat") and np.any(contact):
        keys += ["config.estimator", "environment.effective_stiffness",
                 "environment.surface_point",
                 "config.scenario.station.surface.hunt_crossley_dissipation"]
    return keys


def load_run(run_dir) -> tuple[dict, dict]:
    """(log arrays, run.json) of a run folder, read by
    :func:`mfi_drake.run.evidence.load_run_folder`: a missing, unreadable or truncated file, a
    missing array of the contract or a missing run.json key a check needs is a ConfigError
    naming the file and the key (exit 2)."""
    run_dir = Path(run_dir)
    log, run = load_run_folder(run_dir, REQUIRED_ARRAYS, ("config", "environment"))
    if len(log["t"]) < 2:
        raise ConfigError(f"{run_dir / 'run.npz'}:t", "fewer than two samples")
    require_keys(run, _required_keys(log, run), run_dir / "run.json")
    return log, run


def _judge_evidence(name: str, result: dict, log: dict) -> dict:
    """Bad evidence is never a pass: with NaN or infinite rows in a logged signal the check
    needs (:data:`NEEDS`), the rows are counted per signal (``counts.non_finite_log``) and a
    pass becomes *not applicable* (``bad_evidence``); a failure stays a failure (it failed on
    the finite samples)."""
    present = [k for k in NEEDS[name] if k in log and logged(log, k)]
    bad = {k: n for k, n in nonfinite_counts(log, present).items() if n}
    if not bad:
        return result
    result.setdefault("counts", {})["non_finite_log"] = bad
    text = ", ".join(f"{k} {n}" for k, n in bad.items())
    note = f"non-finite samples in the log ({text} of {len(log['t'])} rows)"
    if result["status"] == "fail":
        result["reason"] = note + (f"; {result['reason']}" if result.get("reason") else "")
        return result
    result.update(status="not_applicable", holds=None, bad_evidence=True, reason=note)
    return result


def _weights(mr: dict) -> np.ndarray:
    """The metric ``W`` of the weighted task coordinates (``robust_axis_scale``)."""
    return np.asarray(mr["robust_axis_scale"], float)


def _theorem2_masks(t, log, cfg, controller, tol, layer_tested=False):
    """Per-sample masks of the samples where Theorem 2 does not apply, by reason (in the
    order they are counted), and the per-step reference resets. The boundary layer is a
    reason only when it is not tested by its own bound (``layer_tested``)."""
    mr = _get(cfg, "model_reaching")
    tau = np.asarray(log["tau"], float)
    W = _weights(mr)
    s_norm = np.sqrt(np.einsum("ni,i,ni->n", np.asarray(log["s"], float), W,
                               np.asarray(log["s"], float)))
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5
    tau_max = np.asarray(mr["tau_max"], float)
    step = float(mr["tau_rate_max"]) * float(mr["period"])
    tau_sat = np.any(np.abs(tau) >= tau_max - 1e-9, axis=1)
    dtau = np.abs(np.diff(tau, axis=0, prepend=tau[:1]))
    rate_sat = np.any(dtau >= step - 1e-9, axis=1)
    change = np.flatnonzero(np.diff(contact.astype(int)) != 0) + 1
    transient = np.zeros(len(t), bool)
    # The logged flag is the estimator's debounced one: it rises contact_samples_on samples
    # after the force crossed its threshold and falls contact_samples_off after it dropped.
    # The window starts at the physical change (the impact ramps the force by ~1.2 N per ms,
    # which the law, one sample late, does not cancel: a disturbance outside the bounds).
    est = cfg.get("estimator", {}) if isinstance(cfg.get("estimator"), dict) else {}
    period = float(est.get("period", 0.001))
    lag_on = float(est.get("contact_samples_on", 0)) * period
    lag_off = float(est.get("contact_samples_off", 0)) * period
    for k in change:
        lag = lag_on if contact[k] else lag_off
        transient |= (t >= t[k] - lag) & (t < t[k] + tol.contact_transient)
    reasons = {"non_finite_log": ~finite_rows(log, ("q", "v", "s", "tau")),
               "torque_saturation": tau_sat, "rate_saturation": rate_sat,
               "contact_transient": transient}
    if not layer_tested:  # the layer is tested by its own bound (theorem2_layer_bound_rate)
        reasons["boundary_layer"] = s_norm < float(mr["boundary_layer"])
    resets = reference_resets(t, float(_get(cfg, "replanner.period"))
                              if controller == "c1" else None)
    return reasons, resets, contact


def _bounds_of_run(run: dict, mr: dict) -> dict:
    """The bounds of (27) the run's controller used (run.json metrics; older runs: the
    config's fixed numbers)."""
    reported = run.get("metrics", {}).get("controller", {}).get("model_error_bounds")
    if isinstance(reported, dict):
        return reported
    return {"delta_MO": mr.get("delta_MO"), "delta_CO": mr.get("delta_CO"),
            "delta_GO": mr.get("delta_GO"), "delta_F": mr.get("delta_F"),
            "source": "fixed (run.json without model_error_bounds)"}


def _measured_bounds(cfg: dict, mr: dict):
    """The bounds of (27) measured from the run's controller model and plant (None when the
    config lacks a field)."""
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


def _layer_series(t, s, x_twist, W, bounds, mr):
    """What the boundary-layer bound needs per sample: ``|s|_W``, the law's ``d`` of (27)
    rebuilt from the log and the bounds the run used (``x'_eq = x' - s`` exactly, by (20) and
    (26); ``x''_eq`` its forward difference), and ``phi``. None when the layer is not tested:
    a run without the 6-D ``x'`` or its bounds, or the sign law (``phi = 0``). The width per
    sample is the law's ``phi = max(boundary_layer, d / layer_gain_max)``."""
    phi = float(mr.get("boundary_layer", 0.0) or 0.0)
    try:
        delta = [float(bounds[name]) for name in BOUND_NAMES]
    except (KeyError, TypeError, ValueError):
        return None
    if x_twist is None or not all(map(math.isfinite, delta)) or (
            phi <= 0.0 and not float(mr.get("layer_gain_max", 0.0) or 0.0) > 0.0):
        return None
    s_w = np.sqrt(np.einsum("ni,i,ni->n", s, W, s))
    xd_eq = x_twist - s
    xdd_eq = np.diff(xd_eq, axis=0, append=xd_eq[-1:]) / np.diff(t, append=2 * t[-1] - t[-2])[
        :, None]
    norm_w = lambda y: np.sqrt(np.einsum("ni,i,ni->n", y, W, y))  # noqa: E731
    d = (delta[0] * norm_w(xdd_eq) + delta[1] * norm_w(xd_eq) + delta[2] + delta[3]
         + float(mr["epsilon"]))
    d_max = float(mr.get("d_max", 0.0) or 0.0)
    if d_max > 0.0:
        d = np.minimum(d, d_max)
    gain = float(mr.get("layer_gain_max", 0.0) or 0.0)   # phi = max(phi_min, d / gain)
    phi_k = np.maximum(phi, d / gain) if gain > 0.0 else np.full(len(d), phi)
    return {"s_w": s_w, "d": d, "phi": phi_k}


def certify_arrays(log: dict, run: dict, tolerances: CertifyTolerances | None = None,
                   kinematics=None) -> dict:
    """All certificates of one run (log arrays + run.json dict); see the module docstring."""
    tol = tolerances if tolerances is not None else CertifyTolerances()
    tol.validate()
    cfg = run["config"]
    t = np.asarray(log["t"], float)
    q, v, s = (np.asarray(log[k], float) for k in ("q", "v", "s"))
    if kinematics is None:
        kinematics = operational_space_kinematics(q, v, twist=True)
    M_O, x_dot = kinematics[:2]
    x_twist = kinematics[2] if len(kinematics) > 2 else None
    results, series = {}, {}
    controller = _controller(run)
    has_s = logged(log, "s")
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5

    # Theorem 2
    if has_s and controller in ("c1", "c2"):
        mr = _get(cfg, "model_reaching")
        V = lyapunov_v(s, M_O)
        # Theorem 2 in the weighted task coordinates (s_w = S s, M_O,w = S^-1 M_O S^-1,
        # K_s,w = S^-1 K_s S^-1, W = S^2; model_reaching.equations): V is the same.
        W = _weights(mr)
        S_inv = 1.0 / np.sqrt(W)
        finite = np.all(np.isfinite(M_O), axis=(1, 2))
        eig_max = np.linalg.eigvalsh(M_O[finite] * np.outer(S_inv, S_inv))[:, -1]
        k_r2 = float(np.max(eig_max))
        bounds = _bounds_of_run(run, mr)
        layer = _layer_series(t, s, x_twist, W, bounds, mr)
        reasons, resets, contact = _theorem2_masks(t, log, cfg, controller, tol,
                                                   layer_tested=layer is not None)
        eps = float(mr["epsilon"])
        lam = float(np.min(np.asarray(mr["K_s"], float) / W))
        result = theorem2_certificate(
            t, V, lam, k_r2, eps, reasons, tol.theorem2, {"reference_reset": resets},
            phases={"contact_free": ~contact, "contact": contact},
            min_tested_fraction=tol.min_tested_fraction, layer=layer)
        limited = reasons["torque_saturation"] | reasons["rate_saturation"]
        result.update(controller_model=mr["controller_model"],
                      mass_scale=mr.get("mass_scale"), V_max=float(np.nanmax(V)),
                      model_error_bounds=bounds, d_max=mr.get("d_max"))
        result["counts"]["robust_gain_unrealisable"] = {
            "samples": int(np.count_nonzero(limited)),
            "torque_saturation": int(np.count_nonzero(reasons["torque_saturation"])),
            "rate_saturation": int(np.count_nonzero(reasons["rate_saturation"])),
            "first_time": float(t[np.argmax(limited)]) if np.any(limited) else None}
        # What the bounds should have been: measured again from the run's models.
        measured = _measured_bounds(cfg, mr)
        if measured is not None:
            result["model_error_bounds_measured"] = measured
            result["bounds_cover_model_error"] = bool(all(
                float(bounds[n]) >= float(measured[n]) - 1e-9 for n in BOUND_NAMES))
            bounds_for_premise = measured
        else:
            bounds_for_premise = bounds
        # The premise of (27) at rest (x'_eq = x''_eq = 0), in the weighted coordinates:
        # d = delta_GO + delta_F + eps (the run's bounds) against |S^-1 dF| <= the measured
        # delta_GO + delta_F (measured with the same W).
        try:
            at_rest = (float(bounds_for_premise["delta_GO"])
                       + float(bounds_for_premise["delta_F"]))
            d_used = float(bounds["delta_GO"]) + float(bounds["delta_F"])
            d_rest = d_used + float(mr["epsilon"])
            result["premise_27_at_rest"] = {
                "model_error_bound": at_rest, "d": d_rest, "holds": bool(d_rest > at_rest)}
        except (KeyError, TypeError, ValueError):
            result["premise_27_at_rest"] = None
        result["axis_weight"] = W.tolist()
        result["boundary_layer"] = float(mr["boundary_layer"])
        if layer is not None:
            result["d_range"] = [float(np.nanmin(layer["d"])), float(np.nanmax(layer["d"]))]
            result["phi_range"] = [float(np.nanmin(layer["phi"])),
                                   float(np.nanmax(layer["phi"]))]
            result["layer_gain_max"] = mr.get("layer_gain_max")
        results["theorem2"] = result
        series["theorem2"] = {"V": V, "reasons": reasons, "a": 2.0 * lam / k_r2,
                              "b": eps * np.sqrt(2.0 / k_r2), "k_r2": k_r2,
                              "layer": None if layer is None else layer["s_w"] < layer["phi"],
                              "phi": None if layer is None else layer["phi"]}
    else:
        results["theorem2"] = _not_applicable("theorem2", "no switching function s")

    # Theorem 1 (against the ground truth) and the least-squares consistency of the estimator
    env = run["environment"]
    normal = np.asarray(env.get("surface_normal", [0, 0, 1]), float)
    axis = int(np.argmax(np.abs(normal)))
    if logged(log, "Ke_hat") and np.any(contact):
        try:
            replay = replay_estimator(log, run, x_dot)
            results["theorem1"] = theorem1_on_run(log, run, x_dot, axis, tol.theorem1, replay)
            results["least_squares"] = least_squares_on_run(log, run, x_dot, axis, normal,
                                                            tol.theorem1, replay)
        except ConfigError as error:  # e.g. a run of an older estimator: Gamma is unknown
            for name in ("theorem1", "least_squares"):
                results[name] = _not_applicable(name, f"cannot replay the estimator ({error})")
    else:
        for name in ("theorem1", "least_squares"):
            results[name] = _not_applicable(name, "no estimator or no contact in the log")

    # Remark 6
    Md, Dd, Kd, Kf = (np.asarray(log[k], float) for k in ("Md", "Dd", "Kd", "Kf"))
    results["passivity"] = passivity_certificate(t, Md, Dd, Kd, tol.passivity)
    x = np.asarray(log["x"], float)
    x_r = np.asarray(log["x_r"], float)
    if logged(log, "Md") and logged(log, "x_r"):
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
            tol.energy, Dd=Dd[:, :3])
    else:
        results["energy_balance"] = _not_applicable("energy_balance", "no target model")

    s_reach = tol.s_reach
    mr_cfg = cfg.get("model_reaching", {})
    W_reach = (np.asarray(mr_cfg["robust_axis_scale"], float)
               if "robust_axis_scale" in mr_cfg else np.ones(s.shape[1]))
    s_w_norm = np.sqrt(np.einsum("ni,i,ni->n", s, W_reach, s))
    layer_phi = series.get("theorem2", {}).get("phi")
    if s_reach == 0.0 and layer_phi is not None:  # inside the law's layer: |s|_W / phi < 1
        results["reaching"] = reaching_certificate(t, s_w_norm / layer_phi, 1.0,
                                                   tol.reach_dwell)
        results["reaching"]["normalised_by_layer_width"] = True
    else:
        if s_reach == 0.0:
            phi = float(mr_cfg.get("boundary_layer", 0.0) or 0.0)
            s_reach = phi if phi > 0.0 else 0.02
        results["reaching"] = reaching_certificate(t, s_w_norm, s_reach, tol.reach_dwell)
    for name in CERTIFICATES:
        results[name] = _judge_evidence(name, results[name], log)
    failed = [name for name in CERTIFICATES if results[name]["status"] == "fail"]
    uncovered = [name for name in CERTIFICATES
                 if results[name].get("insufficient_coverage") and name not in failed]
    bad_evidence = [name for name in CERTIFICATES if results[name].get("bad_evidence")]
    applicable = [name for name in CERTIFICATES
                  if results[name]["status"] != "not_applicable"]
    verdict = "fail" if failed else (
        "not_applicable" if uncovered or bad_evidence or not applicable else "pass")
    return {"run": {"scenario": run.get("scenario"), "controller": controller,
                    "status": run.get("status"), "duration": float(t[-1] - t[0])},
            "verdict": verdict, "holds": True if verdict == "pass" else (
                False if failed else None), "failed": failed,
            "not_applicable_by_coverage": uncovered,
            "not_applicable_by_evidence": bad_evidence,
            "applicable": applicable,
            "non_finite_log": nonfinite_counts(
                log, [k for k in REQUIRED_ARRAYS if logged(log, k)]),
            "tolerances": {f.name: getattr(tol, f.name) for f in fields(tol)},
            "certificates": results, "_series": series}


def certify_run(run_dir, out: Path | None = None, tolerances: CertifyTolerances | None = None,
                plot: bool = True, force: bool = False) -> dict:
    """Certifies ``run_dir``; writes ``certificate.json`` (or ``out``) and ``certificate.png``
    beside it, refusing to replace an existing certificate unless ``force``. Returns the
    certificate dict."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "certificate.json"
    if not force and (out.exists() or (plot and out.with_suffix(".png").exists())):
        raise ConfigError("--out", f"{out} (or its .png) exists: not overwritten without "
                                   "--force")
    log, run = load_run(run_dir)
    t = np.asarray(log["t"], float)
    kinematics = operational_space_kinematics(np.asarray(log["q"], float),
                                              np.asarray(log["v"], float), twist=True)
    try:
        certificate = certify_arrays(log, run, tolerances, kinematics)
    except KeyError as error:  # a key the pre-check does not know of (a run of another version)
        raise ConfigError(f"{run_dir / 'run.json'}:{error.args[0]}", "key missing") from None
    series = certificate.pop("_series")
    out.parent.mkdir(parents=True, exist_ok=True)
    if plot:
        png = out.with_suffix(".png")
        _plot(png, t, log, certificate, series)
        certificate["plot"] = png.name
    certificate["run_dir"] = str(run_dir)
    out.write_text(json.dumps(certificate, indent=2, default=_json_default) + "\n")
    return certificate


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def theorem2_envelope(t: np.ndarray, V: np.ndarray, excluded: np.ndarray, a: float,
                      b: float) -> np.ndarray:
    """The bound (29) integrated over each stretch of applicable samples from its first ``V``:
    ``sqrt(V_b(t)) = (sqrt(V_0) + b/a) exp(-a (t - t_0)/2) - b/a`` (``sqrt(V_0) - b (t - t_0)/2``
    when ``a = 0``; clipped at 0); NaN on excluded samples."""
    out = np.full(len(t), np.nan)
    start = None
    for k in range(len(t)):
        if excluded[k] or not np.isfinite(V[k]):
            start = None
            continue
        if start is None:
            start = k
        root0, elapsed = math.sqrt(max(V[start], 0.0)), t[k] - t[start]
        if a > 0.0:
            root = (root0 + b / a) * math.exp(-0.5 * a * elapsed) - b / a
        else:  # lambda_min(K_s) = 0: sqrt(V) falls at b/2 at most
            root = root0 - 0.5 * b * elapsed
        out[k] = max(root, 0.0) ** 2
    return out


_REASON_COLOURS = {"torque_saturation": "tab:red", "rate_saturation": "tab:orange",
                   "contact_transient": "tab:purple", "boundary_layer": "0.85",
                   "reference_reset": "tab:green"}


def _shade(ax, t, mask, colour, label):
    mask = np.asarray(mask, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    for i, (k0, k1) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[k0], t[min(k1, len(t) - 1)], color=colour, alpha=0.35, lw=0,
                   label=label if i == 0 else None)


def _plot(path: Path, t, log, certificate, series) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = certificate["certificates"]
    s = np.asarray(log["s"], float)
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    if "theorem2" in series:
        data = series["theorem2"]
        V = data["V"]
        excluded = np.zeros(len(t), bool)
        for reason, mask in data["reasons"].items():  # shaded by the reason counted first
            _shade(axes[0], t, mask & ~excluded, _REASON_COLOURS.get(reason, "0.7"), reason)
            excluded |= mask
        if data.get("layer") is not None:  # tested, by the layer bound: lighter shade
            _shade(axes[0], t, data["layer"] & ~excluded, "0.93",
                   "boundary layer (tested by its bound)")
        axes[0].semilogy(t, np.maximum(V, 1e-16), color="C0", label="V = 1/2 s^T M_O s")
        layer = data.get("layer")
        bound = theorem2_envelope(t, V, excluded | (layer if layer is not None else False),
                                  data["a"], data["b"])
        axes[0].semilogy(t, np.maximum(bound, 1e-16), color="k", ls="--", lw=0.8,
                         label="bound (29) from each stretch outside the layer")
        if data.get("phi") is not None:  # the layer's ultimate bound V <= 1/2 k_r'' phi^2
            axes[0].semilogy(t, 0.5 * data["k_r2"] * np.asarray(data["phi"]) ** 2, color="k",
                             ls=":", lw=0.8, label="ultimate bound 1/2 k_r'' phi^2 (layer)")
    axes[0].set_title(f"Theorem 2: {results['theorem2']['status']}")
    if results["reaching"].get("normalised_by_layer_width"):
        phi = series["theorem2"]["phi"]
        W = np.asarray(results["theorem2"].get("axis_weight", [1.0] * s.shape[1]), float)
        axes[1].plot(t, np.sqrt(np.einsum("ni,i,ni->n", s, W, s)) / phi,
                     label="|s|_W / phi (inside the layer below 1)")
    else:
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
    if "Ke_true" in log:
        axes[3].plot(t, np.asarray(log["Ke_true"], float), "k--", lw=0.8)
    axes[3].set_title(f"Theorem 1 (estimator vs truth): {results['theorem1']['status']}")
    axes[3].set_xlabel("t (s)")
    for name, ax in zip(("theorem2", "reaching", "passivity", "theorem1"), axes, strict=True):
        worst = results[name].get("worst_time")
        if worst is not None and results[name]["status"] == "fail":
            ax.axvline(worst, color="r", ls=":", label="worst sample")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
