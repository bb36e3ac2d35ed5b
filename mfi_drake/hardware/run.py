"""Running a controller over LCM: against a Panda (or ``sim-driver``) in real time, or in
lock-step with a simulated driver on one in-process bus.

- :func:`run_hardware` (``mfi-drake run --hardware lcm``): the run diagram with the hardware
  interface in place of the station, ticked at 1 kHz in real time; writes run.npz, run.json
  and ``lcm.log``.
- :func:`run_sim_driver` (``mfi-drake sim-driver``): the simulated driver in real time.
- :func:`run_lockstep`: both diagrams on one ``memq://`` bus, stepped in turn, for tests.

How each one ticks, stops and pumps the bus: docs/design/hardware.md.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import EventStatus

from mfi_drake.errors import json_safe
from mfi_drake.hardware.config import HardwareConfig, gravity_model_of
from mfi_drake.hardware.driver import (
    DRIVER_EXPIRE_SEC,
    DriverHandles,
    MakeSimulatedDriver,
    controller_silent_for,
    driver_log,
)
from mfi_drake.hardware.interface import STOP_REASONS, MakeHardwareInterface
from mfi_drake.hardware.tcpq_hub import loopback_address
from mfi_drake.run.config import config_as_dict
from mfi_drake.run.metrics import run_metrics
from mfi_drake.run.simulation import (
    RunHandles,
    build_run_diagram,
    collect_log,
    initialize_context,
    write_run,
)

HARDWARE_LOGS = ("torque_command", "stop_code")
#: The interface's subscribers, latched at the start of every tick (:func:`latch_messages`).
INTERFACE_SUBSCRIBERS = ("status_subscriber", "status_messages", "ft_messages")


def tick_summary(seconds: list, period: float) -> dict:
    """Median, p99 and worst tick (ms) of the ticks' wall times (s), and the ticks longer than
    ``period`` (s: the control period in wall time, ``hardware.period / realtime_rate``)."""
    if not seconds:
        return {"ticks": 0}
    ms = np.asarray(seconds) * 1e3
    return {"ticks": int(ms.size), "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "worst_ms": float(ms.max()),
            "over_period": int(np.count_nonzero(ms > period * 1e3)), "period_ms": period * 1e3}


def build_hardware_run(config, hardware: HardwareConfig, lcm, clock=time.monotonic,
                       on_publish=None) -> RunHandles:
    """The run diagram with the hardware interface (named ``hardware``) as its station."""
    interface = MakeHardwareInterface(hardware, lcm, gravity_model_of(hardware, config), clock,
                                      on_publish)
    return build_run_diagram(config, station=interface, extra_logs=HARDWARE_LOGS)


def stop_reason(handles: RunHandles, context) -> str:
    monitor = handles.station.GetSubsystemByName("monitor")
    return monitor.stop_reason(monitor.GetMyContextFromRoot(context))


def _stop_monitor(handles: RunHandles):
    """A Simulator monitor that ends the run at the interface's first stop reason."""
    monitor = handles.station.GetSubsystemByName("monitor")

    def check(root_context):
        reason = monitor.stop_reason(monitor.GetMyContextFromRoot(root_context))
        if reason != "running":
            return EventStatus.ReachedTermination(monitor, f"stopped: {reason}")
        return EventStatus.Succeeded()
    return check


def wait_for_status(lcm, channel: str, timeout: float) -> bool:
    """Pumps ``lcm`` until a message arrives on ``channel`` (True) or ``timeout`` (s), then
    handles the backlog (for at most 5 s) so that the first tick starts from the newest."""
    seen = []
    lcm.Subscribe(channel, lambda data: seen.append(True) if not seen else None)
    deadline = time.monotonic() + timeout
    while not seen:
        if time.monotonic() > deadline:
            return False
        lcm.HandleSubscriptions(10)
    deadline = time.monotonic() + 5.0
    while lcm.HandleSubscriptions(0) > 0 and time.monotonic() < deadline:
        pass
    return True


