"""The Panda LCM conventions the hardware path relies on, checked on messages built the way
RobotLocomotion/drake-franka-driver builds them (``franka-driver/franka_driver.cc``, commit
0a42044, over libfranka 0.9.0 / 0.10.0).

``publish_robot_state`` below transcribes ``PandaDriver::PublishRobotState``; ``RobotState``
holds the ``franka::RobotState`` fields it copies, filled from a known physical situation (the
arm at rest, a known wrench on the tool) with libfranka's definitions
(``include/franka/robot_state.h``). Each test then checks what our interface, or our simulated
driver, makes of it. Tier 1/2: no closed-loop simulation beyond a few driver steps.
"""

from dataclasses import dataclass, field

import numpy as np
import pytest
from drake import lcmt_force_torque, lcmt_panda_command, lcmt_panda_status
from pydrake.lcm import DrakeLcm
from pydrake.manipulation import PandaStatusReceiver
from pydrake.math import RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.lcm import LcmSubscriberSystem, _Serializer_

from mfi_drake.hardware.config import HardwareConfig
from mfi_drake.hardware.driver import (
    FALLBACK_DAMPING,
    ExternalJointTorque,
    LibfrankaTorque,
    MakeSimulatedDriver,
    SensorMessageSource,
    driver_torque_to_libfranka,
    external_joint_torque,
    libfranka_applied_torque,
)
from mfi_drake.hardware.interface import (
    ExternalTorqueWrench,
    ForceTorqueMessageWrench,
    MakeHardwareInterface,
    MonitorBook,
    StatusMonitor,
    TorqueCommandSender,
    gravity_torque,
    tool_jacobian,
    tool_sensor_constants,
    wall_clock_utime,
    wrench_from_joint_torque,
)
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import RunHandles, initialize_context

RNG = np.random.default_rng(7)
#: franka::RobotMode -> lcmt_panda_status robot_mode, the switch in PublishRobotState.
ROBOT_MODES = {"kOther": lcmt_panda_status.kOther, "kIdle": lcmt_panda_status.kIdle,
               "kMove": lcmt_panda_status.kMove, "kGuiding": lcmt_panda_status.kGuiding,
               "kReflex": lcmt_panda_status.kReflex,
               "kUserStopped": lcmt_panda_status.kUserStopped,
               "kAutomaticErrorRecovery": lcmt_panda_status.kAutomaticErrorRecovery}
STATUS_SERIALIZER = _Serializer_[lcmt_panda_status]()


@dataclass
class RobotState:
    """The ``franka::RobotState`` fields drake-franka-driver copies into its status."""

    q: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray
    tau_J_d: np.ndarray
    tau_ext_hat_filtered: np.ndarray
    q_d: np.ndarray = field(default_factory=lambda: np.zeros(7))
    dq_d: np.ndarray = field(default_factory=lambda: np.zeros(7))
    ddq_d: np.ndarray = field(default_factory=lambda: np.zeros(7))
    control_command_success_rate: float = 1.0
    robot_mode: str = "kMove"
    time_ms: int = 123456


def publish_robot_state(state: RobotState, now_utime: int) -> lcmt_panda_status:
    """``PandaDriver::PublishRobotState``, field by field; ``now_utime`` its
    ``system_clock`` in microseconds."""
    status = lcmt_panda_status()
    status.num_joints = 7
    status.utime = now_utime
    status.joint_position = list(state.q)
    status.joint_position_desired = list(state.q_d)
    status.joint_velocity = list(state.dq)
    status.joint_velocity_desired = list(state.dq_d)
    status.joint_acceleration_desired = list(state.ddq_d)
    status.joint_torque = list(state.tau_J)
    status.joint_torque_desired = list(state.tau_J_d)
    status.joint_torque_external = list(state.tau_ext_hat_filtered)
    status.control_command_success_rate = state.control_command_success_rate
    status.robot_mode = ROBOT_MODES[state.robot_mode]
    status.robot_utime = state.time_ms * 1000
    return status


def robot_model():
    """The robot's own model (libfranka's, here our "RL" set), with the tool."""
    plant = panda.MakeControllerPlant("RL")
    return plant, plant.CreateDefaultContext()


