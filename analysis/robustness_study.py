"""How much c1's errors grow under bounded model error (eq. (7)), scenario by scenario.

For each scenario, c1 runs twice on the same short contact task:

- ``exact``: plant [G] without joint friction, controller model [G];
- ``alternate``: plant [G] with the [G] joint friction (PANDA_FACTS section 4), controller
  model [RL] (times ``--mass-scale``), no friction compensation.

and the table gives each error for both and their ratio (alternate / exact): free-space
tracking RMS (mm), RMS position error after contact along the surface plane (mm), RMS normal
force error after the contact transient (N), peak normal contact force (N), and the largest
|tau| / TAU_MAX. Usage::

    python analysis/robustness_study.py                 # case1, case2, incline (~1 min)
    python analysis/robustness_study.py --scenarios case1 --mass-scale 1.2 --duration 2
"""

import argparse
import sys
import time

import numpy as np

from mfi_drake.robot import panda
from mfi_drake.run import faults
from mfi_drake.run.metrics import contact_mask
from mfi_drake.run.simulation import run_simulation

#: Short runs into contact (contact at ~0.83 s on case1/case2, ~0.93 s on incline).
DURATIONS = {"case1": 1.5, "case2": 1.5, "incline": 1.8}
#: The incline's first force step (z 5 N, y -2.5 N) brought forward to just after contact.
INCLINE_EARLY_FORCE = ["scenario.force.z=[{time: 1.3, value: 5.0, ramp: 0.1}]",
                       "scenario.force.y=[{time: 1.3, value: -2.5, ramp: 0.1}]"]
TRANSIENT = 0.2  # s after the first contact excluded from the contact errors


def errors(log: dict, config) -> dict:
    """The study's error measures of one run (see the module docstring)."""
    n = config.scenario.station.surface.unit_normal()
    F_n = log["F_true"] @ n
    F_dn = log["F_d"] @ n
    mask = contact_mask(F_n)
    hits = np.flatnonzero(mask)
    t = log["t"]
    e = log["x"] - log["x_d"]
    first = int(hits[0]) if hits.size else len(t)
    out = {"free_rms_mm": 1e3 * float(np.sqrt(np.mean(np.sum(e[:first] ** 2, axis=1))))}
    after = (t >= (t[first] + TRANSIENT if first < len(t) else np.inf))
    if np.any(after):
        tangential = e[after] - np.outer(e[after] @ n, n)
        out["plane_rms_mm"] = 1e3 * float(np.sqrt(np.mean(np.sum(tangential ** 2, axis=1))))
        out["force_rms_N"] = float(np.sqrt(np.mean((F_n[after] - F_dn[after]) ** 2)))
    else:
        out["plane_rms_mm"] = out["force_rms_N"] = float("nan")
    out["peak_force_N"] = float(F_n.max())
    out["torque_ratio"] = float(np.nanmax(np.abs(log["tau"]) / panda.TAU_MAX))
    return out


def study(scenarios, mass_scale: float, duration: float | None, out=sys.stdout) -> dict:
    results = {}
    for scenario in scenarios:
        overrides = INCLINE_EARLY_FORCE if scenario == "incline" else []
        span = duration if duration is not None else DURATIONS[scenario]
        row = {}
        for label, exact in (("exact", True), ("alternate", False)):
            config = faults.model_error(scenario, exact=exact, mass_scale=mass_scale,
                                        duration=span, overrides=overrides)
            start = time.perf_counter()
            log, report = run_simulation(config)
            row[label] = errors(log, config)
            row[label]["status"] = report["status"]
            row[label]["wall_s"] = time.perf_counter() - start
        results[scenario] = row
        print(f"\n{scenario} ({span:g} s, controller model RL x {mass_scale:g} + unmodelled "
              f"friction vs exact; status {row['exact']['status']}/"
              f"{row['alternate']['status']})", file=out)
        print(f"  {'error':<16}{'exact':>10}{'alternate':>12}{'ratio':>9}", file=out)
        for key in ("free_rms_mm", "plane_rms_mm", "force_rms_N", "peak_force_N",
                    "torque_ratio"):
            a, b = row["exact"][key], row["alternate"][key]
            ratio = b / a if a and np.isfinite(a) and a != 0 else float("nan")
            print(f"  {key:<16}{a:>10.4g}{b:>12.4g}{ratio:>9.3g}", file=out)
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(DURATIONS),
                        choices=list(DURATIONS))
    parser.add_argument("--mass-scale", type=float, default=1.0,
                        help="factor on the controller model's masses and inertias")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated seconds per run (default: per scenario)")
    args = parser.parse_args(argv)
    study(args.scenarios, args.mass_scale, args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
