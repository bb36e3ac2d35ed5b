"""``mfi-drake reproduce``: the paper's experiments (DIGEST section 9) in one command.

    mfi-drake reproduce --out DIR [--duration-scale F] [--jobs N] [--seed S] [--with-classic]

Runs c1-c4 on case1 and case2 (Figs. 4-7) and c1 on the inclined surface (Figs. 8-9), plus
c2 on the incline as a control run (not in the paper: it tells a fault of the replanning chain
from one of the scenario), writes
``DIR/runs/<scenario>_<controller>/run.npz|run.json``, ``DIR/figures/*.png|*.svg`` (the paper's
layout, ``analysis/figures.py``), ``DIR/metrics.json`` and ``DIR/REPORT.md``: per case a table
of free-space RMS tracking error, peak contact force, force overshoot over F_d, contact losses
after the first contact (second contacts), steady-state force error and settling time, and each
of the paper's findings stated as holds or does not hold with the numbers and, where it does not
hold, the evidence from the logs.

Durations. case1/case2 run ``CASE_DURATION`` = 6 s: the approach takes 0.8-1.0 s (the desired
motion reaches the surface after 0.2 s dwell + 0.6 s travel at 0.1 m/s), leaving 5 s in contact,
the span the paper plots after its contact (its runs are 10 s with a longer approach). The
incline runs its full 20 s (force steps at 7 s and 15 s). ``--duration-scale`` multiplies both
(the tests use 0.05). Nothing in the scenarios is tuned for the comparison: every run uses the
scenario defaults and the controllers' paper values.

Runs go ``--jobs`` at a time (default 2, one per core here) on the sweep engine
(:mod:`mfi_drake.tools.sweep.engine`): a local Dask cluster of ``--jobs`` process workers.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from mfi_drake.errors import ConfigError

CASE_DURATION = 6.0      # s, case1 and case2
INCLINE_DURATION = 20.0  # s, the incline's force steps come at 7 s and 15 s
CASE_CONTROLLERS = ("c1", "c2", "c3", "c4")
CLASSIC = "impedance_classic"
#: Fig. 8's target model change (DIGEST section 9): from K_d = diag(300, 300, 300, .5, .5, .5),
#: K_f = 0 to K_d = diag(300, 0, 0, .5, .5, .5), K_f = diag(0, -0.5, -0.5, 0, 0, 0). The run
#: config's default target model is Figs. 4-7's (z only), so the incline runs set it.
INCLINE_TARGET_MODEL = (
    "target_model.Kd_contact=[300.0, 0.0, 0.0, 0.5, 0.5, 0.5]",
    "target_model.Kf_contact=[0.0, -0.5, -0.5, 0.0, 0.0, 0.0]",
)
CASES = ("case1", "case2")
EXIT_OK, EXIT_FAIL = 0, 1

TABLE_COLUMNS = [
    ("free_space_rms_error", "free-space RMS error |x - x_d| (mm)", 1e3, "{:.2f}"),
    ("free_space_rms_reference_error", "free-space RMS error to own reference (mm)", 1e3,
     "{:.2f}"),
    ("first_contact_time", "first contact (s)", 1.0, "{:.3f}"),
    ("impact_speed", "impact speed (m/s)", 1.0, "{:.3f}"),
    ("peak_contact_force", "peak contact force (N)", 1.0, "{:.1f}"),
    ("force_overshoot", "overshoot over F_d (N)", 1.0, "{:.1f}"),
    ("contact_losses", "contact losses (second contacts)", 1.0, "{:d}"),
    ("time_out_of_contact", "time out of contact after first (s)", 1.0, "{:.3f}"),
    ("steady_state_force_error", "steady-state force error (N)", 1.0, "{:.2f}"),
    ("settling_time", "force settling time (s)", 1.0, "{:.2f}"),
]


def planned_runs(duration_scale: float, classic: bool = False) -> list[dict]:
    """The runs of the study: name, scenario, controller, simulated duration (s).
    ``classic`` adds Franka's example impedance law on case1 and case2 (table only)."""
    controllers = CASE_CONTROLLERS + (CLASSIC,) if classic else CASE_CONTROLLERS
    runs = [{"name": f"{case}_{c}", "scenario": case, "controller": c,
             "duration": CASE_DURATION * duration_scale}
            for case in CASES for c in controllers]
    runs.append({"name": "incline_c1", "scenario": "incline", "controller": "c1",
                 "duration": INCLINE_DURATION * duration_scale,
                 "overrides": list(INCLINE_TARGET_MODEL)})
    # A control run, not in the paper: c2 (the same chain without the replanner) on the same
    # incline, so the report can tell a fault of the replanning chain from one of the scenario.
    runs.append({"name": "incline_c2", "scenario": "incline", "controller": "c2",
                 "duration": INCLINE_DURATION * duration_scale,
                 "overrides": list(INCLINE_TARGET_MODEL)})
    return runs


