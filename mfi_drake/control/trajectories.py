"""Desired motion and force ``x_d(t)``, ``F_d(t)``: the desired pair of the target model (9)
and the input of the replanner (15)-(16).

- Motion: straight-line segments between waypoints, each rest to rest with a trapezoidal speed
  profile (triangular when too short to reach ``v_max``), as in Sec. IV (0.1 m/s, 2 m/s^2;
  Fig. 8: 0.05 m/s, 1 m/s^2): ``x_d``, ``x_d'`` continuous, ``x_d''`` piecewise constant.
- Force: per axis, steps or linear ramps from 0 N (Fig. 8: z 0 -> 5 N at 7 s, 5 -> 10 N at
  15 s); ``F_d`` is the force on the tool (``F_d,z > 0`` presses on a floor with normal +z).

Both are piecewise polynomials evaluated by one compiled function, ``_sample_at``, behind
:func:`trajectory_sample` (the source system) and :func:`trajectory_samples` (the
replanner's horizon).
"""

import math
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mfi_drake._jit import jitable, njit
from mfi_drake._packed import PackedLayout
from mfi_drake.errors import (
    ConfigError,
    check_finite,
    check_positive,
    check_vector,
    require,
)

_AXES = ("x", "y", "z")


@dataclass
class PointToPointConfig:
    """Straight-line point-to-point motion through waypoints (world frame W).

    ``v_max`` and ``a_max`` hold one value (used for every segment) or one value per segment
    (``len(waypoints) - 1``). ``dwell`` is empty (no dwell) or one hold time per waypoint:
    ``dwell[0]`` is the hold at the start before the first segment, ``dwell[i]`` the hold after
    arriving at waypoint ``i``.
    """

    # Waypoints, m, world frame; the first is the start position. At least one.
    waypoints: list[list[float]] = field(
        default_factory=lambda: [[0.5, 0.0, 0.3], [0.5, 0.0, 0.2]])
    # Maximum path speed, m/s (paper 0.1; Fig. 8: 0.05). One value or one per segment.
    v_max: list[float] = field(default_factory=lambda: [0.1])
    # Maximum path acceleration, m/s^2 (paper 2; Fig. 8: 1). One value or one per segment.
    a_max: list[float] = field(default_factory=lambda: [2.0])
    # Hold time at each waypoint, s (dwell[0] = before the first segment). Empty = none.
    dwell: list[float] = field(default_factory=list)

    def validate(self, path: str) -> None:
        require(len(self.waypoints) >= 1, f"{path}.waypoints", "needs at least one waypoint")
        for i, p in enumerate(self.waypoints):
            check_vector(p, f"{path}.waypoints[{i}]", 3)
        segments = len(self.waypoints) - 1
        for name in ("v_max", "a_max"):
            values = getattr(self, name)
            require(len(values) == 1 or len(values) == segments, f"{path}.{name}",
                    f"must hold 1 value or one per segment ({segments}), got {len(values)}")
            for i, v in enumerate(values):
                check_positive(v, f"{path}.{name}[{i}]")
        if self.dwell:
            require(len(self.dwell) == len(self.waypoints), f"{path}.dwell",
                    f"must be empty or hold one value per waypoint ({len(self.waypoints)}), "
                    f"got {len(self.dwell)}")
            for i, d in enumerate(self.dwell):
                check_positive(d, f"{path}.dwell[{i}]", allow_zero=True)


@dataclass
class ForceStep:
    """One change of a desired force component: from the previous value to ``value`` starting
    at ``time``, linearly over ``ramp`` seconds (``ramp = 0``: a step)."""

    time: float = 0.0  # s, start of the change
    value: float = 0.0  # N, value reached at time + ramp
    ramp: float = 0.0  # s, ramp duration (0 = step)


