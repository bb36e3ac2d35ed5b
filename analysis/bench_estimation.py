"""Per-step CPU cost of the estimator, the target model and the desired-trajectory source.

Prints median and p99 (microseconds, CPU time of the thread, ``time.thread_time``):

- **estimator** (:class:`~mfi_drake.control.estimator.RlsEnvironmentEstimator`):

  - ``callback``: its update callback alone (inputs fixed, the state written back each call),
  - ``eval``: ``EvalUniquePeriodicDiscreteUpdate`` (framework overhead included),
  - ``simulated``: the exclusive CPU time per 1 ms step of all its callbacks (update and output
    calcs, as ``mfi-drake bench`` charges them:
    :class:`mfi_drake.tools.bench.closed_loop.CallbackTimer`) in a
    Simulator where C++ sources play a varying contact signal and C++ loggers read every output,

  in contact (the RLS runs on 3 axes, inputs vary every call) and in free space (detector
  only);
- **target_model** (:class:`~mfi_drake.control.target_model.TargetModelScheduler`), simulated the
same
  way with ``Ke_hat`` crossing the switch threshold at 0.2 s (paper values, ``T_switch`` 1 s):
  per-step figures before the switch, during the transition and after it;
- **desired_trajectory** (:class:`~mfi_drake.control.trajectories.DesiredTrajectorySource`),
simulated
  on the paper's point-to-point motion and a force step, with loggers on its four outputs.

Usage: ``python analysis/bench_estimation.py [N]`` (default 20000 calls; the simulated runs take
N / 5 steps per phase). Nothing here asserts a time: on a shared machine the figures are noisy.
"""

import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from mfi_drake.control.estimator import (
    AddRlsEnvironmentEstimator,
    RlsConfig,
    RlsEnvironmentEstimator,
)
from mfi_drake.control.target_model import TargetModelScheduler
from mfi_drake.control.trajectories import (
    DesiredTrajectory,
    DesiredTrajectorySource,
    ForceProfileConfig,
    ForceStep,
    PointToPointConfig,
)
from mfi_drake.tools.bench.timer import CallbackTimer

DT = 0.001