def chain():
    return SerialChain.from_plant(panda.MakeControllerPlant("G"),
                                  tool_frame=panda.TOOL_TIP_FRAME)


def at_rest_with_push(q: np.ndarray, wrench_on_tool: np.ndarray) -> RobotState:
    """The arm held at rest at ``q`` by its controller against ``[F; M]`` on the tool (world, at
    the tool point). Link statics: ``tau_J = g(q) - J^T [F; M]``. libfranka: ``tau_J_d`` is the
    desired torque "without gravity" (here ``-J^T [F; M]``, what holds the push) and
    ``tau_ext_hat_filtered`` "the error between tau_J and the expected torques given by the
    robot model" (``g(q)`` at rest)."""
    plant, context = robot_model()
    g = gravity_torque(plant, context, q)
    push = tool_jacobian(chain(), q).T @ wrench_on_tool
    tau_J = g - push
    return RobotState(q=q, dq=np.zeros(7), tau_J=tau_J, tau_J_d=-push,
                      tau_ext_hat_filtered=tau_J - g)


def on_the_wire(status: lcmt_panda_status) -> bytes:
    return status.encode()


def receiver_outputs(data: bytes) -> dict:
    """Drake's ``PandaStatusReceiver`` (the interface's) on the C++ message of ``data``."""
    receiver = PandaStatusReceiver(7)
    context = receiver.CreateDefaultContext()
    value = STATUS_SERIALIZER.CreateDefaultValue()
    STATUS_SERIALIZER.Deserialize(data, value)
    receiver.get_input_port().FixValue(context, value)
    return {receiver.get_output_port(i).get_name(): receiver.get_output_port(i).Eval(context)
            for i in range(receiver.num_output_ports())}


def interface_wrench(state: RobotState, config: HardwareConfig) -> np.ndarray:
    """``[F_ext; M_ext]`` of the interface's ``ExternalTorqueWrench`` for the driver's status."""
    outputs = receiver_outputs(on_the_wire(publish_robot_state(state, wall_clock_utime())))
    system = ExternalTorqueWrench(config, panda.MakeControllerPlant("G"))
    context = system.CreateDefaultContext()
    system.GetInputPort("state").FixValue(context, np.concatenate(
        [outputs["position_measured"], outputs["velocity_measured"]]))
    system.GetInputPort("torque_external").FixValue(context, outputs["torque_external"])
    return system.GetOutputPort("wrench").Eval(context)


# -- (a) joint_torque_external: libfranka's tau_ext_hat_filtered, unchanged -------------------
def test_external_torque_of_a_known_push_gives_the_push_with_the_default_sign():
    """A surface pushing the tool up (+z world) and sideways, with a moment: the driver's
    ``joint_torque_external`` is ``-J^T [F; M]``; the default sign (-1) recovers ``[F; M]``,
    the force ON the tool, and +1 would report the push reversed."""
    q = panda.Q_HOME + RNG.normal(0.0, 0.1, 7)
    wrench = np.array([3.0, -2.0, 10.0, 0.1, -0.2, 0.05])
    state = at_rest_with_push(q, wrench)
    J = tool_jacobian(chain(), q)
    np.testing.assert_allclose(state.tau_ext_hat_filtered, -J.T @ wrench, atol=1e-9)
    # libfranka's own wrench from this torque, O_F_ext_hat_K = pinv(J^T) tau_ext, is "positive"
    # for "forces applied by the robot to the environment": the force part is -F.
    np.testing.assert_allclose(wrench_from_joint_torque(J, state.tau_ext_hat_filtered)[:3],
                               -wrench[:3], atol=1e-9)

    assert HardwareConfig().joint_torque_external_sign == -1.0
    recovered = interface_wrench(state, HardwareConfig(wrench_source="joint_torque_external"))
    np.testing.assert_allclose(recovered, wrench, atol=1e-9)
    assert recovered[2] > 9.9  # the surface pushes the tool up: +z
    flipped = interface_wrench(state, HardwareConfig(wrench_source="joint_torque_external",
                                                     joint_torque_external_sign=1.0))
    np.testing.assert_allclose(flipped, -wrench, atol=1e-9)