def latch_messages(lcm, handles: RunHandles, context) -> None:
    """Handles what is queued on the bus (from Python, with the GIL held: no diagram here pumps
    it, docs/design/hardware.md says why) and copies the newest messages into the interface's
    subscribers now (their forced events), before the tick's updates."""
    lcm.HandleSubscriptions(0)
    for name in INTERFACE_SUBSCRIBERS:
        if handles.station.HasSubsystemNamed(name):
            subscriber = handles.station.GetSubsystemByName(name)
            subscriber.ExecuteForcedEvents(subscriber.GetMyMutableContextFromRoot(context))


def _finish(config, hardware: HardwareConfig, handles: RunHandles, context, *, status: str,
            error, reason: str, ticks: list, realtime, wall_start: float) -> tuple[dict, dict]:
    """(log, run.json dict) of a hardware run: the simulated run's keys, the metrics on the
    measured force (no ground truth on a robot) and the ``hardware`` report."""
    log = collect_log(handles, context)
    surface = config.scenario.station.surface
    metrics = run_metrics(dict(log, F_true=log["F_ext"]), surface)
    metrics["contact_force_source"] = "F_ext (measured; no F_true on hardware)"
    report = {"stop_reason": reason,
              "tick_wall_time": tick_summary(ticks, hardware.period / hardware.realtime_rate),
              "actual_realtime_rate": realtime, "lcm_url": hardware.lcm_url,
              "wall_time": time.perf_counter() - wall_start}
    run = {
        "scenario": config.scenario.name, "controller": config.controller,
        "seed": config.seed, "status": status, "error": error,
        "simulated_time": float(context.get_time()),
        "wall_time": time.perf_counter() - wall_start,
        "environment": {"kind": "hardware", "surface_normal": surface.unit_normal().tolist(),
                        "note": "the scenario's surface is not known to a hardware run; its "
                                "normal is used for the contact metrics only"},
        "metrics": metrics, "hardware": report,
        "config": config_as_dict(config), "hardware_config": json_safe(vars(hardware)),
    }
    return log, run


def _stop(handles: RunHandles, context, status: str, error) -> tuple[str, object, str]:
    """(status, error, reason) once the ticks are over, and the final zero-torque command (the
    driver then holds gravity)."""
    reason = stop_reason(handles, context)
    if reason != "running":
        status, error = "stopped", f"stopped on {reason} at t = {context.get_time():.3f} s"
    handles.station.GetSubsystemByName("command_sender").publish_torque(np.zeros(7))
    return status, error, reason


class LcmLogWriter:
    """Copies every message on a bus into an LCM event log file (``DrakeLcm("file://PATH?
    mode=w")``, replayable with ``lcm-logplayer`` or ``DrakeLcm("file://PATH?mode=r")``).
    ``close()`` ends the copy and closes the file (the bus keeps the subscription)."""

    def __init__(self, lcm, path: Path):
        self.path, self.count = Path(path), 0
        self._log = DrakeLcm(f"file://{self.path}?mode=w")
        lcm.SubscribeAllChannels(self._write)

    def _write(self, channel: str, data: bytes) -> None:
        if self._log is not None:
            self._log.Publish(channel, data)
            self.count += 1

    def close(self) -> None:
        self._log = None  # the DrakeLcm's destructor closes the file


def _tick(simulator: Simulator, lcm, handles: RunHandles, context, t: float,
          ticks: list) -> bool:
    """One tick to ``t``: the newest messages latched, then the step; its wall time appended
    to ``ticks``. False once the interface has stopped the run."""
    start = time.perf_counter()
    latch_messages(lcm, handles, context)
    result = simulator.AdvanceTo(t)
    ticks.append(time.perf_counter() - start)
    return result.reason() != result.ReturnReason.kReachedTerminationCondition