def _inputs(num, in_contact, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(num) * DT
    d = 2e-3 + 1e-3 * np.sin(2 * np.pi * 1.5 * t)
    d_dot = 1e-3 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    position = np.stack([0.4 - d, -d, 0.3 - d], axis=1)
    velocity = -np.stack([d_dot] * 3, axis=1)
    force = (3000.0 * d + 20.0 * d_dot)[:, None] * np.ones(3) if in_contact else np.zeros(
        (num, 3))
    return position, velocity, force + rng.uniform(-0.2, 0.2, size=(num, 3))


def _stats(us) -> str:
    us = np.asarray(us, dtype=float)
    return f"median {np.median(us):7.2f} us, p99 {np.percentile(us, 99):7.2f} us"


def bench_callback(num, in_contact):
    """(callback us, eval us) per call of the estimator's update on fixed inputs."""
    clock = time.thread_time_ns
    est = RlsEnvironmentEstimator(RlsConfig(contact_samples_on=1))
    ctx = est.CreateDefaultContext()
    ports = [est.GetInputPort(n) for n in ("tool_position", "tool_velocity", "F_ext")]
    position, velocity, force = _inputs(num, in_contact)
    values = est.AllocateDiscreteVariables()
    callback_ns, eval_ns = np.empty(num), np.empty(num)
    for k in range(num):
        for port, rows in zip(ports, (position, velocity, force), strict=True):
            port.FixValue(ctx, rows[k])
        values.SetFrom(ctx.get_discrete_state())  # what the framework does before the call
        t0 = clock()
        est._update(ctx, values)  # the callback the periodic event runs
        callback_ns[k] = clock() - t0
        t0 = clock()
        result = est.EvalUniquePeriodicDiscreteUpdate(ctx)
        eval_ns[k] = clock() - t0
        ctx.get_mutable_discrete_state().SetFrom(result)
    assert est.is_in_contact(ctx) == in_contact
    return callback_ns * 1e-3, eval_ns * 1e-3


def _signal_source(builder, times, rows):
    """A C++ TrajectorySource playing ``rows`` (first-order hold)."""
    trajectory = PiecewisePolynomial.FirstOrderHold(times, np.asarray(rows, float).T)
    return builder.AddSystem(TrajectorySource(trajectory))


def _log_all_outputs(builder, system):
    for i in range(system.num_output_ports()):
        port = system.get_output_port(i)
        logger = builder.AddSystem(VectorLogSink(port.size(), DT))
        builder.Connect(port, logger.get_input_port())


def _simulate_timed(make_system, connect_inputs, num_steps):
    """Builds ``make_system()`` with its callbacks timed, wires its inputs with
    ``connect_inputs(builder, system)``, logs all its outputs, simulates ``num_steps`` steps;
    returns the per-step exclusive CPU (us) as an array indexed by step."""
    timer = CallbackTimer(DT)
    builder = DiagramBuilder()
    with timer.patch(_CLASSES):
        system = make_system(builder)
    connect_inputs(builder, system)
    _log_all_outputs(builder, system)
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    simulator.AdvanceTo((num_steps - 0.5) * DT)
    per_step = timer.per_system()[system.get_name()]["per_step_ns"]
    return np.array([per_step.get(k, 0) for k in range(num_steps)], dtype=float) * 1e-3


_CLASSES = (RlsEnvironmentEstimator, TargetModelScheduler, DesiredTrajectorySource)


def bench_estimator_simulated(num_steps, in_contact):
    position, velocity, force = _inputs(num_steps + 1, in_contact)
    times = np.arange(num_steps + 1) * DT

    def connect(builder, est):
        for name, rows in (("tool_position", position), ("tool_velocity", velocity),
                           ("F_ext", force)):
            source = _signal_source(builder, times, rows)
            builder.Connect(source.get_output_port(), est.GetInputPort(name))

    us = _simulate_timed(lambda builder: AddRlsEnvironmentEstimator(builder, RlsConfig()),
                         connect, num_steps)
    return us[50:]  # past the latch window


def bench_target_model_simulated(num_steps_per_phase):
    """Per-step us before the switch (0.2 s), during the 1 s transition, after it."""
    free = max(200, num_steps_per_phase)
    total = free + 1000 + num_steps_per_phase
    times = np.array([0.0, free * DT, (free + 1) * DT, (total + 1) * DT])
    Ke = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 2000.0], [0, 0, 2000.0]])
    contact = np.array([[0.0], [0.0], [1.0], [1.0]])

    def make(builder):
        return builder.AddNamedSystem("target_model", TargetModelScheduler())

    def connect(builder, scheduler):
        builder.Connect(_signal_source(builder, times, Ke).get_output_port(),
                        scheduler.GetInputPort("Ke_hat"))
        builder.Connect(_signal_source(builder, times, contact).get_output_port(),
                        scheduler.GetInputPort("in_contact"))

    us = _simulate_timed(make, connect, total)
    return {"before the switch": us[10:free], "switching": us[free + 2:free + 1000],
            "after the switch": us[free + 1002:]}


def bench_trajectory_simulated(num_steps):
    trajectory = DesiredTrajectory(
        PointToPointConfig(waypoints=[[0.5, 0.0, 0.3], [0.5, 0.0, 0.2]]),
        ForceProfileConfig(z=[ForceStep(0.5, 5.0, 0.5)]))

    def make(builder):
        return builder.AddNamedSystem("desired_trajectory", DesiredTrajectorySource(trajectory))

    return _simulate_timed(make, lambda builder, system: None, num_steps)[1:]


def main():
    num = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    steps = max(num // 5, 500)
    print("estimator (RlsEnvironmentEstimator), per call / per 1 ms step:")
    for in_contact in (True, False):
        label = "in contact (RLS x3)" if in_contact else "free space         "
        callback_us, eval_us = bench_callback(num, in_contact)
        print(f"  {label}  callback : {_stats(callback_us)}  ({num} calls)")
        print(f"  {label}  eval     : {_stats(eval_us)}")
        sim_us = bench_estimator_simulated(steps, in_contact)
        print(f"  {label}  simulated: {_stats(sim_us)}  ({sim_us.size} steps, exclusive CPU)")
    print("target_model (TargetModelScheduler), simulated, exclusive CPU per 1 ms step:")
    for phase, us in bench_target_model_simulated(steps).items():
        print(f"  {phase:18s}  {_stats(us)}  ({us.size} steps)")
    us = bench_trajectory_simulated(steps)
    print("desired_trajectory (DesiredTrajectorySource), simulated, exclusive CPU per step:")
    print(f"  all four outputs logged  {_stats(us)}  ({us.size} steps)")


if __name__ == "__main__":
    main()
