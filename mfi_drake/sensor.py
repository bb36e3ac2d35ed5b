"""Force/torque sensor model: the weld-joint reaction between the sensor and the tool.

The Panda carries a Nano25-sized sensor on its flange and the tool is welded to the sensor
(``ft_sensor_tool``). The plant's reaction-force output gives, for that weld, the spatial force
``F_CJc_Jc`` that the sensor exerts on the tool C at the joint's child frame Jc (the tool body
frame), expressed in Jc. Newton-Euler on the tool at (near) rest,
``0 = F_contact + m g + R``, gives the external force on the tool

    F_ext = -R_f - m g                       (force, world frame)
    M_ext,T = -R_m - p_OC x (m g) - p_OT x F_ext   (moment about the tool point T)

with O the tool-frame origin, C the tool's centre of mass and T the tool point. This is the
tool-gravity compensation a real sensor needs; like a real sensor it does not remove the
tool's inertial forces (57 g at up to 2 m/s^2: under 0.12 N). On top come a constant bias,
seeded noise (uniform within +-``noise_force`` by default: the paper's +-0.2 N) and an
optional first-order low-pass filter, sampled at ``period``. The result is the measured
external wrench on the tool, at the tool point, in the world frame, in the sign convention of
CONTRIBUTING.md (force ON the tool).
"""


from dataclasses import dataclass, field

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake import panda
from mfi_drake.errors import check_positive, check_vector, require

SENSOR_NOISE_DISTRIBUTIONS = ("uniform", "gaussian")


@dataclass
class SensorConfig:
    """Measured-wrench model of the ATI Nano25-sized sensor."""

    period: float = 0.001          # s, sampling period
    noise_distribution: str = "uniform"  # "uniform": within +-amplitude; "gaussian": std
    noise_force: float = 0.2       # N (paper: noise within +-0.2 N)
    noise_torque: float = 0.005    # Nm
    bias_force: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])   # N, world
    bias_torque: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # Nm, world
    cutoff_frequency: float = 0.0  # Hz, first-order low-pass; 0 = no filter
    gravity_compensation: bool = True

    def validate(self, path: str) -> None:
        check_positive(self.period, f"{path}.period")
        require(self.noise_distribution in SENSOR_NOISE_DISTRIBUTIONS,
                f"{path}.noise_distribution",
                f"must be one of {list(SENSOR_NOISE_DISTRIBUTIONS)} "
                f"(got {self.noise_distribution!r})")
        check_positive(self.noise_force, f"{path}.noise_force", allow_zero=True)
        check_positive(self.noise_torque, f"{path}.noise_torque", allow_zero=True)
        check_vector(self.bias_force, f"{path}.bias_force", 3)
        check_vector(self.bias_torque, f"{path}.bias_torque", 3)
        check_positive(self.cutoff_frequency, f"{path}.cutoff_frequency", allow_zero=True)
        if self.cutoff_frequency > 0:
            require(self.cutoff_frequency < 0.5 / self.period, f"{path}.cutoff_frequency",
                    f"must be below the Nyquist frequency {0.5 / self.period:g} Hz")

    def random_distribution(self) -> RandomDistribution:
        return (RandomDistribution.kUniform if self.noise_distribution == "uniform"
                else RandomDistribution.kGaussian)


def noise_from_samples(samples: np.ndarray, config: SensorConfig) -> np.ndarray:
    """Maps RandomSource samples (uniform on [0, 1) or standard normal) to a 6-D wrench noise."""
    if config.noise_distribution == "uniform":
        unit = 2.0 * np.asarray(samples) - 1.0
    else:
        unit = np.asarray(samples)
    scale = np.array([config.noise_force] * 3 + [config.noise_torque] * 3)
    return scale * unit


