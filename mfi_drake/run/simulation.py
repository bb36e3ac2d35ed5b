"""Build, run and log one simulation: station + desired trajectory + controller.

``run_simulation(config, out_dir)`` writes ``DIR/run.npz`` (the log: world frame, SI units, one
row per 1 ms, the arrays of :data:`LOG_SIGNALS`, NaN where a controller has no such signal) and
``DIR/run.json`` (config, environment and its truth, metrics, safety, status), every file
atomically; a run that fails part-way still writes what it has. The contract and the statuses:
docs/design/runs.md.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, EventStatus

from mfi_drake.control.interface import (
    CONTROLLER_LOG_OUTPUTS,
    ConnectController,
    controller_subsystems,
)
from mfi_drake.control.trajectories import DesiredTrajectory, DesiredTrajectorySource
from mfi_drake.errors import json_safe
from mfi_drake.robot import panda
from mfi_drake.run.config import RunConfig, config_as_dict
from mfi_drake.run.controllers import MakeController
from mfi_drake.run.log_sink import AddRunLog, RunLog
from mfi_drake.run.logs import LOG_SIGNALS
from mfi_drake.run.metrics import run_metrics
from mfi_drake.run.output import RunFolder, write_atomic, write_text_atomic
from mfi_drake.run.preflight import probe_environment
from mfi_drake.run.safety import Limits, OnlineMonitor, evaluate_log, safety_report
from mfi_drake.run.visualize import AddMeshcatVisualizer
from mfi_drake.scenarios.definitions import stated_material
from mfi_drake.station.probe import (
    contact_relaxation_time,
    drop_test,
    force_penetration_curve,
    reflected_mass,
)
from mfi_drake.station.station import (
    MakeStation,
    contact_force_is_derivable,
    contact_force_series,
    station_plant,
)
from mfi_drake.station.truth import (
    CURVE_FORCE_FACTOR,
    environment_truth,
    estimator_errors,
    truth_series,
)

LOG_PERIOD = 0.001  # s
#: Logged only to compute a signal of LOG_SIGNALS after the run, not written to run.npz: the
#: reference velocity (for s, eq. 20) and the arm's generalized contact forces (for F_true).
DERIVED_FROM = ("xd_r", "tau_contact")


def _contact_force_is_derived(station: Diagram, ports: dict, extra_logs) -> bool:
    """Whether ``F_true`` is computed after the run from the logged ``tau_contact`` and q
    (exact when one log row is one plant step and the tool is the arm's only contact body)
    instead of logged from the Python ``contact_truth``, unless asked for by name."""
    if "F_true" not in ports or "F_true" in extra_logs \
            or not station.HasOutputPort("tau_contact") \
            or not station.HasSubsystemNamed("plant"):
        return False
    plant = station_plant(station)
    return (abs(plant.time_step() - LOG_PERIOD) < 1e-12
            and contact_force_is_derivable(plant))


def _s_is_derived(ports: dict, systems: dict) -> bool:
    """Whether ``s`` is computed after the run (by the controller's own kernel, from logged
    inputs) instead of logged: the unified controllers export ``xd_r`` for it."""
    if not all(name in ports for name in ("s", "x_r", "z", "xd_r")):
        return False
    return hasattr(systems.get("controller"), "switching_variable_series")


@dataclass
class RunHandles:
    """What a built run diagram exposes to the runner and to analysis."""

    diagram: Diagram
    station: Diagram
    trajectory: DesiredTrajectory
    systems: dict = field(default_factory=dict)   # named controller subsystems
    visualizer: object = None                     # MeshcatVisualizer when recording
    controller: Diagram | None = None             # the controller Diagram (fixed interface)
    log: RunLog | None = None                     # the one sink of every logged signal


def build_run_diagram(config: RunConfig, meshcat=None, controller=None,
                      station: Diagram | None = None,
                      extra_logs: tuple[str, ...] = ()) -> RunHandles:
    """The whole diagram of a run, named ``mfi_drake_run``, with one log of every signal
    (:mod:`mfi_drake.run.log_sink`, 1 ms).

    ``controller(config, trajectory) -> Diagram`` replaces the registry's controller (any
    Diagram with the port interface of :mod:`mfi_drake.control.interface`); ``station``
    replaces the simulated station by another Diagram with its ports (the hardware interface;
    an output it lacks is logged as NaN); ``extra_logs`` names station outputs logged under
    their own names too."""
    config.validate()
    builder = DiagramBuilder()
    if station is None:
        station = MakeStation(config.scenario.station)
    station = builder.AddNamedSystem(station.get_name() or "station", station)
    trajectory = DesiredTrajectory(config.scenario.motion, config.scenario.force,
                                   path="scenario")
    desired = builder.AddNamedSystem("desired_trajectory", DesiredTrajectorySource(trajectory))
    make = controller if controller is not None else MakeController
    control = builder.AddSystem(make(config, trajectory))
    ConnectController(builder, station, desired, control)
    ports = {name: control.GetOutputPort(name) for name in ("tau", *CONTROLLER_LOG_OUTPUTS)
             if control.HasOutputPort(name)}
    ports.update({"state": station.GetOutputPort("state"),
                  "x": station.GetOutputPort("tool_position"),
                  "x_d": desired.GetOutputPort("x_d"),
                  "F_ext": station.GetOutputPort("F_ext"),
                  "F_d": desired.GetOutputPort("F_d")})
    if station.HasOutputPort("F_true"):
        ports["F_true"] = station.GetOutputPort("F_true")
    ports.update({name: station.GetOutputPort(name) for name in extra_logs})
    inside = controller_subsystems(control)
    # s (20) is a function of logged inputs (state, x_r, xd_r, z; R_d is fixed after the
    # initialization): computed from them after the run (collect_log), bit-identical, instead
    # of a Python output evaluated at every step for the log alone.
    if _s_is_derived(ports, inside):
        del ports["s"]
    else:
        ports.pop("xd_r", None)
    if _contact_force_is_derived(station, ports, extra_logs):
        del ports["F_true"]
        ports["tau_contact"] = station.GetOutputPort("tau_contact")
    log = AddRunLog(builder, {name: port for name, port in ports.items()
                              if name in ("state", *DERIVED_FROM) or name in LOG_SIGNALS
                              or name in extra_logs}, LOG_PERIOD)
    visualizer = None
    if meshcat is not None:
        visualizer = AddMeshcatVisualizer(builder, station, meshcat)
        from mfi_drake.run.visualize import add_contact_force_arrows, frame_the_tool

        add_contact_force_arrows(builder, station, meshcat)
        frame_the_tool(meshcat, config.scenario.motion.waypoints,
                       config.scenario.station.surface.unit_normal())
    diagram = builder.Build()
    diagram.set_name("mfi_drake_run")
    systems = {name: inside[name] for name in
               ("estimator", "replanner", "target_model", "compensator", "controller")
               if name in inside}
    if station.HasSubsystemNamed("ft_sensor"):
        systems["sensor"] = station.GetSubsystemByName("ft_sensor")  # fault counts in run.json
    return RunHandles(diagram, station, trajectory, systems, visualizer, control, log)


def initialize_context(handles: RunHandles, config: RunConfig):
    """A context seeded from ``config.seed`` with the robot at ``q0`` and at rest."""
    context = handles.diagram.CreateDefaultContext()
    # SetRandomContext resets every state to its (random) default: do it before setting q0.
    handles.diagram.SetRandomContext(context, RandomGenerator(config.seed))
    plant = station_plant(handles.station)
    plant_context = plant.GetMyMutableContextFromRoot(context)
    arm = plant.GetModelInstanceByName("panda")  # the plant may hold a moving surface too
    plant.SetPositions(plant_context, arm, np.asarray(config.scenario.q0))
    plant.SetVelocities(plant_context, arm, np.zeros(panda.NUM_JOINTS))
    return context


def collect_log(handles: RunHandles, context) -> dict[str, np.ndarray]:
    """The log arrays of the contract; NaN for signals this controller has not."""
    times, data = handles.log.signals(context)
    n = len(times)
    out = {"t": times}
    state = data.pop("state")
    out["q"], out["v"] = state[:, :7], state[:, 7:]
    derived = {name: data.pop(name) for name in DERIVED_FROM if name in data}
    controller = handles.systems.get("controller")
    if "s" not in data and "xd_r" in derived:
        data["s"] = controller.switching_variable_series(
            controller.GetMyContextFromRoot(context), state, data["x_r"], derived["xd_r"],
            data["z"])
    if "F_true" not in data and "tau_contact" in derived:
        data["F_true"] = contact_force_series(station_plant(handles.station), state[:, :7],
                                              derived["tau_contact"])
    for name, width in LOG_SIGNALS.items():
        if name in ("q", "v"):
            continue
        array = data.get(name)
        if array is None or array.shape[0] != n:
            array = np.full((n, width), np.nan)
        out[name] = array.reshape(n, width) if width > 1 else array.reshape(n)
    for name, array in data.items():  # extra logs (build_run_diagram's extra_logs)
        if name not in out and array.shape[0] == n:
            out[name] = array if array.shape[1] > 1 else array.reshape(n)
    return out


def _monitor(handles: RunHandles, stop, online: OnlineMonitor | None, verdict: dict):
    """A Simulator monitor: ends the run at a stop request (a signal) or, with ``online``, at
    the first safety violation; ``verdict`` receives the reason."""
    plant_state = handles.station.GetOutputPort("state")
    log = handles.log

    def evaluate(name, root):
        if name not in log.index:  # F_true derived after the run (not logged): the station's
            station = handles.station
            return station.GetOutputPort(name).Eval(station.GetMyContextFromRoot(root))
        return log.input_port(name).Eval(log.mux.GetMyContextFromRoot(root))

    def monitor(root):
        reason = stop() if stop is not None else None
        if reason is not None:
            verdict.update(status="interrupted", reason=reason)
            return EventStatus.ReachedTermination(handles.diagram, reason)
        if online is not None:
            x = plant_state.Eval(handles.station.GetMyContextFromRoot(root))
            found = online.check(root.get_time(), x[:7], x[7:14], evaluate("tau", root),
                                 evaluate("F_true", root), evaluate("F_d", root),
                                 evaluate("x_d", root))
            if found is not None:
                verdict.update(status="unsafe", reason=found["message"])
                return EventStatus.ReachedTermination(handles.diagram, found["message"])
        return EventStatus.Succeeded()
    return monitor


def _simulate(handles: RunHandles, context, duration: float, progress, stop,
              online: OnlineMonitor | None) -> tuple[str, str | None, dict]:
    """Advances the run to ``duration`` in 0.1 s chunks (``progress`` after each); returns
    (status, error, verdict of the monitor). A second signal stops at once, a failure ends the
    run: either way the partial log is kept."""
    simulator = Simulator(handles.diagram, context)
    verdict: dict = {}
    if stop is not None or online is not None:
        simulator.set_monitor(_monitor(handles, stop, online, verdict))
    if handles.visualizer is not None:
        handles.visualizer.StartRecording(set_transforms_while_recording=False)
    try:
        simulator.Initialize()
        chunk = 0.1
        for k in range(1, int(math.ceil(duration / chunk - 1e-9)) + 1):
            simulator.AdvanceTo(min(k * chunk, duration))
            if progress is not None:
                progress(simulator.get_context().get_time(), duration)
            if "status" in verdict:
                break
    except KeyboardInterrupt:
        return "interrupted", "interrupted by a second signal", verdict
    except Exception as exc:
        return "failed", f"{type(exc).__name__}: {exc}", verdict
    return "completed", None, verdict


def run_simulation(config: RunConfig, out_dir: Path | RunFolder | None = None, progress=None,
                   meshcat=None, controller=None, *, stop=None, stop_on_unsafe: bool = False,
                   summary: bool = True) -> tuple[dict[str, np.ndarray], dict]:
    """Builds and runs ``config``; writes run.npz, run.json and summary.png into ``out_dir``
    (a path, claimed exclusively, or a :class:`RunFolder` already claimed) and returns (log
    arrays, run.json dict).

    The config and the probe are checked first; run.json then says ``running`` until the run
    ends ``completed``, ``failed``, ``interrupted`` (``stop()`` returned a reason, e.g. a
    signal) or ``unsafe`` (:mod:`mfi_drake.run.safety`; ``stop_on_unsafe`` ends the run at the
    first violation). ``progress(t, duration)`` is called as it runs; ``meshcat`` records the
    run (replay.html); ``controller``: a ``(config, trajectory) -> Diagram`` factory in place
    of the registry's.
    """
    wall_start = time.perf_counter()
    config.validate()
    probe = probe_environment(config)
    folder = out_dir
    if out_dir is not None and not isinstance(out_dir, RunFolder):
        folder = RunFolder.claim(Path(out_dir))
    try:
        if folder is not None:
            folder.write_json("run.json", json_safe(_header(config, "running")))
        return _run(config, folder, probe, wall_start, progress=progress, meshcat=meshcat,
                    controller=controller, stop=stop, stop_on_unsafe=stop_on_unsafe,
                    summary=summary)
    except BaseException as error:
        if folder is not None and not folder.finished:
            interrupted = isinstance(error, KeyboardInterrupt)
            run = _header(config, "interrupted" if interrupted else "failed")
            run["error"] = "interrupted" if interrupted else f"{type(error).__name__}: {error}"
            folder.write_json("run.json", json_safe(run))
            folder.finished = True
        raise
    finally:
        if folder is not None and folder is not out_dir:
            folder.release()


def _header(config: RunConfig, status: str) -> dict:
    return {"scenario": config.scenario.name, "controller": config.controller,
            "seed": config.seed, "status": status, "error": None, "pid": os.getpid()}


def _run_json(config: RunConfig, handles: RunHandles, context, log: dict, probe: dict, *,
              status: str, error, safety: dict, wall_start: float) -> dict:
    """run.json of a finished run (its truth series added to ``log``)."""
    surface = config.scenario.station.surface
    truth = run_truth(config)
    log["Ke_true"], log["De_true"] = truth_series(log, truth)
    run = {
        **_header(config, status),
        "error": error,
        "simulated_time": float(context.get_time()),
        "duration": config.scenario.duration,
        "wall_time": time.perf_counter() - wall_start,
        "safety": safety,
        "environment": {
            "surface_point": list(map(float, surface.point)),
            "surface_normal": surface.unit_normal().tolist(),
            "effective_stiffness": probe["stiffness"],
            "penetration_at_operating_force": probe["penetration_at_operating_force"],
            "operating_force": probe["operating_force"],
            "truth": truth,
        },
        "metrics": run_metrics(log, surface, handles, context),
        "config": config_as_dict(config),
    }
    run["metrics"]["estimator_error"] = estimator_errors(log, truth, log["Ke_true"],
                                                         log["De_true"], config.estimator.mu1)
    return run


def _run(config, folder, probe, wall_start, *, progress, meshcat, controller, stop,
         stop_on_unsafe, summary):
    handles = build_run_diagram(config, meshcat, controller)
    context = initialize_context(handles, config)
    limits = Limits.from_config(config)
    online = OnlineMonitor(limits) if stop_on_unsafe else None
    status, error, verdict = _simulate(handles, context, config.scenario.duration, progress,
                                       stop, online)
    log = collect_log(handles, context)
    replay_html = None
    if handles.visualizer is not None:
        handles.visualizer.StopRecording()
        handles.visualizer.PublishRecording()
        replay_html = meshcat.StaticHtml()
    violations = evaluate_log(log, limits)
    if online is not None and online.violation is not None and not any(
            v["rule"] == online.violation["rule"] for v in violations):
        violations = sorted([*violations, online.violation], key=lambda v: v["time"])
    if status == "completed" and verdict.get("status") == "interrupted":
        status, error = "interrupted", verdict["reason"]
    elif status == "completed" and violations:
        status = "unsafe"
    run = _run_json(config, handles, context, log, probe, status=status, error=error,
                    safety=safety_report(violations, limits), wall_start=wall_start)
    if controller is not None:  # a controller of the caller's, not the registry's
        run["controller_factory"] = (f"{getattr(controller, '__module__', '?')}."
                                     f"{getattr(controller, '__qualname__', repr(controller))}")
    if violations:
        run["unsafe_reason"], run["unsafe_time"] = violations[0]["message"], violations[0]["time"]
    if verdict.get("status") == "unsafe":
        run["stopped_on_unsafe"] = True
    if folder is not None:
        _write_outputs(folder, log, run, replay_html, stop, summary)
    return log, run


def _write_outputs(folder: RunFolder, log, run: dict, replay_html, stop, summary: bool):
    """Every file atomically, run.json last; a stop request during the writes still lets them
    finish (the log is whole) and marks the run interrupted."""
    folder.write("run.npz", lambda handle: np.savez_compressed(handle, **log))
    if replay_html is not None:
        folder.write("replay.html", lambda handle: handle.write(replay_html.encode()))
        run["replay"] = "replay.html"
    if summary:
        try:
            from mfi_drake.run.summary import plot_summary

            folder.write("summary.png", lambda handle: plot_summary(log, run, handle))
            run["summary"] = "summary.png"
        except Exception as error:  # a picture never costs a result
            run["summary_error"] = f"{type(error).__name__}: {error}"
    reason = stop() if stop is not None else None
    if reason is not None and run["status"] != "interrupted" and run["status"] != "failed":
        run["status"] = "interrupted"
        run["error"] = f"{reason} while the results were written (the log is whole)"
    folder.write_json("run.json", json_safe(run))
    folder.finished = True


def write_run(out_dir: Path, log: dict[str, np.ndarray], run: dict) -> None:
    """Writes ``run.npz`` and ``run.json`` (NaN/inf in JSON become null), each atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "run.npz", lambda handle: np.savez_compressed(handle, **log))
    write_text_atomic(out_dir / "run.json", json.dumps(json_safe(run), indent=2) + "\n")