@dataclass
class ForceProfileConfig:
    """Desired force ``F_d`` on the tool, world frame, per axis; every axis starts at 0 N.

    Steps of one axis must be in time order and a ramp must end before the next change starts.
    """

    x: list[ForceStep] = field(default_factory=list)  # N, along W x
    y: list[ForceStep] = field(default_factory=list)  # N, along W y
    z: list[ForceStep] = field(default_factory=list)  # N, along W z (+z: pressing on a floor)

    def validate(self, path: str) -> None:
        for axis in _AXES:
            steps = getattr(self, axis)
            previous_end = -math.inf
            for i, step in enumerate(steps):
                where = f"{path}.{axis}[{i}]"
                t = check_positive(step.time, f"{where}.time", allow_zero=True)
                check_finite(step.value, f"{where}.value")
                ramp = check_positive(step.ramp, f"{where}.ramp", allow_zero=True)
                if i > 0:
                    require(t > steps[i - 1].time, f"{where}.time",
                            f"times must be strictly increasing (got {t:g} after "
                            f"{steps[i - 1].time:g})")
                    require(t >= previous_end, f"{where}.time",
                            f"starts at {t:g} s before the previous ramp ends "
                            f"({previous_end:g} s)")
                previous_end = t + ramp


#: One constant-acceleration phase of the motion table: start time (s), position (m),
#: velocity (m/s) and acceleration (m/s^2) at the start.
MOTION_PHASE = PackedLayout("motion_phase", [("t", 1), ("x", 3), ("v", 3), ("a", 3)])
#: One linear phase of a force axis: start time (s), force at the start (N), slope (N/s).
FORCE_PHASE = PackedLayout("force_phase", [("t", 1), ("F", 1), ("slope", 1)])
_M = namedtuple("MotionOffsets", MOTION_PHASE.names)(*map(MOTION_PHASE.offset,
                                                          MOTION_PHASE.names))
_F = namedtuple("ForceOffsets", FORCE_PHASE.names)(*map(FORCE_PHASE.offset, FORCE_PHASE.names))


def trapezoid_phases(length: float, v_max: float, a_max: float) -> list[tuple[float, float]]:
    """Phases (duration s, path acceleration m/s^2) of a rest-to-rest move of ``length`` m:
    a trapezoid when ``length >= v_max^2 / a_max``, else a triangle with peak speed
    ``sqrt(length a_max)``; zero-duration phases dropped."""
    if length <= 0.0:
        return []
    if length >= v_max * v_max / a_max:
        t_acc = v_max / a_max
        t_cruise = (length - v_max * v_max / a_max) / v_max
    else:
        t_acc = math.sqrt(length / a_max)
        t_cruise = 0.0
    phases = [(t_acc, a_max), (t_cruise, 0.0), (t_acc, -a_max)]
    return [(d, a) for d, a in phases if d > 0.0]


def motion_table(config: PointToPointConfig) -> np.ndarray:
    """The motion as :data:`MOTION_PHASE` rows (P, 10); the last row is the final hold
    (v = a = 0), extending to +inf."""
    waypoints = [np.asarray(p, dtype=float) for p in config.waypoints]
    dwell = list(config.dwell) if config.dwell else [0.0] * len(waypoints)
    rows, zero, t = [], np.zeros(3), 0.0

    def add(x, v, a):
        rows.append(MOTION_PHASE.pack(t=t, x=x, v=v, a=a))

    if dwell[0] > 0.0:
        add(waypoints[0], zero, zero)
        t += dwell[0]
    for i in range(len(waypoints) - 1):
        v_max = config.v_max[i if len(config.v_max) > 1 else 0]
        a_max = config.a_max[i if len(config.a_max) > 1 else 0]
        p0, p1 = waypoints[i], waypoints[i + 1]
        length = float(np.linalg.norm(p1 - p0))
        u = (p1 - p0) / length if length > 0.0 else zero
        s, sd = 0.0, 0.0  # path position and speed
        for duration, a in trapezoid_phases(length, v_max, a_max):
            add(p0 + s * u, sd * u, a * u)
            s += sd * duration + 0.5 * a * duration * duration
            sd += a * duration
            t += duration
        if dwell[i + 1] > 0.0:
            add(p1, zero, zero)
            t += dwell[i + 1]
    add(waypoints[-1], zero, zero)  # final hold; also removes rounding drift of s
    return np.ascontiguousarray(rows)


