"""The run's log: every logged signal through one C++ ``Multiplexer`` into one ``VectorLogSink``.

One sink behind a ``Multiplexer`` (``log_signals`` -> ``log``) costs one publish event per
1 ms step where a sink per signal costs one each, and records the same values.
:meth:`RunLog.signals` gives the columns back by name, :meth:`RunLog.input_port` the live value
of one signal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import DiagramBuilder, InputPort, OutputPort
from pydrake.systems.primitives import Multiplexer, VectorLogSink


@dataclass
class RunLog:
    """The log of a run: ``mux`` (``Multiplexer``), ``sink`` (``VectorLogSink``), and each
    signal's columns in the sink's vector (``columns``) and input index (``index``)."""

    mux: Multiplexer
    sink: VectorLogSink
    columns: dict = field(default_factory=dict)   # name -> slice of the sink's vector
    index: dict = field(default_factory=dict)     # name -> input port index of the mux

    @property
    def widths(self) -> list[int]:
        return [cols.stop - cols.start for cols in self.columns.values()]

    def input_port(self, name: str) -> InputPort:
        """The Multiplexer's input of signal ``name`` (``Eval`` it in
        ``mux.GetMyContextFromRoot(root)``: the signal's value now)."""
        return self.mux.get_input_port(self.index[name])

    def signals(self, context) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(sample times (N,), {name: (N, width)}) of what the sink recorded (copies)."""
        log = self.sink.FindLog(context)
        rows = log.data().T
        return (np.array(log.sample_times()),
                {name: np.array(rows[:, cols]) for name, cols in self.columns.items()})


def AddRunLog(builder: DiagramBuilder, ports: dict[str, OutputPort], period: float) -> RunLog:
    """Logs every port of ``ports`` (name -> output port, in that column order) every
    ``period`` s through a ``Multiplexer`` named ``log_signals`` into a ``VectorLogSink``
    named ``log``."""
    names = list(ports)
    widths = [ports[name].size() for name in names]
    mux = builder.AddNamedSystem("log_signals", Multiplexer(widths))
    columns, index, start = {}, {}, 0
    for i, (name, width) in enumerate(zip(names, widths, strict=True)):
        builder.Connect(ports[name], mux.get_input_port(i))
        columns[name], index[name], start = slice(start, start + width), i, start + width
    sink = builder.AddNamedSystem("log", VectorLogSink(start, period))
    builder.Connect(mux.get_output_port(0), sink.get_input_port())
    return RunLog(mux, sink, columns, index)
