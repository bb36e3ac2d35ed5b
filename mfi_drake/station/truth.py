"""The environment's ground truth on every run, and the estimator's error against it.

``run.json["environment"]["truth"]`` is ``kelvin_voigt`` (``K_e``, ``D_e``, ``x_e`` as
configured) or ``hydroelastic`` (the local stiffness ``dF/d(delta)`` of the probe's
force-penetration curve at each force, and ``D = tau_eff dF/d(delta)`` with the probe's
measured relaxation time), given along world axes: the normal value on every axis with
``n_i != 0``, NaN on the others. Contact is judged on ``F_true . n`` with hysteresis
(:func:`contact_mask`). The model and its measured factors: docs/design/runs.md.
"""

import math

import numpy as np

__all__ = [
    "CONTACT_OFF",
    "CONTACT_ON",
    "CURVE_FORCE_FACTOR",
    "contact_intervals",
    "contact_mask",
    "combined_relaxation_time",
    "environment_truth",
    "estimator_errors",
    "data_stiffness",
    "local_stiffness",
    "truth_series",
]

#: The probe's curve reaches this multiple of the scenario's operating force (the peak forces
#: of the c1-c4 runs are below 6x 10 N).
CURVE_FORCE_FACTOR = 6.0
#: Fit band of the local stiffness (as the probe's effective stiffness): F +- 20 %.
LOCAL_BAND = 0.2
#: Plateaus of the desired force shorter than this are not judged (s); the judged window is
#: the last PLATEAU_WINDOW s of a plateau (at most half of it).
PLATEAU_MIN = 1.0
PLATEAU_WINDOW = 2.0
#: The estimate judged this long after the first contact (s).
AFTER_CONTACT = 5.0
_AXIS_TOLERANCE = 1e-6
#: Contact is made when the normal force F_true . n exceeds CONTACT_ON and lost when it falls
#: below CONTACT_OFF (hysteresis).
CONTACT_ON = 0.5     # N
CONTACT_OFF = 0.05   # N


def contact_mask(force_normal: np.ndarray, on: float = CONTACT_ON,
                 off: float = CONTACT_OFF) -> np.ndarray:
    """Boolean contact state per sample with hysteresis."""
    state = False
    mask = np.zeros(force_normal.shape, dtype=bool)
    for i, f in enumerate(force_normal):
        if not state and f > on:
            state = True
        elif state and f < off:
            state = False
        mask[i] = state
    return mask


def contact_intervals(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) times (s) of each contact interval of ``mask`` (end = last sample in
    contact; an interval still open at the end of the log ends at ``t[-1]``)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.size == 0:
        return []
    edges = np.diff(mask.astype(np.int8))
    starts = list(np.flatnonzero(edges == 1) + 1)
    ends = list(np.flatnonzero(edges == -1))
    if mask[0]:
        starts.insert(0, 0)
    if mask[-1]:
        ends.append(mask.size - 1)
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=True)]


def combined_relaxation_time(surface, tool) -> float:
    """The sum of the two geometries' ``relaxation_time`` (s), which SAP's dissipation scales
    with."""
    return float(surface.relaxation_time + tool.relaxation_time)


def local_stiffness(delta: np.ndarray, force: np.ndarray, at_force) -> np.ndarray:
    """dF/d(delta) (N/m) of the curve at each force of ``at_force``: the slope of the
    least-squares line over the curve's samples within +-20 % of it (NaN with fewer than 3)."""
    delta, force = np.asarray(delta, dtype=float), np.asarray(force, dtype=float)
    at = np.atleast_1d(np.asarray(at_force, dtype=float))
    out = np.full(at.shape, np.nan)
    for k, f0 in enumerate(at):
        if not (f0 > 0.0):
            continue
        band = np.abs(force - f0) <= LOCAL_BAND * f0
        if np.count_nonzero(band) >= 3:
            out[k] = float(np.polyfit(delta[band], force[band], 1)[0])
    return out


def _axes(normal) -> np.ndarray:
    n = np.asarray(normal, dtype=float)
    return np.abs(n / np.linalg.norm(n)) > _AXIS_TOLERANCE


def _along_axes(value: float, normal) -> list:
    return [float(value) if on else float("nan") for on in _axes(normal)]