def test_simulated_driver_reports_external_torque_with_libfranka_sign():
    """Our simulated driver's ``ExternalJointTorque`` gives the ``tau_ext_hat_filtered`` the
    real robot reports for the same push (``-J^T [F; M]``), not ``+J^T [F; M]``."""
    q = panda.Q_HOME + RNG.normal(0.0, 0.1, 7)
    wrench = np.array([-4.0, 1.0, 8.0, 0.0, 0.3, -0.1])
    system = ExternalJointTorque()
    context = system.CreateDefaultContext()
    system.GetInputPort("state").FixValue(context, np.concatenate([q, np.zeros(7)]))
    system.GetInputPort("F_ext").FixValue(context, wrench[:3])
    system.GetInputPort("M_ext").FixValue(context, wrench[3:])
    expected = at_rest_with_push(q, wrench).tau_ext_hat_filtered
    np.testing.assert_allclose(system.GetOutputPort("torque_external").Eval(context), expected,
                               atol=1e-9)
    np.testing.assert_allclose(external_joint_torque(tool_jacobian(chain(), q), wrench),
                               expected, atol=1e-9)


# -- (b) the torque command: without gravity, libfranka adds it (not Coriolis) -----------------
def _sent_command(tau: np.ndarray, q: np.ndarray, gravity_plant) -> lcmt_panda_command:
    lcm = DrakeLcm("memq://")
    received = []
    lcm.Subscribe("PANDA_COMMAND", lambda data: received.append(lcmt_panda_command.decode(data)))
    sender = TorqueCommandSender(lcm, "PANDA_COMMAND", 0.001, gravity_plant)
    context = sender.CreateDefaultContext()
    sender.GetInputPort("tau").FixValue(context, tau)
    sender.GetInputPort("state").FixValue(context, np.concatenate([q, np.zeros(7)]))
    sender.GetInputPort("stop_code").FixValue(context, [0.0])
    sender.publish_torque(sender.command(context))
    lcm.HandleSubscriptions(0)
    assert len(received) == 1
    return received[0]


def test_command_passes_the_driver_checks_and_libfranka_adds_back_the_gravity_we_removed():
    """The controller's torque includes its model's gravity; the interface sends it less
    ``G^(q)`` with the fields ``DoTorqueControl`` checks; the driver passes it on unchanged
    (default flags) and libfranka applies ``tau_d + tau_g``: the controller's torque, to
    round-off, when the robot's gravity is the model's. Coriolis is the controller's to send."""
    plant, context = robot_model()
    q = panda.Q_HOME + RNG.normal(0.0, 0.1, 7)
    G = gravity_torque(plant, context, q)
    assert np.abs(G).max() > 5.0
    tau = G + RNG.normal(0.0, 3.0, 7)  # the controller's torque: gravity + task + Coriolis
    message = _sent_command(tau, q, plant)
    assert message.control_mode_expected == lcmt_panda_status.CONTROL_MODE_TORQUE
    assert (message.num_joint_position, message.num_joint_velocity,
            message.num_joint_torque) == (0, 0, 7)
    assert abs(wall_clock_utime() - message.utime) < 0.1e6  # within --expire_sec
    np.testing.assert_allclose(message.joint_torque, tau - G, atol=1e-12)
    tau_d = driver_torque_to_libfranka(message.joint_torque)
    applied = libfranka_applied_torque(tau_d, G)
    np.testing.assert_allclose(applied, tau, atol=1e-9)
    # Had the gravity been left in, the arm would get it twice.
    assert np.abs(libfranka_applied_torque(tau, G) - tau).max() > 5.0


