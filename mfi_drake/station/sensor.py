"""Force/torque sensor model: the weld reaction between the sensor and the tool, gravity
compensated, with bias, seeded noise, faults (dropouts, spikes), a tare and a low-pass.

The result is the measured external wrench on the tool (world frame, moment about the tool
point, force ON the tool). docs/design/station.md derives the compensation and describes the
fault model.
"""

from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.common.value import AbstractValue
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem

from mfi_drake._jit import jitable, njit
from mfi_drake._packed import PackedLayout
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


#: The sensor's internal state, one discrete group: the filtered wrench [F; M], whether a
#: sample was taken and whether the last was dropped, the counters, the tare sum [F; M].
SENSOR_STATE = PackedLayout("sensor_state", [
    ("filtered", 6), ("sampled", 1), ("dropped", 1), ("samples", 1), ("dropouts", 1),
    ("spikes", 1), ("tare_samples", 1), ("tare_sum", 6)])
STATE_SIZE = SENSOR_STATE.size
#: The sensor's constants (:func:`sensor_parameters`): the tool weight m g (world; zeros
#: without gravity compensation), its CoM and the tool point in the tool frame, the bias and
#: the noise scale [F; M], the uniform-noise flag, the fault rates and the spike force, the
#: filter coefficient alpha and the tare's end time (s).
SENSOR_PARAMETERS = PackedLayout("sensor_parameters", [
    ("weight", 3), ("com", 3), ("tip", 3), ("bias", 6), ("scale", 6), ("uniform", 1),
    ("dropout_rate", 1), ("spike_rate", 1), ("spike_force", 1), ("alpha", 1),
    ("tare_end", 1)])
NUM_PARAMETERS = SENSOR_PARAMETERS.size
#: Uniform samples per sensor period the fault model draws: dropout, spike, two direction.
NUM_FAULT_SAMPLES = 4
#: What :func:`fault_of_sample` finds in a sample.
NO_FAULT, DROPPED, SPIKE = 0, 1, 2

#: The fields' offsets by name (global tuples: compile-time constants for numba).
_X = namedtuple("StateOffsets", SENSOR_STATE.names)(*map(SENSOR_STATE.offset,
                                                        SENSOR_STATE.names))
_P = namedtuple("ParameterOffsets", SENSOR_PARAMETERS.names)(*map(SENSOR_PARAMETERS.offset,
                                                                 SENSOR_PARAMETERS.names))

def filter_coefficient(config: SensorConfig) -> float:
    """alpha of the first-order low-pass ``y += alpha (u - y)`` (1 without a filter)."""
    if config.cutoff_frequency > 0:
        tau = 1.0 / (2 * np.pi * config.cutoff_frequency)
        return config.period / (tau + config.period)
    return 1.0


def sensor_parameters(config: SensorConfig, tool_mass: float, p_OC_T: np.ndarray,
                      p_OT_T: np.ndarray, gravity_W: np.ndarray) -> np.ndarray:
    """The :data:`SENSOR_PARAMETERS` vector of :func:`sensor_sample_kernel`. Samples taken
    before ``tare_end`` (half a period before the tare's end) enter the tare."""
    weight = tool_mass * np.asarray(gravity_W, float) if config.gravity_compensation else 0.0
    return SENSOR_PARAMETERS.pack(
        weight=weight, com=p_OC_T, tip=p_OT_T,
        bias=np.concatenate([config.bias_force, config.bias_torque]),
        scale=[config.noise_force] * 3 + [config.noise_torque] * 3,
        uniform=1.0 if config.noise_distribution == "uniform" else 0.0,
        dropout_rate=config.dropout_rate, spike_rate=config.spike_rate,
        spike_force=config.spike_force, alpha=filter_coefficient(config),
        tare_end=config.tare_duration - 0.5 * config.period)


@jitable
def _rotate(r, v, o):
    """``R v`` of a row-major rotation ``r`` (9) and ``v[o:o + 3]``, as three floats."""
    return (r[0] * v[o] + r[1] * v[o + 1] + r[2] * v[o + 2],
            r[3] * v[o] + r[4] * v[o + 1] + r[5] * v[o + 2],
            r[6] * v[o] + r[7] * v[o + 1] + r[8] * v[o + 2])