def external_wrench_from_weld_reaction(R_WT: np.ndarray, p_WO: np.ndarray,
                                       reaction: SpatialForce, tool_mass: float,
                                       p_OC_T: np.ndarray, p_OT_T: np.ndarray,
                                       gravity_W: np.ndarray,
                                       compensate_gravity: bool = True) -> np.ndarray:
    """External wrench [F; M_T] (world) on the tool from the sensor-tool weld reaction.

    Args:
        R_WT: rotation of the tool frame in world; p_WO its origin (unused, for clarity).
        reaction: F_CJc_Jc from the plant, expressed in the tool frame.
        p_OC_T, p_OT_T: tool CoM and tool point in the tool frame.
    """
    del p_WO
    R_f = R_WT @ reaction.translational()
    R_m = R_WT @ reaction.rotational()
    weight = tool_mass * gravity_W if compensate_gravity else np.zeros(3)
    p_OC = R_WT @ p_OC_T
    p_OT = R_WT @ p_OT_T
    force = -R_f - weight
    moment_T = -R_m - np.cross(p_OC, weight) - np.cross(p_OT, force)
    return np.concatenate([force, moment_T])


class ForceTorqueSensor(LeafSystem):
    """Measured external wrench on the tool from the weld reaction, sampled at 1 kHz.

    .. pydrake_system::

        name: ForceTorqueSensor
        input_ports:
        - reaction_forces
        - body_poses
        - noise_samples
        output_ports:
        - F_ext
        - M_ext

    ``F_ext`` (3, N) and ``M_ext`` (3, Nm, about the tool point) are in the world frame and
    come from the discrete state (the last sample), so they have no direct feedthrough.
    """

    def __init__(self, plant: MultibodyPlant, config: SensorConfig):
        super().__init__()
        config.validate("sensor")
        self._config = config
        joint = plant.GetJointByName(panda.SENSOR_TOOL_JOINT)
        tool = plant.GetBodyByName(panda.TOOL_BODY)
        self._joint_index = int(joint.index())
        self._tool_index = int(tool.index())
        self._tool_mass, self._p_OC_T = panda.tool_mass_properties(plant)
        self._gravity_W = np.asarray(plant.gravity_field().gravity_vector())
        self._bias = np.concatenate([config.bias_force, config.bias_torque])
        if config.cutoff_frequency > 0:
            tau = 1.0 / (2 * np.pi * config.cutoff_frequency)
            self._alpha = config.period / (tau + config.period)
        else:
            self._alpha = 1.0
        self._reaction_port = self.DeclareAbstractInputPort(
            "reaction_forces", AbstractValue.Make([SpatialForce()]))
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self._noise_port = self.DeclareVectorInputPort("noise_samples", 6)
        # State: the filtered measured wrench [F; M] (6) and whether a sample was taken (1).
        self._wrench_state = self.DeclareDiscreteState(7)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareVectorOutputPort("F_ext", 3, self._calc_force,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("M_ext", 3, self._calc_moment,
                                     prerequisites_of_calc={self.xd_ticket()})

    def true_external_wrench(self, context) -> np.ndarray:
        """The noise-free, bias-free compensated wrench [F; M_T] at the current inputs."""
        reaction = self._reaction_port.Eval(context)[self._joint_index]
        X_WT = self._poses_port.Eval(context)[self._tool_index]
        return external_wrench_from_weld_reaction(
            X_WT.rotation().matrix(), X_WT.translation(), reaction, self._tool_mass,
            self._p_OC_T, panda.P_TOOL_TIP, self._gravity_W, self._config.gravity_compensation)

    def _update(self, context, discrete_state) -> None:
        measured = (self.true_external_wrench(context) + self._bias
                    + noise_from_samples(self._noise_port.Eval(context), self._config))
        previous = context.get_discrete_state(self._wrench_state).get_value()
        if previous[6] > 0.5:
            filtered = previous[:6] + self._alpha * (measured - previous[:6])
        else:
            filtered = measured
        discrete_state.get_mutable_vector(self._wrench_state).SetFromVector(
            np.concatenate([filtered, [1.0]]))

    def _calc_force(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._wrench_state).get_value()[:3])

    def _calc_moment(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._wrench_state).get_value()[3:6])
