"""The paper's findings (Sec. IV) judged on reproduce's metrics, with margins, and their
aggregation over seeds.

Every criterion is a number, its *margin*, >= 0 exactly when the finding holds, stated in words
in :data:`CRITERIA`. Ratios carry a required gap (a tie is not a pass: F2 needs C3's free-space
RMS at least 1.5x the next worst, margin ``ratio / 1.5 - 1``); counts (F3, F7) have integer
margins. Over seeds a finding holds when it holds on every seed, with the worst seed's margin.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mfi_drake.run.metrics import contact_mask
from mfi_drake.tools.sweep.engine import FINISHED

CASES = ("case1", "case2")
CASE_CONTROLLERS = ("c1", "c2", "c3", "c4")

#: Required gaps of the ratio criteria (a tie is not a pass).
F1_GAP = 1.1     # every other controller's peak force >= 1.1x C3's
F2_GAP = 1.5     # C3's free-space RMS >= 1.5x the next worst
F4_GAP = 2.0     # C3's free-space RMS >= 2x C4's
F5_GAP = 1.1     # C4's peak force >= 1.1x the next largest
F6_GAP = 1.1     # C4's second-contact peak force and time out of contact >= 1.1x C3's
F8_GAP = 1.5     # C3's free-space RMS >= 1.5x the worse of C1, C2
F9_GAP = 1.1     # C2's peak force >= 1.1x C1's
F10_FORCE = 0.25  # N, |mean F - F_d| on each plateau, y and z
F11_SPREAD = 0.10  # spread / mean of each estimate over the last 20 % of the run
F11_KE_ERROR = 0.20  # |mean K^_e - mean K_e,true| / mean K_e,true over the same span
F11_DE_ERROR = 0.50  # the same for D^_e (a near-static contact excites damping little)

CRITERIA = {
    "F1": f"every other controller's peak contact force is at least {F1_GAP:g}x C3's on both "
          f"cases; margin = min over cases of (min of C1, C2, C4) / C3 / {F1_GAP:g} - 1",
    "F2": f"C3's free-space RMS |x - x_d| is at least {F2_GAP:g}x the next worst (C1, C2, C4) "
          f"on both cases; margin = min over cases of C3 / max(C1, C2, C4) / {F2_GAP:g} - 1",
    "F3": "C3 loses contact at least once after its first contact on Case II; margin = "
          "losses - 1",
    "F4": f"C3's free-space RMS |x - x_d| is at least {F4_GAP:g}x C4's on both cases; margin "
          f"= min over cases of C3 / C4 / {F4_GAP:g} - 1",
    "F5": f"C4's peak contact force is at least {F5_GAP:g}x the largest of C1, C2, C3 on both "
          f"cases; margin = min over cases of C4 / max(C1, C2, C3) / {F5_GAP:g} - 1",
    "F6": f"on Case II C4 loses contact and its second contact is worse than C3's: its peak "
          f"force after the first loss and its time out of contact are each at least "
          f"{F6_GAP:g}x C3's (0 when C3 does not lose contact), and its Case II second-contact "
          f"peak is at least its Case I one; margin = the smallest of those ratios / required "
          f"- 1 (-1 without a loss)",
    "F7": "C1 and C2 reach the surface and never lose contact on either case; margin = "
          "-(total losses of C1 and C2), -1 if one never touches",
    "F8": f"C3's free-space RMS |x - x_d| is at least {F8_GAP:g}x the worse of C1, C2 on both "
          f"cases; margin = min over cases of C3 / max(C1, C2) / {F8_GAP:g} - 1",
    "F9": f"C2's peak contact force is at least {F9_GAP:g}x C1's on both cases and C2 - C1 is "
          f"larger on Case II; margin = min(min over cases of C2 / C1 / {F9_GAP:g} - 1, "
          f"gap II / gap I - 1)",
    "F10": f"on the incline C1 does not lose contact after the first force step (7 s; with "
           f"F_d = 0 before it, making contact at the step is not a loss) and its "
           f"mean measured force over the last 0.5 s before 15 s and before the end is within "
           f"{F10_FORCE:g} N of F_d on y and z; margin = {F10_FORCE:g} N - the largest plateau "
           f"error (N), or -(losses after the step) when it loses contact",
    "F11": f"on the incline the estimates K^_e, D^_e (y, z) vary by at most "
           f"{F11_SPREAD:.0%} of their mean over the last 20 % of the run and, where the run "
           f"logs the environment's true local stiffness and damping (Ke_true, De_true), their "
           f"means are within {F11_KE_ERROR:.0%} (K_e) and {F11_DE_ERROR:.0%} (D_e) of the "
           f"truth's; margin = the smallest of (limit - value) / limit",
}


# ---------------------------------------------------------------------------------------------
# Helpers


def _m(summaries: dict, case: str, controller: str, key: str):
    run = summaries.get(f"{case}_{controller}")
    if run is None or run.get("status") not in FINISHED:
        return None
    value = run["metrics"].get(key)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def fmt(value, scale: float = 1.0, spec: str = "{:.1f}") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if spec == "{:d}":
        return str(int(round(value)))
    return spec.format(value * scale)


def _values(summaries, key, controllers=CASE_CONTROLLERS, cases=CASES) -> dict:
    return {case: {c: _m(summaries, case, c, key) for c in controllers} for case in cases}


def _line(values: dict, unit: str, scale: float = 1.0, spec: str = "{:.1f}") -> str:
    return "; ".join(f"{case}: " + ", ".join(f"{c} {fmt(v, scale, spec)}" for c, v in row.items())
                     + (f" {unit}" if unit else "") for case, row in values.items())


def _complete(values: dict) -> bool:
    return all(v is not None for row in values.values() for v in row.values())


def ratio(numerator, denominator) -> float:
    """numerator / denominator with x / 0 = +inf for x > 0 and 0 / 0 = 0."""
    if denominator > 0:
        return float(numerator) / float(denominator)
    return math.inf if numerator > 0 else 0.0


def ratio_margin(numerator, denominator, required: float) -> float:
    """``numerator / denominator / required - 1``: >= 0 when the ratio meets the gap."""
    r = ratio(numerator, denominator)
    return math.inf if math.isinf(r) else r / required - 1.0


def _finding(fid: str, claim: str, margin, numbers: dict, evidence: str) -> dict:
    if margin is None:
        status = "not evaluated"
    else:
        status = "holds" if margin >= 0.0 else "does not hold"
    return {"id": fid, "claim": claim, "criterion": CRITERIA[fid], "status": status,
            "margin": None if margin is None else float(margin), "numbers": numbers,
            "evidence": evidence}


# ---------------------------------------------------------------------------------------------
# Findings on one seed


#: The findings that compare two numbers of every case with a required gap: (id, claim, metric,
#: the number that must be larger, the one it must exceed, the gap).
RATIO_FINDINGS = (
    ("F1", "C3 is the most compliant: the smallest contact force (Case I and II)", "peak",
     lambda r: min(r["c1"], r["c2"], r["c4"]), lambda r: r["c3"], F1_GAP),
    ("F2", "C3 tracks worst in free space", "rmse",
     lambda r: r["c3"], lambda r: max(r["c1"], r["c2"], r["c4"]), F2_GAP),
    ("F4", "C4 tracks well in free space (better than C3)", "rmse",
     lambda r: r["c3"], lambda r: r["c4"], F4_GAP),
    ("F5", "C4 has the largest contact force", "peak",
     lambda r: r["c4"], lambda r: max(r["c1"], r["c2"], r["c3"]), F5_GAP),
    ("F8", "C1 and C2 track better than C3 in free space", "rmse",
     lambda r: r["c3"], lambda r: max(r["c1"], r["c2"]), F8_GAP),
)


def _case_metrics(summaries: dict) -> dict:
    """The metrics the case findings read, per case and controller."""
    m = {name: _values(summaries, key) for name, key in (
        ("peak", "peak_contact_force"), ("rmse", "free_space_rms_error"),
        ("losses", "contact_losses"), ("out_time", "time_out_of_contact"),
        ("first", "first_contact_time"), ("speed", "impact_speed"),
        ("second_peak", "second_contact_peak_force"))}
    m["timing"] = (f"first contact: {_line(m['first'], 's', 1.0, '{:.3f}')}; impact speed: "
                   f"{_line(m['speed'], 'm/s', 1.0, '{:.3f}')}")
    return m


def _ratio_finding(spec, m: dict) -> dict:
    fid, claim, metric, larger, smaller, gap = spec
    values = m[metric]
    margin = None
    if _complete(values):
        margin = min(ratio_margin(larger(values[c]), smaller(values[c]), gap) for c in CASES)
    if metric == "peak":
        return _finding(fid, claim, margin, {"peak_contact_force": values},
                        f"peak contact force: {_line(values, 'N')}; {m['timing']}.")
    return _finding(fid, claim, margin, {"free_space_rms_error": values},
                    f"free-space RMS |x - x_d|: {_line(values, 'mm', 1e3, '{:.2f}')}.")


def _f3(summaries: dict, m: dict) -> dict:
    """C3 bounces on Case II."""
    value = _m(summaries, "case2", "c3", "contact_losses")
    touched = _m(summaries, "case2", "c3", "first_contact_time") is not None
    margin = None if value is None else (value - 1 if touched else -1)
    return _finding(
        "F3", "C3 bounces (a second contact) on Case II", margin,
        {"contact_losses": m["losses"], "time_out_of_contact": m["out_time"]},
        f"contact losses after first contact: {_line(m['losses'], '', 1.0, '{:d}')}; time out "
        f"of contact: {_line(m['out_time'], 's', 1.0, '{:.3f}')}.")


def _f6(m: dict) -> dict:
    """C4's second contact worse than C3's, worst on Case II."""
    losses, out_time, second_peak = m["losses"], m["out_time"], m["second_peak"]
    pair = ("c3", "c4")
    sub = {c: {k: losses[c][k] for k in pair} for c in CASES}
    margin = None
    if _complete(sub):
        if losses["case2"]["c4"] < 1:
            margin = -1.0
        else:
            sp = {c: {k: second_peak[c][k] or 0.0 for k in pair} for c in CASES}
            ot = {k: out_time["case2"][k] or 0.0 for k in pair}
            margin = min(ratio_margin(sp["case2"]["c4"], sp["case2"]["c3"], F6_GAP),
                         ratio_margin(ot["c4"], ot["c3"], F6_GAP),
                         ratio_margin(sp["case2"]["c4"], sp["case1"]["c4"], 1.0))
    times = {c: {k: out_time[c][k] for k in pair} for c in CASES}
    peaks = {c: {k: second_peak[c][k] for k in pair} for c in CASES}
    return _finding(
        "F6", "C4 has a worse second contact than C3, worst on Case II", margin,
        {"contact_losses": losses, "time_out_of_contact": out_time,
         "second_contact_peak_force": second_peak},
        f"contact losses: {_line(sub, '', 1.0, '{:d}')}; second-contact peak force: "
        f"{_line(peaks, 'N')} (n/a: no loss); time out of contact: "
        f"{_line(times, 's', 1.0, '{:.3f}')}.")


def _f7(m: dict) -> dict:
    """C1 and C2 establish contact stably."""
    sub = {c: {k: m["losses"][c][k] for k in ("c1", "c2")} for c in CASES}
    margin = None
    if _complete(sub):
        touched = all(m["first"][c][k] is not None for c in CASES for k in ("c1", "c2"))
        margin = float(-sum(sub[c][k] for c in CASES for k in ("c1", "c2"))) if touched \
            else -1.0
    return _finding("F7", "C1 and C2 establish contact stably (no second contact)", margin,
                    {"contact_losses": sub}, f"contact losses: {_line(sub, '', 1.0, '{:d}')}.")


def evaluate_findings(summaries: dict, incline: dict | None = None) -> list[dict]:
    """F1-F11 on one seed's summaries (by base name) and incline summary."""
    m = _case_metrics(summaries)
    findings = [_ratio_finding(spec, m) for spec in RATIO_FINDINGS]
    findings += [_f3(summaries, m), _f6(m), _f7(m), _f9(summaries, "c1")]
    findings.sort(key=lambda f: int(f["id"][1:]))
    return findings + _incline_findings(incline)


