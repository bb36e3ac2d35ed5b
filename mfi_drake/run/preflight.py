"""Checks of a whole run config that no component's ``validate`` can make: what would make a
run impossible, endless or certain to fail, refused (a ConfigError naming the dotted field)
before anything is built. :func:`check_runnable` runs in ``RunConfig.validate``;
:func:`probe_environment` runs the (cached) stiffness probe before simulating.
"""

import math

import numpy as np

from mfi_drake.errors import ConfigError, require
from mfi_drake.robot import panda
from mfi_drake.run.safety import REACH, SHOULDER

#: Drake's ``RandomGenerator`` is a 32-bit Mersenne twister seeded with a uint32: larger seeds
#: would wrap (4294967296 gave the log of seed 0), so they are refused.
SEED_MAX = 2**32 - 1
MAX_DURATION = 3600.0    # s of simulated time (about 1.5 h of wall time at 1 ms steps)
MIN_PERIOD = 1.0e-4      # s: finer periods make a run of seconds last hours
MAX_STEPS = 4.0e6        # duration / finest period
MAX_SOLVER_ITERATIONS = 1_000_000
MAX_OPERATING_FORCE = 1000.0      # N
PROBE_BAND_TOP = 1.2     # the probe fits up to 1.2 x the operating force ...
PROBE_DEPTH_FRACTION = 0.9   # ... which must press less than 90 % of the slab and the sphere


def _periods(config) -> dict[str, float]:
    s = config.scenario.station
    periods = {"scenario.station.plant.time_step": s.plant.time_step,
               "scenario.station.sensor.period": s.sensor.period}
    for name in ("pd", "estimator", "replanner", "target_model", "compensator",
                 "model_reaching", "admittance", "impedance_classic"):
        period = getattr(getattr(config, name), "period", None)
        if period is not None:
            periods[f"{name}.period"] = period
    return periods


def check_budget(config) -> None:
    """Seeds, durations, periods, horizons and iteration counts within what can run."""
    require(isinstance(config.seed, int) and not isinstance(config.seed, bool)
            and 0 <= config.seed <= SEED_MAX, "seed",
            f"must be an integer in [0, {SEED_MAX}], the 32-bit seed of Drake's "
            f"RandomGenerator (got {config.seed!r})")
    duration = config.scenario.duration
    require(duration <= MAX_DURATION, "scenario.duration",
            f"must be <= {MAX_DURATION:g} s of simulated time (got {duration:g})")
    periods = _periods(config)
    for field, period in periods.items():
        require(period >= MIN_PERIOD, field,
                f"must be >= {MIN_PERIOD:g} s: a finer period makes the run endless "
                f"(got {period:g})")
    field, finest = min(periods.items(), key=lambda item: item[1])
    require(duration / finest <= MAX_STEPS, "scenario.duration",
            f"duration / {field} must be <= {MAX_STEPS:g} steps (got {duration / finest:.3g})")
    r = config.replanner  # its horizon is bounded by ReplannerConfig.validate (200 periods)
    require(r.max_iter <= MAX_SOLVER_ITERATIONS, "replanner.max_iter",
            f"must be <= {MAX_SOLVER_ITERATIONS} (got {r.max_iter!r})")


def probe_depth(surface, operating_force: float) -> float:
    """Penetration (m) of the tip sphere at ``operating_force``, by the hydroelastic model of a
    rigid sphere on a slab: pressure ``E d / h``, force ``pi E R d^2 / h`` for ``d << R``."""
    E, h, R = surface.hydroelastic_modulus, surface.slab_thickness, panda.TOOL_TIP_RADIUS
    return math.sqrt(operating_force * h / (math.pi * E * R))


def check_environment(config) -> None:
    """The probe can measure this surface at the operating force (before any simulation); the
    surface's and tool's own ranges are in ``SurfaceConfig`` / ``ToolContactConfig.validate``."""
    scenario = config.scenario
    surface = scenario.station.surface
    where = "scenario.station"
    require(scenario.operating_force <= MAX_OPERATING_FORCE, "scenario.operating_force",
            f"must be <= {MAX_OPERATING_FORCE:g} N (got {scenario.operating_force:g})")
    depth = probe_depth(surface, PROBE_BAND_TOP * scenario.operating_force)
    limit = PROBE_DEPTH_FRACTION * min(surface.slab_thickness, panda.TOOL_TIP_RADIUS)
    require(depth <= limit, f"{where}.surface.hydroelastic_modulus",
            f"too soft for scenario.operating_force {scenario.operating_force:g} N: the tip would "
            f"sink {depth * 1e3:.3g} mm at {PROBE_BAND_TOP:g}x that force, beyond "
            f"{PROBE_DEPTH_FRACTION:g} of the slab ({surface.slab_thickness * 1e3:g} mm) and of "
            f"the tip radius ({panda.TOOL_TIP_RADIUS * 1e3:g} mm); the probe cannot measure it")


def _desired_force_extremes(force) -> dict[str, tuple[int, float, int]]:
    """Per axis, (step index, value, axis index) of the largest desired force."""
    out = {}
    for k, axis in enumerate("xyz"):
        for i, step in enumerate(getattr(force, axis)):
            if axis not in out or abs(step.value) > abs(out[axis][1]):
                out[axis] = (i, float(step.value), k)
    return out


def check_requests(config) -> None:
    """The desired force and motion are ones the controller and the Panda can give."""
    scenario = config.scenario
    bound = config.safety.max_contact_force
    replans = config.controller == "c1"
    for axis, (i, value, k) in _desired_force_extremes(scenario.force).items():
        field = f"scenario.force.{axis}[{i}].value"
        if replans:
            low, high = config.replanner.F_min[k], config.replanner.F_max[k]
            require(low <= value <= high, field,
                    f"{value:g} N is outside the replanner's [F_min, F_max] = [{low:g}, "
                    f"{high:g}] N (replanner.F_min, replanner.F_max): it cannot be tracked")
        require(abs(value) <= bound, field,
                f"{value:g} N is beyond safety.max_contact_force ({bound:g} N)")
    for i, point in enumerate(scenario.motion.waypoints):
        distance = float(np.linalg.norm(np.asarray(point, float) - SHOULDER))
        require(distance <= REACH, f"scenario.motion.waypoints[{i}]",
                f"must be within the Panda's reach ({REACH:.3f} m from the shoulder "
                f"{SHOULDER.tolist()}); it is {distance:.3f} m away")


def check_runnable(config) -> None:
    """Every whole-config check (after each component's own ``validate``)."""
    check_budget(config)
    check_environment(config)
    check_requests(config)


_PROBES: dict = {}


def probe_environment(config) -> dict:
    """The stiffness probe of the scenario's surface (cached), run before simulating; a probe
    that cannot measure is a ConfigError naming the surface, not a lost run."""
    from mfi_drake.station.probe import effective_stiffness

    s = config.scenario.station
    key = repr((s.surface, s.tool_contact, config.scenario.operating_force, s.plant.time_step))
    if key not in _PROBES:
        try:
            _PROBES[key] = effective_stiffness(s.surface, s.tool_contact,
                                               config.scenario.operating_force,
                                               s.plant.time_step)
        except (RuntimeError, ValueError, FloatingPointError) as error:
            raise ConfigError("scenario.station.surface",
                              f"the stiffness probe cannot measure this surface at "
                              f"scenario.operating_force {config.scenario.operating_force:g} N "
                              f"({error})") from None
    return _PROBES[key]