def test_command_with_gravity_needs_the_drivers_mbp_gravity_removal():
    """``command_includes_gravity``: the driver's ``--remove_gravity_compensation=true`` adds
    its gravity vector; with ``--use_mbp`` that is Drake's gravity force ``-G`` and libfranka's
    ``+G`` cancels it; with Franka's ``model.gravity`` (``+G``) the arm gets ``2 G`` extra."""
    plant, context = robot_model()
    q = panda.Q_HOME + RNG.normal(0.0, 0.1, 7)
    G = gravity_torque(plant, context, q)
    tau = G + RNG.normal(0.0, 3.0, 7)
    message = _sent_command(tau, q, None)  # command_includes_gravity: no G^ subtracted
    np.testing.assert_allclose(message.joint_torque, tau, atol=1e-12)
    plant.SetPositions(context, q)
    drake_gravity_force = plant.CalcGravityGeneralizedForces(context)
    with_mbp = libfranka_applied_torque(
        driver_torque_to_libfranka(message.joint_torque, drake_gravity_force), G)
    np.testing.assert_allclose(with_mbp, tau, atol=1e-9)
    franka_model = libfranka_applied_torque(driver_torque_to_libfranka(message.joint_torque, G), G)
    np.testing.assert_allclose(franka_model, tau + 2.0 * G, atol=1e-9)


def test_simulated_driver_applies_the_command_plus_gravity_or_the_drivers_fallback():
    """``LibfrankaTorque``: a fresh command gets the robot's gravity added; a stale one (more
    than 0.1 s from the wall clock) or none gives ``G(q) - kd v`` with the driver's kd."""
    system = LibfrankaTorque("RL", 0.001)
    context = system.CreateDefaultContext()
    plant, plant_context = robot_model()
    q, v = panda.Q_HOME + RNG.normal(0.0, 0.1, 7), RNG.normal(0.0, 0.2, 7)
    G = gravity_torque(plant, plant_context, q)
    torque = RNG.normal(0.0, 3.0, 7)
    system.GetInputPort("state").FixValue(context, np.concatenate([q, v]))
    system.GetInputPort("torque").FixValue(context, torque)
    message = lcmt_panda_command()
    message.control_mode_expected = lcmt_panda_status.CONTROL_MODE_TORQUE
    message.num_joint_torque = 7
    message.joint_torque = list(torque)
    message.utime = wall_clock_utime()
    system.GetInputPort("command").FixValue(context, message)
    np.testing.assert_allclose(system.GetOutputPort("actuation").Eval(context), torque + G,
                               atol=1e-9)
    message.utime -= 200_000  # 0.2 s old
    system.GetInputPort("command").FixValue(context, message)
    np.testing.assert_allclose(FALLBACK_DAMPING, [37.5, 50.0, 37.5, 25.0, 5.0, 3.75, 2.5])
    np.testing.assert_allclose(system.GetOutputPort("actuation").Eval(context),
                               G - FALLBACK_DAMPING * v, atol=1e-9)


# -- (c) the status fields: which the interface reads, and what the driver puts there --------
def _interface_status_run(status: lcmt_panda_status, config: HardwareConfig):
    """The interface Diagram with one driver-built status on a memq bus, latched as the runner
    latches (``lcm.HandleSubscriptions`` and the subscribers' forced events)."""
    lcm = DrakeLcm("memq://")
    diagram = MakeHardwareInterface(config, lcm, ("RL", 1.0))
    context = diagram.CreateDefaultContext()
    diagram.GetInputPort("actuation").FixValue(context, np.zeros(7))
    lcm.Publish(config.status_channel, status.encode())
    lcm.HandleSubscriptions(0)
    for system in diagram.GetSystems():
        if isinstance(system, LcmSubscriberSystem):
            system.ExecuteForcedEvents(system.GetMyMutableContextFromRoot(context))
    return diagram, context


