"""Exclusive time per callback of the Python systems of a run, and the statistics of
``mfi-drake bench`` (CPU time of the simulating thread)."""

import math
import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

__all__ = ["PLANT_OUTPUTS", "CallbackTimer", "loop_figures", "median_us_per_call",
           "python_leaf_classes", "summary_us"]

#: Pseudo-system of the per-system table: the plant's outputs read by Python systems (C++).
PLANT_OUTPUTS = "plant outputs (C++)"
_DECLARE_METHODS = (
    "DeclareVectorOutputPort", "DeclareAbstractOutputPort",
    "DeclarePeriodicDiscreteUpdateEvent", "DeclarePeriodicUnrestrictedUpdateEvent",
    "DeclarePeriodicPublishEvent", "DeclareInitializationDiscreteUpdateEvent",
    "DeclareInitializationUnrestrictedUpdateEvent", "DeclareInitializationPublishEvent",
    "DeclarePerStepDiscreteUpdateEvent", "DeclarePerStepUnrestrictedUpdateEvent",
    "DeclarePerStepPublishEvent", "DeclareForcedDiscreteUpdateEvent",
    "DeclareForcedUnrestrictedUpdateEvent", "DeclareForcedPublishEvent",
)


def summary_us(samples_ns) -> dict:
    """``{"median", "p99", "mean", "count"}`` in microseconds of samples given in nanoseconds."""
    values = np.asarray(samples_ns, dtype=float) / 1e3
    if values.size == 0:
        return {"median": math.nan, "p99": math.nan, "mean": math.nan, "count": 0}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)),
            "mean": float(values.mean()), "count": int(values.size)}


def loop_figures(wall: float, cpu: float, simulated: float, steps: int) -> dict:
    """Wall and CPU (this thread) time of a loop, per step, and its real-time factors."""
    return {"wall_s": wall, "cpu_s": cpu, "simulated_s": simulated,
            "real_time_factor": simulated / wall, "real_time_factor_cpu": simulated / cpu,
            "per_step_us": 1e6 * wall / steps, "per_step_cpu_us": 1e6 * cpu / steps,
            "steps": steps}


def median_us_per_call(function, calls: int, batch: int = 10) -> float:
    """Median per-call CPU time of this thread (us) of ``function(k)``, ``k = 0 .. calls-1``,
    timed in batches of ``batch`` calls (the clock's own cost spread over a batch)."""
    samples = []
    for start_k in range(0, calls, batch):
        start = time.thread_time_ns()
        for k in range(start_k, min(start_k + batch, calls)):
            function(k)
        samples.append((time.thread_time_ns() - start) / (min(start_k + batch, calls) - start_k))
    return float(np.median(samples)) / 1e3


