"""Metrics of a logged run: pure functions of the log arrays (numpy only).

Contact is judged on the noise-free normal force ``F_n = F_true . n`` with hysteresis
(:func:`mfi_drake.station.truth.contact_mask`); a *contact loss* (a bounce, the paper's
"second contact") is a loss after the first contact.
"""

from __future__ import annotations

import numpy as np

from mfi_drake.station.truth import CONTACT_OFF, CONTACT_ON, contact_intervals, contact_mask

__all__ = ["CONTACT_OFF", "CONTACT_ON", "contact_intervals", "contact_mask", "contact_metrics",
           "count_contact_losses", "first_contact_index", "rms", "run_metrics",
           "settling_time"]

SETTLE_BAND_FRACTION = 0.05   # settling band: 5 % of |F_d| ...
SETTLE_BAND_MIN = 0.5         # ... but at least 0.5 N
SETTLE_HOLD = 0.2             # s, the final stay inside the band must last this long
STEADY_WINDOW = 0.5           # s, the last part of the run used for steady-state error


def first_contact_index(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def count_contact_losses(mask: np.ndarray) -> int:
    """Number of contact -> no-contact transitions after the first contact."""
    return int(np.count_nonzero(mask[:-1] & ~mask[1:]))


def rms(values: np.ndarray) -> float:
    """Root mean square of the row norms (or of a 1-D signal)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return float("nan")
    squares = np.sum(values**2, axis=1) if values.ndim == 2 else values**2
    return float(np.sqrt(np.mean(squares)))


def settling_time(t: np.ndarray, error: np.ndarray, band: float, start_index: int,
                  min_hold: float = SETTLE_HOLD) -> float:
    """Time from ``t[start_index]`` until |error| stays within ``band`` to the end of the log.

    NaN if it never does, or if the final stay inside the band is shorter than ``min_hold``
    (s): a signal that merely crosses into the band at the end of the log has not settled."""
    outside = np.flatnonzero(np.abs(error[start_index:]) > band)
    if outside.size == 0:
        return 0.0
    last = start_index + int(outside[-1])
    if last >= len(t) - 1 or t[-1] - t[last + 1] < min_hold:
        return float("nan")
    return float(t[last + 1] - t[start_index])


def contact_metrics(t: np.ndarray, x: np.ndarray, x_d: np.ndarray, F_true: np.ndarray,
                    F_d: np.ndarray, normal: np.ndarray, x_r: np.ndarray | None = None) -> dict:
    """The comparison table's metrics.

    On the noise-free normal force ``F_n = F_true . n`` and the desired ``F_d . n``:

    - ``free_space_rms_error`` (m): RMS of ``|x - x_d|`` before the first contact;
      ``free_space_rms_reference_error`` (m): the same for ``|x - x_r|`` (the reference the
      controller was given: replanned, compliant or filtered), when ``x_r`` is logged;
    - ``impact_speed`` (m/s): the tool's speed into the surface (``-x' . n``, by a backward
      difference of ``x``) at the first contact sample;
    - ``first_contact_time`` (s), ``peak_contact_force`` (N, max of F_n),
      ``force_overshoot`` (N, max of F_n after first contact minus the final ``F_d . n``);
    - ``contact_losses``: contact -> no contact transitions after the first contact (bounces;
      each later touch-down is a "second contact"), ``time_out_of_contact`` (s, after the first
      contact), ``second_contact_peak_force`` (N, max of F_n after the first loss, None without
      a loss);
    - ``steady_state_force_error`` (N, mean |F_n - F_d . n| over the last ``STEADY_WINDOW``),
      ``settling_time`` (s from the first contact until |F_n - F_d . n| stays within
      ``max(5 % |F_d|, 0.5 N)``; NaN if it never does).
    """
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    force_normal = F_true @ n
    desired_normal = F_d @ n
    mask = contact_mask(force_normal)
    first = first_contact_index(mask)
    free = slice(0, first if first is not None else len(t))
    reference_error = float("nan")
    if x_r is not None and np.all(np.isfinite(x_r[free])):
        reference_error = rms(x[free] - x_r[free])
    impact_speed = None
    if first is not None and first > 0:
        dt_first = float(t[first] - t[first - 1])
        impact_speed = float(-(x[first] - x[first - 1]) @ n / dt_first) if dt_first > 0 else None
    out = {
        "impact_speed": impact_speed,
        "free_space_rms_error": rms(x[free] - x_d[free]),
        "free_space_rms_reference_error": reference_error,
        "first_contact_time": float(t[first]) if first is not None else None,
        "peak_contact_force": float(np.max(force_normal)) if len(t) else float("nan"),
        "contact_losses": count_contact_losses(mask) if first is not None else 0,
    }
    if first is None:
        out.update(force_overshoot=None, steady_state_force_error=None, settling_time=None,
                   time_out_of_contact=None, second_contact_peak_force=None)
        return out
    after = mask[first:]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out["time_out_of_contact"] = float(np.count_nonzero(~after) * dt)
    lost = np.flatnonzero(~after)
    out["second_contact_peak_force"] = (float(np.max(force_normal[first + lost[0]:]))
                                        if lost.size else None)
    target = float(desired_normal[-1])
    out["force_overshoot"] = float(np.max(force_normal[first:]) - target)
    steady = t >= t[-1] - STEADY_WINDOW
    out["steady_state_force_error"] = float(np.mean(np.abs(force_normal[steady]
                                                           - desired_normal[steady])))
    band = max(SETTLE_BAND_FRACTION * abs(target), SETTLE_BAND_MIN)
    out["settling_time"] = settling_time(t, force_normal - desired_normal, band, first)
    return out


def run_metrics(log: dict, surface, handles=None, context=None) -> dict:
    """Metrics for run.json: contact metrics, torque extremes and what components report."""
    metrics = contact_metrics(log["t"], log["x"], log["x_d"], log["F_true"], log["F_d"],
                              surface.unit_normal(), x_r=log.get("x_r"))
    tau = log["tau"]
    metrics["max_abs_torque"] = np.nanmax(np.abs(tau), axis=0).tolist() if len(tau) else []
    metrics["nonfinite_torque_samples"] = int(np.count_nonzero(~np.isfinite(tau).all(axis=1)))
    if handles is not None and context is not None:
        for name, system in handles.systems.items():
            report = getattr(system, "run_metrics", None)
            if callable(report):
                metrics[name] = report(system.GetMyContextFromRoot(context))
    return metrics
