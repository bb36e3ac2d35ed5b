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
optional first-order low-pass filter, sampled at ``period``. Sensor faults, all set by config
and all seeded (a second ``RandomSource``, ``fault_samples``, uniform on [0, 1)): dropped
samples (the whole wrench reads NaN, at ``dropout_rate`` per sample), spikes (a one-sample
force of ``spike_force`` N in a random direction, at ``spike_rate`` per sample) and a tare at
start (the mean of the samples of the first ``tare_duration`` seconds is subtracted from every
sample, as practitioners zero a sensor at rest before a task; during the tare the running
mean is subtracted). Counts of samples, dropouts, spikes and tare samples live in the Context
and are reported by :meth:`ForceTorqueSensor.run_metrics`. The result is the measured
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
from mfi_drake.errors import check_interval, check_positive, check_vector, require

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
    tare_duration: float = 0.0     # s, average the first samples and subtract; 0 = no tare
    dropout_rate: float = 0.0      # per sample, probability that the wrench reads NaN
    spike_rate: float = 0.0        # per sample, probability of a one-sample force spike
    spike_force: float = 0.0       # N, magnitude of a spike (random direction)

    def validate(self, path: str) -> None:
        check_positive(self.period, f"{path}.period")
        require(isinstance(self.gravity_compensation, bool), f"{path}.gravity_compensation",
                "must be a bool")
        check_interval(self.tare_duration, f"{path}.tare_duration", 0.0, 10.0)
        if self.tare_duration > 0:
            require(self.tare_duration >= self.period, f"{path}.tare_duration",
                    f"must be 0 (no tare) or at least one period ({self.period:g} s)")
        check_interval(self.dropout_rate, f"{path}.dropout_rate", 0.0, 1.0, high_open=True)
        check_interval(self.spike_rate, f"{path}.spike_rate", 0.0, 1.0)
        check_interval(self.spike_force, f"{path}.spike_force", 0.0, 1.0e4)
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


#: Uniform samples per sensor period the fault model draws: dropout, spike, two direction.
NUM_FAULT_SAMPLES = 4


