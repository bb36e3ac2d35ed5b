"""Convergence of the contact force and effective stiffness in the tool tip's resolution hint,
and what each resolution costs per 1 ms step: to choose ``tip_resolution_hint``.

Run: ``python analysis/contact_resolution_study.py [--hints 0.02,0.01,...] [--floor-duration S]
[--json FILE]``.

The tool tip is a rigid hydroelastic sphere (radius ``panda.TOOL_TIP_RADIUS``) whose tessellation
is set by ``scenario.station.tool_contact.tip_resolution_hint``; the surface is a compliant
hydroelastic box whose pressure field (linear in the depth below the top face) the box mesh
represents exactly, so only the sphere's tessellation is studied. Drake refines the sphere by
whole subdivision levels, so neighbouring hints can give the same mesh (identical rows below).

For each hint and each contact scenario (case1 soft, case2 stiff):

- **accuracy**: the quasi-static probe (:mod:`mfi_drake.station.probe`, no cache) gives the
effective
  normal stiffness ``dF/d(delta)`` at the operating force (10 N) and the penetration at that force;
  compared with the finest hint of the list (the reference) as a relative error;
- **cost**: the physics floor of ``mfi-drake bench``
(:func:`mfi_drake.tools.bench.closed_loop.run_physics_floor`:
  the full station plant, SAP, 1 ms, Drake's C++ JointStiffnessController pressing the tool on
  the surface with 10 N for ``--floor-duration`` s) gives the CPU time per step in contact.

Choice rule: the coarsest (cheapest) hint whose effective stiffness is within ``--tolerance``
(default 5 %) of the reference and whose penetration at 10 N is within ``--offset-tolerance``
(default 0.5 mm) of it, on both surfaces. The effective stiffness is what the RLS estimator has
to find and what the force loop sees; 5 % is below what the estimator and the paper's plots
resolve. The penetration is measured from the lowest point of the *true* sphere, and the
tessellated sphere is inscribed in it, so a coarser mesh shifts the contact by a constant
fraction of a millimetre (its lowest facet sits above the pole) without changing the force law:
that offset is judged in absolute terms, against the 7 mm by which the desired motion overshoots
the surface and the 1-6 mm penetrations at 10 N. The measured costs vary by tens of percent
between identical meshes (a shared VM), so they are read as orders of magnitude.
"""

from __future__ import annotations

import argparse
import copy
import json
import time

from mfi_drake.run.config import load_run_config
from mfi_drake.station.probe import effective_stiffness
from mfi_drake.tools.bench.closed_loop import run_physics_floor

DEFAULT_HINTS = (0.02, 0.015, 0.01, 0.0075, 0.005, 0.0035, 0.0025)
SCENARIOS = ("case1", "case2")


def study(hints, floor_duration: float) -> dict:
    """Rows ``{scenario, hint, stiffness, penetration, floor_us_per_step, floor_force_N}``."""
    rows = []
    for scenario in SCENARIOS:
        base = load_run_config(scenario, controller="c1", duration=floor_duration)
        for hint in hints:
            config = copy.deepcopy(base)
            config.scenario.station.tool_contact.tip_resolution_hint = float(hint)
            station = config.scenario.station
            start = time.perf_counter()
            probe = effective_stiffness(station.surface, station.tool_contact,
                                        config.scenario.operating_force,
                                        station.plant.time_step, use_cache=False)
            probe_wall = time.perf_counter() - start
            floor = run_physics_floor(config)
            rows.append({"scenario": scenario, "hint_m": float(hint),
                         "stiffness_N_per_m": probe["stiffness"],
                         "penetration_at_10N_m": probe["penetration_at_operating_force"],
                         "probe_wall_s": probe_wall,
                         "floor_us_per_step": floor["per_step_cpu_us"],
                         "floor_wall_us_per_step": floor["per_step_us"],
                         "floor_force_N": floor["contact_force_N"]["final"]})
            print(f"{scenario} hint {1e3 * hint:5.2f} mm: K {probe['stiffness']:8.1f} N/m, "
                  f"delta {1e3 * probe['penetration_at_operating_force']:.3f} mm, "
                  f"floor {floor['per_step_cpu_us']:7.1f} us/step (CPU), "
                  f"F {floor['contact_force_N']['final']:.2f} N", flush=True)
    return {"rows": rows}


def choose(rows, tolerance: float, offset_tolerance: float) -> dict:
    """Adds relative errors against the finest hint; returns the chosen hint and the table."""
    finest = min(r["hint_m"] for r in rows)
    reference = {r["scenario"]: r for r in rows if r["hint_m"] == finest}
    for r in rows:
        ref = reference[r["scenario"]]
        r["stiffness_error"] = r["stiffness_N_per_m"] / ref["stiffness_N_per_m"] - 1.0
        r["penetration_error"] = r["penetration_at_10N_m"] / ref["penetration_at_10N_m"] - 1.0
        r["penetration_offset_m"] = r["penetration_at_10N_m"] - ref["penetration_at_10N_m"]
    ok = {}
    for r in rows:
        good = (abs(r["stiffness_error"]) <= tolerance
                and abs(r["penetration_offset_m"]) <= offset_tolerance)
        ok[r["hint_m"]] = ok.get(r["hint_m"], True) and good
    passing = [h for h, good in ok.items() if good]
    return {"reference_hint_m": finest, "tolerance": tolerance,
            "offset_tolerance_m": offset_tolerance,
            "chosen_hint_m": max(passing) if passing else finest, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hints", default=",".join(str(h) for h in DEFAULT_HINTS))
    parser.add_argument("--floor-duration", type=float, default=1.0)
    parser.add_argument("--tolerance", type=float, default=0.05)
    parser.add_argument("--offset-tolerance", type=float, default=0.0005, help="m")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    hints = [float(h) for h in args.hints.split(",")]
    result = choose(study(hints, args.floor_duration)["rows"], args.tolerance,
                    args.offset_tolerance)
    print(f"\nreference: the finest hint, {1e3 * result['reference_hint_m']:g} mm; tolerance "
          f"{100 * args.tolerance:g} % on K, {1e3 * args.offset_tolerance:g} mm on delta")
    print(f"{'scenario':<8}{'hint mm':>8}{'K N/m':>10}{'err K':>8}{'delta mm':>10}"
          f"{'off mm':>8}{'us/step':>9}")
    for r in result["rows"]:
        print(f"{r['scenario']:<8}{1e3 * r['hint_m']:8.2f}{r['stiffness_N_per_m']:10.1f}"
              f"{100 * r['stiffness_error']:7.1f}%{1e3 * r['penetration_at_10N_m']:10.3f}"
              f"{1e3 * r['penetration_offset_m']:8.3f}{r['floor_us_per_step']:9.1f}")
    print(f"\nchosen tip_resolution_hint: {1e3 * result['chosen_hint_m']:g} mm "
          "(the coarsest within tolerance on both surfaces)")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)


if __name__ == "__main__":
    main()