def force_table(force: ForceProfileConfig) -> np.ndarray:
    """The force as :data:`FORCE_PHASE` rows per axis (3, Q, 3); phase 0 is 0 N from -inf,
    shorter axes padded with phases starting at +inf."""
    axes = []
    for axis in _AXES:
        rows, value = [FORCE_PHASE.pack(t=-math.inf)], 0.0
        for step in getattr(force, axis):
            if step.ramp > 0.0:
                rows.append(FORCE_PHASE.pack(t=step.time, F=value,
                                             slope=(step.value - value) / step.ramp))
            rows.append(FORCE_PHASE.pack(t=step.time + step.ramp, F=step.value))
            value = step.value
        axes.append(rows)
    size = max(len(rows) for rows in axes)
    table = np.zeros((3, size, FORCE_PHASE.size))
    table[:, :, _F.t] = math.inf
    for i, rows in enumerate(axes):
        table[i, :len(rows)] = rows
    return table


@jitable
def _sample_at(t, motion, force, k, j, out):
    """``[x_d; x_d'; x_d''; F_d]`` (4, 3) at ``t`` into ``out``, searching the phases forward
    from motion phase ``k`` and force phases ``j`` (3, updated in place); returns the motion
    phase. A time's phase is the last one starting at or before it (phase 0 before the
    first)."""
    while k + 1 < motion.shape[0] and motion[k + 1, _M.t] <= t:
        k += 1
    tau = max(t - motion[k, _M.t], 0.0)
    for i in range(3):
        x, v, a = motion[k, _M.x + i], motion[k, _M.v + i], motion[k, _M.a + i]
        out[0, i] = x + v * tau + 0.5 * a * tau * tau
        out[1, i] = v + a * tau
        out[2, i] = a
        while j[i] + 1 < force.shape[1] and force[i, j[i] + 1, _F.t] <= t:
            j[i] += 1
        phase = force[i, j[i]]
        slope = phase[_F.slope]
        out[3, i] = phase[_F.F] + (slope * (t - phase[_F.t]) if slope != 0.0 else 0.0)
    return k


@njit
def trajectory_sample(t, motion, force, out):
    """``[x_d; x_d'; x_d''; F_d]`` (4, 3) at time ``t`` into ``out``, from the tables of
    :func:`motion_table` and :func:`force_table`."""
    _sample_at(t, motion, force, 0, np.zeros(3, np.int64), out)


@njit
def trajectory_samples(times, motion, force, x_out, F_out):
    """``x_d`` and ``F_d`` at each of ``times`` (N,) into ``x_out``, ``F_out`` (N, 3); the
    phase search moves forward through increasing times and restarts where they decrease."""
    k, j, sample = 0, np.zeros(3, np.int64), np.empty((4, 3))
    for q in range(times.shape[0]):
        if q > 0 and times[q] < times[q - 1]:
            k = 0
            j[:] = 0
        k = _sample_at(times[q], motion, force, k, j, sample)
        x_out[q] = sample[0]
        F_out[q] = sample[3]