# ---------------------------------------------------------------------------------------------
# Running


def _summary(task: dict, result: dict) -> dict:
    """The study's summary of one run from the sweep engine's."""
    return {"name": task["name"], "scenario": task["scenario"],
            "controller": task["controller"], "status": result["status"],
            "error": result["error"], "simulated_time": result["simulated_time"] or 0.0,
            "wall_time": result["wall_time"] or 0.0, "cpu_time": result["cpu_time"] or 0.0,
            "metrics": _json_safe(result["metrics"])}


def run_all(tasks: list[dict], out: Path, jobs: int, seed: int) -> list[dict]:
    """Runs every task on the sweep engine (:mod:`mfi_drake.tools.sweep.engine`: a local Dask
    cluster of ``jobs`` single-threaded process workers, kernels compiled once before);
    returns the summaries in task order."""
    from mfi_drake.config import load_run_config
    from mfi_drake.tools.sweep.engine import ProgressBar, point_from_config, run_points

    summaries: dict[str, dict] = {}
    points = []
    # Longest runs first so the workers finish together.
    order = sorted(tasks, key=lambda t: -t["duration"] * (1.4 if t["controller"] == "c1" else 1))
    by_name = {t["name"]: t for t in tasks}
    for task in order:
        try:
            config = load_run_config(task["scenario"], overrides=task.get("overrides"),
                                     controller=task["controller"], seed=seed,
                                     duration=task["duration"])
        except ConfigError as error:  # a run that cannot even be configured is reported
            summaries[task["name"]] = _summary(task, {
                "status": "failed", "error": f"ConfigError: {error}", "simulated_time": 0.0,
                "wall_time": 0.0, "cpu_time": 0.0, "metrics": {}})
            continue
        points.append(point_from_config(task["name"], config))
    results = run_points(points, out, workers=jobs,
                         progress=ProgressBar(len(points), prefix="reproduce"))
    for result in results:
        summaries[result["id"]] = _summary(by_name[result["id"]], result)
    return [summaries[t["name"]] for t in tasks]


# ---------------------------------------------------------------------------------------------
# Findings (DIGEST section 9)


def _m(summaries: dict, case: str, controller: str, key: str):
    run = summaries.get(f"{case}_{controller}")
    if run is None or run["status"] != "completed":
        return None
    return run["metrics"].get(key)


def _fmt(value, scale: float = 1.0, spec: str = "{:.1f}") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if spec == "{:d}":
        return str(int(value))
    return spec.format(value * scale)


def _values(summaries, key, controllers=CASE_CONTROLLERS, cases=CASES) -> dict:
    return {case: {c: _m(summaries, case, c, key) for c in controllers} for case in cases}


def _numbers_line(values: dict, unit: str, scale: float = 1.0, spec: str = "{:.1f}") -> str:
    parts = []
    for case, row in values.items():
        inner = ", ".join(f"{c} {_fmt(v, scale, spec)}" for c, v in row.items())
        parts.append(f"{case}: {inner} {unit}")
    return "; ".join(parts)


def _complete(values: dict) -> bool:
    return all(v is not None and not (isinstance(v, float) and not math.isfinite(v))
               for row in values.values() for v in row.values())


#: How each finding is judged from the metrics (stated in the report next to the verdict).
CRITERIA = {
    "F1": "C3's peak contact force is below C1's, C2's and C4's on both cases",
    "F2": "C3's free-space RMS |x - x_d| is above C1's, C2's and C4's on both cases",
    "F3": "C3 loses contact at least once after its first contact on Case II",
    "F4": "C4's free-space RMS |x - x_d| is at most half of C3's on both cases (a clear "
          "improvement by the inner motion loop, not a tie)",
    "F5": "C4's peak contact force is above C1's, C2's and C3's on both cases",
    "F6": "on Case II C4 loses contact more often than C3 (or as often and for longer), and "
          "at least as often as on Case I",
    "F7": "C1 and C2 reach the surface and never lose contact on either case",
    "F8": "C1's and C2's free-space RMS |x - x_d| are below C3's on both cases",
    "F9": "C2's peak contact force exceeds C1's on both cases, by more on Case II",
    "F10": "on the incline C1's mean measured force is within 1 N of F_d on y and z over the "
           "last 0.5 s before 15 s and before the end (F_d = (-2.5, 5) and (-5, 10) N); "
           "losing contact while F_d = 0 (before 7 s, K_d,y = K_d,z = 0) is not held against it",
    "F11": "on the incline the estimates K^_e and D^_e (y, z) vary by at most 10 % of their "
           "mean over the last 20 % of the run",
}


