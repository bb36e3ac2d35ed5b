"""c1 on the stiff surface (case2) with one step of actuation delay: what rides the torque-rate
limit, and what removes it.

    python analysis/delay_oscillation.py [--scenario case2] [--duration 2.0]

One 2 s run per row (a few seconds each), all with ``station.plant.actuation_delay_steps = 1``
unless the row says otherwise. Per row: the share of the settled steps (from 0.3 s after the
first contact) on which some joint's torque step is on the rate limit (the criterion of
tests/station/test_actuation_delay.py, < 1 %), the joints concerned, the 99th percentile of
joint 1's and joint 3's torque steps (N m per 1 ms sample), the rms of the true contact
force's sample-to-sample change along x and y (N: the lateral oscillation) and the normal
force over the last 0.2 s.

Rows: the default; no delay; no contact friction; the F/T sensor's first-order low-pass at
100 Hz (``station.sensor.cutoff_frequency``, every reader of F_ext sees it); and the same
low-pass applied only to the wrench the model-reaching law feeds through (eq. 30's
``J^T [F_ext; M_ext]``), the estimator, compensator and replanner reading the raw F_ext. The
last row monkeypatches the controller's update for the experiment only.
"""

from __future__ import annotations

import argparse
import math
from contextlib import contextmanager

import numpy as np

from mfi_drake.control.model_reaching import system as model_reaching
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation

DELAY = "scenario.station.plant.actuation_delay_steps=1"


class _Fixed:
    """An input port stand-in returning a fixed value (the filtered wrench)."""

    def __init__(self, value):
        self._value = value

    def Eval(self, context):  # Drake's name
        return self._value


@contextmanager
def feedthrough_lowpass(cutoff: float, period: float = 0.001):
    """The model-reaching law's torque computed with a first-order low-pass of [F_ext; M_ext]
    (the sensor module's discretisation), everything else as is."""
    alpha = period / (period + 1.0 / (2.0 * math.pi * cutoff))
    original = model_reaching.RobustModelReachingController._update

    def update(self, context, discrete_state):
        wrench = np.concatenate([self._F_ext_port.Eval(context), self._M_ext_port.Eval(context)])
        state = getattr(self, "_lowpass_state", None)
        if state is None:
            state = self._lowpass_state = wrench.copy()
        else:
            state += alpha * (wrench - state)
        ports = self._F_ext_port, self._M_ext_port
        self._F_ext_port, self._M_ext_port = _Fixed(state[:3].copy()), _Fixed(state[3:].copy())
        try:
            original(self, context, discrete_state)
        finally:
            self._F_ext_port, self._M_ext_port = ports

    model_reaching.RobustModelReachingController._update = update
    try:
        yield
    finally:
        model_reaching.RobustModelReachingController._update = original


def row(scenario: str, duration: float, overrides: list[str]) -> dict:
    config = load_run_config(scenario, None, overrides, controller="c1", duration=duration)
    log, run = run_simulation(config, summary=False)
    first = run["metrics"]["first_contact_time"]
    rate_step = config.model_reaching.tau_rate_max * config.model_reaching.period
    steps = np.abs(np.diff(log["tau"], axis=0))
    settled = log["t"][1:] >= first + 0.3
    on_limit = steps[settled] > 0.99 * rate_step
    lateral = np.diff(log["F_true"][1:][settled], axis=0)
    last = log["t"] > log["t"][-1] - 0.2
    return {"status": run["status"], "first_contact": first,
            "losses": run["metrics"]["contact_losses"],
            "on_limit_pct": 100.0 * float(np.mean(on_limit.any(axis=1))),
            "joints": [j + 1 for j in range(7) if on_limit[:, j].any()],
            "p99_j1": float(np.percentile(steps[settled][:, 0], 99)),
            "p99_j3": float(np.percentile(steps[settled][:, 2], 99)),
            "lateral_rms": np.sqrt(np.mean(lateral[:, :2] ** 2, axis=0)).tolist(),
            "F_last": float(np.mean(log["F_true"][last, 2]))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="case2")
    parser.add_argument("--duration", type=float, default=2.0)
    args = parser.parse_args()
    rows = [("default (one step of delay)", [DELAY], None),
            ("no delay", [], None),
            ("no contact friction", [DELAY, "scenario.station.surface.friction=0",
                                     "scenario.station.tool_contact.friction=0"], None),
            ("F/T low-pass 100 Hz", [DELAY, "scenario.station.sensor.cutoff_frequency=100"],
             None),
            ("law's feedthrough only, 100 Hz", [DELAY], 100.0)]
    print(f"{args.scenario}, c1, {args.duration:g} s; torque steps in N m per sample "
          f"(rate limit 1.0)")
    print(f"{'':32s} {'on limit':>8s} {'joints':>8s} {'p99 j1':>7s} {'p99 j3':>7s} "
          f"{'dF_x rms':>8s} {'dF_y rms':>8s} {'F_z last':>8s} losses")
    for name, overrides, cutoff in rows:
        if cutoff is None:
            r = row(args.scenario, args.duration, overrides)
        else:
            with feedthrough_lowpass(cutoff):
                r = row(args.scenario, args.duration, overrides)
        print(f"{name:32s} {r['on_limit_pct']:7.2f}% {str(r['joints']):>8s} "
              f"{r['p99_j1']:7.2f} {r['p99_j3']:7.2f} {r['lateral_rms'][0]:8.3f} "
              f"{r['lateral_rms'][1]:8.3f} {r['F_last']:8.2f} {r['losses']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
