"""The hardware interface: the simulated station's ports, served by a Panda over LCM.

``MakeHardwareInterface(config, lcm, ...)`` builds a Diagram named ``hardware`` that a
controller builder wires exactly as it wires the station: input ``actuation`` (7, N m, the
controller's full torque); outputs ``state`` (14), ``tool_position``, ``tool_velocity``,
``tool_angular_velocity``, ``F_ext``, ``M_ext`` (3 each, world, at the tool point),
``torque_command`` (7, what is sent) and ``stop_code`` (1, :data:`STOP_REASONS`). What the
driver (drake-franka-driver, torque mode) needs and gives, with its sources:
docs/design/hardware.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from drake import lcmt_force_torque, lcmt_panda_command, lcmt_panda_status
from pydrake.common.containers import namedview
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcmInterface
from pydrake.manipulation import PandaStatusReceiver
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmSubscriberSystem
from pydrake.systems.primitives import Demultiplexer, Multiplexer

from mfi_drake.hardware.config import HardwareConfig
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain, kinematics
from mfi_drake.station.sensor import STATE_SIZE as SENSOR_STATE_SIZE
from mfi_drake.station.sensor import SensorConfig, sensor_parameters, sensor_sample_kernel
from mfi_drake.station.station import TOOL_KINEMATICS_OUTPUTS, ToolPointKinematics

NUM_JOINTS = panda.NUM_JOINTS

#: stop_code -> reason. 0 is running; every other code ends the run with zero torque.
STOP_REASONS = ("running", "stale_status", "reflex", "user_stopped", "invalid_status",
                "nonfinite_status", "stale_ft", "nonfinite_wrench", "nonfinite_command")
STOP_CODES = {name: code for code, name in enumerate(STOP_REASONS)}
#: The monitor's bookkeeping (discrete state): the last stamps and the wall time each was
#: first seen, and the wall time of the stop.
MonitorBook = namedview("MonitorBook", ["status_utime", "status_seen", "ft_stamp", "ft_seen",
                                        "stop_time"])
#: robot_mode values of lcmt_panda_status that stop the run.
STOPPING_MODES = {lcmt_panda_status.kReflex: "reflex",
                  lcmt_panda_status.kUserStopped: "user_stopped"}


def wall_clock_utime() -> int:
    """Microseconds since the epoch, the clock drake-franka-driver compares ``utime`` with."""
    return time.time_ns() // 1000


def gravity_torque(plant: MultibodyPlant, context, q: np.ndarray) -> np.ndarray:
    """``G^(q)``: the joint torque that holds the model against gravity (N m), the sign of
    libfranka's ``tau_g``: minus Drake's ``CalcGravityGeneralizedForces``."""
    plant.SetPositions(context, q)
    return -plant.CalcGravityGeneralizedForces(context)


def torque_command(tau: np.ndarray, gravity: np.ndarray | None, stop_code: int) -> np.ndarray:
    """The torque sent (N m, libfranka's ``franka::Torques``, without gravity): zero once
    stopped or if anything is non-finite, else ``tau - G^`` (``gravity`` None: ``tau``)."""
    if stop_code != 0:
        return np.zeros(NUM_JOINTS)
    command = tau - gravity if gravity is not None else np.array(tau, dtype=float)
    if not np.all(np.isfinite(command)):
        return np.zeros(NUM_JOINTS)
    return command


class StatusMonitor(LeafSystem):
    """Latches the first reason to stop (:data:`STOP_REASONS`) at every 1 ms tick.

    .. pydrake_system::

        name: StatusMonitor
        input_ports:
        - status
        - ft
        - tau
        - F_ext
        - M_ext
        output_ports:
        - stop_code

    ``status`` (``lcmt_panda_status``) and ``ft`` (``lcmt_force_torque``, read only with
    ``check_ft``) are messages, ``tau`` (7) the controller's torque, ``F_ext``, ``M_ext`` (3)
    the interface's wrench. Discrete state: ``stop_code`` (never changes once non-zero) and
    the :data:`MonitorBook`. A channel is stale when its stamp has not changed for its timeout
    on ``clock`` (wall time, s), divided by ``realtime_rate``.
    """

    def __init__(self, config: HardwareConfig, check_ft: bool,
                 clock: Callable[[], float] = time.monotonic):
        super().__init__()
        self._check_ft, self._clock = check_ft, clock
        # Timeouts are in the robot's time: a rehearsal slowed to realtime_rate r waits 1/r.
        self._status_timeout = config.status_timeout / config.realtime_rate
        self._ft_timeout = config.ft_timeout / config.realtime_rate
        self._use_tau_ext = config.wrench_source == "joint_torque_external"
        self._status = self.DeclareAbstractInputPort(
            "status", AbstractValue.Make(lcmt_panda_status()))
        self._ft = self.DeclareAbstractInputPort("ft", AbstractValue.Make(lcmt_force_torque()))
        self._tau = self.DeclareVectorInputPort("tau", NUM_JOINTS)
        self._F = self.DeclareVectorInputPort("F_ext", 3)
        self._M = self.DeclareVectorInputPort("M_ext", 3)
        self._code = self.DeclareDiscreteState(1)
        self._book = self.DeclareDiscreteState(len(MonitorBook.get_fields()))
        self.DeclareStateOutputPort("stop_code", self._code)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)

    def _initialize(self, context, discrete_state) -> None:
        now = self._clock()
        ft = self._ft.Eval(context).timestamp if self._check_ft else 0.0
        book = MonitorBook(np.zeros(len(MonitorBook.get_fields())))
        book.status_utime, book.status_seen = self._status.Eval(context).utime, now
        book.ft_stamp, book.ft_seen, book.stop_time = ft, now, math.nan
        discrete_state.get_mutable_vector(self._book).SetFromVector(book[:])

    def _update(self, context, discrete_state) -> None:
        if context.get_discrete_state(self._code).GetAtIndex(0) != 0:
            return
        book = MonitorBook(context.get_discrete_state(self._book).get_value().copy())
        now = self._clock()
        reason = self.reason_to_stop(context, book, now)
        if reason != "running":
            discrete_state.get_mutable_vector(self._code).SetAtIndex(0, STOP_CODES[reason])
            book.stop_time = now
        discrete_state.get_mutable_vector(self._book).SetFromVector(book[:])

    def reason_to_stop(self, context, book, now: float) -> str:
        """The first reason to stop at wall time ``now`` (updates ``book``'s stamps)."""
        status = self._status.Eval(context)
        if (status.num_joints != NUM_JOINTS or len(status.joint_position) != NUM_JOINTS
                or len(status.joint_velocity) != NUM_JOINTS):
            return "invalid_status"
        if status.robot_mode in STOPPING_MODES:
            return STOPPING_MODES[status.robot_mode]
        values = list(status.joint_position) + list(status.joint_velocity)
        if self._use_tau_ext:
            values += list(status.joint_torque_external)
        if not all(math.isfinite(x) for x in values):
            return "nonfinite_status"
        if status.utime != book.status_utime:
            book.status_utime, book.status_seen = status.utime, now
        elif now - book.status_seen > self._status_timeout:
            return "stale_status"
        if self._check_ft:
            ft = self._ft.Eval(context)
            if ft.timestamp != book.ft_stamp:
                book.ft_stamp, book.ft_seen = ft.timestamp, now
            elif now - book.ft_seen > self._ft_timeout:
                return "stale_ft"
        wrench = np.concatenate([self._F.Eval(context), self._M.Eval(context)])
        if not np.all(np.isfinite(wrench)):
            return "nonfinite_wrench"
        if not np.all(np.isfinite(self._tau.Eval(context))):
            return "nonfinite_command"
        return "running"

    def stop_reason(self, context) -> str:
        return STOP_REASONS[int(context.get_discrete_state(self._code).GetAtIndex(0))]


class TorqueCommandSender(LeafSystem):
    """Publishes ``lcmt_panda_command`` (torque mode) every ``period``, wall-clock stamped.

    .. pydrake_system::

        name: TorqueCommandSender
        input_ports:
        - tau
        - state
        - stop_code
        output_ports:
        - torque_command

    ``tau`` (7) the controller's torque, ``state`` (14, for ``G^(q)``; ``gravity_plant`` None:
    none subtracted), ``stop_code`` (1). The periodic publish sends :func:`torque_command`;
    the output is the same torque, for the log. ``on_publish(message, wall_utime)`` is called
    after each publish (a probe for tests).
    """

    def __init__(self, lcm: DrakeLcmInterface, channel: str, period: float,
                 gravity_plant: MultibodyPlant | None,
                 on_publish: Callable[[lcmt_panda_command, int], None] | None = None):
        super().__init__()
        self._lcm, self._channel, self._on_publish = lcm, channel, on_publish
        self._plant = gravity_plant
        # A scratch context for G^(q): it carries nothing between calls.
        self._scratch = gravity_plant.CreateDefaultContext() if gravity_plant else None
        self._tau = self.DeclareVectorInputPort("tau", NUM_JOINTS)
        self._state = self.DeclareVectorInputPort("state", 2 * NUM_JOINTS)
        self._stop = self.DeclareVectorInputPort("stop_code", 1)
        self.DeclareVectorOutputPort("torque_command", NUM_JOINTS, self._calc)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)

    def command(self, context) -> np.ndarray:
        code = int(self._stop.Eval(context)[0])
        if code != 0:
            return np.zeros(NUM_JOINTS)
        gravity = None
        if self._plant is not None:
            q = self._state.Eval(context)[:NUM_JOINTS]
            if not np.all(np.isfinite(q)):
                return np.zeros(NUM_JOINTS)
            gravity = gravity_torque(self._plant, self._scratch, q)
        return torque_command(self._tau.Eval(context), gravity, code)

    def _calc(self, context, output: BasicVector) -> None:
        output.SetFromVector(self.command(context))

    def _publish(self, context) -> None:
        self.publish_torque(self.command(context))

    def publish_torque(self, torque: np.ndarray) -> None:
        """Sends one torque command now, in the fields drake-franka-driver's torque mode
        checks, stamped from the wall clock just before ``Publish`` (also the runner's final
        zero)."""
        message = lcmt_panda_command()
        message.control_mode_expected = lcmt_panda_status.CONTROL_MODE_TORQUE
        message.num_joint_position = 0
        message.num_joint_velocity = 0
        message.num_joint_torque = NUM_JOINTS
        message.joint_torque = [float(x) for x in torque]
        message.utime = wall_clock_utime()
        self._lcm.Publish(self._channel, message.encode())
        if self._on_publish is not None:
            self._on_publish(message, wall_clock_utime())


def wrench_to_sensor_message(F_ext: np.ndarray, M_ext: np.ndarray, R_WT: np.ndarray,
                             tool_weight_W: np.ndarray, p_OC_T: np.ndarray,
                             p_OT_T: np.ndarray) -> np.ndarray:
    """What an F/T sensor between flange and tool reads, ``[f; tau]`` (6, tool frame, about the
    tool frame origin O): the wrench the tool exerts on the sensor for the external wrench
    ``[F_ext; M_ext]`` on the tool (world, about the tool point T) and the tool's weight
    ``m g`` (world, N); the inverse of
    :func:`mfi_drake.station.sensor.external_wrench_from_weld_reaction`."""
    R = np.asarray(R_WT, dtype=float).reshape(3, 3)
    p_OC_W, p_OT_W = R @ p_OC_T, R @ p_OT_T
    force_on_sensor = F_ext + tool_weight_W
    moment_on_sensor = M_ext + np.cross(p_OT_W, F_ext) + np.cross(p_OC_W, tool_weight_W)
    return np.concatenate([R.T @ force_on_sensor, R.T @ moment_on_sensor])


def tool_sensor_constants(plant: MultibodyPlant) -> tuple[float, np.ndarray, np.ndarray]:
    """(tool mass, its CoM in the tool frame, gravity vector) of our model."""
    mass, p_OC_T = panda.tool_mass_properties(plant)
    return mass, np.asarray(p_OC_T, dtype=float), plant.gravity_field().gravity_vector()


class ForceTorqueMessageWrench(LeafSystem):
    """``[F_ext; M_ext]`` (world, at the tool point) from ``lcmt_force_torque`` messages.

    .. pydrake_system::

        name: ForceTorqueMessageWrench
        input_ports:
        - ft
        - tool_rotation
        output_ports:
        - wrench

    ``ft``: the wrench the tool exerts on the sensor (tool frame, about its origin; the
    convention: docs/design/hardware.md); ``tool_rotation`` (9, R_WT row-major). Each sample is
    the station sensor's compiled step (:func:`mfi_drake.station.sensor.sensor_sample_kernel`:
    to world, tool gravity removed, tare, low-pass) with no noise or faults; the output applies
    it to the current message from the committed state (direct feedthrough), and a periodic
    update commits the sensor's state.
    """

    def __init__(self, config: HardwareConfig, plant: MultibodyPlant):
        super().__init__()
        mass, p_OC_T, gravity = tool_sensor_constants(plant)
        processing = SensorConfig(period=config.period, noise_force=0.0, noise_torque=0.0,
                                  cutoff_frequency=config.ft_cutoff_frequency,
                                  tare_duration=config.tare_duration)
        processing.validate("hardware.ft_processing")
        self._params = sensor_parameters(processing, mass, p_OC_T, panda.P_TOOL_TIP, gravity)
        self._samples = np.zeros(10)  # no noise, no faults: the message is the measurement
        # Scratch buffers of each sample, filled and read within one call (no state).
        self._reaction = np.zeros(6)
        self._scratch = np.zeros(SENSOR_STATE_SIZE)
        self._F, self._M = np.zeros(3), np.zeros(3)
        self._ft = self.DeclareAbstractInputPort("ft", AbstractValue.Make(lcmt_force_torque()))
        self._rotation = self.DeclareVectorInputPort("tool_rotation", 9)
        self._internal = self.DeclareDiscreteState(SENSOR_STATE_SIZE)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareVectorOutputPort("wrench", 6, self._calc)

    def _sample(self, context, state: np.ndarray) -> None:
        m = self._ft.Eval(context)
        # SpatialForce coefficients [moment; force] of the sensor's push on the tool.
        self._reaction[:] = (-m.tx, -m.ty, -m.tz, -m.fx, -m.fy, -m.fz)
        sensor_sample_kernel(np.ascontiguousarray(self._rotation.Eval(context)), self._reaction,
                             self._samples, context.get_time(), self._params, state, self._F,
                             self._M)

    def _calc(self, context, output: BasicVector) -> None:
        self._scratch[:] = context.get_discrete_state(self._internal).get_value()
        self._sample(context, self._scratch)
        output.SetFromVector(np.concatenate([self._F, self._M]))

    def _update(self, context, discrete_state) -> None:
        self._sample(context, discrete_state.get_mutable_value(self._internal))


def tool_jacobian(chain: SerialChain, q: np.ndarray) -> np.ndarray:
    """The tool point's geometric Jacobian ``[J_v; J_w]`` (6x7, world) of our model."""
    R, p, J, Jdot, V = np.zeros((3, 3)), np.zeros(3), np.zeros((6, chain.n)), \
        np.zeros((6, chain.n)), np.zeros(6)
    kinematics(np.ascontiguousarray(q, dtype=float), np.zeros(chain.n), chain.arrays,
               R, p, J, Jdot, V)
    return J


def wrench_from_joint_torque(J: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
    """``[F; M]`` with ``J^T [F; M] = tau_ext`` in least squares, ``(J J^T)^-1 J tau_ext``
    (exact when ``tau_ext`` is in the range of ``J^T``)."""
    return np.linalg.solve(J @ J.T, J @ tau_ext)


class ExternalTorqueWrench(LeafSystem):
    """``[F_ext; M_ext]`` (6, world, at the tool point) from ``joint_torque_external``.

    Inputs ``state`` (14) and ``torque_external`` (7, from ``PandaStatusReceiver``); output
    ``wrench = sign * (J J^T)^-1 J tau_ext`` (:func:`wrench_from_joint_torque`, J of our model
    at the measured q), ``sign`` the config's ``joint_torque_external_sign`` (libfranka's -1).
    """

    def __init__(self, config: HardwareConfig, plant: MultibodyPlant):
        super().__init__()
        self._chain = SerialChain.from_plant(plant, tool_frame=panda.TOOL_TIP_FRAME)
        self._sign = float(config.joint_torque_external_sign)
        self._state = self.DeclareVectorInputPort("state", 2 * NUM_JOINTS)
        self._tau_ext = self.DeclareVectorInputPort("torque_external", NUM_JOINTS)
        self.DeclareVectorOutputPort("wrench", 6, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        q = self._state.Eval(context)[:NUM_JOINTS]
        tau_ext = self._tau_ext.Eval(context)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(tau_ext))):
            output.SetFromVector(np.full(6, np.nan))
            return
        output.SetFromVector(self._sign * wrench_from_joint_torque(
            tool_jacobian(self._chain, q), tau_ext))


def MakeHardwareInterface(config: HardwareConfig, lcm: DrakeLcmInterface,
                          gravity_model: tuple[str, float] = ("RL", 1.0),
                          clock: Callable[[], float] = time.monotonic,
                          on_publish=None) -> Diagram:
    """The interface Diagram (named ``hardware``; its ports: the module docstring) on the bus
    ``lcm``, pumped by the caller between ticks. ``gravity_model`` (inertial set, mass scale):
    the model whose ``G^(q)`` is subtracted from the command; ``clock``: the monitor's."""
    config.validate("hardware")
    builder = DiagramBuilder()
    status_cpp = builder.AddNamedSystem("status_subscriber", LcmSubscriberSystem.Make(
        config.status_channel, lcmt_panda_status, lcm, use_cpp_serializer=True))
    receiver = builder.AddNamedSystem("status_receiver", PandaStatusReceiver(NUM_JOINTS))
    builder.Connect(status_cpp.get_output_port(), receiver.get_input_port())
    status_py = builder.AddNamedSystem("status_messages", LcmSubscriberSystem.Make(
        config.status_channel, lcmt_panda_status, lcm))

    state = builder.AddNamedSystem("state_mux", Multiplexer([NUM_JOINTS, NUM_JOINTS]))
    builder.Connect(receiver.GetOutputPort("position_measured"), state.get_input_port(0))
    builder.Connect(receiver.GetOutputPort("velocity_measured"), state.get_input_port(1))

    model = panda.MakeControllerPlant("G")  # kinematics only: geometry is the same in G, RL
    kinematics_system = builder.AddNamedSystem("tool_kinematics", ToolPointKinematics(model))
    builder.Connect(state.get_output_port(), kinematics_system.GetInputPort("plant_state"))
    split = builder.AddNamedSystem("tool_kinematics_split", Demultiplexer([3, 3, 3, 9]))
    builder.Connect(kinematics_system.GetOutputPort("tool_kinematics"), split.get_input_port(0))

    use_ft = config.wrench_source == "ft_sensor"
    if use_ft:
        ft = builder.AddNamedSystem("ft_messages", LcmSubscriberSystem.Make(
            config.ft_channel, lcmt_force_torque, lcm))
        wrench = builder.AddNamedSystem("ft_wrench", ForceTorqueMessageWrench(config, model))
        builder.Connect(ft.get_output_port(), wrench.GetInputPort("ft"))
        builder.Connect(split.get_output_port(3), wrench.GetInputPort("tool_rotation"))
    else:
        wrench = builder.AddNamedSystem("external_torque_wrench",
                                        ExternalTorqueWrench(config, model))
        builder.Connect(state.get_output_port(), wrench.GetInputPort("state"))
        builder.Connect(receiver.GetOutputPort("torque_external"),
                        wrench.GetInputPort("torque_external"))
    wrench_split = builder.AddNamedSystem("wrench_split", Demultiplexer([3, 3]))
    builder.Connect(wrench.GetOutputPort("wrench"), wrench_split.get_input_port(0))
    F_port, M_port = wrench_split.get_output_port(0), wrench_split.get_output_port(1)

    monitor = builder.AddNamedSystem("monitor", StatusMonitor(config, use_ft, clock))
    builder.Connect(status_py.get_output_port(), monitor.GetInputPort("status"))
    if use_ft:  # else the monitor's ft input stays unconnected (never evaluated)
        builder.Connect(ft.get_output_port(), monitor.GetInputPort("ft"))
    builder.Connect(F_port, monitor.GetInputPort("F_ext"))
    builder.Connect(M_port, monitor.GetInputPort("M_ext"))

    gravity_plant = None
    if not config.command_includes_gravity:
        gravity_plant = panda.MakeControllerPlant(*gravity_model)
    sender = builder.AddNamedSystem("command_sender", TorqueCommandSender(
        lcm, config.command_channel, config.period, gravity_plant, on_publish))
    builder.Connect(state.get_output_port(), sender.GetInputPort("state"))
    builder.Connect(monitor.GetOutputPort("stop_code"), sender.GetInputPort("stop_code"))

    builder.ExportInput(sender.GetInputPort("tau"), "actuation")
    builder.ConnectInput("actuation", monitor.GetInputPort("tau"))
    builder.ExportOutput(state.get_output_port(), "state")
    for i, name in enumerate(TOOL_KINEMATICS_OUTPUTS):
        builder.ExportOutput(split.get_output_port(i), name)
    builder.ExportOutput(F_port, "F_ext")
    builder.ExportOutput(M_port, "M_ext")
    builder.ExportOutput(sender.GetOutputPort("torque_command"), "torque_command")
    builder.ExportOutput(monitor.GetOutputPort("stop_code"), "stop_code")
    diagram = builder.Build()
    diagram.set_name("hardware")
    return diagram