def f9_margin(c1: dict, c2: dict) -> float:
    """F9's margin from per-case peak forces of C1 and C2 (dicts case -> N)."""
    gaps = {c: c2[c] - c1[c] for c in CASES}
    growth = ratio_margin(gaps["case2"], gaps["case1"], 1.0) if gaps["case1"] > 0 else (
        1.0 if gaps["case2"] > gaps["case1"] else -1.0)
    return min(min(ratio_margin(c2[c], c1[c], F9_GAP) for c in CASES), growth)


def _f9(summaries: dict, c1_name: str) -> dict:
    """C2's contact force exceeds C1's, most on Case II; also with the printed anchoring."""
    c1 = {c: _m(summaries, c, c1_name, "peak_contact_force") for c in CASES}
    c2 = {c: _m(summaries, c, "c2", "peak_contact_force") for c in CASES}
    margin, evidence = None, ""
    if all(v is not None for v in (*c1.values(), *c2.values())):
        margin = f9_margin(c1, c2)
        evidence = (f"peak contact force C1 / C2: case1 {c1['case1']:.1f} / {c2['case1']:.1f} N,"
                    f" case2 {c1['case2']:.1f} / {c2['case2']:.1f} N; C2 - C1: case1 "
                    f"{c2['case1'] - c1['case1']:+.1f} N, case2 {c2['case2'] - c1['case2']:+.1f}"
                    " N.")
    finding = _finding("F9", "C2's contact force exceeds C1's, most on Case II", margin,
                       {"peak_contact_force": {"c1": c1, "c2": c2}}, evidence)
    printed = {c: _m(summaries, c, "c1_anchor_measured", "peak_contact_force") for c in CASES}
    if all(v is not None for v in printed.values()) and margin is not None:
        alt = f9_margin(printed, c2)
        finding["printed_anchoring"] = {"peak_contact_force_c1": printed, "margin": alt,
                                        "status": "holds" if alt >= 0 else "does not hold"}
        finding["evidence"] += (
            f" With the paper's printed anchoring (x_r' = x' every period, "
            f"replanner.anchor_velocity=measured) C1's peak is case1 {printed['case1']:.1f} N, "
            f"case2 {printed['case2']:.1f} N: the criterion "
            f"{'holds' if alt >= 0 else 'does not hold'} (margin {alt:+.2f}).")
    return finding


