"""Per-call and per-step cost of the unified controller's systems (medians over many calls).

Run: ``python analysis/bench_controller.py [--calls N] [--steps N]``.

1. Per call, on the system's own context with fixed inputs: one input is changed in place by a
   tiny amount before every call so no cached result is reused (the cost of that change is
   measured separately and subtracted). "torque law alone" is eq. (30) with the shared motion
   evaluation cached (as in a diagram, where the compensator has asked for the errors first).
2. Per 1 ms step in a closed loop (plant + controller + compensator + scheduler + loggers on
   s and z, free space): the exclusive time of the controller's and the
   compensator's callbacks per step, charged as ``mfi-drake bench`` charges them
   (:class:`mfi_drake.tools.bench.closed_loop.CallbackTimer`), and the whole step.

Times are CPU time of the calling thread, which other processes on the machine inflate less
than wall time (on a shared VM they still vary by tens of percent from run to run; compare
figures of one run).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from mfi_drake.control.compensator import DynamicCompensator
from mfi_drake.control.model_reaching import ModelReachingConfig, RobustModelReachingController
from mfi_drake.control.target_model import TargetModelScheduler
from mfi_drake.control.unified import ConnectCompensatorLoop
from mfi_drake.robot import panda
from mfi_drake.tools.bench.timer import median_us_per_call


class _Perturber:
    """Changes a fixed input in place (which invalidates everything that depends on it)."""

    def __init__(self, port, context, value):
        self._fixed = port.FixValue(context, np.asarray(value, float))
        self._base = float(value[0])

    def __call__(self, k):
        vector = self._fixed.GetMutableData().get_mutable_value()
        vector.SetAtIndex(0, self._base + 1e-9 * (k % 7))


def _fix_cost(perturb, calls):
    return median_us_per_call(perturb, calls)


def bench_scheduler(calls: int) -> dict[str, float]:
    system = TargetModelScheduler()
    context = system.CreateDefaultContext()
    ke_port = system.GetInputPort("Ke_hat")
    system.GetInputPort("in_contact").FixValue(context, [1.0])
    perturb = _Perturber(ke_port, context, np.array([20.0, 0.0, 20.0]))
    outputs = [system.GetOutputPort(n) for n in ("Md", "Dd", "Kd", "Kf")]

    def update(k):
        perturb(k)
        system.EvalUniquePeriodicDiscreteUpdate(context)

    def outs(k):
        perturb(k)
        context.SetDiscreteState(0, [0.5 + 1e-9 * (k % 7), 1.0])
        for port in outputs:
            port.Eval(context)

    fix = _fix_cost(perturb, calls)
    set_state = median_us_per_call(
        lambda k: context.SetDiscreteState(0, [0.5 + 1e-9 * (k % 7), 1.0]), calls)
    return {"scheduler update": median_us_per_call(update, calls) - fix,
            "scheduler outputs Md,Dd,Kd,Kf": median_us_per_call(outs, calls) - fix - set_state}


def bench_compensator(calls: int) -> dict[str, float]:
    system = DynamicCompensator()
    context = system.CreateDefaultContext()
    rng = np.random.default_rng(0)
    for name in ("e_pr", "e_pr_dot", "e_fr"):
        system.GetInputPort(name).FixValue(context, 0.01 * rng.normal(size=6))
    for name, value in (("Md", [1, 1, 1, .01, .01, .01]), ("Dd", [34.6] * 3 + [.14] * 3),
                        ("Kd", [300, 300, 50, .5, .5, .5]), ("Kf", [0, 0, -.5, 0, 0, 0])):
        system.GetInputPort(name).FixValue(context, np.asarray(value, float))
    perturb = _Perturber(system.GetInputPort("e_pr"), context, 0.01 * rng.normal(size=6))
    z_dot = system.GetOutputPort("z_dot")

    def update(k):
        perturb(k)
        system.EvalUniquePeriodicDiscreteUpdate(context)

    def rate(k):
        perturb(k)
        z_dot.Eval(context)

    fix = _fix_cost(perturb, calls)
    return {"compensator update": median_us_per_call(update, calls) - fix,
            "compensator z_dot output": median_us_per_call(rate, calls) - fix}


def bench_controller(calls: int, **overrides) -> dict[str, float]:
    config = ModelReachingConfig(**overrides)
    system = RobustModelReachingController(config)
    context = system.CreateDefaultContext()
    rng = np.random.default_rng(1)
    x = np.concatenate([panda.Q_HOME + 0.05 * rng.normal(size=7), 0.2 * rng.normal(size=7)])
    for name, size in (("x_r", 3), ("xd_r", 3), ("xdd_r", 3), ("F_r", 3), ("F_ext", 3),
                       ("M_ext", 3), ("z", 6), ("z_dot", 6)):
        system.GetInputPort(name).FixValue(context, 0.01 * rng.normal(size=size))
    system.GetInputPort("x_r").FixValue(context, [0.3, 0.0, 0.45])
    perturb = _Perturber(system.GetInputPort("state"), context, x)
    outputs = [system.GetOutputPort(n) for n in ("errors", "s")]

    def update(k):
        perturb(k)
        system.EvalUniquePeriodicDiscreteUpdate(context)

    def torque_law(k):
        perturb(k)
        outputs[0].Eval(context)
        start = time.thread_time_ns()
        system.compute_torque(context)
        law_samples.append(time.thread_time_ns() - start)

    def errors(k):
        perturb(k)
        for port in outputs:
            port.Eval(context)

    law_samples = []
    median_us_per_call(torque_law, calls, batch=1)
    fix = _fix_cost(perturb, calls)
    tag = ", ".join(["compiled"] + [f"{k}={v}" for k, v in overrides.items()])
    return {f"controller update [{tag}]": median_us_per_call(update, calls) - fix,
            f"controller torque law alone (motion cached) [{tag}]":
                statistics.median(law_samples) / 1e3,
            f"controller outputs errors,s [{tag}]": median_us_per_call(errors, calls) - fix}


def bench_closed_loop(steps: int) -> dict[str, float]:
    """Per-step exclusive time of the controller and compensator callbacks, and the step."""
    from mfi_drake.tools.bench.timer import CallbackTimer

    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(time_step=0.001))
    panda.AddPanda(plant, "G")
    plant.Finalize()
    timer = CallbackTimer(0.001)
    with timer.patch([RobustModelReachingController, DynamicCompensator]):
        controller = builder.AddNamedSystem("controller", RobustModelReachingController(
            ModelReachingConfig(controller_model="G")))
        compensator = builder.AddNamedSystem("compensator", DynamicCompensator())
    scheduler = builder.AddSystem(TargetModelScheduler())

    def constant(value, port):
        source = builder.AddSystem(ConstantVectorSource(np.asarray(value, float)))
        builder.Connect(source.get_output_port(), port)

    builder.Connect(plant.get_state_output_port(), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("tau"), plant.get_actuation_input_port())
    constant([0.32, 0.0, 0.45], controller.GetInputPort("x_r"))
    for name in ("xd_r", "xdd_r", "F_r", "F_ext", "M_ext"):
        constant(np.zeros(3), controller.GetInputPort(name))
    ConnectCompensatorLoop(builder, controller, compensator, scheduler)
    constant(np.zeros(3), scheduler.GetInputPort("Ke_hat"))
    constant([0.0], scheduler.GetInputPort("in_contact"))
    for port in (controller.GetOutputPort("s"), compensator.GetOutputPort("z")):
        builder.Connect(port, builder.AddSystem(VectorLogSink(6, 0.001)).get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant.SetPositions(plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()),
                       panda.Q_HOME)
    simulator.Initialize()
    simulator.AdvanceTo(0.05)  # warm up (first calls, compiled code loaded)
    timer.records.clear()

    def step(k):
        simulator.AdvanceTo(0.05 + (k + 1) * 0.001)

    whole = median_us_per_call(step, steps, batch=1)
    per_step = defaultdict(int)
    for system in (controller, compensator):
        for samples in timer.records[system].values():
            for step_index, ns in samples:
                per_step[step_index] += ns
    tag = "compiled"
    return {f"closed loop: controller + compensator callbacks per step [{tag}]":
                statistics.median(per_step.values()) / 1e3,
            f"closed loop: whole step, timed callbacks included [{tag}]": whole}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    results = {}
    results.update(bench_scheduler(args.calls))
    results.update(bench_compensator(args.calls))
    results.update(bench_controller(args.calls))
    results.update(bench_controller(args.calls, jdot_correction=False))
    results.update(bench_controller(args.calls, friction_compensation=True))
    results.update(bench_closed_loop(args.steps))
    width = max(len(k) for k in results)
    print(f"median per call over {args.calls} calls, per step over {args.steps} steps "
          "(microseconds, thread CPU):")
    for name, value in results.items():
        print(f"  {name:<{width}}  {value:8.1f}")
    key = "closed loop: controller + compensator callbacks per step [compiled]"
    print(f"  controller step in the loop (compensator + torque law): {results[key]:.1f} us "
          "(target <= 50)")


if __name__ == "__main__":
    main()
