"""Fault injection: model error, sensor faults and contact faults as run-config edits.

Each function returns a new, validated :class:`mfi_drake.run.config.RunConfig` built from a
scenario's defaults (what each fault is: docs/design/runs.md); :func:`limit_violations` checks
a torque log against the Panda's torque and torque-rate limits.
"""


import copy

import numpy as np

from mfi_drake.errors import check_interval, check_positive, require
from mfi_drake.robot import panda
from mfi_drake.run.config import RunConfig, load_run_config
from mfi_drake.scenarios.definitions import OVERSHOOT_BEYOND_SURFACE, tool_point_at

#: Near the elbow-stretched singularity: upper arm vertical (q2 = 0), elbow at -0.3 rad from
#: straight (q4 limit -0.07), wrist pitched so that the tool points straight down
#: (q2 - q4 - q6 = 0). The smallest singular value of the tool Jacobian is 0.024 (m/rad,
#: mixed units), below the controller's damping threshold 0.05; at Q_HOME it is 0.22.
Q_NEAR_SINGULAR = [0.0, 0.0, 0.0, -0.3, 0.0, 0.3, np.pi / 4]


def _load(scenario: str, duration: float | None, overrides: list[str] | None,
          controller: str) -> RunConfig:
    return load_run_config(scenario, overrides=overrides or [], controller=controller,
                           duration=duration)


def model_error(scenario: str, *, exact: bool = False, mass_scale: float = 1.0,
                controller: str = "c1", duration: float | None = None,
                overrides: list[str] | None = None) -> RunConfig:
    """Plant [G] + joint friction, controller [RL] x ``mass_scale``, no friction compensation.

    ``exact=True``: plant [G] without friction and controller [G] (mass scale 1): the
    reference against which the growth of the errors is measured.
    """
    check_positive(mass_scale, "mass_scale")
    config = _load(scenario, duration, overrides, controller)
    plant = config.scenario.station.plant
    plant.inertials = "G"
    plant.joint_friction = not exact
    model = config.model_reaching
    model.controller_model = "G" if exact else "RL"
    model.mass_scale = 1.0 if exact else float(mass_scale)
    model.friction_compensation = False
    config.pd.controller_model = model.controller_model
    config.validate()
    return config


def sensor_faults(config: RunConfig, *, noise: float = 0.5, bias: float = 1.0,
                  tare: float = 0.1, dropout_rate: float = 0.01, spike_rate: float = 0.005,
                  spike_force: float = 20.0) -> RunConfig:
    """A copy of ``config`` with sensor faults: uniform noise within +-``noise`` N, a bias of
    ``bias`` N on every force axis, a tare over the first ``tare`` s (0: none), NaN dropouts
    and ``spike_force`` N spikes at the given per-sample rates."""
    config = copy.deepcopy(config)
    sensor = config.scenario.station.sensor
    sensor.noise_force = float(noise)
    sensor.bias_force = [float(bias)] * 3
    sensor.tare_duration = float(tare)
    sensor.dropout_rate = float(dropout_rate)
    sensor.spike_rate = float(spike_rate)
    sensor.spike_force = float(spike_force)
    config.validate()
    return config


def stiff_surface(factor: float = 10.0, *, controller: str = "c1",
                  duration: float | None = None) -> RunConfig:
    """case2 with a surface ``factor`` times as stiff in hydroelastic modulus."""
    check_interval(factor, "factor", 1.0, 1.0e3)
    config = _load("case2", duration, None, controller)
    surface = config.scenario.station.surface
    surface.hydroelastic_modulus = surface.hydroelastic_modulus * float(factor)
    config.validate()
    return config


def stepping_surface(scenario: str = "case1", *, leave: float = 1.2, back: float = 1.6,
                     depth: float = 0.02, ramp: float = 0.1, controller: str = "c1",
                     duration: float | None = None) -> RunConfig:
    """The scenario's surface steps ``depth`` m away along its normal at ``leave`` s (in
    ``ramp`` s) and comes back at ``back`` s: contact lost and made again."""
    require(back >= leave + ramp, "back", "must be at least one ramp after leave")
    config = _load(scenario, duration, None, controller)
    surface = config.scenario.station.surface
    surface.motion_times = [leave, leave + ramp, back, back + ramp]
    surface.motion_offsets = [0.0, -float(depth), -float(depth), 0.0]
    config.validate()
    return config


def near_singular_start(scenario: str = "case1", *, q0=None, controller: str = "c1",
                        duration: float | None = None) -> RunConfig:
    """The scenario moved to start at ``q0`` (default :data:`Q_NEAR_SINGULAR`): the surface
    6 cm below the start's tool point, the desired motion straight down to 7 mm beyond it,
    the null-space posture at ``q0`` (a practitioner's choice: no posture pull at start)."""
    require(scenario in ("case1", "case2"), "scenario", "must be case1 or case2")
    q0 = list(map(float, Q_NEAR_SINGULAR if q0 is None else q0))
    config = _load(scenario, duration, None, controller)
    start = tool_point_at(np.asarray(q0))
    surface = config.scenario.station.surface
    surface_z = float(start[2]) - 0.06
    surface.point = [float(start[0]), float(start[1]), surface_z]
    config.scenario.q0 = q0
    target = [float(start[0]), float(start[1]), surface_z - OVERSHOOT_BEYOND_SURFACE]
    config.scenario.motion.waypoints = [start.tolist(), target]
    config.model_reaching.q_null = q0
    config.validate()
    return config


def limit_violations(tau: np.ndarray, period: float = 0.001,
                     tolerance: float = 1e-9) -> dict:
    """How far a torque log (N, 7) exceeds the Panda's limits: the largest ``|tau| / TAU_MAX``
    and the largest ``|diff(tau)|`` per sample against ``TAU_RATE_MAX * period`` (Nm), and
    the number of non-finite rows."""
    tau = np.asarray(tau, dtype=float)
    finite = np.isfinite(tau).all(axis=1)
    good = tau[finite]
    step = np.abs(np.diff(good, axis=0)) if len(good) > 1 else np.zeros((0, 7))
    max_step = float(step.max()) if step.size else 0.0
    ratio = float((np.abs(good) / panda.TAU_MAX).max()) if good.size else 0.0
    return {"nonfinite_rows": int(np.count_nonzero(~finite)),
            "torque_ratio": ratio,
            "max_step": max_step,
            "step_limit": panda.TAU_RATE_MAX * period,
            "ok": bool(finite.all() and ratio <= 1.0 + tolerance
                       and max_step <= panda.TAU_RATE_MAX * period + tolerance)}