def test_interface_reads_q_dq_and_tau_ext_from_the_fields_the_driver_fills():
    """Every array of the driver's status distinct: the interface's ``state`` is ``[q; dq]``
    (``joint_position``, ``joint_velocity``; not ``q_d``, ``dq_d``), its wrench comes from
    ``joint_torque_external`` (not ``joint_torque`` or ``joint_torque_desired``), and the
    monitor runs on a ``kMove`` status with a wall-clock ``utime``."""
    q = panda.Q_HOME + RNG.normal(0.0, 0.1, 7)
    wrench = np.array([1.0, 2.0, 12.0, -0.1, 0.2, 0.0])
    state = at_rest_with_push(q, wrench)
    state.dq = RNG.normal(0.0, 0.1, 7)
    state.q_d, state.dq_d, state.ddq_d = q + 0.01, state.dq + 0.02, np.full(7, 0.3)
    status = publish_robot_state(state, wall_clock_utime())
    assert status.robot_mode == lcmt_panda_status.kMove
    diagram, context = _interface_status_run(
        status, HardwareConfig(wrench_source="joint_torque_external"))
    np.testing.assert_array_equal(diagram.GetOutputPort("state").Eval(context),
                                  np.concatenate([state.q, state.dq]))
    measured = np.concatenate([diagram.GetOutputPort("F_ext").Eval(context),
                               diagram.GetOutputPort("M_ext").Eval(context)])
    np.testing.assert_allclose(measured, wrench, atol=1e-9)
    monitor = next(s for s in diagram.GetSystems() if isinstance(s, StatusMonitor))
    monitor_context = monitor.GetMyMutableContextFromRoot(context)
    book = MonitorBook(np.array([0.0, 0.0, 0.0, 0.0, np.nan]))  # a utime never seen: new
    assert monitor.reason_to_stop(monitor_context, book, 0.0) == "running"
    assert book.status_utime == status.utime


@pytest.mark.parametrize("mode, reason", [("kReflex", "reflex"),
                                          ("kUserStopped", "user_stopped"),
                                          ("kIdle", "running"), ("kGuiding", "running")])
def test_robot_mode_is_mapped_one_to_one_and_reflex_or_user_stop_stops(mode, reason):
    """``robot_mode`` is ``franka::RobotMode`` one to one; the monitor stops on the two that
    mean the robot stopped. (In torque mode this driver never publishes them: libfranka throws
    when the robot leaves ``kMove``, and the stop arrives as a stale status.)"""
    state = at_rest_with_push(panda.Q_HOME, np.zeros(6))
    state.robot_mode = mode
    status = publish_robot_state(state, wall_clock_utime())
    assert status.robot_mode == getattr(lcmt_panda_status, mode)
    config = HardwareConfig(wrench_source="joint_torque_external")
    diagram, context = _interface_status_run(status, config)
    monitor = next(s for s in diagram.GetSystems() if isinstance(s, StatusMonitor))
    book = MonitorBook(np.array([0.0, 0.0, 0.0, 0.0, np.nan]))
    got = monitor.reason_to_stop(monitor.GetMyMutableContextFromRoot(context), book, 0.0)
    assert got == reason


def test_simulated_driver_status_matches_the_drivers_for_the_same_state():
    """A few steps of the simulated driver, then its status against ``publish_robot_state`` of
    the same robot state (q, v, applied torque as tau_J, command as tau_J_d, libfranka's
    external torque of the station's measured wrench): the fields the interface reads agree
    exactly; ``utime`` and ``robot_mode`` are the documented differences."""
    config = load_run_config("case1", None, ["model_reaching.controller_model=G"],
                             controller="c1", duration=0.01)
    driver = MakeSimulatedDriver(config, HardwareConfig(), DrakeLcm("memq://"))
    context = initialize_context(RunHandles(driver.diagram, driver.station, None), config)
    simulator = Simulator(driver.diagram, context)
    simulator.AdvanceTo(0.003)
    station_context = driver.station.GetMyContextFromRoot(context)
    x = driver.station.GetOutputPort("state").Eval(station_context)
    q, v = x[:7], x[7:]
    wrench = np.concatenate([driver.station.GetOutputPort(name).Eval(station_context)
                             for name in ("F_ext", "M_ext")])
    assert np.abs(wrench).max() > 0.0  # the sensor's noise: a non-zero wrench to carry
    libfranka = driver.libfranka
    applied = libfranka.GetOutputPort("actuation").Eval(libfranka.GetMyContextFromRoot(context))
    receiver = driver.diagram.GetSubsystemByName("command_receiver")
    commanded = receiver.GetOutputPort("torque").Eval(receiver.GetMyContextFromRoot(context))
    sender = driver.diagram.GetSubsystemByName("status_sender")
    simulated = lcmt_panda_status.decode(STATUS_SERIALIZER.Serialize(
        sender.get_output_port().EvalAbstract(sender.GetMyContextFromRoot(context))))
    real = publish_robot_state(RobotState(
        q=q, dq=v, tau_J=applied, tau_J_d=commanded,
        tau_ext_hat_filtered=external_joint_torque(tool_jacobian(chain(), q), wrench)),
        wall_clock_utime())
    assert simulated.num_joints == real.num_joints == 7
    for name in ("joint_position", "joint_velocity", "joint_torque_external", "joint_torque",
                 "joint_torque_desired"):
        np.testing.assert_allclose(getattr(simulated, name), getattr(real, name), atol=1e-12,
                                   err_msg=name)
    assert simulated.robot_mode == lcmt_panda_status.kOther  # the real one: kMove
    assert simulated.robot_mode not in (lcmt_panda_status.kReflex,
                                        lcmt_panda_status.kUserStopped)