@jitable
def weld_wrench(R_WT, reaction, params, F_out, M_out):
    """External wrench on the tool (world, moment about the tool point T) from the weld
    reaction ``[moment; force]`` (tool frame) at rest: ``F = -R_f - m g``, ``M_T = -R_m -
    p_OC x (m g) - p_OT x F``, into ``F_out``, ``M_out``."""
    mx, my, mz = _rotate(R_WT, reaction, 0)
    fx, fy, fz = _rotate(R_WT, reaction, 3)
    cx, cy, cz = _rotate(R_WT, params, _P.com)
    tx, ty, tz = _rotate(R_WT, params, _P.tip)
    wx, wy, wz = params[_P.weight], params[_P.weight + 1], params[_P.weight + 2]
    Fx, Fy, Fz = -fx - wx, -fy - wy, -fz - wz
    F_out[0], F_out[1], F_out[2] = Fx, Fy, Fz
    M_out[0] = -mx - (cy * wz - cz * wy) - (ty * Fz - tz * Fy)
    M_out[1] = -my - (cz * wx - cx * wz) - (tz * Fx - tx * Fz)
    M_out[2] = -mz - (cx * wy - cy * wx) - (tx * Fy - ty * Fx)


@jitable
def spike_direction(u_z, u_phi):
    """Unit vector (3 floats) uniform on the sphere from two uniform [0, 1) samples."""
    z = 2.0 * u_z - 1.0
    r = np.sqrt(max(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u_phi
    return r * np.cos(phi), r * np.sin(phi), z


@jitable
def fault_of_sample(fault_samples, dropout_rate, spike_rate, spike_force):
    """:data:`DROPPED` with probability ``dropout_rate``, else :data:`SPIKE` with
    probability ``spike_rate`` (and a non-zero ``spike_force``), else :data:`NO_FAULT`."""
    if fault_samples[0] < dropout_rate:
        return DROPPED
    if fault_samples[1] < spike_rate and spike_force != 0.0:
        return SPIKE
    return NO_FAULT


def fault_events(samples, config: SensorConfig) -> tuple[bool, np.ndarray | None]:
    """(dropped, spike force (N, 3) or None) of one sample from its four fault samples."""
    u = np.asarray(samples, dtype=float)
    fault = fault_of_sample(u, config.dropout_rate, config.spike_rate, config.spike_force)
    if fault != SPIKE:
        return fault == DROPPED, None
    return False, config.spike_force * np.array(spike_direction(u[2], u[3]))


def external_wrench_from_weld_reaction(R_WT: np.ndarray, reaction: SpatialForce,
                                       tool_mass: float, p_OC_T: np.ndarray,
                                       p_OT_T: np.ndarray, gravity_W: np.ndarray,
                                       compensate_gravity: bool = True) -> np.ndarray:
    """[F; M_T] (world) of :func:`weld_wrench` for a ``SpatialForce`` reaction (tool frame)."""
    weight = tool_mass * np.asarray(gravity_W, float) if compensate_gravity else 0.0
    params = SENSOR_PARAMETERS.pack(weight=weight, com=p_OC_T, tip=p_OT_T)
    F, M = np.zeros(3), np.zeros(3)
    weld_wrench(np.ravel(R_WT), reaction.get_coeffs(), params, F, M)
    return np.concatenate([F, M])


@jitable
def _add_noise_and_spike(samples, params, state, F_out, M_out):
    """Bias, noise (``2 s - 1`` of uniform samples, or standard normal ones) and a spike."""
    uniform = params[_P.uniform] > 0.5
    for i in range(6):
        u = 2.0 * samples[i] - 1.0 if uniform else samples[i]
        out = F_out if i < 3 else M_out
        j = i if i < 3 else i - 3
        out[j] = out[j] + params[_P.bias + i] + params[_P.scale + i] * u
    spike_force = params[_P.spike_force]
    if fault_of_sample(samples[6:], params[_P.dropout_rate], params[_P.spike_rate],
                       spike_force) == SPIKE:
        state[_X.spikes] += 1.0
        x, y, z = spike_direction(samples[8], samples[9])
        F_out[0] += spike_force * x
        F_out[1] += spike_force * y
        F_out[2] += spike_force * z


@jitable
def _tare_and_filter(time, params, state, F_out, M_out):
    """Adds a finite sample taken before the tare's end to the tare sum, subtracts the tare
    mean, then the first-order low-pass (from the first sample on) into the state."""
    finite = True
    for i in range(3):
        finite = finite and np.isfinite(F_out[i]) and np.isfinite(M_out[i])
    if time < params[_P.tare_end] and finite:
        state[_X.tare_samples] += 1.0
        for i in range(3):
            state[_X.tare_sum + i] += F_out[i]
            state[_X.tare_sum + 3 + i] += M_out[i]
    count = state[_X.tare_samples]
    if count > 0:
        for i in range(3):
            F_out[i] = F_out[i] - state[_X.tare_sum + i] / count
            M_out[i] = M_out[i] - state[_X.tare_sum + 3 + i] / count
    alpha = params[_P.alpha]
    if state[_X.sampled] > 0.5:
        for i in range(3):
            F_out[i] = state[_X.filtered + i] + alpha * (F_out[i] - state[_X.filtered + i])
            M_out[i] = state[_X.filtered + 3 + i] + alpha * (M_out[i] - state[_X.filtered + 3 + i])
    for i in range(3):
        state[_X.filtered + i] = F_out[i]
        state[_X.filtered + 3 + i] = M_out[i]


@njit
def sensor_sample_kernel(R_WT, reaction, samples, time, params, state, F_out, M_out):
    """One sensor sample in place: updates ``state`` (:data:`SENSOR_STATE`) and writes the
    measured wrench (world, moment about the tool point) to ``F_out``, ``M_out``.

    ``R_WT`` (9) the tool frame's rotation, row-major; ``reaction`` the weld reaction's
    ``SpatialForce.get_coeffs()`` [moment; force], tool frame; ``samples`` (10) the noise (6)
    then fault (4) samples; ``params`` of :func:`sensor_parameters`. The measurement is
    :func:`weld_wrench` + bias + noise (+ a spike), less the tare mean, low-passed; a
    dropped sample reads NaN and holds the filter.
    """
    state[_X.samples] += 1.0
    if fault_of_sample(samples[6:], params[_P.dropout_rate], params[_P.spike_rate],
                       params[_P.spike_force]) == DROPPED:
        state[_X.dropouts] += 1.0
        state[_X.dropped] = 1.0
        F_out[:] = np.nan
        M_out[:] = np.nan
        return
    weld_wrench(R_WT, reaction, params, F_out, M_out)
    _add_noise_and_spike(samples, params, state, F_out, M_out)
    _tare_and_filter(time, params, state, F_out, M_out)
    state[_X.sampled] = 1.0
    state[_X.dropped] = 0.0


class ForceTorqueSensor(LeafSystem):
    """Measured external wrench on the tool from the weld reaction, sampled every period.

    .. pydrake_system::

        name: ForceTorqueSensor
        input_ports:
        - reaction_forces
        - tool_rotation
        - random_samples
        output_ports:
        - F_ext
        - M_ext

    ``reaction_forces`` is the plant's; ``tool_rotation`` (9) R_WT, row-major, from the
    robot's kinematics (as a real sensor's gravity compensation gets it); ``random_samples``
    (10) the seeded noise (6) and fault (4) samples. ``F_ext`` (3, N) and ``M_ext`` (3, N m,
    about the tool point), world, are discrete state (the last sample; NaN for a dropped
    one); a third group holds :data:`SENSOR_STATE`. One periodic update per sample:
    :func:`sensor_sample_kernel` in place on the discrete state.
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

    def _state(self, context):
        return SENSOR_STATE.view(context.get_discrete_state(self._internal_state).get_value())

    def fault_counts(self, context) -> dict:
        """Samples taken, dropped (NaN) samples, spikes and tare samples so far."""
        state = self._state(context)
        return {name: int(getattr(state, name))
                for name in ("samples", "dropouts", "spikes", "tare_samples")}

    def tare_offset(self, context) -> np.ndarray:
        """The wrench [F; M] the tare subtracts (zeros before the first tare sample)."""
        state = self._state(context)
        count = state.tare_samples
        return state.tare_sum / count if count > 0 else np.zeros(6)

    def run_metrics(self, context) -> dict:
        """Fault counts and the tare offset, for run.json."""
        report = self.fault_counts(context)
        report["tare_offset_force"] = self.tare_offset(context)[:3].tolist()
        return report