def _real_time_ticks(config, hardware: HardwareConfig, lcm, handles: RunHandles, context,
                     progress, paced_clock, ticks: list) -> float:
    """Ticks the run in real time (or, paced, on each new status) until its duration or the
    interface's stop; returns the actual real-time rate."""
    new_status = StatusCounter(lcm, hardware.status_channel)
    simulator = Simulator(handles.diagram, context)
    simulator.set_target_realtime_rate(0.0 if hardware.paced else hardware.realtime_rate)
    simulator.set_monitor(_stop_monitor(handles))
    latch_messages(lcm, handles, context)  # initialization events read the status
    simulator.Initialize()
    steps = int(round(config.scenario.duration / hardware.period))
    for k in range(1, steps + 1):
        if paced_clock is not None:  # wait for the status of the driver's last step
            paced_clock.now = (k - 1) * hardware.period
            if not new_status.wait(hardware.first_status_timeout):
                paced_clock.now += 2 * hardware.status_timeout  # -> stale_status
        running = _tick(simulator, lcm, handles, context, k * hardware.period, ticks)
        if progress is not None and k % 100 == 0:
            progress(context.get_time(), config.scenario.duration)
        if not running:
            break
    return simulator.get_actual_realtime_rate()


def run_hardware(config, hardware: HardwareConfig, out_dir: Path | None = None, *, lcm=None,
                 progress=None, clock=time.monotonic) -> tuple[dict, dict]:
    """Runs ``config``'s controller against the robot on ``hardware.lcm_url`` (or ``lcm``):
    waits for the first status, ticks, stops, sends a zero torque and writes ``out_dir``."""
    hardware.validate("hardware")
    wall_start = time.perf_counter()
    lcm = lcm if lcm is not None else DrakeLcm(hardware.lcm_url)
    lcm_log = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        if hardware.lcm_log:
            lcm_log = LcmLogWriter(lcm, Path(out_dir) / "lcm.log")
    paced_clock = LockstepClock() if hardware.paced else None
    handles = build_hardware_run(config, hardware, lcm, paced_clock or clock)
    context = handles.diagram.CreateDefaultContext()
    ticks, status, error, reason, realtime = [], "completed", None, "no_status", None
    if not wait_for_status(lcm, hardware.status_channel, hardware.first_status_timeout):
        status = "failed"
        error = (f"no lcmt_panda_status on {hardware.status_channel!r} within "
                 f"{hardware.first_status_timeout:g} s; nothing was sent")
    else:
        try:
            realtime = _real_time_ticks(config, hardware, lcm, handles, context, progress,
                                        paced_clock, ticks)
        except Exception as exc:
            status, error = "failed", f"{type(exc).__name__}: {exc}"
        status, error, reason = _stop(handles, context, status, error)
    log, run = _finish(config, hardware, handles, context, status=status, error=error,
                       reason=reason, ticks=ticks, realtime=realtime, wall_start=wall_start)
    run["hardware"]["paced"] = hardware.paced
    if out_dir is not None:
        if lcm_log is not None:
            lcm.HandleSubscriptions(0)  # the log subscription copies what is still queued
            run["lcm_log"] = "lcm.log"
            run["hardware"]["lcm_log_messages"] = lcm_log.count
            lcm_log.close()
        write_run(Path(out_dir), log, run)
    return log, run


class StatusCounter:
    """Counts the messages on a channel; ``wait(timeout)`` pumps the bus until a new one."""

    def __init__(self, lcm, channel: str):
        self._lcm, self.count, self._seen = lcm, 0, 0
        lcm.Subscribe(channel, self._on_message)

    def _on_message(self, data: bytes) -> None:
        self.count += 1

    def wait(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while self.count == self._seen:
            if time.monotonic() > deadline:
                return False
            self._lcm.HandleSubscriptions(1)
        self._seen = self.count
        return True


class LockstepClock:
    """The monitor's clock in lock-step: the time of the tick being stepped (s), so that the
    stale-status timeout counts ticks, not the wall time a slow machine takes per tick."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@dataclass
class LockstepResult:
    """What :func:`run_lockstep` returns: the controller's log and run.json dict (as
    :func:`run_hardware` writes them), the driver's log, and the diagrams and contexts."""

    log: dict
    run: dict
    driver_log: dict
    handles: RunHandles
    context: object
    driver: DriverHandles
    driver_context: object