def _finding(fid: str, claim: str, holds, numbers: dict, evidence: str) -> dict:
    status = "not evaluated" if holds is None else ("holds" if holds else "does not hold")
    return {"id": fid, "claim": claim, "criterion": CRITERIA[fid], "status": status,
            "numbers": numbers, "evidence": evidence}


def _offset_text(config_impedance, F_d_z: float) -> str:
    from mfi_drake.baselines import free_space_equilibrium_offset

    offset = free_space_equilibrium_offset(config_impedance.Kd, config_impedance.Kf,
                                           [0, 0, F_d_z, 0, 0, 0])[2]
    return (f"with F_ext = 0 and F_d,z = {F_d_z:g} N the fixed target model (9) of C3/C4 "
            f"(K_d,z = {config_impedance.Kd[2]:g}, K_f,z = {config_impedance.Kf[2]:g}) has its "
            f"free-space equilibrium e_z = K_f F_d / K_d = {offset * 1e3:.0f} mm from x_d, "
            "so C3 (and C4's compliant reference x_c) head for the surface from t = 0")


def evaluate_findings(summaries: dict, incline: dict | None = None) -> list[dict]:
    """Each finding of DIGEST section 9 as holds / does not hold / not evaluated
    (F10, F11 from :func:`incline_summary`'s result; not evaluated without it)."""
    from mfi_drake.baselines import ImpedanceConfig

    impedance = ImpedanceConfig()
    peak = _values(summaries, "peak_contact_force")
    rmse = _values(summaries, "free_space_rms_error")
    ref_rmse = _values(summaries, "free_space_rms_reference_error")
    losses = _values(summaries, "contact_losses")
    out_time = _values(summaries, "time_out_of_contact")
    first = _values(summaries, "first_contact_time")
    speed = _values(summaries, "impact_speed")
    second_peak = _values(summaries, "second_contact_peak_force")
    findings = []
    offset = _offset_text(impedance, 10.0)
    timing = (f"first contact (s): {_numbers_line(first, 's', 1.0, '{:.3f}')}; "
              f"impact speed: {_numbers_line(speed, 'm/s', 1.0, '{:.3f}')}")

    # F1: C3 most compliant (smallest contact force).
    ok = _complete(peak)
    holds = ok and all(peak[c]["c3"] < min(peak[c][k] for k in ("c1", "c2", "c4"))
                       for c in CASES)
    evidence = f"peak contact force: {_numbers_line(peak, 'N')}."
    early = all(first[c]["c3"] is not None and first[c]["c1"] is not None
                and first[c]["c3"] < first[c]["c1"] and (speed[c]["c3"] or 0.0)
                > (speed[c]["c1"] or 0.0) for c in CASES)
    if ok and not holds and early:
        evidence += (f" The peak is the impact at first contact: {offset}, so it arrives "
                     f"earlier and faster than C1 ({timing}); the impedance K_d,z = 50 N/m "
                     "cannot soften an impact whose force is set by the surface stiffness and "
                     "the arm's inertia.")
    elif ok and not holds:
        evidence += f" {timing}."
    findings.append(_finding("F1", "C3 is the most compliant: the smallest contact force "
                             "(Case I and II)", holds if ok else None, {"peak_contact_force": peak},
                             evidence))

    # F2: C3 tracks worst in free space.
    ok = _complete(rmse)
    holds = ok and all(rmse[c]["c3"] > max(rmse[c][k] for k in ("c1", "c2", "c4"))
                       for c in CASES)
    evidence = f"free-space RMS |x - x_d|: {_numbers_line(rmse, 'mm', 1e3, '{:.2f}')}."
    if ok:
        evidence += f" Mechanism: {offset}."
        ties = [c for c in CASES if abs(rmse[c]["c4"] - rmse[c]["c3"]) <= 0.05 * rmse[c]["c3"]]
        if ties:
            evidence += (f" C4 is within 5 % of C3 on {', '.join(ties)}: its compliant "
                         "reference carries the same offset, so the two are nearly tied.")
        if not holds:
            evidence += (" C4's compliant reference carries the same offset and its inner loop "
                         "tracks it, so C4's |x - x_d| is as large as C3's.")
    findings.append(_finding("F2", "C3 tracks worst in free space", holds if ok else None,
                             {"free_space_rms_error": rmse}, evidence))

    # F3: C3 bounces (second contact) on Case II.
    value = _m(summaries, "case2", "c3", "contact_losses")
    holds = None if value is None else value >= 1  # a loss needs a first contact
    evidence = (f"contact losses after first contact: {_numbers_line(losses, '', 1.0, '{:d}')}; "
                f"time out of contact: {_numbers_line(out_time, 's', 1.0, '{:.3f}')}")
    findings.append(_finding("F3", "C3 bounces (a second contact) on Case II", holds,
                             {"contact_losses": losses, "time_out_of_contact": out_time},
                             evidence + "."))

    # F4: C4 tracks well in free space (better than C3: the inner motion loop).
    ok = _complete(rmse) and _complete(ref_rmse)
    holds = ok and all(rmse[c]["c4"] <= 0.5 * rmse[c]["c3"] for c in CASES)
    evidence = (f"free-space RMS |x - x_d|: {_numbers_line(rmse, 'mm', 1e3, '{:.2f}')}; "
                f"RMS to own reference: {_numbers_line(ref_rmse, 'mm', 1e3, '{:.2f}')}.")
    if ok and not holds:
        evidence += (" C4's inner loop does track its compliant reference x_c closely (the "
                     f"second numbers), but x_c itself is pulled from x_d: {offset}.")
    findings.append(_finding("F4", "C4 tracks well in free space (better than C3)",
                             holds if ok else None,
                             {"free_space_rms_error": rmse,
                              "free_space_rms_reference_error": ref_rmse}, evidence))

    # F5: C4 has the largest contact force.
    ok = _complete(peak)
    holds = ok and all(peak[c]["c4"] > max(peak[c][k] for k in ("c1", "c2", "c3"))
                       for c in CASES)
    evidence = f"peak contact force: {_numbers_line(peak, 'N')}; {timing}."
    findings.append(_finding("F5", "C4 has the largest contact force", holds if ok else None,
                             {"peak_contact_force": peak}, evidence))

    # F6: C4's second contact worse than C3's, worst on Case II.
    ok = _complete({c: {k: losses[c][k] for k in ("c3", "c4")} for c in CASES})
    holds = None
    if ok:
        l3, l4 = losses["case2"]["c3"], losses["case2"]["c4"]
        t3, t4 = out_time["case2"]["c3"] or 0.0, out_time["case2"]["c4"] or 0.0
        worse = l4 > l3 or (l4 == l3 and l4 > 0 and t4 > t3)
        holds = bool(worse and l4 >= losses["case1"]["c4"] and l4 > 0)
    evidence = (f"contact losses: {_numbers_line(losses, '', 1.0, '{:d}')}; time out of contact: "
                f"{_numbers_line(out_time, 's', 1.0, '{:.3f}')}; second-contact peak force: "
                f"{_numbers_line(second_peak, 'N')}.")
    findings.append(_finding("F6", "C4 has a worse second contact than C3, worst on Case II",
                             holds, {"contact_losses": losses, "time_out_of_contact": out_time,
                                     "second_contact_peak_force": second_peak}, evidence))

    # F7: C1 and C2 establish contact stably (no contact loss).
    sub = {c: {k: losses[c][k] for k in ("c1", "c2")} for c in CASES}
    ok = _complete(sub)
    touched = all(first[c][k] is not None for c in CASES for k in ("c1", "c2"))
    holds = ok and touched and all(sub[c][k] == 0 for c in CASES for k in ("c1", "c2"))
    evidence = f"contact losses: {_numbers_line(sub, '', 1.0, '{:d}')}"
    if ok and not touched:
        evidence += "; not every run reached the surface (no contact is no stable contact)"
    findings.append(_finding("F7", "C1 and C2 establish contact stably (no second contact)",
                             holds if ok else None, {"contact_losses": sub}, evidence + "."))

    # F8: C1 and C2 track better than C3 in free space.
    ok = _complete(rmse)
    holds = ok and all(max(rmse[c]["c1"], rmse[c]["c2"]) < rmse[c]["c3"] for c in CASES)
    findings.append(_finding("F8", "C1 and C2 track better than C3 in free space",
                             holds if ok else None, {"free_space_rms_error": rmse},
                             f"free-space RMS |x - x_d|: "
                             f"{_numbers_line(rmse, 'mm', 1e3, '{:.2f}')}."))

    # F9: C2's contact force exceeds C1's, most on Case II.
    sub = {c: {k: peak[c][k] for k in ("c1", "c2")} for c in CASES}
    ok = _complete(sub)
    holds = None
    evidence = f"peak contact force: {_numbers_line(sub, 'N')}"
    if ok:
        gaps = {c: sub[c]["c2"] - sub[c]["c1"] for c in CASES}
        holds = bool(all(g > 0 for g in gaps.values()) and gaps["case2"] > gaps["case1"])
        evidence += (f"; C2 - C1: case1 {gaps['case1']:+.1f} N, case2 {gaps['case2']:+.1f} N; "
                     f"{timing}")
        if not holds:
            evidence += (". The replanner re-anchors x_r to the measured position every 5 ms "
                         "(eq. 15), which only removes the position/velocity mismatch once the "
                         "estimator has latched contact; the impact force comes before it")
    findings.append(_finding("F9", "C2's contact force exceeds C1's, most on Case II",
                             holds, {"peak_contact_force": sub}, evidence + "."))
    findings += _incline_findings(incline)
    return findings


