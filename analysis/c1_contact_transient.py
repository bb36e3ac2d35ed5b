"""What sets c1's first-contact peak force, and what bounds it.

    python analysis/c1_contact_transient.py [--seeds 0 1] [--duration 1.2] [--variants ...]

Part 1 (no simulation): the passive bound. A tool with the arm's reflected translational
inertia along z at the contact pose, ``Lambda_zz = (J_v M^-1 J_v^T)^-1_zz``, meeting the surface
at 0.1 m/s, in a 1-DOF model of the contact (the hydroelastic force against the 10 mm sphere
grows like the square of the penetration, ``F = a delta^2`` fitted to the probe's stiffness
at 10 N, plus SAP's linear dissipation ``tau_r k(delta) delta'`` with the relaxation time
``tau_r`` = 0.1 s and ``k = dF/d delta``), and the largest change of the z force the torque
rate limit (1000 N m/s) allows per 1 ms through ``Lambda J_v M^-1``.

Part 2: c1 on case1/case2 for each variant (a list of ``--set`` overrides) and seed: the peak,
its time after the first contact, when the estimator latches contact and when K^_e first
leaves 0, contact losses, and the approach speed.
"""

import argparse
import json
import multiprocessing
import tempfile
from pathlib import Path

import numpy as np

VARIANTS = {
    "default": [],
    "before": ["estimator.contact_samples_on=10", "replanner.xdd_min=[-3.0, -3.0, -3.0]",
               "replanner.xdd_max=[3.0, 3.0, 3.0]"],
    "latch3": ["estimator.contact_samples_on=3"],
    "latch5": ["estimator.contact_samples_on=5"],
    "xdd10": ["replanner.xdd_min=[-10.0, -10.0, -10.0]", "replanner.xdd_max=[10.0, 10.0, 10.0]"],
    "latch3_xdd10": ["estimator.contact_samples_on=3", "replanner.xdd_min=[-10.0, -10.0, -10.0]",
                     "replanner.xdd_max=[10.0, 10.0, 10.0]"],
}
PROBE_STIFFNESS = {"case1": 3230.0, "case2": 19700.0}   # N/m at 10 N (docs/scenarios.md, probe)


def passive_peak(m: float, k10: float, tau_r: float, v0: float = 0.1, dt: float = 1e-6,
                 horizon: float = 0.5) -> tuple[float, float]:
    """(peak force N, its time s) of a mass ``m`` meeting ``F = a d^2 + tau_r (2 a d) d'``."""
    delta10 = 2.0 * 10.0 / k10
    a = 10.0 / delta10**2
    x, v, t, peak, when = 0.0, v0, 0.0, 0.0, 0.0
    while t < horizon:
        force = max(a * x * x + tau_r * 2.0 * a * x * v, 0.0) if x > 0 else 0.0
        if force > peak:
            peak, when = force, t
        v -= force / m * dt
        x += v * dt
        t += dt
        if x <= 0.0 and v < 0.0:
            break
    return peak, when


def bound(q_contact: np.ndarray) -> dict:
    from pydrake.multibody.tree import JacobianWrtVariable

    from mfi_drake.robot import panda

    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q_contact)
    M = plant.CalcMassMatrix(context)
    tip = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, tip, np.zeros(3),
                                          plant.world_frame(), plant.world_frame())[3:]
    Minv = np.linalg.inv(M)
    lam = np.linalg.inv(J @ Minv @ J.T)
    rate = float(np.abs((lam @ J @ Minv)[2]).sum() * panda.TAU_RATE_MAX * 1e-3)
    out = {"Lambda_zz": float(lam[2, 2]), "z_force_change_per_ms": rate, "cases": {}}
    for case, k10 in PROBE_STIFFNESS.items():
        rows = {}
        for m in (1.0, float(lam[2, 2])):
            elastic, _ = passive_peak(m, k10, 0.0)
            damped, when = passive_peak(m, k10, 0.1)
            rows[f"{m:.2f} kg"] = {"elastic_only": elastic, "with_dissipation": damped,
                                   "peak_time": when, "v_sqrt_km": 0.1 * np.sqrt(k10 * m)}
        out["cases"][case] = rows
    return out


def run(args):
    case, variant, seed, duration, root = args
    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.simulation import run_simulation

    config = load_run_config(case, overrides=VARIANTS[variant], controller="c1", seed=seed,
                             duration=duration)
    out = Path(root) / f"{case}_{variant}_{seed}"
    _, result = run_simulation(config, out)
    m = result["metrics"]
    with np.load(out / "run.npz") as data:
        t, F, inc, Ke, q = (data["t"], data["F_true"][:, 2], data["in_contact"],
                            data["Ke_hat"][:, 2], data["q"])
    i0 = int(np.argmax(F > 0.5))
    ip = int(np.argmax(F))
    latch = np.flatnonzero(inc > 0.5)
    est = np.flatnonzero(Ke > 0)
    return {"case": case, "variant": variant, "seed": seed, "peak": m["peak_contact_force"],
            "peak_after_contact": float(t[ip] - t[i0]),
            "latch_after_contact": float(t[latch[0]] - t[i0]) if latch.size else None,
            "estimate_after_contact": float(t[est[0]] - t[i0]) if est.size else None,
            "losses": m["contact_losses"], "impact_speed": m["impact_speed"],
            "first_contact_time": m["first_contact_time"], "q_contact": q[i0].tolist()}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--duration", type=float, default=1.2)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--cases", nargs="+", default=["case1", "case2"])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        tasks = [(c, v, s, args.duration, root) for v in args.variants for c in args.cases
                 for s in args.seeds]
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            rows = pool.map(run, tasks)
    for r in rows:
        print(f"{r['case']} {r['variant']:14s} seed {r['seed']}: peak {r['peak']:5.1f} N at "
              f"+{r['peak_after_contact'] * 1e3:4.0f} ms, latch "
              f"+{r['latch_after_contact'] * 1e3:3.0f} ms, K^_e "
              f"+{r['estimate_after_contact'] * 1e3:3.0f} ms, losses {r['losses']}, "
              f"impact {r['impact_speed']:.3f} m/s at {r['first_contact_time']:.3f} s")
    b = bound(np.asarray(rows[0]["q_contact"]))
    print(f"Lambda_zz at contact {b['Lambda_zz']:.2f} kg; torque rate limit allows "
          f"{b['z_force_change_per_ms']:.2f} N of z force per ms")
    for case, table in b["cases"].items():
        for m, v in table.items():
            print(f"  {case} passive {m}: {v['elastic_only']:.1f} N elastic only, "
                  f"{v['with_dissipation']:.1f} N with SAP dissipation (at "
                  f"+{v['peak_time'] * 1e3:.0f} ms); linear v sqrt(k m) {v['v_sqrt_km']:.1f} N")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": rows, "bound": b}, indent=1))


if __name__ == "__main__":
    main()