def run_lockstep(config, hardware: HardwareConfig, duration: float, *, lcm=None, clock=None,
                 on_publish=None, driver_steps=None, after_driver_step=None,
                 driver_expire_sec: float = DRIVER_EXPIRE_SEC) -> LockstepResult:
    """Controller and simulated driver on one bus (default a new ``memq://``), stepped in turn
    every ``hardware.period``: the controller to ``t_k``, then the driver (one step of latency
    between a state and its torque, docs/design/hardware.md). The run ends at ``duration`` or
    at the interface's first stop, then a zero torque is sent, as :func:`run_hardware` does.

    ``clock``: the monitor's (default a :class:`LockstepClock`); ``driver_steps(k)`` False
    skips the driver's step k (a driver that stops publishing); ``after_driver_step(k, lcm)``
    runs after it (e.g. publishes a faulty status); ``driver_expire_sec``: the driver's
    command expiry on the wall clock (inf: never; a loaded machine's tick can be slower).
    """
    wall_start = time.perf_counter()
    lcm = lcm if lcm is not None else DrakeLcm("memq://")
    lockstep_clock = LockstepClock() if clock is None else None
    handles = build_hardware_run(config, hardware, lcm, clock or lockstep_clock, on_publish)
    driver = MakeSimulatedDriver(config, hardware, lcm, driver_expire_sec)
    driver_context = initialize_context(RunHandles(driver.diagram, driver.station, None), config)
    driver_sim = Simulator(driver.diagram, driver_context)
    driver_sim.Initialize()
    context = handles.diagram.CreateDefaultContext()
    simulator = Simulator(handles.diagram, context)
    simulator.set_monitor(_stop_monitor(handles))
    latch_messages(lcm, handles, context)  # initialization events read the first status
    simulator.Initialize()
    ticks = []
    for k in range(1, int(round(duration / hardware.period)) + 1):
        t = k * hardware.period
        if lockstep_clock is not None:
            lockstep_clock.now = t
        # The controller's update at t_(k-1) on the status of x(t_(k-1)), its command sent.
        if not _tick(simulator, lcm, handles, context, t, ticks):
            break
        if driver_steps is None or driver_steps(k):
            lcm.HandleSubscriptions(0)  # the command just published reaches the driver
            driver_sim.AdvanceTo(t)     # the plant's step from t_(k-1); status of x(t_k)
        if after_driver_step is not None:
            after_driver_step(k, lcm)
    status, error, reason = _stop(handles, context, "completed", None)
    lcm.HandleSubscriptions(0)
    log, run = _finish(config, hardware, handles, context, status=status, error=error,
                       reason=reason, ticks=ticks, realtime=None, wall_start=wall_start)
    run["hardware"]["mode"] = "lockstep"
    return LockstepResult(log, run, driver_log(driver, driver_context), handles, context,
                          driver, driver_context)


def _paced_driver_steps(driver: DriverHandles, simulator: Simulator, context, lcm,
                        hardware: HardwareConfig, duration: float, idle_exit: float,
                        progress) -> str:
    """The simulated driver paced by the controller: one step per new command (the first
    status is re-sent until the controller is there); returns why it ended."""
    commands = StatusCounter(lcm, hardware.command_channel)
    k, silent_since = 0, time.perf_counter()
    while k * hardware.period < duration - 1e-9:
        if not commands.wait(0.1):
            if k == 0:
                for name in ("status_publisher", "ft_publisher"):
                    publisher = driver.diagram.GetSubsystemByName(name)
                    publisher.ForcedPublish(publisher.GetMyContextFromRoot(context))
            silent = time.perf_counter() - silent_since
            if (k > 0 and silent > idle_exit) or silent > 120.0:
                return "controller_silent" if k > 0 else "no_controller"
            continue
        silent_since = time.perf_counter()
        k += 1
        simulator.AdvanceTo(k * hardware.period)
        if progress is not None and k % 100 == 0:
            progress(context.get_time(), duration)
    return "duration"