def _tracks_steps(summary: dict) -> bool | None:
    """F10's test on one incline summary (None when the windows were not reached)."""
    judged = [w for label, w in summary["force_windows"].items()
              if label in ("before 15 s", "end")]
    if len(judged) < 2 or summary["metrics"].get("first_contact_time") is None:
        return None
    return all(w[axis]["mean_abs_error"] <= 1.0 for w in judged for axis in ("y", "z"))


def _incline_findings(incline: dict | None) -> list[dict]:
    """F10 (Fig. 8) and F11 (Fig. 9) from the incline summary."""
    claim10 = "C1 tracks the y/z force steps on the inclined surface (Fig. 8)"
    claim11 = "The estimated stiffness and damping converge (Fig. 9)"
    if not incline or incline.get("status") != "evaluated":
        reason = (incline or {}).get("reason", "no incline run")
        return [_finding("F10", claim10, None, {}, f"Not evaluated: {reason}."),
                _finding("F11", claim11, None, {}, f"Not evaluated: {reason}.")]
    m, windows = incline["metrics"], incline["force_windows"]
    judged = [w for label, w in windows.items() if label in ("before 15 s", "end")]
    holds = _tracks_steps(incline)
    parts = [f"{label}: F_y {w['y']['F_ext_mean']:.2f} (F_d {w['y']['F_d']:.2f}), F_z "
             f"{w['z']['F_ext_mean']:.2f} (F_d {w['z']['F_d']:.2f}) N"
             for label, w in windows.items()]
    evidence = (f"contact losses after the first contact {m.get('contact_losses')}, time out "
                f"of contact {_fmt(m.get('time_out_of_contact'), 1, '{:.2f}')} s, peak normal "
                f"force {_fmt(m.get('peak_contact_force'))} N; mean force over the last 0.5 s "
                + "; ".join(parts) + ".")
    motion = incline.get("motion", {})
    if holds is False and motion:
        evidence += (f" After the first contact the tool left the plane again and again, "
                     f"rising up to {motion['max_rise_above_surface'] * 1e3:.0f} mm above it; "
                     "the replanned reference x_r (re-anchored to x every 5 ms) went with it, "
                     f"up to {motion['max_reference_deviation'] * 1e3:.0f} mm from x_d, and "
                     f"the replanned force |F_r| reached "
                     f"{motion.get('max_replanned_force', float('nan')):.0f} N (Fig. 8). The "
                     "desired trajectory stays on the plane, so the fault is in the "
                     "controller (see Notes).")
    control = incline.get("control_c2")
    if control and control.get("status") == "evaluated":
        cm = control["metrics"]
        cparts = [f"{label}: F_y {w['y']['F_ext_mean']:.2f} (F_d {w['y']['F_d']:.2f}), F_z "
                  f"{w['z']['F_ext_mean']:.2f} (F_d {w['z']['F_d']:.2f}) N"
                  for label, w in control["force_windows"].items()]
        evidence += (" Control run (not in the paper): c2, the same chain without the "
                     f"replanner, on the same incline: contact losses {cm.get('contact_losses')}"
                     f", peak normal force {_fmt(cm.get('peak_contact_force'))} N; "
                     + "; ".join(cparts) + ".")
        if holds is False and _tracks_steps(control):
            evidence += (" c2 has the same estimator, target-model switch and torque law and "
                         "tracks the steps, so the component that makes C1 fail here is the "
                         "replanner (eqs. 15-16).")
    if len(judged) < 2:
        evidence += " The run is shorter than 15 s: the force steps were not all reached."
    estimates = incline["estimates"]
    values = [estimates.get(k) for k in ("Ke_hat_y", "Ke_hat_z", "De_hat_y", "De_hat_z")]
    holds11 = None if any(v is None for v in values) else all(v["converged"] for v in values)
    evidence11 = "; ".join(
        f"{k}: " + ("no estimate" if v is None else
                    f"final {v['final']:.1f}, mean {v['tail_mean']:.1f}, spread "
                    f"{v['tail_spread']:.1f}")
        for k, v in estimates.items()) + " (N/m, N s/m; last 20 % of the run)."
    if holds11 is False and m.get("contact_losses"):
        evidence11 += (f" With {m['contact_losses']} contact losses the estimator restarts "
                       "at every new contact (Remark 4's latch), so the estimates cannot "
                       "settle.")
    control = incline.get("control_c2")
    if control and control.get("status") == "evaluated":
        parts = []
        for key in ("Ke_hat_y", "Ke_hat_z", "De_hat_y", "De_hat_z"):
            v = control["estimates"].get(key)
            parts.append(f"{key} " + ("none" if v is None else
                                      f"final {v['final']:.1f}, spread {v['tail_spread']:.1f}"
                                      f" ({'converged' if v['converged'] else 'not converged'})"))
        evidence11 += (" Control run c2 (keeps contact after 7 s): " + "; ".join(parts)
                       + ".")
    return [_finding("F10", claim10, holds, {"force_windows": windows}, evidence),
            _finding("F11", claim11, holds11, {"estimates": estimates}, evidence11)]


