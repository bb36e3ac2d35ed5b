"""The simulated station as a Panda driver on LCM: what ``mfi-drake sim-driver`` runs.

``MakeSimulatedDriver(run_config, hardware_config, lcm)`` wraps the scenario's station the way
drake-franka-driver wraps a Panda in torque mode: ``lcmt_panda_command`` in (plus the arm's
gravity, as libfranka adds it; a stale command gives the driver's fallback), the station's
state and torques out as ``lcmt_panda_status`` and its F/T sensor as ``lcmt_force_torque``,
every 1 ms. What it models of the driver and libfranka, and what not: docs/design/hardware.md.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from drake import lcmt_force_torque, lcmt_panda_command, lcmt_panda_status
from pydrake.common.containers import namedview
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcmInterface
from pydrake.manipulation import PandaCommandReceiver, PandaControlMode, PandaStatusSender
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.primitives import Demultiplexer, VectorLogSink

from mfi_drake.hardware.config import HardwareConfig
from mfi_drake.hardware.interface import (
    NUM_JOINTS,
    gravity_torque,
    tool_jacobian,
    tool_sensor_constants,
    wall_clock_utime,
    wrench_to_sensor_message,
)
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain
from mfi_drake.station.station import MakeStation, ToolPointKinematics

#: drake-franka-driver's default ``--expire_sec``.
DRIVER_EXPIRE_SEC = 0.1
#: Joint damping of the fallback (N m s/rad) when no fresh command is there: drake-franka-driver's
#: ``kd`` (``SetGainsForJointStiffnessErrorToTorque``, ``--torque_kd_scale`` 1), which
#: ``PandaDriver::DoTorqueControl`` sends as ``-kd * v`` ("gravity compensation and damping").
FALLBACK_DAMPING = np.array([37.5, 50.0, 37.5, 25.0, 5.0, 3.75, 2.5])
DRIVER_LOG_PERIOD = 0.001
#: What the simulated driver counts (discrete state): ticks with a fresh command, an expired
#: one, none yet, and the wall time (s) of the last fresh tick.
DriverCounts = namedview("DriverCounts", ["fresh_ticks", "expired_ticks", "no_command_ticks",
                                          "last_fresh_wall_time"])


def driver_torque_to_libfranka(joint_torque: np.ndarray,
                               driver_gravity_vector: np.ndarray | None = None) -> np.ndarray:
    """What ``PandaDriver::DoTorqueControl`` returns to libfranka for a fresh torque command:
    the message's ``joint_torque``, or, with ``--remove_gravity_compensation=true``, that plus
    ``driver_gravity_vector`` (``tau_cmd -= -gravity_vector_``; None: the flag is off)."""
    tau = np.asarray(joint_torque, dtype=float)
    if driver_gravity_vector is None:
        return tau.copy()
    return tau - (-np.asarray(driver_gravity_vector, dtype=float))


def libfranka_applied_torque(tau_d: np.ndarray, robot_gravity: np.ndarray) -> np.ndarray:
    """``tau_c = tau_d + tau_f + tau_g``: the torque Control applies for libfranka's desired
    torque ``tau_d``, ``tau_g`` (``robot_gravity``) the holding torque of the arm and its
    configured load; no motor friction ``tau_f`` (the simulated arm has none), no Coriolis."""
    return np.asarray(tau_d, dtype=float) + np.asarray(robot_gravity, dtype=float)


class LibfrankaTorque(LeafSystem):
    """The torque the simulated robot gets: the command plus gravity, as libfranka applies it.

    .. pydrake_system::

        name: LibfrankaTorque
        input_ports:
        - command
        - torque
        - state
        output_ports:
        - actuation

    ``command`` (``lcmt_panda_command``, for its stamp and size), ``torque`` (7,
    ``PandaCommandReceiver``'s), ``state`` (14). ``actuation = torque + G(q)`` for a fresh
    command (``|now - utime| <= expire_sec`` on the wall clock, the driver's test), else
    ``G(q) - FALLBACK_DAMPING v``. A periodic update counts the ticks in discrete state
    (:data:`DriverCounts`).
    """

    def __init__(self, inertials: str, period: float, expire_sec: float = DRIVER_EXPIRE_SEC):
        super().__init__()
        self._plant = panda.MakeControllerPlant(inertials)
        self._scratch = self._plant.CreateDefaultContext()  # scratch for G(q), no state
        self._expire_us = expire_sec * 1e6  # inf: never expires
        self._command = self.DeclareAbstractInputPort(
            "command", AbstractValue.Make(lcmt_panda_command()))
        self._torque = self.DeclareVectorInputPort("torque", NUM_JOINTS)
        self._state = self.DeclareVectorInputPort("state", 2 * NUM_JOINTS)
        self._counts = self.DeclareDiscreteState(len(DriverCounts.get_fields()))
        self.DeclareVectorOutputPort("actuation", NUM_JOINTS, self._calc)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._count)

    def freshness(self, context) -> str:
        """``fresh``, ``expired`` or ``none`` for the command in ``context`` now."""
        message = self._command.Eval(context)
        if message.num_joint_torque != NUM_JOINTS:
            return "none"
        if abs(wall_clock_utime() - message.utime) > self._expire_us:
            return "expired"
        return "fresh"

    def _calc(self, context, output: BasicVector) -> None:
        x = self._state.Eval(context)
        gravity = gravity_torque(self._plant, self._scratch, x[:NUM_JOINTS])
        if self.freshness(context) == "fresh":
            tau_d = driver_torque_to_libfranka(self._torque.Eval(context))
        else:
            tau_d = -FALLBACK_DAMPING * x[NUM_JOINTS:]
        output.SetFromVector(libfranka_applied_torque(tau_d, gravity))

    def _count(self, context, discrete_state) -> None:
        counts = DriverCounts(context.get_discrete_state(self._counts).get_value().copy())
        kind = self.freshness(context)
        name = {"fresh": "fresh_ticks", "expired": "expired_ticks", "none": "no_command_ticks"}
        setattr(counts, name[kind], getattr(counts, name[kind]) + 1)
        if kind == "fresh":
            counts.last_fresh_wall_time = time.time()
        discrete_state.get_mutable_vector(self._counts).SetFromVector(counts[:])

    def counts(self, context) -> dict:
        c = DriverCounts(context.get_discrete_state(self._counts).get_value())
        return {"fresh_ticks": int(c.fresh_ticks), "expired_ticks": int(c.expired_ticks),
                "no_command_ticks": int(c.no_command_ticks),
                "last_fresh_wall_time": float(c.last_fresh_wall_time)}


def external_joint_torque(J: np.ndarray, wrench_on_tool: np.ndarray) -> np.ndarray:
    """libfranka's ``tau_ext_hat_filtered`` at rest for the wrench ``[F; M]`` ON the tool
    (world, at the tool point; J its 6x7 Jacobian): ``-J^T [F; M]``."""
    return -(J.T @ np.asarray(wrench_on_tool, dtype=float))


class ExternalJointTorque(LeafSystem):
    """``torque_external = -J^T [F_ext; M_ext]`` (7, :func:`external_joint_torque`) from the
    inputs ``state`` (14), ``F_ext``, ``M_ext`` (3 each, on the tool at the tool point)."""

    def __init__(self):
        super().__init__()
        self._chain = SerialChain.from_plant(panda.MakeControllerPlant("G"),
                                             tool_frame=panda.TOOL_TIP_FRAME)
        self._state = self.DeclareVectorInputPort("state", 2 * NUM_JOINTS)
        self._F = self.DeclareVectorInputPort("F_ext", 3)
        self._M = self.DeclareVectorInputPort("M_ext", 3)
        self.DeclareVectorOutputPort("torque_external", NUM_JOINTS, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        J = tool_jacobian(self._chain, self._state.Eval(context)[:NUM_JOINTS])
        wrench = np.concatenate([self._F.Eval(context), self._M.Eval(context)])
        output.SetFromVector(external_joint_torque(J, wrench))


class SensorMessageSource(LeafSystem):
    """The station's measured wrench as an F/T sensor driver publishes it (``lcmt_force_torque``).

    Inputs ``F_ext``, ``M_ext`` (3 each, world, at the tool point: the station sensor's output)
    and ``tool_rotation`` (9, R_WT row-major); output ``message``:
    :func:`mfi_drake.hardware.interface.wrench_to_sensor_message`, stamped with simulation time
    in milliseconds (the unit ``lcmt_force_torque`` declares).
    """

    def __init__(self):
        super().__init__()
        plant = panda.MakeControllerPlant("G")
        mass, self._p_OC_T, gravity = tool_sensor_constants(plant)
        self._weight = mass * np.asarray(gravity, dtype=float)
        self._F = self.DeclareVectorInputPort("F_ext", 3)
        self._M = self.DeclareVectorInputPort("M_ext", 3)
        self._R = self.DeclareVectorInputPort("tool_rotation", 9)
        self.DeclareAbstractOutputPort(
            "message", lambda: AbstractValue.Make(lcmt_force_torque()), self._calc)

    def _calc(self, context, output) -> None:
        raw = wrench_to_sensor_message(self._F.Eval(context), self._M.Eval(context),
                                       self._R.Eval(context), self._weight, self._p_OC_T,
                                       panda.P_TOOL_TIP)
        message = lcmt_force_torque()
        message.timestamp = int(round(context.get_time() * 1e3))
        message.fx, message.fy, message.fz, message.tx, message.ty, message.tz = (
            float(v) for v in raw)
        output.set_value(message)


@dataclass
class DriverHandles:
    """What a built simulated driver exposes (its station, the libfranka stage, loggers)."""

    diagram: Diagram
    station: Diagram
    libfranka: LibfrankaTorque
    loggers: dict = field(default_factory=dict)


def _add_command_path(builder, hardware: HardwareConfig, lcm, station, split, inertials: str,
                      expire_sec: float) -> tuple:
    """``lcmt_panda_command`` -> ``PandaCommandReceiver`` -> :class:`LibfrankaTorque` -> the
    station's actuation; returns (receiver, libfranka)."""
    command_cpp = builder.AddNamedSystem("command_subscriber", LcmSubscriberSystem.Make(
        hardware.command_channel, lcmt_panda_command, lcm, use_cpp_serializer=True))
    receiver = builder.AddNamedSystem(
        "command_receiver", PandaCommandReceiver(NUM_JOINTS, PandaControlMode.kTorque))
    builder.Connect(command_cpp.get_output_port(), receiver.GetInputPort("lcmt_panda_command"))
    builder.Connect(split.get_output_port(0), receiver.GetInputPort("position_measured"))
    command_py = builder.AddNamedSystem("command_messages", LcmSubscriberSystem.Make(
        hardware.command_channel, lcmt_panda_command, lcm))
    libfranka = builder.AddNamedSystem(
        "libfranka", LibfrankaTorque(inertials, hardware.period, expire_sec))
    builder.Connect(command_py.get_output_port(), libfranka.GetInputPort("command"))
    builder.Connect(receiver.GetOutputPort("torque"), libfranka.GetInputPort("torque"))
    builder.Connect(station.GetOutputPort("state"), libfranka.GetInputPort("state"))
    builder.Connect(libfranka.GetOutputPort("actuation"), station.GetInputPort("actuation"))
    return receiver, libfranka


def _add_status_path(builder, hardware: HardwareConfig, lcm, station, split, receiver,
                     libfranka) -> None:
    """State, commanded and applied torque and external joint torque -> ``PandaStatusSender``
    -> ``lcmt_panda_status`` every period."""
    external = builder.AddNamedSystem("external_joint_torque", ExternalJointTorque())
    builder.Connect(station.GetOutputPort("state"), external.GetInputPort("state"))
    for name in ("F_ext", "M_ext"):
        builder.Connect(station.GetOutputPort(name), external.GetInputPort(name))
    status = builder.AddNamedSystem("status_sender", PandaStatusSender(NUM_JOINTS))
    builder.Connect(split.get_output_port(0), status.GetInputPort("position_measured"))
    builder.Connect(split.get_output_port(1), status.GetInputPort("velocity_measured"))
    builder.Connect(receiver.GetOutputPort("torque"), status.GetInputPort("torque_commanded"))
    builder.Connect(libfranka.GetOutputPort("actuation"), status.GetInputPort("torque_measured"))
    builder.Connect(external.GetOutputPort("torque_external"),
                    status.GetInputPort("torque_external"))
    publisher = builder.AddNamedSystem("status_publisher", LcmPublisherSystem.Make(
        hardware.status_channel, lcmt_panda_status, lcm, publish_period=hardware.period,
        use_cpp_serializer=True))
    builder.Connect(status.get_output_port(), publisher.get_input_port())


def _add_sensor_path(builder, hardware: HardwareConfig, lcm, station) -> None:
    """The station's F/T sensor -> :class:`SensorMessageSource` -> ``lcmt_force_torque``."""
    kinematics = builder.AddNamedSystem("tool_kinematics",
                                        ToolPointKinematics(panda.MakeControllerPlant("G")))
    builder.Connect(station.GetOutputPort("state"), kinematics.GetInputPort("plant_state"))
    split = builder.AddNamedSystem("tool_kinematics_split", Demultiplexer([3, 3, 3, 9]))
    builder.Connect(kinematics.GetOutputPort("tool_kinematics"), split.get_input_port(0))
    sensor = builder.AddNamedSystem("ft_sensor_message", SensorMessageSource())
    for name in ("F_ext", "M_ext"):
        builder.Connect(station.GetOutputPort(name), sensor.GetInputPort(name))
    builder.Connect(split.get_output_port(3), sensor.GetInputPort("tool_rotation"))
    publisher = builder.AddNamedSystem("ft_publisher", LcmPublisherSystem.Make(
        hardware.ft_channel, lcmt_force_torque, lcm, publish_period=hardware.period))
    builder.Connect(sensor.GetOutputPort("message"), publisher.get_input_port())


def MakeSimulatedDriver(run_config, hardware: HardwareConfig, lcm: DrakeLcmInterface,
                        expire_sec: float = DRIVER_EXPIRE_SEC) -> DriverHandles:
    """The driver Diagram (named ``sim_driver``): station + LCM command/status/F-T, logged.
    Its subscribers listen on ``lcm`` itself: the caller pumps the bus between steps."""
    hardware.validate("hardware")
    # No actuation delay of its own: the LCM round trip is the latency, as on a real Panda.
    station_config = dataclasses.replace(
        run_config.scenario.station,
        plant=dataclasses.replace(run_config.scenario.station.plant, actuation_delay_steps=0))
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(station_config))
    split = builder.AddNamedSystem("state_split", Demultiplexer([NUM_JOINTS, NUM_JOINTS]))
    builder.Connect(station.GetOutputPort("state"), split.get_input_port(0))
    receiver, libfranka = _add_command_path(builder, hardware, lcm, station, split,
                                            station_config.plant.inertials, expire_sec)
    _add_status_path(builder, hardware, lcm, station, split, receiver, libfranka)
    _add_sensor_path(builder, hardware, lcm, station)
    loggers = {}
    for name, port in (("state", station.GetOutputPort("state")),
                       ("x", station.GetOutputPort("tool_position")),
                       ("F_ext", station.GetOutputPort("F_ext")),
                       ("F_true", station.GetOutputPort("F_true")),
                       ("actuation", libfranka.GetOutputPort("actuation")),
                       ("torque_commanded", receiver.GetOutputPort("torque"))):
        loggers[name] = builder.AddNamedSystem(f"log_{name}", VectorLogSink(port.size(),
                                                                            DRIVER_LOG_PERIOD))
        builder.Connect(port, loggers[name].get_input_port())
    diagram = builder.Build()
    diagram.set_name("sim_driver")
    return DriverHandles(diagram, station, libfranka, loggers)


def driver_log(handles: DriverHandles, context) -> dict[str, np.ndarray]:
    """The driver's logs: ``t`` and one (N, width) array per logger."""
    out = {}
    for name, sink in handles.loggers.items():
        log = sink.FindLog(context)
        out[name] = log.data().T
        out["t"] = log.sample_times()
    return out


def controller_silent_for(handles: DriverHandles, context, now: float) -> float:
    """Wall seconds since the last fresh command (inf if none came yet)."""
    last = handles.libfranka.counts(handles.libfranka.GetMyContextFromRoot(context))[
        "last_fresh_wall_time"]
    return now - last if last > 0 else math.inf