def spike_direction(u_z: float, u_phi: float) -> np.ndarray:
    """Unit vector uniform on the sphere from two uniform [0, 1) samples (inverse CDF)."""
    z = 2.0 * u_z - 1.0
    r = np.sqrt(max(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u_phi
    return np.array([r * np.cos(phi), r * np.sin(phi), z])


def fault_events(samples: np.ndarray, config: SensorConfig) -> tuple[bool, np.ndarray | None]:
    """(dropped, spike force or None) of one sample from its four uniform fault samples.

    A dropped sample has no spike (nothing is read); otherwise a spike comes with probability
    ``spike_rate`` as a force of ``spike_force`` N along a direction uniform on the sphere.
    """
    u = np.asarray(samples, dtype=float)
    dropped = bool(u[0] < config.dropout_rate)
    if dropped or not (u[1] < config.spike_rate) or config.spike_force == 0.0:
        return dropped, None
    return False, config.spike_force * spike_direction(u[2], u[3])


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
    R = R_WT.tolist()  # plain floats: numpy's per-call cost dominates at 3-vectors
    fx, fy, fz = _rotate(R, reaction.translational())
    mx, my, mz = _rotate(R, reaction.rotational())
    if compensate_gravity:
        wx, wy, wz = (tool_mass * gravity_W).tolist()
    else:
        wx = wy = wz = 0.0
    cx, cy, cz = _rotate(R, p_OC_T)
    tx, ty, tz = _rotate(R, p_OT_T)
    Fx, Fy, Fz = -fx - wx, -fy - wy, -fz - wz
    return np.array([
        Fx, Fy, Fz,
        -mx - (cy * wz - cz * wy) - (ty * Fz - tz * Fy),
        -my - (cz * wx - cx * wz) - (tz * Fx - tx * Fz),
        -mz - (cx * wy - cy * wx) - (tx * Fy - ty * Fx)])


def _rotate(R: list, v: np.ndarray) -> tuple[float, float, float]:
    """``R v`` of a 3x3 rotation (nested lists) and a 3-vector, in plain floats."""
    x, y, z = v.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    return (r00 * x + r01 * y + r02 * z, r10 * x + r11 * y + r12 * z,
            r20 * x + r21 * y + r22 * z)


class ForceTorqueSensor(LeafSystem):
    """Measured external wrench on the tool from the weld reaction, sampled at 1 kHz.

    .. pydrake_system::

        name: ForceTorqueSensor
        input_ports:
        - reaction_forces
        - plant_state
        - noise_samples
        - fault_samples
        output_ports:
        - F_ext
        - M_ext

    ``F_ext`` (3, N) and ``M_ext`` (3, Nm, about the tool point) are in the world frame and
    come from the discrete state (the last sample), so they have no direct feedthrough. Both
    read NaN for a dropped sample (the low-pass state holds through it). Discrete state:
    the filtered wrench (6), sampled flag, dropped flag; the fault counters (samples,
    dropouts, spikes, tare samples) and the tare sum (6).

    ``plant_state`` is the plant's full state (positions then velocities); the tool pose
    comes from it through one scratch plant context (a cache, not state: converting the
    plant's ``body_poses`` vector to Python for one entry cost more than the kinematics).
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
        self._plant = plant
        self._tool_body = tool
        self._num_positions = plant.num_positions()
        self._scratch_context = plant.CreateDefaultContext()
        self._plant_state_port = self.DeclareVectorInputPort(
            "plant_state", plant.num_multibody_states())
        self._noise_port = self.DeclareVectorInputPort("noise_samples", 6)
        self._fault_port = self.DeclareVectorInputPort("fault_samples", NUM_FAULT_SAMPLES)
        # State: the filtered measured wrench [F; M] (6), whether a sample was taken (1) and
        # whether the last one was dropped (1).
        self._wrench_state = self.DeclareDiscreteState(8)
        # Counters: samples, dropouts, spikes, tare samples (4); the tare sum [F; M] (6).
        self._fault_state = self.DeclareDiscreteState(10)
        self._tare_end = config.tare_duration - 0.5 * config.period
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareVectorOutputPort("F_ext", 3, self._calc_force,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("M_ext", 3, self._calc_moment,
                                     prerequisites_of_calc={self.xd_ticket()})

    def true_external_wrench(self, context) -> np.ndarray:
        """The noise-free, bias-free compensated wrench [F; M_T] at the current inputs."""
        reaction = self._reaction_port.Eval(context)[self._joint_index]
        X_WT = self._tool_pose(context)
        return external_wrench_from_weld_reaction(
            X_WT.rotation().matrix(), X_WT.translation(), reaction, self._tool_mass,
            self._p_OC_T, panda.P_TOOL_TIP, self._gravity_W, self._config.gravity_compensation)

    def _tool_pose(self, context) -> RigidTransform:
        """X_WT from the plant state input (scratch context; positions only)."""
        q = self._plant_state_port.Eval(context)[:self._num_positions]
        self._plant.SetPositions(self._scratch_context, q)
        return self._plant.EvalBodyPoseInWorld(self._scratch_context, self._tool_body)

    def _update(self, context, discrete_state) -> None:
        config = self._config
        counters = context.get_discrete_state(self._fault_state).get_value().copy()
        previous = context.get_discrete_state(self._wrench_state).get_value()
        counters[0] += 1.0
        dropped, spike = fault_events(self._fault_port.Eval(context), config)
        if dropped:
            counters[1] += 1.0
            discrete_state.get_mutable_vector(self._fault_state).SetFromVector(counters)
            held = previous.copy()
            held[7] = 1.0
            discrete_state.get_mutable_vector(self._wrench_state).SetFromVector(held)
            return
        measured = (self.true_external_wrench(context) + self._bias
                    + noise_from_samples(self._noise_port.Eval(context), config))
        if spike is not None:
            counters[2] += 1.0
            measured[:3] += spike
        if context.get_time() < self._tare_end and np.all(np.isfinite(measured)):
            counters[3] += 1.0
            counters[4:] += measured
        if counters[3] > 0:
            measured = measured - counters[4:] / counters[3]
        if previous[6] > 0.5:
            filtered = previous[:6] + self._alpha * (measured - previous[:6])
        else:
            filtered = measured
        discrete_state.get_mutable_vector(self._fault_state).SetFromVector(counters)
        discrete_state.get_mutable_vector(self._wrench_state).SetFromVector(
            np.concatenate([filtered, [1.0, 0.0]]))

    def _output(self, context) -> np.ndarray:
        state = context.get_discrete_state(self._wrench_state).get_value()
        return np.full(6, np.nan) if state[7] > 0.5 else state[:6]

    def _calc_force(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._output(context)[:3])

    def _calc_moment(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._output(context)[3:])

    # -- fault counts ----------------------------------------------------------------------------
    def fault_counts(self, context) -> dict:
        """Samples taken, dropped (NaN) samples, spikes and tare samples so far."""
        counters = context.get_discrete_state(self._fault_state).get_value()
        return {"samples": int(counters[0]), "dropouts": int(counters[1]),
                "spikes": int(counters[2]), "tare_samples": int(counters[3])}

    def tare_offset(self, context) -> np.ndarray:
        """The wrench [F; M] the tare subtracts (zeros before the first tare sample)."""
        counters = context.get_discrete_state(self._fault_state).get_value()
        return counters[4:] / counters[3] if counters[3] > 0 else np.zeros(6)

    def run_metrics(self, context) -> dict:
        """Fault counts and the tare offset, for run.json."""
        report = self.fault_counts(context)
        report["tare_offset_force"] = self.tare_offset(context)[:3].tolist()
        return report