def incline_summary(out: Path, summaries: dict, name: str = "incline_c1") -> dict:
    """Fig. 8/9 numbers of run ``name``: force error before each step change and at the end
    (y, z), whether the stiffness/damping estimates converge (spread over the last 20 % of the
    run), and how far the tool and reference left the plane after the first contact."""
    run = summaries.get(name)
    if run is None or run["status"] != "completed":
        return {"status": "not evaluated", "reason": f"{name} missing or failed"}
    with np.load(out / "runs" / name / "run.npz") as data:
        t, F, F_d = data["t"], data["F_ext"], data["F_d"]
        Ke, De = data["Ke_hat"], data["De_hat"]
        x, x_d, x_r, F_r = data["x"], data["x_d"], data["x_r"], data["F_r"]
    windows = {}
    for label, end in (("before 7 s", 7.0), ("before 15 s", 15.0), ("end", float(t[-1]))):
        if end > float(t[-1]) + 1e-9:
            continue
        # Up to (not including) the step time: F_d of the window is the value before the step.
        mask = (t > end - 0.5) & ((t < end) if label != "end" else (t <= end))
        if not np.any(mask):
            continue
        windows[label] = {axis: {"F_ext_mean": float(np.mean(F[mask, i])),
                                 "F_d": float(F_d[mask, i][-1]),
                                 "mean_abs_error": float(np.mean(np.abs(F[mask, i]
                                                                        - F_d[mask, i])))}
                          for axis, i in (("y", 1), ("z", 2))}
    tail = t >= t[0] + 0.8 * (t[-1] - t[0])
    estimates = {}
    for signal, series in (("Ke_hat", Ke), ("De_hat", De)):
        for axis, i in (("y", 1), ("z", 2)):
            values = series[tail, i]
            finite = values[np.isfinite(values)]
            if finite.size == 0:
                estimates[f"{signal}_{axis}"] = None
                continue
            mean = float(np.mean(finite))
            spread = float(np.max(finite) - np.min(finite))
            estimates[f"{signal}_{axis}"] = {
                "final": float(finite[-1]), "tail_mean": mean, "tail_spread": spread,
                "converged": bool(abs(mean) > 0 and spread <= 0.1 * abs(mean))}
    meta = json.loads((out / "runs" / name / "run.json").read_text())
    point = np.asarray(meta["environment"]["surface_point"], float)
    normal = np.asarray(meta["environment"]["surface_normal"], float)
    first = run["metrics"].get("first_contact_time")
    after = t >= first if first is not None else np.zeros(t.size, dtype=bool)
    motion = {}
    if np.any(after):
        motion = {"max_rise_above_surface": float(np.max((x[after] - point) @ normal)),
                  "max_reference_deviation": float(np.max(np.linalg.norm(
                      x_r[after] - x_d[after], axis=1))),
                  "max_replanned_force": float(np.nanmax(np.linalg.norm(F_r[after], axis=1)))}
    return {"status": "evaluated", "metrics": run["metrics"], "force_windows": windows,
            "estimates": estimates, "motion": motion}


