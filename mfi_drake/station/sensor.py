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
and all seeded (a second ``RandomSource``, uniform on [0, 1)): dropped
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
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem

from mfi_drake._jit import njit
from mfi_drake.errors import check_interval, check_positive, check_vector, require
from mfi_drake.robot import panda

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


def external_wrench_from_weld_reaction(R_WT: np.ndarray, reaction: SpatialForce,
                                       tool_mass: float, p_OC_T: np.ndarray,
                                       p_OT_T: np.ndarray, gravity_W: np.ndarray,
                                       compensate_gravity: bool = True) -> np.ndarray:
    """External wrench [F; M_T] (world) on the tool from the sensor-tool weld reaction.

    Args:
        R_WT: rotation of the tool frame in world (the wrench does not depend on its origin).
        reaction: F_CJc_Jc from the plant, expressed in the tool frame.
        p_OC_T, p_OT_T: tool CoM and tool point in the tool frame.
    """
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


# -- one sample: the numpy reference and the compiled kernel ---------------------------------
#: Layout of the sensor's internal discrete state (one group of 18): the filtered wrench
#: [F; M] (6), sampled flag, dropped flag, the counters (samples, dropouts, spikes, tare
#: samples) and the tare sum [F; M] (6).
STATE_SIZE = 18
_SAMPLED, _DROPPED, _COUNTERS, _TARE_SUM = 6, 7, 8, 12

#: Layout of the kernel's constant parameters (:func:`sensor_parameters`): tool weight m g
#: (3, world; zeros without gravity compensation), tool CoM and tool point in the tool frame
#: (3 + 3), bias (6), noise scale (6), uniform-noise flag, dropout rate, spike rate, spike
#: force, filter coefficient alpha, tare end time.
_P_WEIGHT, _P_COM, _P_TIP, _P_BIAS, _P_SCALE = 0, 3, 6, 9, 15
_P_UNIFORM, _P_DROPOUT, _P_SPIKE_RATE, _P_SPIKE_FORCE, _P_ALPHA, _P_TARE_END = range(21, 27)
NUM_PARAMETERS = 27


def filter_coefficient(config: SensorConfig) -> float:
    """alpha of the first-order low-pass ``y += alpha (u - y)`` (1 without a filter)."""
    if config.cutoff_frequency > 0:
        tau = 1.0 / (2 * np.pi * config.cutoff_frequency)
        return config.period / (tau + config.period)
    return 1.0


def tare_end_time(config: SensorConfig) -> float:
    """Samples taken before this time (s) enter the tare (half a period before its end)."""
    return config.tare_duration - 0.5 * config.period


def sensor_parameters(config: SensorConfig, tool_mass: float, p_OC_T: np.ndarray,
                      p_OT_T: np.ndarray, gravity_W: np.ndarray) -> np.ndarray:
    """The constant parameter vector of :func:`sensor_sample_kernel` (layout above)."""
    params = np.zeros(NUM_PARAMETERS)
    if config.gravity_compensation:
        params[_P_WEIGHT:_P_WEIGHT + 3] = tool_mass * np.asarray(gravity_W, dtype=float)
    params[_P_COM:_P_COM + 3] = p_OC_T
    params[_P_TIP:_P_TIP + 3] = p_OT_T
    params[_P_BIAS:_P_BIAS + 6] = np.concatenate([config.bias_force, config.bias_torque])
    params[_P_SCALE:_P_SCALE + 6] = [config.noise_force] * 3 + [config.noise_torque] * 3
    params[_P_UNIFORM] = 1.0 if config.noise_distribution == "uniform" else 0.0
    params[_P_DROPOUT] = config.dropout_rate
    params[_P_SPIKE_RATE] = config.spike_rate
    params[_P_SPIKE_FORCE] = config.spike_force
    params[_P_ALPHA] = filter_coefficient(config)
    params[_P_TARE_END] = tare_end_time(config)
    return params