def environment_truth(station, operating_force: float, curve,
                      relaxation: dict | None = None, drop: dict | None = None) -> dict:
    """``run.json["environment"]["truth"]`` of a station config at ``operating_force`` (N): from
    the probe's curve ``(delta, force)`` (or None), its measured damping ``relaxation`` (else
    the configured sum of relaxation times) and the ``drop`` test (or None)."""
    surface, plate = station.surface, station.plate
    normal = surface.unit_normal()
    fp = None
    if curve is not None:
        fp = {"delta": [float(v) for v in curve[0]], "force": [float(v) for v in curve[1]]}
    if plate.enabled:
        return {"kind": "kelvin_voigt", "K_e": _along_axes(plate.K_e, normal),
                "D_e": _along_axes(plate.D_e, normal),
                "x_e": [float(v) for v in surface.point], "normal": normal.tolist(),
                "force_penetration": fp, "drop": drop}
    K = float("nan")
    if curve is not None:
        K = float(local_stiffness(curve[0], curve[1], operating_force)[0])
    tau = (relaxation["relaxation_time"] if relaxation is not None
           else combined_relaxation_time(surface, station.tool_contact))
    return {"kind": "hydroelastic", "K_e": _along_axes(K, normal),
            "D_e": _along_axes(tau * K, normal), "x_e": None, "normal": normal.tolist(),
            "force_penetration": fp, "relaxation_time": tau, "drop": drop}