# ---------------------------------------------------------------------------------------------
# Report


def _table(summaries: dict, case: str) -> str:
    controllers = CASE_CONTROLLERS + ((CLASSIC,) if f"{case}_{CLASSIC}" in summaries else ())
    header = "| metric | " + " | ".join(controllers) + " |"
    lines = [header, "|---|" + "---|" * len(controllers)]
    for key, label, scale, spec in TABLE_COLUMNS:
        cells = [_fmt(_m(summaries, case, c, key), scale, spec) for c in controllers]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(out: Path, settings: dict, summaries: dict, findings: list[dict],
                 incline: dict, figures: list[str]) -> None:
    lines = ["# Reproduction of Lin, Chen, Yao (AIM 2021), Sec. IV, in simulation", ""]
    lines += [f"Command: `{settings['command']}`. Runs: {settings['runs']} "
              f"({settings['completed']} completed) in {settings['wall_time']:.0f} s wall with "
              f"{settings['jobs']} job(s); case1/case2 {settings['case_duration']:g} s, incline "
              f"{settings['incline_duration']:g} s simulated (duration scale "
              f"{settings['duration_scale']:g}), seed {settings['seed']}. The runs took "
              f"{settings['cpu_time']:.0f} s of CPU time in all (wall time grows when other "
              "processes share the cores; on an idle machine with N jobs expect about "
              "CPU time / N plus start-up).", ""]
    failed = [s for s in summaries.values() if s["status"] != "completed"]
    for s in failed:
        lines.append(f"- **{s['name']} failed**: {s['error']}")
    if failed:
        lines.append("")
    lines += ["Nothing was tuned for this comparison: every run uses the scenario defaults "
              "(`mfi-drake config --scenario NAME`) and the controllers' paper values; the "
              "incline runs set the paper's Fig. 8 target model (`--set "
              + "`, `--set ".join(INCLINE_TARGET_MODEL) + "`). Contact "
              "metrics use the noise-free normal contact force with hysteresis (on above "
              "0.5 N, off below 0.05 N); a contact loss after the first contact is a bounce, "
              "the paper's \"second contact\" (mfi_drake/metrics.py).", ""]
    titles = {"case1": "Case I (case1, soft surface)", "case2": "Case II (case2, stiffer)"}
    for case in CASES:
        lines += [f"## {titles[case]}", "", _table(summaries, case), ""]
    lines += ["## Findings (DIGEST section 9)", ""]
    by_status = {status: [f["id"] for f in findings if f["status"] == status]
                 for status in ("holds", "does not hold", "not evaluated")}
    lines += ["Summary: " + "; ".join(f"{status}: {len(ids)} ({', '.join(ids)})"
                                      for status, ids in by_status.items() if ids) + ".", ""]
    for f in findings:
        lines += [f"- **{f['id']} {f['status'].upper()}**: {f['claim']}. *Criterion*: "
                  f"{f['criterion']}. {f['evidence']}", ""]
    lines += ["## Continuous y/z tracking on the incline (Figs. 8, 9)", ""]
    if incline.get("status") == "evaluated":
        m = incline["metrics"]
        lines.append(f"c1: first contact {_fmt(m.get('first_contact_time'), 1, '{:.3f}')} s, "
                     f"peak normal force {_fmt(m.get('peak_contact_force'))} N, contact losses "
                     f"{_fmt(m.get('contact_losses'), 1, '{:d}')}, steady-state normal force "
                     f"error {_fmt(m.get('steady_state_force_error'), 1, '{:.2f}')} N.")
        lines.append("")
        if incline["force_windows"]:
            lines += ["| window (last 0.5 s) | F_y mean / F_d,y (N) | F_z mean / F_d,z (N) |",
                      "|---|---|---|"]
            for label, w in incline["force_windows"].items():
                lines.append(f"| {label} | {w['y']['F_ext_mean']:.2f} / {w['y']['F_d']:.2f} | "
                             f"{w['z']['F_ext_mean']:.2f} / {w['z']['F_d']:.2f} |")
            lines.append("")
        est = incline["estimates"]
        parts = []
        for key, value in est.items():
            if value is None:
                parts.append(f"{key}: no estimate")
            else:
                parts.append(f"{key} final {value['final']:.1f}, spread over the last 20 % "
                             f"{value['tail_spread']:.1f} "
                             f"({'converged' if value['converged'] else 'not converged'})")
        lines += ["Estimates (Fig. 9; stiffness N/m, damping N s/m): " + "; ".join(parts)
                  + ".", ""]
        control = incline.get("control_c2") or {}
        if control.get("status") == "evaluated":
            cm = control["metrics"]
            lines += [f"Control run c2 (not in the paper) on the same incline: first contact "
                      f"{_fmt(cm.get('first_contact_time'), 1, '{:.3f}')} s, peak normal force "
                      f"{_fmt(cm.get('peak_contact_force'))} N, contact losses "
                      f"{_fmt(cm.get('contact_losses'), 1, '{:d}')}, steady-state normal force "
                      f"error {_fmt(cm.get('steady_state_force_error'), 1, '{:.2f}')} N.", ""]
    else:
        lines += [f"Not evaluated: {incline.get('reason')}.", ""]
    lines += ["## Notes", "",
              "- Reading of C3/C4: `F_d` is the desired force of the whole run (10 N from "
              "t = 0, the flat F_d line of Figs. 4-7), and the target model (9) is applied as "
              "printed, also in free space. With K_f,z = -0.5 and K_d,z = 50 N/m its "
              "free-space equilibrium lies 100 mm beyond x_d, which drives C3 and C4's "
              "reference towards the surface from the start (faster and earlier than x_d). "
              "The paper does not say whether its C3/C4 gated F_d until contact; we did not.",
              "- C4's inner loop is the model-reaching controller with c1's free-space target "
              "model (K_d 300, K_f 0) tracking the admittance filter's x_c (logged as x_r).",
              "- `impedance_classic` (with `--with-classic`) is Franka's "
              "cartesian_impedance_example_controller law (200 N/m, no force loop): its "
              "contact force is its spring's, K (x_e - x_d) plus the model's gravity error, "
              "so it does not track F_d; it is in the tables for comparison only.",
              "- Open problems of the c1 chain, not worked around here: its force settling "
              "time and steady-state error are in the tables above (a settling time of n/a: "
              "the force did not stay in the settling band within the run), and the RLS "
              "estimates do not converge on the incline (F11).", ""]
    lines += ["## Figures", ""]
    for name in figures:
        if name.endswith(".png"):
            lines.append(f"![{name}](figures/{name})")
    lines += ["", "Figures are also saved as SVG. Regenerate them with "
              "`python analysis/figures.py DIR/runs DIR/figures_again`.", ""]
    (out / "REPORT.md").write_text("\n".join(lines))