_CLAIM10 = "C1 tracks the y/z force steps on the inclined surface (Fig. 8)"
_CLAIM11 = "The estimated stiffness and damping converge (Fig. 9)"


def _incline_findings(incline: dict | None) -> list[dict]:
    """F10 (Fig. 8) and F11 (Fig. 9) from the incline summary."""
    if not incline or incline.get("status") != "evaluated":
        reason = (incline or {}).get("reason", "no incline run")
        return [_finding("F10", _CLAIM10, None, {}, f"Not evaluated: {reason}."),
                _finding("F11", _CLAIM11, None, {}, f"Not evaluated: {reason}.")]
    judged = {label: w for label, w in incline["force_windows"].items()
              if label in ("before 15 s", "end")}
    return [_f10(incline, judged), _f11(incline, judged)]


def _f10(incline: dict, judged: dict) -> dict:
    """The plateaus of the force steps, and no contact loss after the first step."""
    windows = incline["force_windows"]
    step = incline.get("after_step") or {}
    margin = None
    if len(judged) == 2 and step.get("losses") is not None:
        worst = max(abs(w[a]["F_ext_mean"] - w[a]["F_d"]) for w in judged.values()
                    for a in ("y", "z"))
        margin = (F10_FORCE - worst) if step["losses"] == 0 else -float(step["losses"])
    parts = [f"{label}: F_y {w['y']['F_ext_mean']:.2f} (F_d {w['y']['F_d']:.2f}), F_z "
             f"{w['z']['F_ext_mean']:.2f} (F_d {w['z']['F_d']:.2f}) N"
             for label, w in windows.items()]
    evidence = (f"contact losses after the first force step ({fmt(step.get('time'), 1, '{:.2f}')}"
                f" s): {fmt(step.get('losses'), 1, '{:d}')}, in contact "
                f"{fmt(step.get('time_to_contact'), 1, '{:.3f}')} s after it, then out of "
                f"contact {fmt(step.get('time_out_of_contact'), 1, '{:.3f}')} s; mean force over "
                "the last 0.5 s: " + ("; ".join(parts) if parts else "no window reached") + ".")
    if len(judged) < 2:
        evidence += " The run is shorter than 15 s: the force steps were not all reached."
    control = incline.get("control_c2")
    if control and control.get("status") == "evaluated":
        cstep = control.get("after_step") or {}
        cparts = [f"{label}: F_y {w['y']['F_ext_mean']:.2f}, F_z {w['z']['F_ext_mean']:.2f} N"
                  for label, w in control["force_windows"].items()]
        evidence += (" Control run (not in the paper): c2 on the same incline: losses after "
                     f"the step {fmt(cstep.get('losses'), 1, '{:d}')}; " + "; ".join(cparts)
                     + ".")
    return _finding("F10", _CLAIM10, margin, {"force_windows": windows, "after_step": step},
                    evidence)


