"""The candidate readings of C3/C4 before contact, measured against Figs. 4-7.

    python analysis/baseline_readings.py [--duration 2.0] [--seeds 0] [--out runs/readings]

Runs c3 and c4 on case1 and case2 under each reading (``impedance.force_onset``: ``start``,
today's F_d from t = 0; ``contact``, F_d from the detected first contact, ramped), with and
without the plant's joint friction, and prints what the paper's figures show before contact:
the approach speed at first contact (the paper: 0.1 m/s), the free-space RMS and max
|x - x_d| (the figures' 0-10 mm axis), the first-contact time and the peak force.
"""

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation

KEYS = ("first_contact_time", "impact_speed", "free_space_rms_error", "peak_contact_force",
        "contact_losses")


def measure(scenario, controller, overrides, seed, duration, out):
    config = load_run_config(scenario, overrides=overrides, controller=controller, seed=seed,
                             duration=duration)
    _, run = run_simulation(config, out)
    m = run["metrics"]
    with np.load(Path(out) / "run.npz") as data:
        t, x, x_d = data["t"], data["x"], data["x_d"]
    first = m["first_contact_time"]
    free = t < (first if first is not None else t[-1] + 1)
    row = {k: m.get(k) for k in KEYS}
    row["free_space_max_error"] = float(np.max(np.linalg.norm(x[free] - x_d[free], axis=1)))
    return row


def fmt(v, s=1.0, f="{:.3f}"):
    return "n/a" if v is None else f.format(v * s)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--readings", nargs="+", default=["start", "contact"])
    parser.add_argument("--controllers", nargs="+", default=["c3", "c4"])
    parser.add_argument("--friction", nargs="+", default=["true"])
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for friction in args.friction:
            for reading in args.readings:
                for case in ("case1", "case2"):
                    for controller in args.controllers:
                        for seed in args.seeds:
                            overrides = [f"impedance.force_onset={reading}",
                                         f"scenario.station.plant.joint_friction={friction}"]
                            name = f"{case}_{controller}_{reading}_{friction}_{seed}"
                            row = measure(case, controller, overrides, seed, args.duration,
                                          Path(tmp) / name)
                            row.update(case=case, controller=controller, reading=reading,
                                       friction=friction, seed=seed)
                            rows.append(row)
                            print(f"{name:32s} contact {fmt(row['first_contact_time'])} s, "
                                  f"speed {fmt(row['impact_speed'])} m/s, free RMS "
                                  f"{fmt(row['free_space_rms_error'], 1e3, '{:.2f}')} mm, max "
                                  f"{fmt(row['free_space_max_error'], 1e3, '{:.2f}')} mm, "
                                  f"peak {fmt(row['peak_contact_force'], 1, '{:.1f}')} N, "
                                  f"losses {row['contact_losses']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