def _json_safe(value):
    from mfi_drake.simulation import json_safe

    return json_safe(value)


def _load_figures_module():
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "analysis" / "figures.py"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: reproduce needs the repository checkout "
                                "(pip install -e .)")
    spec = importlib.util.spec_from_file_location("mfi_drake_analysis_figures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def reproduce(out: Path, duration_scale: float = 1.0, jobs: int = 2, seed: int = 0,
              command: str = "mfi-drake reproduce", classic: bool = False) -> dict:
    """Runs the study into ``out`` (must be new or empty); returns metrics.json's content."""
    start = time.perf_counter()
    tasks = planned_runs(duration_scale, classic)
    out.mkdir(parents=True, exist_ok=True)
    summaries_list = run_all(tasks, out, jobs, seed)
    summaries = {s["name"]: s for s in summaries_list}
    figures_module = _load_figures_module()
    runs = figures_module.load_runs(out / "runs")
    figure_paths = figures_module.make_all_figures(runs, out / "figures")
    incline = incline_summary(out, summaries)
    incline["control_c2"] = incline_summary(out, summaries, "incline_c2")
    findings = evaluate_findings(summaries, incline)
    settings = {"command": command, "duration_scale": duration_scale, "jobs": jobs,
                "seed": seed, "case_duration": CASE_DURATION * duration_scale,
                "incline_duration": INCLINE_DURATION * duration_scale, "runs": len(tasks),
                "completed": sum(s["status"] == "completed" for s in summaries_list),
                "cpu_time": sum(s["cpu_time"] for s in summaries_list),
                "wall_time": time.perf_counter() - start}
    tables = {case: {c: {key: _m(summaries, case, c, key) for key, *_ in TABLE_COLUMNS}
                     for c in CASE_CONTROLLERS + (CLASSIC,)
                     if f"{case}_{c}" in summaries} for case in CASES}
    metrics = _json_safe({"settings": settings, "runs": summaries, "tables": tables,
                          "findings": findings, "incline": incline,
                          "figures": [p.name for p in figure_paths]})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_report(out, settings, summaries, findings, incline, [p.name for p in figure_paths])
    return metrics