class CallbackTimer:
    """Exclusive CPU time of every callback of the Python LeafSystems built under
    :meth:`patch`: ``records[system][callback]`` lists ``(step, ns)``, ``step`` the 1 ms step
    of the context time, ``ns`` the callback's time less the instrumented callbacks it
    triggered and the clock's own cost. Instrumentation only, no simulation state."""

    def __init__(self, period: float = 0.001, clock=time.thread_time_ns):
        self._period = period
        self._clock = clock
        self._stack: list[int] = []
        self.records: dict = defaultdict(lambda: defaultdict(list))
        self.clock_overhead_ns = self._calibrate()
        self._prefetch = None
        self._last_step = None

    def attach_plant(self, plant, plant_context, contact_results: bool = True) -> None:
        """Evaluates the plant outputs the Python systems read (the reaction forces; the
        contact results when ``F_true`` is logged) at the start of every step and charges them
        to ``PLANT_OUTPUTS``, not to whichever Python system asks first."""
        ports = [("reaction_forces", plant.get_reaction_forces_output_port())]
        if contact_results:
            ports.append(("contact_results", plant.get_contact_results_output_port()))
        self._prefetch = (plant_context, ports)

    def _prefetch_plant_outputs(self, step: int) -> None:
        self._last_step = step
        plant_context, ports = self._prefetch
        clock, records = self._clock, self.records[PLANT_OUTPUTS]
        for name, port in ports:
            start = clock()
            port.Eval(plant_context)
            records[name].append((step, max(clock() - start - self.clock_overhead_ns, 0)))

    def _calibrate(self, samples: int = 2001) -> int:
        """Median time between two consecutive clock reads (ns): charged to every sample."""
        clock = self._clock
        deltas = []
        for _ in range(samples):
            start = clock()
            deltas.append(clock() - start)
        return int(np.median(deltas))

    def _wrap(self, system: LeafSystem, label: str, function):
        stack, records, period, clock = self._stack, self.records, self._period, self._clock
        overhead = self.clock_overhead_ns

        def timed(context, *args):
            if not stack and self._prefetch is not None:
                step = int(round(context.get_time() / period))
                if step != self._last_step:
                    self._prefetch_plant_outputs(step)
            stack.append(0)
            start = clock()
            try:
                return function(context, *args)
            finally:
                elapsed = clock() - start - overhead
                children = stack.pop()
                if stack:
                    stack[-1] += elapsed
                step = int(round(context.get_time() / period))
                records[system][label].append((step, max(elapsed - children, 0)))
        return timed

    def _patched_declare(self, name: str):
        original = getattr(LeafSystem, name)
        timer = self

        def declare(system, *args, **kwargs):
            def wrap(value, key):
                if callable(value) and not isinstance(value, BasicVector | AbstractValue):
                    label = getattr(value, "__name__", key)
                    if isinstance(args[0] if args else None, str):
                        label = f"{label}[{args[0]}]" if "Output" in name else label
                    return timer._wrap(system, label, value)
                return value
            new_args = [wrap(a, str(i)) for i, a in enumerate(args)]
            new_kwargs = {k: wrap(v, k) if k in ("calc", "update", "publish") else v
                          for k, v in kwargs.items()}
            return original(system, *new_args, **new_kwargs)
        return declare

    @contextmanager
    def patch(self, classes):
        """While active, systems of ``classes`` built get their callbacks wrapped."""
        saved = []
        try:
            for cls in classes:
                for name in _DECLARE_METHODS:
                    saved.append((cls, name, cls.__dict__.get(name)))
                    setattr(cls, name, self._patched_declare(name))
            yield self
        finally:
            for cls, name, previous in reversed(saved):
                if previous is None:
                    delattr(cls, name)
                else:
                    setattr(cls, name, previous)

    def per_system(self) -> dict:
        """system name -> {"per_step": summary over steps, "callbacks": {label: summary}}."""
        out = {}
        steps = sorted({step for callbacks in self.records.values()
                        for samples in callbacks.values() for step, _ in samples})
        for system, callbacks in self.records.items():
            per_step = defaultdict(int)
            details = {}
            for label, samples in callbacks.items():
                for step, ns in samples:
                    per_step[step] += ns
                details[label] = summary_us([ns for _, ns in samples])
            name = system if isinstance(system, str) else system.get_name()
            # over every step of the run: a system not called at a step costs 0 there
            out[name] = {"per_step": summary_us([per_step.get(step, 0) for step in steps]),
                         "per_step_ns": per_step, "callbacks": details}
        return out


def python_leaf_classes():
    """The LeafSystem classes of this package that a run may build."""
    from mfi_drake.control.compensator import DynamicCompensator
    from mfi_drake.control.estimator import RlsEnvironmentEstimator
    from mfi_drake.control.model_reaching import RobustModelReachingController
    from mfi_drake.control.replanner import TrajectoryReplanner
    from mfi_drake.control.target_model import TargetModelScheduler
    from mfi_drake.control.trajectories import DesiredTrajectorySource
    from mfi_drake.station.sensor import ForceTorqueSensor
    from mfi_drake.station.station import ContactForceOnTool, JointFriction, ToolPointKinematics
    return (DynamicCompensator, RlsEnvironmentEstimator, RobustModelReachingController,
            TrajectoryReplanner, ForceTorqueSensor, ContactForceOnTool, JointFriction,
            ToolPointKinematics, TargetModelScheduler, DesiredTrajectorySource)
