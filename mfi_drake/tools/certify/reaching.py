"""Reaching: the time after which ``|s|_W`` stays inside the boundary layer of (25)."""

import numpy as np

from mfi_drake.tools.certify.common import not_applicable, result, weighted_norm

__all__ = ["reaching_certificate", "reaching_on_run"]


def reaching_certificate(t: np.ndarray, s_norm: np.ndarray, tolerance: float,
                         dwell: float = 0.1) -> dict:
    """Time after which ``||s||`` stays below ``tolerance``; holds if that is at least ``dwell``
    s before the end. Margin: ``tolerance - max ||s||`` after that time (negative, from the last
    sample, when it never settles). A NaN ``||s||`` counts as above the tolerance."""
    t = np.asarray(t, float)
    s_norm = np.asarray(s_norm, float)
    if not np.any(np.isfinite(s_norm)):
        return not_applicable("reaching", "no switching function s in the log")
    above = ~(s_norm < tolerance)  # NaN counts as above
    counts = {"samples": len(t), "samples_above": int(np.count_nonzero(above)),
              "non_finite": int(np.count_nonzero(~np.isfinite(s_norm)))}
    if not np.any(above):
        return result("reaching", True, tolerance - float(np.max(s_norm)), float(t[0]), "",
                      counts, reach_time=float(t[0]), tolerance=tolerance)
    last = int(np.flatnonzero(above)[-1])
    if last == len(t) - 1 or t[-1] - t[last + 1] < dwell:
        return result("reaching", False, tolerance - float(np.nan_to_num(s_norm[-1], nan=np.inf)),
                      float(t[last]), "", counts, reach_time=None, tolerance=tolerance)
    reach = float(t[last + 1])
    margin = tolerance - float(np.max(s_norm[last + 1:]))
    return result("reaching", True, margin, float(t[last]), "", counts, reach_time=reach,
                  tolerance=tolerance)


def reaching_on_run(t, s: np.ndarray, cfg: dict, layer_phi, tol) -> dict:
    """Reaching on a logged run, in the law's weighted norm ``|s|_W``: against the law's layer
    per sample (``|s|_W / phi < 1``) when ``tol.s_reach`` is 0 and the layer is known, else
    against ``s_reach`` (0: the config's ``boundary_layer``, or 0.02 m/s)."""
    s_reach = tol.s_reach
    mr = cfg.get("model_reaching", {})
    W = (np.asarray(mr["robust_axis_scale"], float) if "robust_axis_scale" in mr
         else np.ones(s.shape[1]))
    s_w = weighted_norm(s, W)
    if s_reach == 0.0 and layer_phi is not None:
        out = reaching_certificate(t, s_w / layer_phi, 1.0, tol.reach_dwell)
        out["normalised_by_layer_width"] = True
        return out
    if s_reach == 0.0:
        phi = float(mr.get("boundary_layer", 0.0) or 0.0)
        s_reach = phi if phi > 0.0 else 0.02
    return reaching_certificate(t, s_w, s_reach, tol.reach_dwell)
