"""Where the LCM lock-step run and the directly wired simulation part: case1.

    python analysis/lockstep_timing.py [--duration 1.2] [--controller c1]

Prints, for the tool position of the simulated driver's plant against the wired run's:

1. the lock-step (:func:`mfi_drake.hardware.run.run_lockstep`) against the wired run as
   configured (no actuation delay) and with ``station.plant.actuation_delay_steps = 1``;
2. an *aligned* lock-step that removes by hand the three one-sample timing differences
   left against the delayed wired run, then the first sample at which the two plants'
   states differ at all, and which controller signal differs first:

   - the driver is stepped before the controller in each tick, so that the controller's
     update at ``t_(k-1)`` reads the status of ``x_k``, as the wired controller does (in the
     wired run the plant's step is an unrestricted update, which Drake runs before the
     discrete updates of the same instant);
   - the F/T message carries the sensor sample of one step before (the wired controller
     reads the sensor's state before the sensor's own update of that instant), rotated into
     the tool frame at the current pose;
   - no gravity hop: the interface sends the controller's whole torque and the driver adds
     no gravity (the real path subtracts ``G^(q)`` at the status q and libfranka adds
     ``G(q)`` at the robot's q one step later).

The aligned run monkeypatches two classes of :mod:`mfi_drake.hardware.driver` for the
experiment only; nothing here changes the package.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from drake import lcmt_force_torque
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator

import mfi_drake.hardware.driver as driver_module
from mfi_drake.hardware.config import HardwareConfig
from mfi_drake.hardware.run import LockstepClock, build_hardware_run, latch_messages, run_lockstep
from mfi_drake.robot import panda
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import RunHandles, collect_log, initialize_context, run_simulation

OVERRIDES = ["model_reaching.controller_model=G"]


def config_of(duration: float, delay: int = 0, controller: str = "c1"):
    extra = [f"scenario.station.plant.actuation_delay_steps={delay}"] if delay else []
    return load_run_config("case1", None, OVERRIDES + extra, controller=controller,
                           duration=duration)


def aligned_lockstep(config, duration: float):
    """The lock-step with the three timing differences removed (module docstring)."""
    history = {}

    def older_sensor_sample(self, context, output):
        k = int(round(context.get_time() / 1e-3))
        history.setdefault(k, (self._F.Eval(context).copy(), self._M.Eval(context).copy()))
        F, M = history.get(k - 1, history[k])
        raw = driver_module.wrench_to_sensor_message(F, M, self._R.Eval(context), self._weight,
                                                     self._p_OC_T, panda.P_TOOL_TIP)
        message = lcmt_force_torque()
        message.timestamp = k * 1000
        message.fx, message.fy, message.fz, message.tx, message.ty, message.tz = (
            float(v) for v in raw)
        output.set_value(message)

    def torque_without_gravity(self, context, output):
        x = self._state.Eval(context)
        if self.freshness(context) == "fresh":
            output.SetFromVector(self._torque.Eval(context))
        else:  # the fallback as before: hold gravity, damp
            output.SetFromVector(driver_module.gravity_torque(self._plant, self._scratch,
                                                              x[:7])
                                 - driver_module.FALLBACK_DAMPING * x[7:])

    saved = (driver_module.SensorMessageSource._calc, driver_module.LibfrankaTorque._calc)
    driver_module.SensorMessageSource._calc = older_sensor_sample
    driver_module.LibfrankaTorque._calc = torque_without_gravity
    try:
        hardware = HardwareConfig(tare_duration=0.0, ft_cutoff_frequency=0.0,
                                  command_includes_gravity=True)
        lcm, clock = DrakeLcm("memq://"), LockstepClock()
        handles = build_hardware_run(config, hardware, lcm, clock)
        driver = driver_module.MakeSimulatedDriver(
            config, HardwareConfig(tare_duration=0.0, ft_cutoff_frequency=0.0), lcm, math.inf)
        driver_context = initialize_context(RunHandles(driver.diagram, driver.station, None),
                                            config)
        driver_sim = Simulator(driver.diagram, driver_context)
        driver_sim.Initialize()
        context = handles.diagram.CreateDefaultContext()
        simulator = Simulator(handles.diagram, context)
        latch_messages(lcm, handles, context)
        simulator.Initialize()
        for k in range(1, int(round(duration / hardware.period)) + 1):
            t = k * hardware.period
            clock.now = t
            driver_sim.AdvanceTo(t)              # the driver first: x_k on the bus
            latch_messages(lcm, handles, context)
            simulator.AdvanceTo(t)               # the update at t_(k-1) reads x_k
        return collect_log(handles, context), driver_module.driver_log(driver, driver_context)
    finally:
        driver_module.SensorMessageSource._calc, driver_module.LibfrankaTorque._calc = saved


def first_difference(a: np.ndarray, b: np.ndarray) -> tuple[int | None, float]:
    n = min(len(a), len(b))
    diff = np.abs(np.asarray(a[:n]) - np.asarray(b[:n])).reshape(n, -1).max(axis=1)
    nonzero = np.nonzero(diff > 0)[0]
    return (int(nonzero[0]) if nonzero.size else None), diff


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1.2)
    parser.add_argument("--controller", default="c1",
                        help="c2 has no replanner (the one timing difference left)")
    args = parser.parse_args()
    duration, controller = args.duration, args.controller
    wired = {delay: run_simulation(config_of(duration, delay, controller), summary=False)[0]
             for delay in (0, 1)}
    result = run_lockstep(config_of(duration, 0, controller),
                          HardwareConfig(tare_duration=0.0, ft_cutoff_frequency=0.0),
                          duration, driver_expire_sec=math.inf)
    x_lcm = result.driver_log["x"]
    for delay, log in wired.items():
        n = min(len(log["x"]), len(x_lcm))
        dx = np.abs(log["x"][:n] - x_lcm[:n]).max(axis=1)
        print(f"lock-step vs wired (actuation_delay_steps={delay}): max |dx| "
              f"{dx.max() * 1e3:.3f} mm at t = {log['t'][dx.argmax()]:.3f} s")
    controller_log, plant_log = aligned_lockstep(config_of(duration, 0, controller), duration)
    reference = wired[1]
    state = np.hstack([reference["q"], reference["v"]])
    k, diff = first_difference(plant_log["state"], state)
    n = min(len(plant_log["x"]), len(reference["x"]))
    dx = np.abs(plant_log["x"][:n] - reference["x"][:n]).max(axis=1)
    print(f"aligned lock-step vs wired (delay 1): max |dx| {dx.max():.2e} m; plant "
          f"states bit-identical through t = {(k - 1) * 1e-3 if k else duration:.3f} s")
    checkpoints = [t for t in (0.01, 0.1, 0.5, 0.8, 0.85, 0.9, 1.0, 1.2, 2.0) if t <= duration]
    print("  max |state difference| up to t: " + ", ".join(
        f"{t:g} s {diff[:int(round(t / 1e-3)) + 1].max():.1e}" for t in checkpoints))
    if k is not None:
        print(f"  first state difference at t = {k * 1e-3:.3f} s: {diff[k]:.2e}; then "
              + ", ".join(f"{diff[j]:.1e}" for j in range(k + 1, min(k + 6, len(diff)))))
        for name in ("x_r", "F_r", "z", "tau"):
            if np.all(np.isnan(reference[name])):
                continue
            j, d = first_difference(controller_log[name], reference[name])
            if j is not None:
                print(f"  controller {name}: first differs in the log at t = {j * 1e-3:.3f} s "
                      f"by {d[j]:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
