"""What sets c2's first-contact peak on case2, one factor at a time (docs/design/c2_case2.md).

    python analysis/c2_case2_contact.py [--duration 2] [--seed 0] [--variants ...] [--json F]

Runs c2 on case2 (and the variants' other scenarios) one simulation at a time, every run
with one step of actuation delay unless the variant says otherwise, and prints per run: the
peak normal contact force and its time after the first touch (noise-free force above 0.5 N),
the largest force in the first 10 ms (the impact),
when ``K^_e,z`` first reaches the switch threshold, when the target model starts and finishes
its switch (``K_d,z`` leaves 300 N/m, reaches 50 N/m; n/a: not within the run), ``K_f,z`` at
the peak, the tool error ``x - x_d`` along z at the touch and at the peak, joint 4's torque
at the peak (its limit is 87 N m) and the share of the steps from the touch to the peak on
which some joint's torque moved by the full 1 N m the 1000 N m/s rate limit allows.

The ``first_order`` row of docs/design/c2_case2.md (Fig. 3's "smooth change" read as a
first-order lag, time constant 0.2 s) was measured with this script at commit 8dac790, where it
subclassed the scheduler's internals; the scheduler is now one compiled schedule, and the
variant is not kept here.
"""

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

DELAY = "scenario.station.plant.actuation_delay_steps=1"
RT_SURFACE = "scenario.station.surface.relaxation_time"
RT_TOOL = "scenario.station.tool_contact.relaxation_time"
END_5MM = ("scenario.motion.waypoints=[[0.30689056659294117, 0.0, 0.4686820523028393], "
           "[0.30689056659294117, 0.0, 0.4037]]")

#: name -> (scenario, controller, overrides)
VARIANTS = {
    "default": ("case2", "c2", [DELAY]),
    "no_delay": ("case2", "c2", []),
    "surface_rt_0": ("case2", "c2", [DELAY, f"{RT_SURFACE}=0.0"]),
    "surface_rt_0.005": ("case2", "c2", [DELAY, f"{RT_SURFACE}=0.005"]),
    "both_rt_0": ("case2", "c2", [DELAY, f"{RT_SURFACE}=0.0", f"{RT_TOOL}=0.0"]),
    "both_rt_0.005": ("case2", "c2", [DELAY, f"{RT_SURFACE}=0.005", f"{RT_TOOL}=0.005"]),
    "v_0.05": ("case2", "c2", [DELAY, "scenario.motion.v_max=[0.05]"]),
    "x_d_5mm": ("case2", "c2", [DELAY, END_5MM]),
    "detect_3": ("case2", "c2", [DELAY, "estimator.contact_samples_on=3"]),
    "T_switch_0.1": ("case2", "c2", [DELAY, "target_model.T_switch=0.1"]),
    "T_switch_0.01": ("case2", "c2", [DELAY, "target_model.T_switch=0.01"]),
    "step_detect_3": ("case2", "c2", [DELAY, "target_model.T_switch=0.01",
                                      "estimator.contact_samples_on=3"]),
    "step_detect_3_rt_0.005": ("case2", "c2", [DELAY, "target_model.T_switch=0.01",
                                               "estimator.contact_samples_on=3",
                                               f"{RT_SURFACE}=0.005", f"{RT_TOOL}=0.005"]),
    "joint4_60": ("case2", "c2", [DELAY, "model_reaching.tau_max=[87.0, 87.0, 87.0, 60.0, "
                                         "12.0, 12.0, 12.0]"]),
    "softer_2e5": ("case2", "c2", [DELAY, "scenario.station.surface.hydroelastic_modulus=2e5"]),
    "softer_2e5_rt_0": ("case2", "c2", [DELAY, "scenario.station.surface.hydroelastic_modulus=2e5",
                                        f"{RT_SURFACE}=0.0", f"{RT_TOOL}=0.0"]),
    "case1": ("case1", "c2", [DELAY]),
    "case1_rt_0": ("case1", "c2", [DELAY, f"{RT_SURFACE}=0.0", f"{RT_TOOL}=0.0"]),
    "c1_case1": ("case1", "c1", [DELAY]),
    "c1_case2": ("case2", "c1", [DELAY]),
}

