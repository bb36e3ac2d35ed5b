"""Per-step cost of the RLS environment estimator's periodic discrete update.

Prints median and p99 (microseconds) over N calls of

- ``callback``: the estimator's update callback alone (ports evaluated from fixed values),
- ``eval``: ``EvalUniquePeriodicDiscreteUpdate`` on a context whose state was just changed
  (framework overhead included),
- ``simulator``: wall time per 1 ms step of a Simulator advancing a Diagram of constant
  sources and the estimator (everything a simulation pays for the estimator),

in contact (the RLS runs on 3 axes, inputs vary every call) and out of contact (detector
only). Usage: ``python analysis/bench_estimation.py [N]`` (default 20000).
"""

import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from mfi_drake.estimation import AddRlsEnvironmentEstimator, RlsConfig, RlsEnvironmentEstimator


def _inputs(num, in_contact, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(num) * 1e-3
    d = 2e-3 + 1e-3 * np.sin(2 * np.pi * 1.5 * t)
    d_dot = 1e-3 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    position = np.stack([0.4 - d, -d, 0.3 - d], axis=1)
    velocity = -np.stack([d_dot] * 3, axis=1)
    force = (3000.0 * d + 20.0 * d_dot)[:, None] * np.ones(3) if in_contact else np.zeros(
        (num, 3))
    return position, velocity, force + rng.uniform(-0.2, 0.2, size=(num, 3))


def bench(num, in_contact):
    est = RlsEnvironmentEstimator(RlsConfig(contact_samples_on=1))
    ctx = est.CreateDefaultContext()
    ports = [est.GetInputPort(n) for n in ("tool_position", "tool_velocity", "F_ext")]
    position, velocity, force = _inputs(num, in_contact)
    values = est.AllocateDiscreteVariables()
    callback_ns, eval_ns = np.empty(num), np.empty(num)
    for k in range(num):
        for port, rows in zip(ports, (position, velocity, force), strict=True):
            port.FixValue(ctx, rows[k])
        t0 = time.perf_counter_ns()
        est._update(ctx, values)  # the callback the periodic event runs
        callback_ns[k] = time.perf_counter_ns() - t0
        t0 = time.perf_counter_ns()
        result = est.EvalUniquePeriodicDiscreteUpdate(ctx)
        eval_ns[k] = time.perf_counter_ns() - t0
        ctx.SetDiscreteState(result.get_vector(0).get_value().copy())
    assert est.is_in_contact(ctx) == in_contact
    return callback_ns * 1e-3, eval_ns * 1e-3


def bench_simulator(num, in_contact, repeats=5):
    """Per-step wall time (us) of Simulator.AdvanceTo over ``num`` steps, ``repeats`` times."""
    builder = DiagramBuilder()
    est = AddRlsEnvironmentEstimator(builder, RlsConfig())
    values = {"tool_position": [0.4, 0.0, 0.298], "tool_velocity": [0.0, 0.0, -0.001],
              "F_ext": [0.1, -0.1, 6.0] if in_contact else [0.1, -0.1, 0.1]}
    for name, value in values.items():
        source = builder.AddSystem(ConstantVectorSource(np.array(value)))
        builder.Connect(source.get_output_port(), est.GetInputPort(name))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.1)  # past the latch window
    per_step = []
    for _ in range(repeats):
        t_start = simulator.get_context().get_time()
        t0 = time.perf_counter_ns()
        simulator.AdvanceTo(t_start + num * 1e-3)
        per_step.append((time.perf_counter_ns() - t0) * 1e-3 / num)
    return np.array(per_step)


def main():
    num = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    for in_contact in (True, False):
        callback_us, eval_us = bench(num, in_contact)
        label = "in contact (RLS x3)" if in_contact else "free space        "
        for name, us in (("callback", callback_us), ("eval    ", eval_us)):
            print(f"{label}  {name}: median {np.median(us):6.2f} us, "
                  f"p99 {np.percentile(us, 99):6.2f} us over {num} calls")
        sim_us = bench_simulator(num // 5, in_contact)
        print(f"{label}  simulator: median {np.median(sim_us):6.2f} us per step "
              f"(5 runs of {num // 5} steps)")


if __name__ == "__main__":
    main()