def _f11(incline: dict, judged: dict) -> dict:
    """The estimates' spread over the end of the run, and their error to the logged truth."""
    estimates = incline["estimates"]
    keys = ("Ke_hat_y", "Ke_hat_z", "De_hat_y", "De_hat_z")
    values = [estimates.get(k) for k in keys]
    margin = None
    if len(judged) == 2 and all(v is not None for v in values):
        margins = [1.0 - v["tail_spread"] / (F11_SPREAD * abs(v["tail_mean"]))
                   if v["tail_mean"] else -1.0 for v in values]
        for key, v in zip(keys, values, strict=True):
            if v.get("truth_error") is not None:
                limit = F11_KE_ERROR if key.startswith("Ke") else F11_DE_ERROR
                margins.append(1.0 - v["truth_error"] / limit)
        margin = min(margins)
    evidence = "; ".join(
        f"{k}: " + ("no estimate" if v is None else
                    f"final {v['final']:.1f}, mean {v['tail_mean']:.1f}, spread "
                    f"{v['tail_spread']:.1f}" + (
                        f", truth {v['truth_mean']:.1f} (error {v['truth_error']:.0%})"
                        if v.get("truth_error") is not None else ""))
        for k, v in estimates.items()) + " (N/m, N s/m; last 20 % of the run)."
    if len(judged) < 2:
        evidence += " The run is shorter than 15 s: the estimates are judged on full runs."
    if not incline.get("truth_available", False):
        evidence = ("No ground truth (the run logs no Ke_true/De_true): judged on the "
                    "spread only, not against the environment. " + evidence)
    return _finding("F11", _CLAIM11, margin, {"estimates": estimates}, evidence)