def run_truth(config: RunConfig) -> dict:
    """``run.json["environment"]["truth"]`` (:mod:`mfi_drake.station.truth`): the
    probe's loading curve up to ``CURVE_FORCE_FACTOR`` times the operating force, the
    contact's damping measured by the probe with dissipation on, and the drop test
    (:func:`run_drop`)."""
    station, scenario = config.scenario.station, config.scenario
    curve = force_penetration_curve(station.surface, station.tool_contact,
                                    scenario.operating_force,
                                    CURVE_FORCE_FACTOR * scenario.operating_force,
                                    station.plant.time_step, plate=station.plate)
    relaxation = None
    if not station.plate.enabled:
        relaxation = contact_relaxation_time(station.surface, station.tool_contact,
                                             scenario.operating_force, station.plant.time_step)
    return environment_truth(station, scenario.operating_force, curve, relaxation,
                             drop=run_drop(scenario))


def run_drop(scenario) -> dict:
    """The drop test of a scenario's surface (:func:`mfi_drake.station.probe.drop_test`,
    cached): the arm's passive reflected mass at the tool along the normal at ``q0``
    (:func:`mfi_drake.station.probe.reflected_mass`, the plant's inertial set) at the
    motion's first ``v_max``, under the plant's contact approximation; with the stated
    material's restitution and description when the surface is still that material
    (:func:`mfi_drake.scenarios.definitions.stated_material`, else None). A drop that does
    not end (the body never leaves the surface) gives ``{"error": reason}``: the run goes on."""
    station = scenario.station
    mass = reflected_mass(scenario.q0, station.surface.unit_normal(), station.plant.inertials)
    try:
        drop = drop_test(station.surface, station.tool_contact, mass,
                         float(scenario.motion.v_max[0]), station.plant.time_step,
                         plate=station.plate,
                         contact_approximation=station.plant.discrete_contact_approximation)
    except RuntimeError as error:
        return {"error": str(error)}
    material = stated_material(scenario)
    result = drop.as_dict()
    result.pop("cached")
    result["stated_restitution"] = material.restitution if material else None
    result["material"] = material.stands_for if material else None
    return result
