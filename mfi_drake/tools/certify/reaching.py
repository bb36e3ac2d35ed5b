"""Reaching: the time after which ``||s||`` stays inside the boundary layer."""

import numpy as np

from mfi_drake.tools.certify.common import _not_applicable, _result

__all__ = ["reaching_certificate"]


def reaching_certificate(t: np.ndarray, s_norm: np.ndarray, tolerance: float,
                         dwell: float = 0.1) -> dict:
    """Time after which ``||s||`` stays below ``tolerance``; holds if that is at least ``dwell``
    s before the end. Margin: ``tolerance - max ||s||`` after that time (negative, from the last
    sample, when it never settles). A NaN ``||s||`` counts as above the tolerance (so one in
    the last ``dwell`` fails); with any, a settling run is not a pass: ``certify_arrays`` makes
    it not applicable with the count (``counts.non_finite``)."""
    t = np.asarray(t, float)
    s_norm = np.asarray(s_norm, float)
    if not np.any(np.isfinite(s_norm)):
        return _not_applicable("reaching", "no switching function s in the log")
    above = ~(s_norm < tolerance)  # NaN counts as above
    counts = {"samples": len(t), "samples_above": int(np.count_nonzero(above)),
              "non_finite": int(np.count_nonzero(~np.isfinite(s_norm)))}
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
