"""The fixed port interface of every controller Diagram, and the helpers that build one.

Every controller of this package (``MakeUnifiedController``, ``MakeImpedanceController``,
``MakeAdmittanceController``, ``MakePdController``, ``MakeImpedanceClassicController``) is a
``Diagram`` with the same input ports, in the order of :data:`CONTROLLER_INPUTS` (world frame,
SI units), whether it reads them or not: ``state`` (14: q, v), ``tool_position``,
``tool_velocity``, ``F_ext``, ``M_ext`` (3 each: the measured wrench on the tool at the tool
point), ``x_d``, ``xd_d``, ``xdd_d``, ``F_d`` (3 each: the desired motion and force). These are
the names of the station's and of the desired-trajectory source's outputs, so
:func:`ConnectController` wires any controller by name. Outputs: ``tau`` (7, N m) first, then
the logged signals it has (:data:`CONTROLLER_LOG_OUTPUTS`). Inputs a controller does not read
go into one C++ ``Multiplexer`` named ``unused_inputs`` that is never evaluated.

The unified controller's estimator slot takes any ``System`` whose input ports are named after
controller inputs and whose outputs include :data:`ESTIMATOR_OUTPUTS` (``Ke_last``,
``De_last``, ``push_sign`` only when the replanner runs).
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import Diagram, DiagramBuilder, InputPort, OutputPort, System
from pydrake.systems.primitives import Multiplexer, PassThrough

from mfi_drake.control.estimator import RlsEnvironmentEstimator
from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda

#: name -> size of every controller input, in port order.
CONTROLLER_INPUTS: dict[str, int] = {
    "state": 14, "tool_position": 3, "tool_velocity": 3, "F_ext": 3, "M_ext": 3,
    "x_d": 3, "xd_d": 3, "xdd_d": 3, "F_d": 3,
}
#: The inputs that come from the station (the rest from the desired-trajectory source).
STATION_SIGNALS = ("state", "tool_position", "tool_velocity", "F_ext", "M_ext")
DESIRED_SIGNALS = ("x_d", "xd_d", "xdd_d", "F_d")
#: The log outputs a controller may have besides ``tau``, in port order (``xd_r`` is logged,
#: not written to run.npz: the run computes ``s`` from it).
CONTROLLER_LOG_OUTPUTS = ("x_r", "F_r", "Ke_hat", "De_hat", "xe_hat", "in_contact", "s", "z",
                          "Md", "Dd", "Kd", "Kf", "xd_r")
#: name -> size of the estimator outputs the unified controller reads (target model (17):
#: the first four; the replanner (15)-(16), c1 only: Ke_last, De_last, xe_hat, push_sign).
ESTIMATOR_OUTPUTS: dict[str, int] = {
    "Ke_hat": 3, "De_hat": 3, "xe_hat": 3, "in_contact": 1,
    "Ke_last": 3, "De_last": 3, "push_sign": 3,
}
ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER = ("Ke_hat", "De_hat", "xe_hat", "in_contact")


class ControllerDiagramBuilder:
    """A ``DiagramBuilder`` that ends as a controller Diagram with the fixed interface.

    Add systems with ``builder`` (a ``DiagramBuilder``), route a controller input to a
    system's input with :meth:`ConnectInput` (as often as needed: the Diagram input fans out),
    name outputs with :meth:`ExportOutput`, then :meth:`Build`."""

    def __init__(self, name: str):
        self.builder = DiagramBuilder()
        self._name = name
        self._inputs: dict[str, list[InputPort]] = {name: [] for name in CONTROLLER_INPUTS}
        self._outputs: dict[str, OutputPort] = {}
        self._passthroughs: dict[str, OutputPort] = {}

    def AddNamedSystem(self, name: str, system: System) -> System:
        return self.builder.AddNamedSystem(name, system)

    def ConnectInput(self, name: str, port: InputPort) -> None:
        """Feeds the controller input ``name`` to ``port`` of a system of this builder."""
        if name not in CONTROLLER_INPUTS:
            raise ConfigError(f"{self._name}.inputs",
                              f"unknown controller input {name!r}; the inputs are "
                              f"{list(CONTROLLER_INPUTS)}")
        if port.size() != CONTROLLER_INPUTS[name]:
            raise ConfigError(f"{self._name}.inputs.{name}",
                              f"port {port.get_name()!r} has size {port.size()}, the input "
                              f"{name!r} has size {CONTROLLER_INPUTS[name]}")
        self._inputs[name].append(port)

    def InputAsOutput(self, name: str) -> OutputPort:
        """An output port carrying the controller input ``name`` (a C++ ``PassThrough``), to
        export an input as a logged signal (e.g. c2's ``x_r = x_d``)."""
        if name not in self._passthroughs:
            system = self.builder.AddNamedSystem(f"{name}_passthrough",
                                                 PassThrough(CONTROLLER_INPUTS[name]))
            self.ConnectInput(name, system.get_input_port())
            self._passthroughs[name] = system.get_output_port()
        return self._passthroughs[name]

    def ExportOutput(self, port: OutputPort, name: str) -> None:
        self._outputs[name] = port

    def Build(self) -> Diagram:
        """The Diagram: inputs in :data:`CONTROLLER_INPUTS` order, ``tau`` first."""
        if "tau" not in self._outputs:
            raise ConfigError(f"{self._name}.outputs", "a controller must export 'tau'")
        unused = [name for name, ports in self._inputs.items() if not ports]
        sink = None
        if unused:
            sink = self.builder.AddNamedSystem(
                "unused_inputs", Multiplexer([CONTROLLER_INPUTS[n] for n in unused]))
        for name, ports in self._inputs.items():
            if ports:
                self.builder.ExportInput(ports[0], name)
                for port in ports[1:]:
                    self.builder.ConnectInput(name, port)
            else:
                self.builder.ExportInput(sink.get_input_port(unused.index(name)), name)
        order = ["tau"] + [n for n in CONTROLLER_LOG_OUTPUTS if n in self._outputs]
        order += [n for n in self._outputs if n not in order]
        for name in order:
            self.builder.ExportOutput(self._outputs[name], name)
        diagram = self.builder.Build()
        diagram.set_name(self._name)
        return diagram


def ConnectController(builder: DiagramBuilder, station: System, desired: System,
                      controller: System) -> None:
    """Connects a controller Diagram (added to ``builder``) to the station's outputs, the
    desired-trajectory source's outputs, and its ``tau`` to the station's ``actuation``."""
    for name in STATION_SIGNALS:
        builder.Connect(station.GetOutputPort(name), controller.GetInputPort(name))
    for name in DESIRED_SIGNALS:
        builder.Connect(desired.GetOutputPort(name), controller.GetInputPort(name))
    builder.Connect(controller.GetOutputPort("tau"), station.GetInputPort("actuation"))


def ConnectEstimator(cb: ControllerDiagramBuilder, estimator: System,
                     outputs=tuple(ESTIMATOR_OUTPUTS), path: str = "estimator") -> None:
    """Checks that ``estimator`` offers ``outputs`` (names and sizes of
    :data:`ESTIMATOR_OUTPUTS`) and connects each of its input ports to the controller input
    of the same name. Raises ConfigError naming what is missing."""
    for name in outputs:
        if not estimator.HasOutputPort(name):
            raise ConfigError(path, f"must have an output port {name!r} of size "
                                    f"{ESTIMATOR_OUTPUTS[name]} (a unified-controller "
                                    f"estimator outputs {list(outputs)})")
        size = estimator.GetOutputPort(name).size()
        if size != ESTIMATOR_OUTPUTS[name]:
            raise ConfigError(f"{path}.{name}", f"must have size {ESTIMATOR_OUTPUTS[name]} "
                                                f"(got {size})")
    for i in range(estimator.num_input_ports()):
        port = estimator.get_input_port(i)
        if port.get_name() not in CONTROLLER_INPUTS:
            raise ConfigError(f"{path}.{port.get_name()}",
                              f"an estimator's input ports must be named after controller "
                              f"inputs {list(CONTROLLER_INPUTS)}")
        cb.ConnectInput(port.get_name(), port)


def desired_rotation(rpy_d) -> np.ndarray:
    """R_WD of a desired tool orientation given as roll-pitch-yaw (rad)."""
    return RotationMatrix(RollPitchYaw(np.asarray(rpy_d, float))).matrix()


class ToolPointModel:
    """A controller's own model of the arm (inertial set ``inertials``) with one scratch
    context (it carries nothing between calls: each call sets ``q`` and ``v`` first)."""

    def __init__(self, inertials: str):
        self.plant = panda.MakeControllerPlant(inertials)
        self.context = self.plant.CreateDefaultContext()
        self._tip = self.plant.GetFrameByName(panda.TOOL_TIP_FRAME)
        self._world = self.plant.world_frame()

    def pose_and_jacobian(self, q: np.ndarray, v: np.ndarray):
        """``(X_WT, J)`` at ``(q, v)``: the tool point's pose and its spatial-velocity
        Jacobian (6 x 7, rows ``[J_w; J_v]``, world)."""
        self.plant.SetPositions(self.context, q)
        self.plant.SetVelocities(self.context, v)
        return self._tip.CalcPoseInWorld(self.context), self.plant.CalcJacobianSpatialVelocity(
            self.context, JacobianWrtVariable.kV, self._tip, np.zeros(3), self._world,
            self._world)


def initial_torque(q0, inertials: str) -> np.ndarray:
    """Gravity-holding torque at q0 from the given model (the controller's first held torque)."""
    plant = panda.MakeControllerPlant(inertials)
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(q0, dtype=float))
    return -plant.CalcGravityGeneralizedForces(context)


def AddEstimatorObserver(cb: ControllerDiagramBuilder, config) -> None:
    """The RLS estimator (``config``: an RlsConfig) as an observer: its outputs are exported
    for the log, nothing uses them (the baselines pd and impedance_classic)."""
    estimator = cb.AddNamedSystem("estimator", RlsEnvironmentEstimator(config))
    ConnectEstimator(cb, estimator, ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER)
    for name in ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER:
        cb.ExportOutput(estimator.GetOutputPort(name), name)


def controller_subsystems(controller: Diagram) -> dict[str, System]:
    """name -> subsystem of a controller Diagram (one level)."""
    return {system.get_name(): system for system in controller.GetSystems()}
