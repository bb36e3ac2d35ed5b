"""The simulation station: a discrete Panda MultibodyPlant with hydroelastic contact, the
unknown surface, the F/T sensor and the tool-point kinematics, as one named Diagram.

``MakeStation(config)`` exports the input ``actuation`` (7, N m) and the outputs
:data:`STATION_OUTPUT_PORTS`: ``state`` (14, q and v of the arm), ``tool_position`` (3, m),
``tool_velocity`` (3, m/s), ``tool_angular_velocity`` (3, rad/s) of the tool point in world;
``F_ext`` (3, N) and ``M_ext`` (3, N m), the measured wrench on the tool at the tool point
(:mod:`mfi_drake.station.sensor`); ``F_true`` (3, N), the noise-free contact force on the tool
(analysis only); ``tau_contact`` (7, N m), the arm's generalized contact forces, from which a
run derives ``F_true`` after the run (:func:`contact_force_series`); ``contact_results`` and
``query_object``. docs/design/station.md describes the wiring, the actuation delay and the
moving surface.
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    ContactResults,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Demultiplexer,
    Multiplexer,
    RandomSource,
)

from mfi_drake._jit import njit
from mfi_drake.errors import check_positive, require
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain, kinematics
from mfi_drake.robot.panda import joint_friction
from mfi_drake.station.actuation_delay import ActuationDelay
from mfi_drake.station.environment import (
    AddSurface,
    AddToolTipContact,
    SurfaceConfig,
    SurfaceMotionSource,
    ToolContactConfig,
    surface_weight_feedforward,
)
from mfi_drake.station.kelvin_voigt import AddKelvinVoigtPlate, KelvinVoigtConfig
from mfi_drake.station.sensor import NUM_FAULT_SAMPLES, ForceTorqueSensor, SensorConfig

CONTACT_APPROXIMATIONS = ("sap", "lagged", "similar", "tamsi")
#: The station's tool-point outputs, in the order of ToolPointKinematics' ``tool_kinematics``
#: (which ends with the tool rotation, 9, for the F/T sensor).
TOOL_KINEMATICS_OUTPUTS = ("tool_position", "tool_velocity", "tool_angular_velocity")
TOOL_KINEMATICS_SIZE = 18
#: The station Diagram's output ports, in port order (its one input is ``actuation``).
STATION_OUTPUT_PORTS = ("state", *TOOL_KINEMATICS_OUTPUTS, "F_ext", "M_ext", "F_true",
                        "tau_contact", "contact_results", "query_object")


@dataclass
class PlantConfig:
    """The simulated robot."""

    time_step: float = 0.001           # s, discrete plant step
    discrete_contact_approximation: str = "sap"
    inertials: str = "G"               # the simulated robot's inertial set ("G" or "RL")
    joint_friction: bool = True        # the [G] friction model (PANDA_FACTS section 4); no
    #                                    controller models it unless configured
    # Steps between the actuation input and the plant: 1, a real Panda's (a torque computed
    # from the state of tick k is applied from tick k + 1); 0 for the undelayed loop.
    actuation_delay_steps: int = 1

    def validate(self, path: str) -> None:
        check_positive(self.time_step, f"{path}.time_step")
        require(self.discrete_contact_approximation in CONTACT_APPROXIMATIONS,
                f"{path}.discrete_contact_approximation",
                f"must be one of {list(CONTACT_APPROXIMATIONS)}")
        require(self.inertials in panda.INERTIAL_SETS, f"{path}.inertials",
                f"must be one of {list(panda.INERTIAL_SETS)} (got {self.inertials!r})")
        require(isinstance(self.joint_friction, bool), f"{path}.joint_friction", "must be a bool")
        require(isinstance(self.actuation_delay_steps, int) and not isinstance(
            self.actuation_delay_steps, bool) and 0 <= self.actuation_delay_steps <= 100,
                f"{path}.actuation_delay_steps", "must be an integer in [0, 100]")


@dataclass
class StationConfig:
    """Everything the simulated world is made of; nothing here is known to a controller."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    tool_contact: ToolContactConfig = field(default_factory=ToolContactConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    # A Kelvin-Voigt plate (spring and damper) in place of the hydroelastic surface, at the
    # surface's point and normal (mfi_drake.station.kelvin_voigt; scenario kelvin_voigt).
    plate: KelvinVoigtConfig = field(default_factory=KelvinVoigtConfig)

    def validate(self, path: str) -> None:
        self.plant.validate(f"{path}.plant")
        self.surface.validate(f"{path}.surface")
        self.tool_contact.validate(f"{path}.tool_contact")
        self.sensor.validate(f"{path}.sensor")
        self.plate.validate(f"{path}.plate")
        require(not (self.plate.enabled and self.surface.is_moving()), f"{path}.plate.enabled",
                "a Kelvin-Voigt plate cannot be combined with a moving surface")