# ---------------------------------------------------------------------------------------------
# The incline's numbers


def losses_after(t: np.ndarray, force_normal: np.ndarray, start: float) -> dict:
    """Contact losses from ``start`` on, on the metrics' hysteresis
    (:func:`mfi_drake.run.metrics.contact_mask`): every contact -> no-contact transition from
    the sample before ``start`` on. A tool out of contact at ``start`` counts as one loss when
    it was in contact at the sample before (the contact was lost at the step), not when it
    was already out: with ``F_d = 0`` before the step (the incline before 7 s) the tool may
    hover at zero force, and the step is where the contact is made, not lost; a tool that
    never makes contact after ``start`` counts as one loss. Also the time out of contact
    after ``start`` (s) and ``time_to_contact`` (s from ``start`` to the first sample in
    contact; None if never)."""
    mask = contact_mask(force_normal)
    after = t >= start
    if not np.any(after):
        return {"time": float(start), "losses": None, "time_out_of_contact": None,
                "time_to_contact": None}
    first = int(np.flatnonzero(after)[0])
    window = mask[max(first - 1, 0):]
    on = np.flatnonzero(mask[first:])
    count = int(np.count_nonzero(window[:-1] & ~window[1:])) + (0 if on.size else 1)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    # Out of contact from start when the contact was lost at the step or never made, else
    # from the contact made after it.
    lost_at_step = first > 0 and bool(mask[first - 1])
    begin = first if lost_at_step or not on.size else first + int(on[0])
    return {"time": float(start), "losses": count,
            "time_out_of_contact": float(np.count_nonzero(~mask[begin:]) * dt),
            "time_to_contact": float(t[first + on[0]] - start) if on.size else None}


def estimate_summary(t, series, truth=None, axes=(("y", 1), ("z", 2))) -> dict:
    """Per axis: final, mean and spread of an estimate over the last 20 % of the run and,
    with ``truth`` (N, 3; NaN out of contact), the truth's mean there and the relative error
    of the estimate's mean."""
    tail = t >= t[0] + 0.8 * (t[-1] - t[0])
    out = {}
    for axis, i in axes:
        values = series[tail, i]
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            out[axis] = None
            continue
        mean = float(np.mean(finite))
        spread = float(np.max(finite) - np.min(finite))
        entry = {"final": float(finite[-1]), "tail_mean": mean, "tail_spread": spread,
                 "converged": bool(abs(mean) > 0 and spread <= F11_SPREAD * abs(mean)),
                 "truth_mean": None, "truth_error": None}
        if truth is not None:
            true_values = truth[tail, i]
            true_values = true_values[np.isfinite(true_values)]
            if true_values.size and np.mean(true_values) != 0:
                true_mean = float(np.mean(true_values))
                entry["truth_mean"] = true_mean
                entry["truth_error"] = abs(mean - true_mean) / abs(true_mean)
        out[axis] = entry
    return out


