"""Where the closed loop's step goes: the plain loop's mean step split into the plant step
(the replay floor), each Python system, the plant outputs they read, the C++ -> Python dispatch
of every callback, the logging and the Simulator's rest, summing to the measured total (the
parts: docs/design/speed.md)."""

from __future__ import annotations

import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Multiplexer,
    VectorLogSink,
    ZeroOrderHold,
)

PERIOD = 0.001
PARTS = ("plant step (replay floor, C++)", "plant outputs read by Python (C++)",
         "Python dispatch (C++ -> Python, outside the callbacks)", "logging (C++)",
         "Simulator and framework (rest)")


class _TrivialOutput(LeafSystem):
    """One 3-vector output that depends on time (recomputed every step), a trivial body."""

    def __init__(self):
        super().__init__()
        self._value = np.zeros(3)
        self.DeclareVectorOutputPort("y", 3, self._calc,
                                     prerequisites_of_calc={self.time_ticket()})

    def _calc(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._value)


def _cpu_per_step_us(builder_fn, steps: int) -> float:
    builder = DiagramBuilder()
    builder_fn(builder)
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    simulator.AdvanceTo(0.05)
    start = time.thread_time()
    simulator.AdvanceTo(0.05 + steps * PERIOD)
    return 1e6 * (time.thread_time() - start) / steps


def _clock_system(builder):
    """A C++ periodic update at 1 ms, so that the Simulator steps at 1 ms in every variant."""
    source = builder.AddSystem(ConstantVectorSource([0.0]))
    hold = builder.AddSystem(ZeroOrderHold(PERIOD, 1))
    builder.Connect(source.get_output_port(), hold.get_input_port())


def python_dispatch_us(steps: int = 3000, outputs: int = 10) -> float:
    """Per-call CPU cost (us) of a Python output callback evaluated from C++, its trivial body
    included: ``outputs`` such outputs read by C++ loggers every 1 ms, against the same
    diagram with C++ constant sources in their place, per output and step."""

    def python(builder):
        _clock_system(builder)
        for _ in range(outputs):
            system = builder.AddSystem(_TrivialOutput())
            sink = builder.AddSystem(VectorLogSink(3, PERIOD))
            builder.Connect(system.get_output_port(), sink.get_input_port())

    def cpp(builder):
        _clock_system(builder)
        for _ in range(outputs):
            system = builder.AddSystem(ConstantVectorSource(np.zeros(3)))
            sink = builder.AddSystem(VectorLogSink(3, PERIOD))
            builder.Connect(system.get_output_port(), sink.get_input_port())

    return max(_cpu_per_step_us(python, steps) - _cpu_per_step_us(cpp, steps), 0.0) / outputs


def logging_us_per_step(widths, steps: int = 3000) -> float:
    """CPU cost (us) per 1 ms step of a ``Multiplexer(widths)`` + ``VectorLogSink`` reading
    constant C++ sources, against the sources alone."""

    def sources(builder):
        _clock_system(builder)
        return [builder.AddSystem(ConstantVectorSource(np.zeros(w))) for w in widths]

    def logged(builder):
        ports = sources(builder)
        mux = builder.AddSystem(Multiplexer(list(widths)))
        for i, source in enumerate(ports):
            builder.Connect(source.get_output_port(), mux.get_input_port(i))
        sink = builder.AddSystem(VectorLogSink(int(sum(widths)), PERIOD))
        builder.Connect(mux.get_output_port(0), sink.get_input_port())

    return max(_cpu_per_step_us(logged, steps) - _cpu_per_step_us(sources, steps), 0.0)


def step_breakdown(total_us: float, replay_floor_us: float, python_systems_us: dict,
                   plant_outputs_us: float, callbacks_per_step: float, dispatch_us: float,
                   logging_us: float) -> dict:
    """``{"parts": {name: us}, "python_systems": {name: us}, "total": us, ...}``: the parts sum
    to ``total_us`` (the last, the Simulator and framework, is what the others leave)."""
    parts = {PARTS[0]: replay_floor_us, PARTS[1]: plant_outputs_us,
             PARTS[2]: callbacks_per_step * dispatch_us, PARTS[3]: logging_us}
    python_total = float(sum(python_systems_us.values()))
    parts[PARTS[4]] = total_us - python_total - sum(parts.values())
    return {"parts": parts, "python_systems": dict(python_systems_us),
            "python_systems_total": python_total, "callbacks_per_step": callbacks_per_step,
            "dispatch_us_per_call": dispatch_us, "total": total_us}


def format_breakdown(breakdown: dict) -> list[str]:
    """The table lines of :func:`step_breakdown`'s result."""
    total = breakdown["total"]
    lines = ["closed loop, mean CPU per 1 ms step, by part (sums to the measured total):"]

    def row(name, value):
        lines.append(f"  {name:<58}{value:8.1f} us {100 * value / total:5.1f} %")

    parts = breakdown["parts"]
    row(PARTS[0], parts[PARTS[0]])
    for name, value in sorted(breakdown["python_systems"].items(), key=lambda kv: -kv[1]):
        row(f"Python: {name}", value)
    for name in PARTS[1:]:
        label = name
        if name == PARTS[2]:
            label = (f"Python dispatch: {breakdown['callbacks_per_step']:.1f} calls x "
                     f"{breakdown['dispatch_us_per_call']:.1f} us")
        row(label, parts[name])
    row("total (measured, plain run)", total)
    if parts[PARTS[4]] < 0:  # the parts come from three runs: the load changed between them
        lines.append("  (the rest is negative: the plain run, the replay floor and the "
                     "instrumented run saw different loads; read the interleaved ratio)")
    return lines