class ToolPointKinematics(LeafSystem):
    """Position and velocity of the tool point T in world from the plant's state, (2)-(3).

    Input ``plant_state`` (the plant's positions then velocities); one output
    ``tool_kinematics`` (18) ``= [p_WT; v_WT; w_WT; R_WT]`` (row-major rotation), from one
    compiled call of :func:`mfi_drake.robot.chain_dynamics.kinematics` (``V = J v``) per
    state (the output depends on the state input alone). The station splits it into its
    three tool outputs and the F/T sensor's ``tool_rotation``. Raises ValueError when the
    arm is not a :class:`SerialChain`.
    """

    def __init__(self, plant: MultibodyPlant):
        super().__init__()
        chain = SerialChain.from_plant(plant, tool_frame=panda.TOOL_TIP_FRAME)
        nq = plant.num_positions()
        self._q = slice(chain.position_start, chain.position_start + chain.n)
        self._v = slice(nq + chain.velocity_start, nq + chain.velocity_start + chain.n)
        self._arrays = chain.arrays
        # Scratch (rewritten whole by each call): the kernel writes p_WT, V = [v_WT; w_WT]
        # and R_WT straight into views of the output layout.
        self._out = np.zeros(TOOL_KINEMATICS_SIZE)
        self._p_WT, self._V = self._out[0:3], self._out[3:9]
        self._R_WT = self._out[9:18].reshape(3, 3)
        self._J, self._Jdot = np.zeros((6, chain.n)), np.zeros((6, chain.n))
        self._state = self.DeclareVectorInputPort("plant_state", plant.num_multibody_states())
        self.DeclareVectorOutputPort(
            "tool_kinematics", TOOL_KINEMATICS_SIZE, self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._state.get_index())})

    def _calc(self, context, output: BasicVector) -> None:
        x = self._state.Eval(context)
        kinematics(x[self._q], x[self._v], self._arrays, self._R_WT, self._p_WT,
                   self._J, self._Jdot, self._V)
        output.SetFromVector(self._out)


def _serial_chain(plant: MultibodyPlant) -> SerialChain | None:
    """The arm as a :class:`SerialChain` (tool point frame), or None if it is not one."""
    try:
        return SerialChain.from_plant(plant, tool_frame=panda.TOOL_TIP_FRAME)
    except ValueError:
        return None


class ContactForceOnTool(LeafSystem):
    """Noise-free total contact force on the tool (N, world) from the plant's contact
    results, hydroelastic and (fallback) point contacts: ground truth for analysis."""

    def __init__(self, plant: MultibodyPlant):
        super().__init__()
        tool = plant.GetBodyByName(panda.TOOL_BODY)
        self._tool_body_index = tool.index()
        self._tool_geometries = frozenset(
            g.get_value() for g in plant.GetCollisionGeometriesForBody(tool))
        self._results = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self.DeclareVectorOutputPort(
            "F_true", 3, self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._results.get_index())})

    def _calc(self, context, output: BasicVector) -> None:
        results = self._results.Eval(context)
        total = np.zeros(3)
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            if surface.id_M().get_value() in self._tool_geometries:
                total += info.F_Ac_W().translational()  # on the body of geometry M
            elif surface.id_N().get_value() in self._tool_geometries:
                total -= info.F_Ac_W().translational()
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            force = info.contact_force()  # on body B
            if info.bodyB_index() == self._tool_body_index:
                total += force
            elif info.bodyA_index() == self._tool_body_index:
                total -= force
        output.SetFromVector(total)


def contact_force_is_derivable(plant: MultibodyPlant) -> bool:
    """Whether :func:`contact_force_series` gives ``F_true`` exactly on ``plant``: the arm is a
    :class:`SerialChain` and, of the arm's bodies, only the tool has collision geometry (so
    the arm's generalized contact forces are the tool's contacts alone)."""
    if _serial_chain(plant) is None:
        return False
    tool = plant.GetBodyByName(panda.TOOL_BODY)
    arm = plant.GetModelInstanceByName("panda")
    for index in plant.GetBodyIndices(arm):
        if index != tool.index() and plant.GetCollisionGeometriesForBody(plant.get_body(index)):
            return False
    return bool(plant.GetCollisionGeometriesForBody(tool))