def truth_series(log: dict, truth: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """``Ke_true``, ``De_true`` (N, 3) of a log: the truth at the noise-free normal contact
    force of each sample (``F_true . n``); NaN out of contact (metrics' contact mask), on
    axes orthogonal to the normal, and where the curve does not reach the force."""
    num = len(log["t"])
    nan = np.full((num, 3), np.nan)
    if not truth:
        return nan, nan.copy()
    normal = np.asarray(truth["normal"], dtype=float)
    force_normal = np.asarray(log["F_true"], dtype=float) @ normal
    mask = contact_mask(force_normal)
    axes = _axes(normal)
    if truth["kind"] == "kelvin_voigt":
        K = np.where(mask, float(np.nanmax(truth["K_e"])), np.nan)
        D = np.where(mask, float(np.nanmax(truth["D_e"])), np.nan)
    else:
        fp = truth.get("force_penetration")
        if not fp:
            return nan, nan.copy()
        delta, force = np.asarray(fp["delta"]), np.asarray(fp["force"])
        grid = np.linspace(0.25, float(force.max()) / (1.0 + LOCAL_BAND), 400)
        k_grid = local_stiffness(delta, force, grid)
        ok = np.isfinite(k_grid)
        K = np.full(num, np.nan)
        inside = mask & (force_normal >= grid[ok][0]) & (force_normal <= grid[ok][-1])
        K[inside] = np.interp(force_normal[inside], grid[ok], k_grid[ok])
        D = truth["relaxation_time"] * K
    Ke = np.where(axes[None, :], K[:, None], np.nan)
    De = np.where(axes[None, :], D[:, None], np.nan)
    return Ke, De


def _along_normal(values: np.ndarray, normal: np.ndarray) -> np.ndarray:
    weights = np.asarray(normal, dtype=float) ** 2
    return np.asarray(values, dtype=float) @ weights


def _relative(estimate: float, truth: float):
    if not (math.isfinite(estimate) and math.isfinite(truth)) or truth == 0.0:
        return None
    return float(estimate / truth - 1.0)


def data_stiffness(log: dict, normal: np.ndarray, k: int, mu1: float,
                   estimating: np.ndarray) -> float:
    """The stiffness the data determine at sample ``k`` (N/m): the slope ``K`` of the
    least-squares fit ``F_n = K (x0 - x_n) + D (-x_n') + c`` of the measured normal force over
    the samples up to ``k`` where the estimator is in contact, weighted ``mu1^(k - j)`` as the
    RLS memory (12) weights them, without the prior; NaN where the fit is singular. Under a
    force held constant this is the approach's secant, not the local slope."""
    index = np.flatnonzero(estimating[:k + 1])
    if index.size < 10:
        return float("nan")
    t = np.asarray(log["t"], dtype=float)
    x_n = np.asarray(log["x"], dtype=float) @ normal
    v_n = np.gradient(x_n, t)
    F_n = np.asarray(log["F_ext"], dtype=float) @ normal
    w = np.sqrt(mu1 ** (k - index).astype(float))
    A = np.column_stack([-(x_n[index] - x_n[index].mean()), -v_n[index],
                         np.ones(index.size)]) * w[:, None]
    b = F_n[index] * w
    if np.linalg.cond(A) > 1e10:
        return float("nan")
    return float(np.linalg.lstsq(A, b, rcond=None)[0][0])


def _after_contact(log, normal, K_hat, K_true, mu1, estimating, delay=AFTER_CONTACT):
    """``K^_e`` along the normal ``delay`` s after the first contact, against the local truth
    and against :func:`data_stiffness` (None when the run is shorter or has no contact)."""
    t = np.asarray(log["t"])
    force = np.asarray(log["F_true"]) @ normal
    on = np.flatnonzero(contact_mask(force))
    if on.size == 0 or t[-1] < t[on[0]] + delay:
        return None
    k = int(np.searchsorted(t, t[on[0]] + delay))
    K_data = data_stiffness(log, normal, k, mu1, estimating)
    return {"time": float(t[k]), "delay": delay, "Ke_hat": float(K_hat[k]),
            "Ke_true": float(K_true[k]), "Ke_error": _relative(K_hat[k], K_true[k]),
            "Ke_data": K_data, "Ke_error_data": _relative(K_hat[k], K_data),
            "Ke_data_vs_true": _relative(K_data, K_true[k])}


def estimator_errors(log: dict, truth: dict | None, Ke_true: np.ndarray,
                     De_true: np.ndarray, mu1: float = 0.9996) -> dict | None:
    """``K^_e``, ``D^_e`` along the normal relative to the truth (``estimate / truth - 1``):
    ``contact_phases`` (the last sample of each phase in contact with a known truth),
    ``force_plateaus`` (means over the last ``PLATEAU_WINDOW`` s, at most half, of each plateau
    of the desired normal force of ``PLATEAU_MIN`` s or more; ``Ke_variation`` is the
    estimate's ``(max - min) / truth`` there; ``Ke_data`` is :func:`data_stiffness` at the
    window's last sample, ``Ke_error_data`` the estimate there against it) and
    ``after_contact`` (:data:`AFTER_CONTACT` s after the first contact, also against
    :func:`data_stiffness`). None without truth or without the estimator's signals."""
    if not truth or not np.any(np.isfinite(log["Ke_hat"])):
        return None
    normal = np.asarray(truth["normal"], dtype=float)
    t = np.asarray(log["t"])
    K_hat = _along_normal(log["Ke_hat"], normal)
    D_hat = _along_normal(log["De_hat"], normal)
    K_true = np.nanmax(np.where(np.isfinite(Ke_true), Ke_true, -np.inf), axis=1)
    D_true = np.nanmax(np.where(np.isfinite(De_true), De_true, -np.inf), axis=1)
    K_true[~np.isfinite(K_true)] = np.nan
    D_true[~np.isfinite(D_true)] = np.nan
    in_contact = np.asarray(log["in_contact"]) > 0.5
    estimating = in_contact & np.isfinite(K_true)
    phases = []
    mask = contact_mask(np.asarray(log["F_true"]) @ normal)
    for start, end in contact_intervals(t, mask):
        index = np.flatnonzero(estimating & (t >= start) & (t <= end))
        if index.size == 0:
            continue
        k = int(index[-1])
        phases.append({"start": start, "end": end, "time": float(t[k]),
                       "Ke_true": float(K_true[k]), "Ke_hat": float(K_hat[k]),
                       "Ke_error": _relative(K_hat[k], K_true[k]),
                       "De_true": float(D_true[k]), "De_hat": float(D_hat[k]),
                       "De_error": _relative(D_hat[k], D_true[k])})
    plateaus = []
    desired = np.asarray(log["F_d"]) @ normal
    changes = np.flatnonzero(np.abs(np.diff(desired)) > 1e-9)
    bounds = np.concatenate([[0], changes + 1, [len(t)]])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b - a < 2 or t[b - 1] - t[a] < PLATEAU_MIN:
            continue
        window = min(PLATEAU_WINDOW, 0.5 * (t[b - 1] - t[a]))
        index = np.flatnonzero(estimating & (t >= t[b - 1] - window) & (t <= t[b - 1]))
        if index.size == 0:
            continue
        K_t, K_e = float(np.mean(K_true[index])), float(np.mean(K_hat[index]))
        D_t, D_e = float(np.mean(D_true[index])), float(np.mean(D_hat[index]))
        last = int(index[-1])
        K_data = (data_stiffness(log, normal, last, mu1, in_contact)
                  if "x" in log and "F_ext" in log else float("nan"))
        plateaus.append({"start": float(t[a]), "end": float(t[b - 1]),
                         "force": float(desired[a]), "window": float(window),
                         "Ke_true": K_t, "Ke_hat": K_e, "Ke_error": _relative(K_e, K_t),
                         "Ke_variation": float((K_hat[index].max() - K_hat[index].min()) / K_t),
                         "Ke_data": K_data, "Ke_error_data": _relative(K_hat[last], K_data),
                         "Ke_data_vs_true": _relative(K_data, K_true[last]),
                         "De_true": D_t, "De_hat": D_e, "De_error": _relative(D_e, D_t)})
    return {"contact_phases": phases, "force_plateaus": plateaus,
            "after_contact": _after_contact(log, normal, K_hat, K_true, mu1, in_contact)}