def sensor_sample_reference(true_wrench: np.ndarray, noise_samples: np.ndarray,
                            fault_samples: np.ndarray, time: float, state: np.ndarray,
                            config: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """One sensor sample (numpy reference): (next internal state (18), output wrench (6)).

    ``true_wrench`` is :func:`external_wrench_from_weld_reaction`'s; the measured sample is
    ``true + bias + noise`` (+ a spike), less the tare mean, then low-passed; a dropped sample
    reads NaN and holds the filter. ``state`` is the internal state at the sample (layout of
    ``STATE_SIZE``).
    """
    state = np.asarray(state, dtype=float)
    previous = state[:_COUNTERS]
    counters = state[_COUNTERS:].copy()
    counters[0] += 1.0
    dropped, spike = fault_events(fault_samples, config)
    if dropped:
        counters[1] += 1.0
        held = previous.copy()
        held[_DROPPED] = 1.0
        return np.concatenate([held, counters]), np.full(6, np.nan)
    bias = np.concatenate([config.bias_force, config.bias_torque])
    measured = true_wrench + bias + noise_from_samples(noise_samples, config)
    if spike is not None:
        counters[2] += 1.0
        measured[:3] += spike
    if time < tare_end_time(config) and np.all(np.isfinite(measured)):
        counters[3] += 1.0
        counters[4:] += measured
    if counters[3] > 0:
        measured = measured - counters[4:] / counters[3]
    if previous[_SAMPLED] > 0.5:
        filtered = previous[:6] + filter_coefficient(config) * (measured - previous[:6])
    else:
        filtered = measured
    return np.concatenate([filtered, [1.0, 0.0], counters]), filtered.copy()


@njit
def sensor_sample_kernel(R_WT, reaction, samples, time, params, state, F_out, M_out):
    """One sensor sample in place (the compiled :func:`sensor_sample_reference`).

    ``R_WT`` (9) the tool frame's rotation, row-major; ``reaction`` the weld reaction's
    coefficients [moment; force] in the tool frame (``SpatialForce.get_coeffs()``);
    ``samples`` (10) the RandomSource samples, noise (6) then faults (4); ``params`` of
    :func:`sensor_parameters`. Updates ``state`` (18) and writes the output wrench to
    ``F_out``, ``M_out`` (3 each; they also hold the measured sample while it is formed).
    Same operations in the same order as the reference (equal to round-off).
    """
    noise_samples, fault_samples = samples[:6], samples[6:]
    state[_COUNTERS] += 1.0
    if fault_samples[0] < params[_P_DROPOUT]:
        state[_COUNTERS + 1] += 1.0
        state[_DROPPED] = 1.0
        for i in range(3):
            F_out[i] = np.nan
            M_out[i] = np.nan
        return
    # External wrench from the weld reaction, gravity compensated (see the reference).
    r = R_WT
    mx = r[0] * reaction[0] + r[1] * reaction[1] + r[2] * reaction[2]
    my = r[3] * reaction[0] + r[4] * reaction[1] + r[5] * reaction[2]
    mz = r[6] * reaction[0] + r[7] * reaction[1] + r[8] * reaction[2]
    fx = r[0] * reaction[3] + r[1] * reaction[4] + r[2] * reaction[5]
    fy = r[3] * reaction[3] + r[4] * reaction[4] + r[5] * reaction[5]
    fz = r[6] * reaction[3] + r[7] * reaction[4] + r[8] * reaction[5]
    c, t = _P_COM, _P_TIP
    cx = r[0] * params[c] + r[1] * params[c + 1] + r[2] * params[c + 2]
    cy = r[3] * params[c] + r[4] * params[c + 1] + r[5] * params[c + 2]
    cz = r[6] * params[c] + r[7] * params[c + 1] + r[8] * params[c + 2]
    tx = r[0] * params[t] + r[1] * params[t + 1] + r[2] * params[t + 2]
    ty = r[3] * params[t] + r[4] * params[t + 1] + r[5] * params[t + 2]
    tz = r[6] * params[t] + r[7] * params[t + 1] + r[8] * params[t + 2]
    wx, wy, wz = params[_P_WEIGHT], params[_P_WEIGHT + 1], params[_P_WEIGHT + 2]
    Fx, Fy, Fz = -fx - wx, -fy - wy, -fz - wz
    F_out[0], F_out[1], F_out[2] = Fx, Fy, Fz
    M_out[0] = -mx - (cy * wz - cz * wy) - (ty * Fz - tz * Fy)
    M_out[1] = -my - (cz * wx - cx * wz) - (tz * Fx - tx * Fz)
    M_out[2] = -mz - (cx * wy - cy * wx) - (tx * Fy - ty * Fx)
    # + bias + noise: F_out, M_out now hold the measured sample.
    uniform = params[_P_UNIFORM] > 0.5
    finite = True
    for i in range(6):
        u = 2.0 * noise_samples[i] - 1.0 if uniform else noise_samples[i]
        out = F_out if i < 3 else M_out
        j = i if i < 3 else i - 3
        out[j] = out[j] + params[_P_BIAS + i] + params[_P_SCALE + i] * u
    spike_force = params[_P_SPIKE_FORCE]
    if fault_samples[1] < params[_P_SPIKE_RATE] and spike_force != 0.0:
        state[_COUNTERS + 2] += 1.0
        z = 2.0 * fault_samples[2] - 1.0
        r = np.sqrt(max(0.0, 1.0 - z * z))
        phi = 2.0 * np.pi * fault_samples[3]
        F_out[0] += spike_force * (r * np.cos(phi))
        F_out[1] += spike_force * (r * np.sin(phi))
        F_out[2] += spike_force * z
    for i in range(3):
        finite = finite and np.isfinite(F_out[i]) and np.isfinite(M_out[i])
    tare = _COUNTERS + 3
    if time < params[_P_TARE_END] and finite:
        state[tare] += 1.0
        for i in range(3):
            state[_TARE_SUM + i] += F_out[i]
            state[_TARE_SUM + 3 + i] += M_out[i]
    if state[tare] > 0:
        for i in range(3):
            F_out[i] = F_out[i] - state[_TARE_SUM + i] / state[tare]
            M_out[i] = M_out[i] - state[_TARE_SUM + 3 + i] / state[tare]
    # Low-pass (from the first sample on), then the state and the outputs.
    alpha = params[_P_ALPHA]
    if state[_SAMPLED] > 0.5:
        for i in range(3):
            F_out[i] = state[i] + alpha * (F_out[i] - state[i])
            M_out[i] = state[3 + i] + alpha * (M_out[i] - state[3 + i])
    for i in range(3):
        state[i] = F_out[i]
        state[3 + i] = M_out[i]
    state[_SAMPLED] = 1.0
    state[_DROPPED] = 0.0


class ForceTorqueSensor(LeafSystem):
    """Measured external wrench on the tool from the weld reaction, sampled at 1 kHz.

    .. pydrake_system::

        name: ForceTorqueSensor
        input_ports:
        - reaction_forces
        - tool_rotation
        - random_samples
        output_ports:
        - F_ext
        - M_ext

    ``reaction_forces`` is the plant's; ``tool_rotation`` (9) the tool frame's rotation R_WT,
    row-major, from the robot's kinematics (as a real sensor's gravity compensation gets it;
    the station feeds the tool kinematics', :class:`mfi_drake.station.station.ToolPointKinematics`,
    computed once per step for all its readers); ``random_samples`` (10) the two seeded
    RandomSources' samples, noise (6) then faults (:data:`NUM_FAULT_SAMPLES`).

    ``F_ext`` (3, N) and ``M_ext`` (3, Nm, about the tool point) are in the world frame and
    are discrete state (the last sample, ``DeclareStateOutputPort``: no callback, no direct
    feedthrough). Both read NaN for a dropped sample (the low-pass state holds through it).
    Discrete state: the outputs F_ext (3) and M_ext (3), and the internal state (18: the
    filtered wrench, sampled and dropped flags, the fault counters (samples, dropouts, spikes,
    tare samples) and the tare sum).

    One periodic update per sample: the three inputs are evaluated once, and the whole sample
    is one compiled call (:func:`sensor_sample_kernel`, equal to :func:`sensor_sample_reference`)
    writing in place into the discrete state the update receives (pre-initialised to the
    current state).
    """

    def __init__(self, plant: MultibodyPlant, config: SensorConfig):
        super().__init__()
        config.validate("sensor")
        joint = plant.GetJointByName(panda.SENSOR_TOOL_JOINT)
        self._joint_index = int(joint.index())
        tool_mass, p_OC_T = panda.tool_mass_properties(plant)
        self._params = sensor_parameters(config, tool_mass, p_OC_T, panda.P_TOOL_TIP,
                                         plant.gravity_field().gravity_vector())
        self._tare = config.tare_duration > 0  # else the time is not read (never in a tare)
        self._reaction_port = self.DeclareAbstractInputPort(
            "reaction_forces", AbstractValue.Make([SpatialForce()]))
        self._rotation_port = self.DeclareVectorInputPort("tool_rotation", 9)
        self._samples_port = self.DeclareVectorInputPort("random_samples",
                                                         6 + NUM_FAULT_SAMPLES)
        force = self.DeclareDiscreteState(3)
        moment = self.DeclareDiscreteState(3)
        self._internal_state = self.DeclareDiscreteState(STATE_SIZE)
        self._groups = (int(force), int(moment), int(self._internal_state))
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareStateOutputPort("F_ext", force)
        self.DeclareStateOutputPort("M_ext", moment)

    def _update(self, context, discrete_state) -> None:
        reaction = self._reaction_port.Eval(context)[self._joint_index].get_coeffs()
        force, moment, internal = self._groups
        sensor_sample_kernel(self._rotation_port.Eval(context), reaction,
                      self._samples_port.Eval(context),
                      context.get_time() if self._tare else 0.0, self._params,
                      discrete_state.get_mutable_value(internal),
                      discrete_state.get_mutable_value(force),
                      discrete_state.get_mutable_value(moment))

    # -- fault counts ----------------------------------------------------------------------------
    def _counters(self, context) -> np.ndarray:
        return context.get_discrete_state(self._internal_state).get_value()[_COUNTERS:]

    def fault_counts(self, context) -> dict:
        """Samples taken, dropped (NaN) samples, spikes and tare samples so far."""
        counters = self._counters(context)
        return {"samples": int(counters[0]), "dropouts": int(counters[1]),
                "spikes": int(counters[2]), "tare_samples": int(counters[3])}

    def tare_offset(self, context) -> np.ndarray:
        """The wrench [F; M] the tare subtracts (zeros before the first tare sample)."""
        counters = self._counters(context)
        return counters[4:] / counters[3] if counters[3] > 0 else np.zeros(6)

    def run_metrics(self, context) -> dict:
        """Fault counts and the tare offset, for run.json."""
        report = self.fault_counts(context)
        report["tare_offset_force"] = self.tare_offset(context)[:3].tolist()
        return report