def contact_force_series(plant: MultibodyPlant, q: np.ndarray, tau_contact: np.ndarray
                         ) -> np.ndarray:
    """``F_true`` (N, 3: the total contact force on the tool, world) of a log, from the arm's
    generalized contact forces ``tau_contact`` (N, 7) and joint positions ``q`` (N, 7).

    Row k's ``tau_contact`` is the plant step from ``x_(k-1)`` to ``x_k``: ``J(q_(k-1))^T W_k``
    with ``W_k = [F; M_T]`` the contact wrench on the tool and ``J`` the tool Jacobian, so
    ``W_k = pinv(J^T) tau_contact_k`` (row 0 uses ``q_0``); rows without contact force are
    exact zeros. Exact where :func:`contact_force_is_derivable`; docs/design/station.md gives
    the measured agreement with :class:`ContactForceOnTool`.
    """
    q = np.ascontiguousarray(q, dtype=float)
    tau_contact = np.asarray(tau_contact, dtype=float)
    F = np.zeros((q.shape[0], 3))
    rows = np.flatnonzero(np.any(tau_contact != 0.0, axis=1))
    if rows.size == 0:
        return F
    chain = _serial_chain(plant)
    J = np.empty((rows.size, 6, chain.n))
    tool_jacobians(np.ascontiguousarray(q[np.maximum(rows - 1, 0)]), chain.arrays, J)
    W = np.linalg.pinv(J.transpose(0, 2, 1)) @ tau_contact[rows][:, :, None]
    F[rows] = W[:, :3, 0]
    return F


@njit
def tool_jacobians(q, chain_arrays, J):
    """``J[i]`` (6 x n, ``[J_v; J_w]``, world) of the tool point at each row ``q[i]``, (3);
    ``chain_arrays`` is ``SerialChain.arrays``."""
    n = q.shape[1]
    R_WT, p_WT = np.empty((3, 3)), np.empty(3)
    Jdot, V, v = np.empty((6, n)), np.empty(6), np.zeros(n)
    for i in range(q.shape[0]):
        kinematics(q[i], v, chain_arrays, R_WT, p_WT, J[i], Jdot, V)


def AddStationPlant(builder: DiagramBuilder, config: StationConfig):
    """Adds plant, scene graph, Panda, surface and tool contact; returns (plant, scene_graph)."""
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=config.plant.time_step,
            discrete_contact_approximation=config.plant.discrete_contact_approximation,
            contact_model="hydroelastic_with_fallback"),
        builder)
    panda.AddPanda(plant, config.plant.inertials)
    AddToolTipContact(plant, config.tool_contact, config.surface)
    if config.plate.enabled:
        AddKelvinVoigtPlate(plant, config.surface, config.plate)
    else:
        AddSurface(plant, config.surface, movable=True,
                   rigid=config.tool_contact.tip == "compliant")
    plant.Finalize()
    return plant, scene_graph


class JointFriction(LeafSystem):
    """Applies the [G] joint friction, ``-tau_f(v)``, as a generalized force on the plant.

    Input ``state`` (the arm's q and v, ``2 * num_positions``); output ``generalized_force``
    of the whole plant (``num_plant_velocities``, the arm's first: zero for other bodies).
    """

    def __init__(self, num_positions: int, num_plant_velocities: int | None = None):
        super().__init__()
        self._n = num_positions
        self._size = num_plant_velocities if num_plant_velocities is not None else num_positions
        self._state = self.DeclareVectorInputPort("state", 2 * num_positions)
        self.DeclareVectorOutputPort(
            "generalized_force", self._size, self._calc,
            prerequisites_of_calc={self.input_port_ticket(self._state.get_index())})

    def _calc(self, context, output: BasicVector) -> None:
        joint_friction_kernel(self._state.Eval(context), self._n, panda.FRICTION,
                              output.get_mutable_value())