# -- (d) lcmt_force_torque: our convention (no Panda driver publishes it) ---------------------
def test_ft_message_is_the_tool_on_the_sensor_in_the_tool_frame():
    """Tool pointing down (R_WT = RollPitchYaw(pi, 0, 0)), a surface pushing it up with 10 N:
    the sensor between flange and tool carries the tool's weight and the push, ``F + m g``
    (world), read in the tool frame, whose z points down: ``fz = -(10 - 9.81 m)``. The
    interface gives back +10 N up, world; the simulated driver publishes the same message,
    stamped in milliseconds (Drake's ``lcmt_force_torque``: "The timestamp in milliseconds.")."""
    plant = panda.MakeControllerPlant("G")
    mass, p_OC_T, gravity = tool_sensor_constants(plant)
    assert gravity[2] < -9.0 and mass > 0.05
    R = RollPitchYaw(np.pi, 0.0, 0.0).ToRotationMatrix().matrix()
    np.testing.assert_allclose(np.diag(R), [1.0, -1.0, -1.0], atol=1e-12)
    F = np.array([0.0, 0.0, 10.0])
    weight = mass * gravity
    force_T = R.T @ (F + weight)
    np.testing.assert_allclose(force_T, [0.0, 0.0, -(10.0 + weight[2])], atol=1e-12)
    p_OT_W, p_OC_W = R @ panda.P_TOOL_TIP, R @ p_OC_T
    moment_T = R.T @ (np.cross(p_OT_W, F) + np.cross(p_OC_W, weight))

    source = SensorMessageSource()
    source_context = source.CreateDefaultContext()
    source_context.SetTime(0.123)
    source.GetInputPort("F_ext").FixValue(source_context, F)
    source.GetInputPort("M_ext").FixValue(source_context, np.zeros(3))
    source.GetInputPort("tool_rotation").FixValue(source_context, R.ravel())
    message = source.GetOutputPort("message").Eval(source_context)
    assert isinstance(message, lcmt_force_torque) and message.timestamp == 123
    np.testing.assert_allclose([message.fx, message.fy, message.fz], force_T, atol=1e-12)
    np.testing.assert_allclose([message.tx, message.ty, message.tz], moment_T, atol=1e-12)

    wrench = ForceTorqueMessageWrench(HardwareConfig(tare_duration=0.0,
                                                     ft_cutoff_frequency=0.0), plant)
    context = wrench.CreateDefaultContext()
    wrench.GetInputPort("tool_rotation").FixValue(context, R.ravel())
    wrench.GetInputPort("ft").FixValue(context, message)
    np.testing.assert_allclose(wrench.GetOutputPort("wrench").Eval(context),
                               np.concatenate([F, np.zeros(3)]), atol=1e-9)
    # The opposite reading (the sensor on the tool) would come out as a pull, not a push.
    reversed_message = lcmt_force_torque()
    reversed_message.fx, reversed_message.fy, reversed_message.fz = (-force_T).tolist()
    reversed_message.tx, reversed_message.ty, reversed_message.tz = (-moment_T).tolist()
    wrench.GetInputPort("ft").FixValue(context, reversed_message)
    assert wrench.GetOutputPort("wrench").Eval(context)[2] < 0.0