def _real_time_driver_steps(driver: DriverHandles, simulator: Simulator, context, lcm,
                            hardware: HardwareConfig, duration: float, idle_exit: float,
                            progress) -> str:
    """The simulated driver in real time, the newest command latched at each step's start,
    until ``duration`` or a controller silent for ``idle_exit`` s; returns why it ended."""
    libfranka = driver.libfranka
    for k in range(1, int(math.ceil(duration / hardware.period - 1e-9)) + 1):
        lcm.HandleSubscriptions(0)
        simulator.AdvanceTo(min(k * hardware.period, duration))
        if k % 10:
            continue
        if progress is not None and k % 100 == 0:
            progress(context.get_time(), duration)
        fresh = libfranka.counts(libfranka.GetMyContextFromRoot(context))["fresh_ticks"]
        if controller_silent_for(driver, context, time.time()) > idle_exit and fresh > 0:
            return "controller_silent"
    return "duration"


def run_sim_driver(config, hardware: HardwareConfig, duration: float, idle_exit: float = 2.0,
                   *, lcm=None, progress=None) -> dict:
    """The simulated driver in real time (``hardware.realtime_rate``) on ``hardware.lcm_url``
    until ``duration`` simulated seconds, or until the controller has been silent (no fresh
    command) for ``idle_exit`` wall seconds after its first command. Returns a report."""
    hardware.validate("hardware")
    lcm = lcm if lcm is not None else DrakeLcm(hardware.lcm_url)
    driver = MakeSimulatedDriver(config, hardware, lcm,
                                 math.inf if hardware.paced else DRIVER_EXPIRE_SEC)
    context = initialize_context(RunHandles(driver.diagram, driver.station, None), config)
    simulator = Simulator(driver.diagram, context)
    simulator.set_target_realtime_rate(0.0 if hardware.paced else hardware.realtime_rate)
    simulator.Initialize()
    wall_start = time.perf_counter()
    steps = _paced_driver_steps if hardware.paced else _real_time_driver_steps
    ended = steps(driver, simulator, context, lcm, hardware, duration, idle_exit, progress)
    counts = driver.libfranka.counts(driver.libfranka.GetMyContextFromRoot(context))
    return {"ended": ended, "paced": hardware.paced, "simulated_time": float(context.get_time()),
            "wall_time": time.perf_counter() - wall_start,
            "actual_realtime_rate": simulator.get_actual_realtime_rate(), **counts}


def start_hub_if_tcpq(url: str, linger: float = 0.0):
    """For a ``tcpq://`` URL, starts the loopback hub as a child process (returned; the
    caller terminates it), relaying on after that for at most ``linger`` s while clients
    remain; None for other URLs."""
    if urlparse(url).scheme != "tcpq":
        return None
    host, port = loopback_address(url)
    hub = subprocess.Popen([sys.executable, "-m", "mfi_drake.hardware.tcpq_hub", "--host", host,
                            "--port", str(port), "--linger", str(linger)],
                           stdout=subprocess.PIPE, text=True)
    line = hub.stdout.readline()  # "serving ..." once it listens
    if not line.startswith("serving"):
        hub.terminate()
        raise RuntimeError(f"the tcpq hub did not start on {host}:{port}")
    return hub


__all__ = ["STOP_REASONS", "LockstepResult", "tick_summary", "build_hardware_run", "run_hardware",
           "run_lockstep", "run_sim_driver", "start_hub_if_tcpq"]