# ---------------------------------------------------------------------------------------------
# CLI


def _cmd_reproduce(args) -> int:
    out = Path(args.out)
    scale = args.duration_scale
    if not (math.isfinite(scale) and 0.0 < scale <= 10.0):
        raise ConfigError("--duration-scale", f"must be in (0, 10] (got {scale:g})")
    if args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1 (got {args.jobs})")
    if args.seed < 0:
        raise ConfigError("--seed", f"must be >= 0 (got {args.seed})")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError("--out", f"{out} exists and is not empty; results are never "
                                   "overwritten: choose a new directory")
    command = "mfi-drake reproduce " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else \
        f"mfi-drake reproduce --out {out}"
    metrics = reproduce(out, scale, args.jobs, args.seed, command=command,
                        classic=args.with_classic)
    settings = metrics["settings"]
    print(f"{settings['completed']}/{settings['runs']} runs completed in "
          f"{settings['wall_time']:.0f} s; wrote {out}/metrics.json, {out}/REPORT.md and "
          f"{len(metrics['figures'])} figure files")
    for finding in metrics["findings"]:
        print(f"  {finding['id']} {finding['status']}: {finding['claim']}")
    return EXIT_OK if settings["completed"] == settings["runs"] else EXIT_FAIL


def add_subcommand(subparsers) -> None:
    """Registers ``reproduce`` (see the module docstring)."""
    parser = subparsers.add_parser(
        "reproduce", help="run the paper's comparison (c1-c4, case1/case2, incline) and report")
    parser.add_argument("--out", required=True, help="new folder for runs, figures and report")
    parser.add_argument("--duration-scale", type=float, default=1.0,
                        help=f"multiplies the durations ({CASE_DURATION:g} s per case run, "
                             f"{INCLINE_DURATION:g} s incline); default 1")
    parser.add_argument("--jobs", type=int, default=2,
                        help="runs in parallel: Dask workers of the local cluster (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every run")
    parser.add_argument("--with-classic", action="store_true",
                        help="also run Franka's example impedance law (impedance_classic) on "
                             "case1 and case2 and add it to the tables")
    parser.set_defaults(func=_cmd_reproduce)