@njit
def joint_friction_kernel(state, n, friction, out):
    """``out[:n] = -tau_f(v)`` at the joint speeds ``v = state[n:2n]``
    (:func:`mfi_drake.robot.panda.joint_friction`, coefficients ``friction``), ``out[n:] = 0``."""
    for i in range(n):
        out[i] = -joint_friction(friction, i, state[n + i])
    for i in range(n, out.shape[0]):
        out[i] = 0.0


def MakeStation(config: StationConfig) -> Diagram:
    """Builds the station Diagram (named ``station``); see the module docstring for ports."""
    config.validate("station")
    builder = DiagramBuilder()
    plant, scene_graph = AddStationPlant(builder, config)
    plant.set_name("plant")
    instance = plant.GetModelInstanceByName("panda")

    kinematics = builder.AddNamedSystem("tool_kinematics", ToolPointKinematics(plant))
    builder.Connect(plant.get_state_output_port(), kinematics.GetInputPort("plant_state"))
    split = builder.AddNamedSystem("tool_kinematics_split", Demultiplexer([3, 3, 3, 9]))
    builder.Connect(kinematics.GetOutputPort("tool_kinematics"), split.get_input_port(0))

    sensor = builder.AddNamedSystem("ft_sensor", ForceTorqueSensor(plant, config.sensor))
    noise = builder.AddNamedSystem(
        "ft_sensor_noise",
        RandomSource(config.sensor.random_distribution(), 6, config.sensor.period))
    faults = builder.AddNamedSystem(
        "ft_sensor_faults",
        RandomSource(RandomDistribution.kUniform, NUM_FAULT_SAMPLES, config.sensor.period))
    samples = builder.AddNamedSystem("ft_sensor_samples",
                                     Multiplexer([6, NUM_FAULT_SAMPLES]))
    builder.Connect(noise.get_output_port(0), samples.get_input_port(0))
    builder.Connect(faults.get_output_port(0), samples.get_input_port(1))
    builder.Connect(plant.get_reaction_forces_output_port(), sensor.GetInputPort("reaction_forces"))
    builder.Connect(split.get_output_port(3), sensor.GetInputPort("tool_rotation"))
    builder.Connect(samples.get_output_port(0), sensor.GetInputPort("random_samples"))

    truth = builder.AddNamedSystem("contact_truth", ContactForceOnTool(plant))
    builder.Connect(plant.get_contact_results_output_port(),
                    truth.GetInputPort("contact_results"))

    if config.plant.joint_friction:
        friction = builder.AddNamedSystem(
            "joint_friction", JointFriction(plant.num_positions(instance), plant.num_velocities()))
        builder.Connect(plant.get_state_output_port(instance), friction.GetInputPort("state"))
        builder.Connect(friction.get_output_port(0),
                        plant.get_applied_generalized_force_input_port())

    if config.surface.is_moving():
        surface = plant.GetModelInstanceByName("surface")
        motion = builder.AddNamedSystem("surface_motion", SurfaceMotionSource(config.surface))
        builder.Connect(motion.get_output_port(0), plant.get_desired_state_input_port(surface))
        hold = builder.AddNamedSystem("surface_weight", ConstantVectorSource(
            [surface_weight_feedforward(plant, config.surface)]))
        builder.Connect(hold.get_output_port(0), plant.get_actuation_input_port(surface))

    if config.plant.actuation_delay_steps > 0:
        delay = builder.AddNamedSystem("actuation_delay", ActuationDelay(
            panda.NUM_JOINTS, config.plant.actuation_delay_steps, config.plant.time_step))
        builder.Connect(delay.get_output_port(0), plant.get_actuation_input_port(instance))
        builder.ExportInput(delay.get_input_port(0), "actuation")
    else:
        builder.ExportInput(plant.get_actuation_input_port(instance), "actuation")
    builder.ExportOutput(plant.get_state_output_port(instance), "state")
    for i, name in enumerate(TOOL_KINEMATICS_OUTPUTS):
        builder.ExportOutput(split.get_output_port(i), name)
    builder.ExportOutput(sensor.GetOutputPort("F_ext"), "F_ext")
    builder.ExportOutput(sensor.GetOutputPort("M_ext"), "M_ext")
    builder.ExportOutput(truth.GetOutputPort("F_true"), "F_true")
    builder.ExportOutput(plant.get_generalized_contact_forces_output_port(instance),
                         "tau_contact")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def station_plant(station: Diagram) -> MultibodyPlant:
    """The MultibodyPlant inside a station Diagram."""
    return station.GetSubsystemByName("plant")
