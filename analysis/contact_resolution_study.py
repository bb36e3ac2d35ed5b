"""Which contact geometry pair and resolution to simulate: the force law each gives against the
finest converged one, and what each costs per 1 ms step.

Run: ``python analysis/contact_resolution_study.py [--scenarios case1,case2,incline]
[--hints 0.01,0.0075,...] [--compliant-hints 0.01,0.005,...] [--floor-duration S]
[--tolerance 0.02] [--json FILE]``.

The physics is fixed by the scenario: a compliant layer of modulus ``E`` and thickness ``h``
(``scenario.station.surface``) under the rigid tip sphere of radius ``r``; pressure
``E * depth / h``, so a true sphere carries
``F(delta) = 2 pi E / h [(delta - r) a^2 / 2 + (r^3 - (r - delta)^3) / 3]``,
``a^2 = 2 r delta - delta^2`` (about ``pi r E delta^2 / h``). What is studied is how Drake
represents it (``surface.geometry``, ``tool_contact.tip``, ``tool_contact.tip_resolution_hint``):

- **rigid tip on a compliant half space** (``half_space``, ``rigid``): the half space's field
  is analytic; only the sphere is tessellated;
- **rigid tip on a compliant box** (``box``, ``rigid``): the same field on the box's
  tetrahedral mesh, down to ``h`` below the surface (the 0.1 representation);
- **compliant tip on a rigid surface** (``half_space`` or ``box``, ``compliant``): the tip
  sphere carries the compliance, with the modulus that gives the reference stiffness at the
  operating force (calibrated here: ``K ~ sqrt(E_t)`` at a given force). Its field
  ``E_t (1 - rho / r)`` vanishes at the tip's centre plane, so it cannot be pressed deeper
  than ``r``: the force it reaches before it punches through is reported.

For each pair, hint and scenario (case1, case2, incline):

- **force law**: the quasi-static probe (:mod:`mfi_drake.station.probe`, no cache) gives the
  force-penetration curve (in the JSON), the local stiffness ``dF/d(delta)`` at 10 N and the
  penetration at 10 N; the reference is the finest rigid hint on the half space (the only
  discretisation left is the sphere's); the analytic true-sphere stiffness is printed next to
  it as a check;
- **cost**: the physics floor of ``mfi-drake bench``
(:func:`mfi_drake.tools.bench.closed_loop.run_physics_floor`:
  the full station plant, SAP, 1 ms, Drake's C++ JointStiffnessController pressing the tool on
  the surface with 10 N for ``--floor-duration`` s): CPU time per step in contact, and the
  floor's final force (a pair that cannot hold 10 N is not a candidate).

Choice rule: the cheapest pair (summed floor cost over the scenarios) whose stiffness at 10 N
is within ``--tolerance`` (2 %) of the reference on every scenario, whose penetration at 10 N is
within ``--offset-tolerance`` (0.5 mm) of it, that holds the floor's force (within 5 % of the
reference's floor) and reaches twice the operating force in the probe. Hints that give the same
mesh (identical probe results on every scenario: Drake refines the sphere by whole levels)
are one candidate, costed by their mean, and named by the largest such hint. The closed loop
with the chosen pair is judged separately (``mfi-drake reproduce`` before and after,
docs/scenarios.md). Costs vary by tens of percent on a shared VM: read
them as ratios of rows of one run.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time

import numpy as np

from mfi_drake.robot import panda
from mfi_drake.run.config import load_run_config
from mfi_drake.station.environment import equivalent_tip_modulus
from mfi_drake.station.probe import fit_effective_stiffness, simulate_probe
from mfi_drake.tools.bench.floor import run_physics_floor

DEFAULT_HINTS = (0.01, 0.0075, 0.005, 0.0035, 0.0025)
DEFAULT_COMPLIANT_HINTS = (0.01, 0.005, 0.0025)
SCENARIOS = ("case1", "case2", "incline")
#: (surface.geometry, tool_contact.tip) of every pair studied.
PAIRS = (("half_space", "rigid"), ("box", "rigid"), ("half_space", "compliant"),
         ("box", "compliant"))
REFERENCE_PAIR = ("half_space", "rigid")
FLOOR_FORCE_TOLERANCE = 0.05
CURVE_POINTS = 60


def true_sphere_force(delta: np.ndarray, r: float, E: float, h: float) -> np.ndarray:
    """Normal force (N) of a rigid sphere of radius r pressed by delta into pressure E depth/h."""
    delta = np.clip(np.asarray(delta, dtype=float), 0.0, r)
    a2 = 2.0 * r * delta - delta**2
    return 2.0 * math.pi * E / h * ((delta - r) * a2 / 2.0 + (r**3 - (r - delta) ** 3) / 3.0)


def true_sphere_stiffness(force: float, r: float, E: float, h: float) -> float:
    """``dF/d(delta)`` (N/m) of the true sphere at ``force``."""
    grid = np.linspace(0.0, r, 20001)
    f = true_sphere_force(grid, r, E, h)
    delta = float(np.interp(force, f, grid))
    # dF/d(delta) = 2 pi E / h * integral of a d(a) ... = pi E / h * a^2(delta) (the cap's
    # projected area times the pressure gradient E / h).
    return math.pi * E / h * (2.0 * r * delta - delta**2)


def _probe(station, operating_force: float, time_step: float) -> dict:
    penetration, force = simulate_probe(station.surface, station.tool_contact, operating_force,
                                        time_step)
    peak = int(np.argmax(force))
    rising = slice(0, peak + 1)  # a compliant tip that punches through drops to 0 after
    out = {"max_force_N": float(force[peak]),
           "reaches_twice_operating": bool(force[peak] >= 2.0 * operating_force * 0.97)}
    try:
        out["stiffness_N_per_m"] = fit_effective_stiffness(penetration[rising], force[rising],
                                                           operating_force)
        out["penetration_at_10N_m"] = float(np.interp(operating_force, force[rising],
                                                      penetration[rising]))
    except RuntimeError:
        out["stiffness_N_per_m"], out["penetration_at_10N_m"] = math.nan, math.nan
    keep = np.linspace(0, peak, min(CURVE_POINTS, peak + 1)).astype(int)
    out["curve"] = {"delta_m": penetration[keep].tolist(), "force_N": force[keep].tolist()}
    return out


def study(scenarios, hints, compliant_hints, floor_duration: float) -> dict:
    """Rows ``{scenario, geometry, tip, hint_m, stiffness_N_per_m, ..., floor_us_per_step}``."""
    rows, references = [], {}
    for scenario in scenarios:
        base = load_run_config(scenario, controller="c1", duration=floor_duration)
        surface = base.scenario.station.surface
        operating_force = base.scenario.operating_force
        time_step = base.scenario.station.plant.time_step
        analytic = true_sphere_stiffness(operating_force, panda.TOOL_TIP_RADIUS,
                                         surface.hydroelastic_modulus, surface.slab_thickness)
        for geometry, tip in PAIRS:
            for hint in (hints if tip == "rigid" else compliant_hints):
                config = copy.deepcopy(base)
                station = config.scenario.station
                station.surface.geometry = geometry
                station.tool_contact.tip = tip
                station.tool_contact.tip_resolution_hint = float(hint)
                start = time.perf_counter()
                probe = _probe(station, operating_force, time_step)
                if tip == "compliant":
                    # K ~ sqrt(E_t) at a given force (F ~ E_t delta^2): two secant steps on
                    # the modulus to the reference stiffness of this scenario.
                    modulus = equivalent_tip_modulus(station.surface)
                    target = references.get(scenario, analytic)
                    for _ in range(2):
                        if not math.isfinite(probe["stiffness_N_per_m"]):
                            break
                        modulus *= (target / probe["stiffness_N_per_m"]) ** 2
                        station.tool_contact.tip_modulus = float(modulus)
                        probe = _probe(station, operating_force, time_step)
                probe_wall = time.perf_counter() - start
                floor = run_physics_floor(config)
                row = {"scenario": scenario, "geometry": geometry, "tip": tip,
                       "hint_m": float(hint), "tip_modulus_Pa": station.tool_contact.tip_modulus,
                       "analytic_stiffness_N_per_m": analytic, "probe_wall_s": probe_wall,
                       "floor_us_per_step": floor["per_step_cpu_us"],
                       "floor_wall_us_per_step": floor["per_step_us"],
                       "floor_force_N": floor["contact_force_N"]["final"], **probe}
                rows.append(row)
                if (geometry, tip) == REFERENCE_PAIR and hint == min(hints):
                    references[scenario] = probe["stiffness_N_per_m"]
                print(f"{scenario:<8}{geometry:<11}{tip:<10}{1e3 * hint:5.2f} mm: "
                      f"K {probe['stiffness_N_per_m']:8.1f} N/m (true sphere {analytic:.1f}), "
                      f"delta {1e3 * probe['penetration_at_10N_m']:.3f} mm, max "
                      f"{probe['max_force_N']:.1f} N; floor {floor['per_step_cpu_us']:7.1f} "
                      f"us/step (CPU), F {floor['contact_force_N']['final']:.2f} N", flush=True)
    return {"rows": rows}


def choose(rows, tolerance: float, offset_tolerance: float) -> dict:
    """Adds errors against the reference (finest rigid hint on the half space, per scenario);
    returns the cheapest passing pair and the table."""
    finest = min(r["hint_m"] for r in rows if (r["geometry"], r["tip"]) == REFERENCE_PAIR)
    reference = {r["scenario"]: r for r in rows
                 if (r["geometry"], r["tip"]) == REFERENCE_PAIR and r["hint_m"] == finest}
    candidates: dict = {}
    for r in rows:
        ref = reference[r["scenario"]]
        r["stiffness_error"] = r["stiffness_N_per_m"] / ref["stiffness_N_per_m"] - 1.0
        r["penetration_offset_m"] = r["penetration_at_10N_m"] - ref["penetration_at_10N_m"]
        # the floor's joint stiffness balances the operating force only approximately (the
        # incline's is 11.4 N): judged against the reference pair's floor on the scenario
        r["holds_floor_force"] = bool(abs(r["floor_force_N"] / ref["floor_force_N"] - 1.0)
                                      <= FLOOR_FORCE_TOLERANCE)
        r["passes"] = bool(abs(r["stiffness_error"]) <= tolerance
                           and abs(r["penetration_offset_m"]) <= offset_tolerance
                           and r["holds_floor_force"] and r["reaches_twice_operating"])
    # one candidate per (pair, mesh): hints with identical probe results on every scenario
    signature: dict = {}
    for r in rows:
        signature.setdefault((r["geometry"], r["tip"], r["hint_m"]), []).append(
            (r["scenario"], round(r["stiffness_N_per_m"], 6), round(r["max_force_N"], 6)))
    groups: dict = {}
    for (geometry, tip, hint), sig in signature.items():
        groups.setdefault((geometry, tip, tuple(sorted(sig))), []).append(hint)
    for (geometry, tip, _), group in groups.items():
        members = [r for r in rows if (r["geometry"], r["tip"]) == (geometry, tip)
                   and r["hint_m"] in group]
        scenarios = {r["scenario"] for r in members}
        cost = sum(np.mean([r["floor_us_per_step"] for r in members if r["scenario"] == sc])
                   for sc in scenarios)
        candidates[(geometry, tip, max(group))] = {
            "passes": all(r["passes"] for r in members), "cost_us": float(cost),
            "same_mesh_hints_m": sorted(group)}
    passing = sorted((v["cost_us"], k) for k, v in candidates.items() if v["passes"])
    chosen = passing[0][1] if passing else None
    return {"reference": {"geometry": REFERENCE_PAIR[0], "tip": REFERENCE_PAIR[1],
                          "hint_m": finest},
            "floor_force_tolerance": FLOOR_FORCE_TOLERANCE,
            "tolerance": tolerance, "offset_tolerance_m": offset_tolerance,
            "chosen": None if chosen is None else
            {"geometry": chosen[0], "tip": chosen[1], "hint_m": chosen[2],
             "summed_floor_us_per_step": passing[0][0]},
            "candidates": [{"geometry": k[0], "tip": k[1], "hint_m": k[2], **v}
                           for k, v in candidates.items()],
            "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--hints", default=",".join(str(h) for h in DEFAULT_HINTS))
    parser.add_argument("--compliant-hints",
                        default=",".join(str(h) for h in DEFAULT_COMPLIANT_HINTS))
    parser.add_argument("--floor-duration", type=float, default=1.0)
    parser.add_argument("--tolerance", type=float, default=0.02)
    parser.add_argument("--offset-tolerance", type=float, default=0.0005, help="m")
    parser.add_argument("--json", default=None)
    parser.add_argument("--from-json", default=None,
                        help="re-apply the choice rule to the rows of an earlier --json")
    args = parser.parse_args()
    hints = [float(h) for h in args.hints.split(",")]
    compliant_hints = [float(h) for h in args.compliant_hints.split(",") if h]
    if args.from_json:
        with open(args.from_json) as handle:
            rows = json.load(handle)["rows"]
    else:
        rows = study(args.scenarios.split(","), hints, compliant_hints,
                     args.floor_duration)["rows"]
    result = choose(rows, args.tolerance, args.offset_tolerance)
    ref = result["reference"]
    print(f"\nreference: rigid tip {1e3 * ref['hint_m']:g} mm on the compliant half space; "
          f"tolerance {100 * args.tolerance:g} % on K at 10 N, "
          f"{1e3 * args.offset_tolerance:g} mm on delta")
    print(f"{'scenario':<9}{'surface':<11}{'tip':<10}{'hint mm':>8}{'K N/m':>10}{'err K':>8}"
          f"{'off mm':>8}{'max N':>7}{'floor N':>8}{'us/step':>9}  pass")
    for r in result["rows"]:
        print(f"{r['scenario']:<9}{r['geometry']:<11}{r['tip']:<10}{1e3 * r['hint_m']:8.2f}"
              f"{r['stiffness_N_per_m']:10.1f}{100 * r['stiffness_error']:7.2f}%"
              f"{1e3 * r['penetration_offset_m']:8.3f}{r['max_force_N']:7.1f}"
              f"{r['floor_force_N']:8.2f}{r['floor_us_per_step']:9.1f}  "
              f"{'yes' if r['passes'] else 'no'}")
    chosen = result["chosen"]
    if chosen is None:
        print("\nno pair passes on every scenario")
    else:
        print(f"\nchosen: {chosen['tip']} tip, {1e3 * chosen['hint_m']:g} mm, on the "
              f"{chosen['geometry']} ({chosen['summed_floor_us_per_step']:.0f} us/step summed "
              "over the scenarios; the cheapest that passes on every one)")
    print("candidates (one per mesh; floor us/step summed over the scenarios):")
    for c in sorted(result["candidates"], key=lambda c: c["cost_us"]):
        hints_mm = ", ".join(f"{1e3 * h:g}" for h in c["same_mesh_hints_m"])
        print(f"  {c['tip']:<10}tip on {c['geometry']:<11} hints {hints_mm:<12} mm "
              f"{c['cost_us']:8.0f} us  {'passes' if c['passes'] else 'fails'}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2, default=float)


if __name__ == "__main__":
    main()