def incline_summary(runs_dir: Path, summaries: dict, name: str = "incline_c1") -> dict:
    """Fig. 8/9 numbers of run ``name`` in ``runs_dir``: the mean force before each step change
    and at the end (y, z), contact losses after the first force step, the estimates over the
    last 20 % of the run against the logged truth where there is one."""
    run = summaries.get(name)
    if run is None or run.get("status") not in FINISHED:
        return {"status": "not evaluated", "reason": f"{name} missing or failed"}
    with np.load(Path(runs_dir) / name / "run.npz") as data:
        t, F, F_d, F_true = data["t"], data["F_ext"], data["F_d"], data["F_true"]
        Ke, De = data["Ke_hat"], data["De_hat"]
        Ke_true = data["Ke_true"] if "Ke_true" in data.files else None
        De_true = data["De_true"] if "De_true" in data.files else None
    meta = json.loads((Path(runs_dir) / name / "run.json").read_text())
    normal = np.asarray(meta["environment"]["surface_normal"], float)
    normal = normal / np.linalg.norm(normal)
    windows = {}
    for label, end in (("before 7 s", 7.0), ("before 15 s", 15.0), ("end", float(t[-1]))):
        if end > float(t[-1]) + 1e-9:
            continue
        mask = (t > end - 0.5) & ((t < end) if label != "end" else (t <= end))
        if not np.any(mask):
            continue
        windows[label] = {axis: {"F_ext_mean": float(np.mean(F[mask, i])),
                                 "F_d": float(F_d[mask, i][-1]),
                                 "mean_abs_error": float(np.mean(np.abs(F[mask, i]
                                                                        - F_d[mask, i])))}
                          for axis, i in (("y", 1), ("z", 2))}
    stepped = np.flatnonzero(np.linalg.norm(F_d, axis=1) > 1e-9)
    after_step = (losses_after(t, F_true @ normal, float(t[stepped[0]])) if stepped.size
                  else {"time": None, "losses": None, "time_out_of_contact": None,
                        "time_to_contact": None})
    estimates = {}
    for signal, series, truth in (("Ke_hat", Ke, Ke_true), ("De_hat", De, De_true)):
        for axis, entry in estimate_summary(t, series, truth).items():
            estimates[f"{signal}_{axis}"] = entry
    return {"status": "evaluated", "metrics": run["metrics"], "force_windows": windows,
            "after_step": after_step, "estimates": estimates,
            "truth_available": Ke_true is not None}


# ---------------------------------------------------------------------------------------------
# Over seeds


def aggregate_findings(by_seed: dict) -> list[dict]:
    """Findings over seeds (``{seed: [finding, ...]}``): holds when it holds on every seed,
    not evaluated when any seed could not evaluate it; the margin is the worst seed's; the
    evidence is the worst seed's."""
    seeds = list(by_seed)
    out = []
    for index, first in enumerate(by_seed[seeds[0]]):
        per_seed = {s: by_seed[s][index] for s in seeds}
        margins = {s: f["margin"] for s, f in per_seed.items()}
        evaluated = all(m is not None for m in margins.values())
        worst_seed = min(seeds, key=lambda s: margins[s]) if evaluated else next(
            s for s in seeds if margins[s] is None)
        worst = per_seed[worst_seed]
        entry = {key: first[key] for key in ("id", "claim", "criterion")}
        entry.update(
            status=("not evaluated" if not evaluated else
                    "holds" if all(m >= 0 for m in margins.values()) else "does not hold"),
            margin=margins[worst_seed] if evaluated else None, worst_seed=worst_seed,
            margins=margins, statuses={s: f["status"] for s, f in per_seed.items()},
            evidence=worst["evidence"], numbers=worst["numbers"])
        printed = [f.get("printed_anchoring") for f in per_seed.values()]
        if any(p is not None for p in printed):
            entry["printed_anchoring"] = {s: f.get("printed_anchoring")
                                          for s, f in per_seed.items()}
        out.append(entry)
    return out


def metric_statistics(by_seed: dict, keys, names) -> dict:
    """``{name: {key: {"mean", "min", "max", "values"}}}`` over seeds (``{seed: summaries}``);
    None where no seed has a value."""
    out = {}
    for name in names:
        row = {}
        for key in keys:
            values = []
            for summaries in by_seed.values():
                run = summaries.get(name)
                if run is None or run.get("status") not in FINISHED:
                    continue
                v = run["metrics"].get(key)
                if v is not None and not (isinstance(v, float) and not math.isfinite(v)):
                    values.append(float(v))
            row[key] = ({"mean": float(np.mean(values)), "min": float(np.min(values)),
                         "max": float(np.max(values)), "values": values, "seeds": len(values)}
                        if values else None)
        out[name] = row
    return out
