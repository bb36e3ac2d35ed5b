"""The paper's unified controller, wired: c1 (with trajectory adaptation) and c2 (without).

c1 (DIGEST sections 4-8): RLS environment estimator (10-14) -> MPC replanner (15-16) ->
time-varying target model (17) -> dynamic compensator z (19, 23) -> robust model-reaching
torque law (20, 25-27, 30). c2 is the same without replanning: ``x_r = x_d``, ``F_r = F_d``
(the estimator still drives the target-model switch, as in the paper).

Subsystems are named ``estimator``, ``replanner`` (c1 only), ``target_model``,
``compensator`` and ``controller``.
"""

from __future__ import annotations

from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort
from pydrake.systems.primitives import Demultiplexer

from mfi_drake.control.compensator import DynamicCompensator
from mfi_drake.control.estimator import RlsEnvironmentEstimator
from mfi_drake.control.model_reaching import AddRobustModelReachingController
from mfi_drake.control.replanner import TrajectoryReplanner
from mfi_drake.control.target_model import TargetModelScheduler

TARGET_MODEL_PORTS = ("Md", "Dd", "Kd", "Kf")
#: The replanner's ``reference`` output (12) split, in order.
REFERENCE_PORTS = ("x_r", "xd_r", "xdd_r", "F_r")


ERROR_PORTS = ("e_pr", "e_pr_dot", "e_fr")


def ConnectCompensatorLoop(builder: DiagramBuilder, controller, compensator,
                           target_model) -> None:
    """Wires the loop of eqs. 19-20: the controller's errors and the target model's matrices
    into the compensator, its ``z`` and ``z_dot`` back into the controller.

    The controller's ``errors`` output (18: ``[e_pr; e_pr'; e_fr]``) feeds the compensator's
    three inputs through a C++ ``Demultiplexer`` named ``errors_split`` (one Python callback
    per evaluation instead of three)."""
    demux = builder.AddNamedSystem("errors_split", Demultiplexer([6, 6, 6]))
    builder.Connect(controller.GetOutputPort("errors"), demux.get_input_port(0))
    for i, name in enumerate(ERROR_PORTS):
        builder.Connect(demux.get_output_port(i), compensator.GetInputPort(name))
    for name in TARGET_MODEL_PORTS:
        builder.Connect(target_model.GetOutputPort(name), compensator.GetInputPort(name))
    for name in ("z", "z_dot"):
        builder.Connect(compensator.GetOutputPort(name), controller.GetInputPort(name))


def AddUnifiedController(builder: DiagramBuilder, station: Diagram, desired, trajectory,
                         config, replan: bool = True,
                         reference: dict[str, OutputPort] | None = None) -> dict[str, OutputPort]:
    """Adds c1 (``replan=True``) or c2 between ``station`` and ``desired``; returns log ports.

    ``reference`` (only with ``replan=False``) replaces the desired ``x_d, xd_d, xdd_d, F_d`` as
    the controller's ``x_r, xd_r, xdd_r, F_r`` (keys of those names), e.g. the compliant
    reference of an admittance filter (baseline c4, :mod:`mfi_drake.baselines.impedance`)."""
    estimator = builder.AddNamedSystem("estimator", RlsEnvironmentEstimator(config.estimator))
    for name in ("tool_position", "tool_velocity", "F_ext"):
        builder.Connect(station.GetOutputPort(name), estimator.GetInputPort(name))

    if replan:
        replanner = builder.AddNamedSystem(
            "replanner", TrajectoryReplanner(config.replanner, trajectory))
        for name in ("tool_position", "tool_velocity"):
            builder.Connect(station.GetOutputPort(name), replanner.GetInputPort(name))
        # The MPC (15-16) plans with the last contact's estimate, kept after a release, and
        # with the unilateral bound from the push direction seen at contact onset (estimator
        # equations' docstring, "Unilateral contact"); the target model (17) switches on Ke_hat.
        for source, name in (("Ke_last", "Ke_hat"), ("De_last", "De_hat"), ("xe_hat", "xe_hat"),
                             ("push_sign", "push_sign")):
            builder.Connect(estimator.GetOutputPort(source), replanner.GetInputPort(name))
        split = builder.AddNamedSystem("reference_split", Demultiplexer([3, 3, 3, 3]))
        builder.Connect(replanner.GetOutputPort("reference"), split.get_input_port(0))
        reference = {name: split.get_output_port(i) for i, name in enumerate(REFERENCE_PORTS)}
    elif reference is None:
        reference = {"x_r": desired.GetOutputPort("x_d"), "xd_r": desired.GetOutputPort("xd_d"),
                     "xdd_r": desired.GetOutputPort("xdd_d"), "F_r": desired.GetOutputPort("F_d")}

    target_model = builder.AddNamedSystem("target_model",
                                          TargetModelScheduler(config.target_model))
    builder.Connect(estimator.GetOutputPort("Ke_hat"), target_model.GetInputPort("Ke_hat"))
    builder.Connect(estimator.GetOutputPort("in_contact"), target_model.GetInputPort("in_contact"))
    if replan:  # (15)'s position weights follow the target model's K_d (position_weights)
        builder.Connect(target_model.GetOutputPort("Kd"), replanner.GetInputPort("Kd"))

    controller = AddRobustModelReachingController(
        builder, config.model_reaching, q0=config.scenario.q0, rpy_d=config.scenario.rpy_d,
        plant_inertials=config.scenario.station.plant.inertials,
        plant_friction=config.scenario.station.plant.joint_friction, name="controller")
    builder.Connect(station.GetOutputPort("state"), controller.GetInputPort("state"))
    for name in ("F_ext", "M_ext"):
        builder.Connect(station.GetOutputPort(name), controller.GetInputPort(name))
    for name, port in reference.items():
        builder.Connect(port, controller.GetInputPort(name))

    compensator = builder.AddNamedSystem("compensator", DynamicCompensator(config.compensator))
    ConnectCompensatorLoop(builder, controller, compensator, target_model)
    builder.Connect(controller.GetOutputPort("tau"), station.GetInputPort("actuation"))

    ports = {"tau": controller.GetOutputPort("tau"), "s": controller.GetOutputPort("s"),
             "z": compensator.GetOutputPort("z"), "x_r": reference["x_r"],
             "F_r": reference["F_r"]}
    for name in ("Ke_hat", "De_hat", "xe_hat", "in_contact"):
        ports[name] = estimator.GetOutputPort(name)
    for name in TARGET_MODEL_PORTS:
        ports[name] = target_model.GetOutputPort(name)
    return ports


def AddC1(builder, station, desired, trajectory, config) -> dict[str, OutputPort]:
    """c1: the proposed method."""
    return AddUnifiedController(builder, station, desired, trajectory, config, replan=True)


def AddC2(builder, station, desired, trajectory, config) -> dict[str, OutputPort]:
    """c2: c1 without trajectory adaptation (x_r = x_d, F_r = F_d)."""
    return AddUnifiedController(builder, station, desired, trajectory, config, replan=False)


BUILDERS = {"c1": AddC1, "c2": AddC2}