FIRST_ORDER_BETA = 0.2


def summarise(path: Path, Ke_switch: float = 10.0, Kd_contact: float = 50.0) -> dict:
    with np.load(path / "run.npz") as d:
        t, F, x, x_d = d["t"], d["F_true"][:, 2], d["x"][:, 2], d["x_d"][:, 2]
        Kd, Kf, Ke, tau = d["Kd"][:, 2], d["Kf"][:, 2], d["Ke_hat"][:, 2], d["tau"]
    touch = np.flatnonzero(F > 0.5)
    if not touch.size:
        return {"peak": float(F.max()), "touch": None}
    i0, ip = int(touch[0]), int(np.argmax(F))

    def after(mask):
        idx = np.flatnonzero(mask)
        return float((t[idx[0]] - t[i0]) * 1e3) if idx.size else None

    steps = np.abs(np.diff(tau, axis=0)).max(axis=1)[i0:ip]
    impact = float(F[i0:i0 + int(round(0.010 / (t[1] - t[0]))) + 1].max())
    return {"peak": float(F[ip]), "peak_after_ms": float((t[ip] - t[i0]) * 1e3), "impact": impact,
            "touch": float(t[i0]), "Ke_switch_ms": after(Ke >= Ke_switch),
            "switch_start_ms": after(Kd < Kd[0] - 1e-9),
            "switch_end_ms": after(np.abs(Kd - Kd_contact) < 1e-6),
            "Kf_at_peak": float(Kf[ip]), "error_at_touch_mm": float((x[i0] - x_d[i0]) * 1e3),
            "error_at_peak_mm": float((x[ip] - x_d[ip]) * 1e3), "tau4_at_peak": float(tau[ip, 3]),
            "rate_limited": float(np.mean(steps > 0.999)) if steps.size else 0.0}


def run(name: str, duration: float, seed: int, root: Path) -> dict:
    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.simulation import run_simulation

    scenario, controller, overrides = VARIANTS[name]
    config = load_run_config(scenario, overrides=overrides, controller=controller, seed=seed,
                             duration=duration)
    run_simulation(config, root / name, summary=False)
    return {"variant": name, **summarise(root / name, config.target_model.Ke_switch,
                                         config.target_model.Kd_contact[2])}


def _fmt(value, spec):
    return "n/a" if value is None else format(value, spec)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as root:
        for name in args.variants:  # one at a time: the machine is shared
            rows.append(run(name, args.duration, args.seed, Path(root)))
            r = rows[-1]
            print(f"{name:24s} peak {r['peak']:6.1f} N at +{_fmt(r.get('peak_after_ms'), '4.0f')}"
                  f" ms (first 10 ms: {_fmt(r.get('impact'), '5.1f')} N) | touch "
                  f"{_fmt(r['touch'], '.3f')} s | K^_e>=10 "
                  f"+{_fmt(r.get('Ke_switch_ms'), '.0f')} | switch "
                  f"+{_fmt(r.get('switch_start_ms'), '.0f')}.."
                  f"+{_fmt(r.get('switch_end_ms'), '.0f')}"
                  f" ms | K_f at peak {_fmt(r.get('Kf_at_peak'), '.3f')} | e touch/peak "
                  f"{_fmt(r.get('error_at_touch_mm'), '.2f')}/"
                  f"{_fmt(r.get('error_at_peak_mm'), '.2f')}"
                  f" mm | tau4 {_fmt(r.get('tau4_at_peak'), '.1f')} N m | rate-limited "
                  f"{_fmt(r.get('rate_limited'), '.2f')}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
