"""What the station's Python systems cost per 1 ms step (F/T sensor, tool kinematics, truth).

Run: ``python analysis/bench_station.py [--duration S] [--calls N]``. Prints

1. **in the loop**: the case1/c1 closed loop (as ``mfi-drake bench`` builds it) instrumented by
   :class:`mfi_drake.tools.bench.closed_loop.CallbackTimer`: per 1 ms step, the exclusive CPU time
   of each station
   system's callbacks (median, p99) and per callback (the plant outputs the systems read are
   evaluated first and charged to their own row, as in ``mfi-drake bench``);
2. **parts, at a contact state** (the end of that run): the median CPU time (this thread,
   ``time.thread_time_ns``, over ``--calls`` calls) of each system's whole callback called
   directly, and of the pieces it is made of: the ways to read the plant's abstract
   ``reaction_forces`` (``std::vector<SpatialForce>``, converted to a Python list of every
   joint's force) and ``contact_results``, the input Evals, the compiled kernels and the
   plant's own kinematics they replace.

Thread CPU time is not inflated by other processes on the shared cores, but the figures still
move by tens of percent from run to run; in the loop each callback costs more than called
hot in a tight loop (caches are cold after the plant's step).
"""

from __future__ import annotations

import argparse

from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector

from mfi_drake.robot import panda
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import build_run_diagram, initialize_context
from mfi_drake.station.station import TOOL_KINEMATICS_SIZE, station_plant
from mfi_drake.tools.bench.closed_loop import run_closed_loop
from mfi_drake.tools.bench.timer import CallbackTimer, median_us_per_call

STATION_SYSTEMS = ("ft_sensor", "tool_kinematics", "contact_truth", "plant outputs (C++)")


def in_the_loop(duration: float) -> None:
    config = load_run_config("case1", controller="c1", duration=duration)
    timer = CallbackTimer(config.scenario.station.plant.time_step)
    run_closed_loop(config, timer)
    systems = timer.per_system()
    print(f"in the loop: case1/c1, {duration:g} s, exclusive CPU per 1 ms step (us)")
    print(f"  {'system / callback':44s} {'median':>8s} {'p99':>8s} {'calls':>6s}")
    for name in STATION_SYSTEMS:
        if name not in systems:
            continue
        stat = systems[name]["per_step"]
        print(f"  {name:44s} {stat['median']:8.1f} {stat['p99']:8.1f} {stat['count']:6d}")
        for label, call in systems[name]["callbacks"].items():
            print(f"    {label:42s} {call['median']:8.1f} {call['p99']:8.1f} "
                  f"{call['count']:6d}")


def parts(calls: int) -> None:
    config = load_run_config("case1", controller="c1", duration=1.5)
    handles = build_run_diagram(config)
    context = initialize_context(handles, config)
    simulator = Simulator(handles.diagram, context)
    simulator.AdvanceTo(1.5)
    station = handles.station
    plant = station_plant(station)
    sensor = station.GetSubsystemByName("ft_sensor")
    sensor_context = sensor.GetMyContextFromRoot(context)
    kinematics = station.GetSubsystemByName("tool_kinematics")
    kinematics_context = kinematics.GetMyContextFromRoot(context)
    truth = station.GetSubsystemByName("contact_truth")
    truth_context = truth.GetMyContextFromRoot(context)
    reaction_port = sensor.GetInputPort("reaction_forces")
    rotation_port = sensor.GetInputPort("tool_rotation")
    samples_port = sensor.GetInputPort("random_samples")
    joint = int(plant.GetJointByName(panda.SENSOR_TOOL_JOINT).index())
    results = truth.get_input_port(0).Eval(truth_context)

    discrete = sensor.AllocateDiscreteVariables()

    def sensor_update():
        discrete.SetFrom(sensor_context.get_discrete_state())
        sensor._update(sensor_context, discrete)

    out18, out3 = BasicVector(TOOL_KINEMATICS_SIZE), BasicVector(3)

    rows = [
        ("ft_sensor update (whole, direct call)", sensor_update),
        ("  reaction_forces: port Eval (list of all)", lambda: reaction_port.Eval(sensor_context)),
        ("  reaction_forces: EvalAbstract only",
         lambda: reaction_port.EvalAbstract(sensor_context)),
        ("  reaction_forces: EvalAbstract.get_value",
         lambda: reaction_port.EvalAbstract(sensor_context).get_value()),
        ("  reaction_forces: Eval[joint].get_coeffs",
         lambda: reaction_port.Eval(sensor_context)[joint].get_coeffs()),
        ("  tool_rotation Eval (cached kinematics)", lambda: rotation_port.Eval(sensor_context)),
        ("  random_samples Eval (noise and faults)", lambda: samples_port.Eval(sensor_context)),
        ("  discrete_state.get_mutable_value", lambda: discrete.get_mutable_value(0)),
        ("tool_kinematics calc, serial chain (whole, direct call)",
         lambda: kinematics._calc(kinematics_context, out18)),
        ("  plant_state Eval", lambda: kinematics.get_input_port(0).Eval(kinematics_context)),
        ("contact_truth calc (whole, direct call)", lambda: truth._calc(truth_context, out3)),
        ("  contact_results Eval", lambda: truth.get_input_port(0).Eval(truth_context)),
        ("  hydroelastic_contact_info(0)", lambda: results.hydroelastic_contact_info(0)),
        ("  .contact_surface().id_M().get_value()",
         lambda: results.hydroelastic_contact_info(0).contact_surface().id_M().get_value()),
        ("  .F_Ac_W().translational()",
         lambda: results.hydroelastic_contact_info(0).F_Ac_W().translational()),
    ]
    print(f"\nparts at t = 1.5 s (in contact: {results.num_hydroelastic_contacts()} "
          f"hydroelastic contact(s)), median CPU per call over {calls} calls (us)")
    for label, function in rows:
        print(f"  {label:62s} {median_us_per_call(lambda _k, f=function: f(), calls):8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--calls", type=int, default=3000)
    args = parser.parse_args()
    in_the_loop(args.duration)
    parts(args.calls)


if __name__ == "__main__":
    main()