class DesiredTrajectory:
    """The desired motion ``x_d(t)`` and force ``F_d(t)``, 3-D in the world frame.

    Before ``t = 0`` the motion holds the start and the force is 0; after ``duration``
    everything holds its final value.
    """

    def __init__(self, motion: PointToPointConfig, force: ForceProfileConfig | None = None,
                 path: str = "trajectory"):
        force = force if force is not None else ForceProfileConfig()
        motion.validate(f"{path}.motion")
        force.validate(f"{path}.force")
        self._motion = motion_table(motion)
        self._force = force_table(force)
        force_end = max([0.0] + [s.time + s.ramp for axis in _AXES for s in getattr(force, axis)])
        self._duration = max(float(self._motion[-1, _M.t]), force_end)

    @property
    def duration(self) -> float:
        """Time (s) after which motion and force are constant."""
        return self._duration

    @property
    def breakpoints(self) -> np.ndarray:
        """Start times (s) of the motion's phases."""
        return self._motion[:, _M.t].copy()

    def sample_into(self, t: float, out: np.ndarray) -> None:
        """Writes ``x_d, x_d', x_d'', F_d`` at time ``t`` into the rows of ``out`` (4, 3)."""
        trajectory_sample(t, self._motion, self._force, out)

    def samples_into(self, times: np.ndarray, x_out: np.ndarray, F_out: np.ndarray) -> None:
        """``x_d`` and ``F_d`` at ``times`` (N,) written into ``x_out`` and ``F_out`` (N, 3)."""
        trajectory_samples(times, self._motion, self._force, x_out, F_out)

    def samples(self, times) -> np.ndarray:
        """``[x_d; x_d'; x_d''; F_d]`` at each time: an (N, 4, 3) array."""
        return np.array([self._sample(float(t)) for t in times]).reshape(-1, 4, 3)

    def _sample(self, t: float) -> np.ndarray:
        out = np.empty((4, 3))
        trajectory_sample(t, self._motion, self._force, out)
        return out

    def motion(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x_d, x_d', x_d'')`` at time ``t``: three 3-vectors (m, m/s, m/s^2)."""
        out = self._sample(t)
        return out[0], out[1], out[2]

    def force(self, t: float) -> np.ndarray:
        """``F_d`` (N, 3) at time ``t``: force on the tool."""
        return self._sample(t)[3]

    def position_samples(self, times) -> np.ndarray:
        """``x_d`` at each time: an (N, 3) array, m."""
        return self._position_force(times)[0]

    def force_samples(self, times) -> np.ndarray:
        """``F_d`` at each time: an (N, 3) array, N."""
        return self._position_force(times)[1]

    def _position_force(self, times) -> tuple[np.ndarray, np.ndarray]:
        times = np.ascontiguousarray(times, dtype=float)
        x, F = np.empty((times.size, 3)), np.empty((times.size, 3))
        trajectory_samples(times, self._motion, self._force, x, F)
        return x, F


class DesiredTrajectorySource(LeafSystem):
    """Outputs the desired motion and force at the context time (no state).

    .. pydrake_system::

        name: DesiredTrajectorySource
        output_ports:
        - x_d
        - xd_d
        - xdd_d
        - F_d

    ``x_d`` (m), ``xd_d`` (m/s), ``xdd_d`` (m/s^2), ``F_d`` (N, force on the tool): 3-D, world,
    the rows of one sample per context time (a cache entry on the time).
    """

    def __init__(self, trajectory: DesiredTrajectory):
        super().__init__()
        if not isinstance(trajectory, DesiredTrajectory):
            raise ConfigError("trajectory", "must be a DesiredTrajectory")
        self._trajectory = trajectory
        self._sample = self.DeclareCacheEntry(
            "sample", ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros((4, 3))),
                                    calc=self._calc_sample),
            prerequisites_of_calc={self.time_ticket()})
        time_only = {self._sample.ticket()}
        for row, name in enumerate(("x_d", "xd_d", "xdd_d", "F_d")):
            self.DeclareVectorOutputPort(name, 3, self._calc_row(row),
                                         prerequisites_of_calc=time_only)

    def _calc_sample(self, context, value) -> None:
        self._trajectory.sample_into(context.get_time(), value.get_mutable_value())

    def _calc_row(self, row: int):
        def calc(context, output: BasicVector) -> None:
            output.SetFromVector(self._sample.Eval(context)[row])
        return calc
