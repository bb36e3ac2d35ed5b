"""The paper's experiments as scenarios: case1, case2 (DIGEST section 9, Figs. 4-7) and
incline (Fig. 8).

A scenario fixes the world (the station: robot, unknown surface, sensor), the initial
configuration and the desired motion and force. The desired motion ends 7 mm beyond the
unknown surface along its normal (the paper: ``x_e - x_d`` = 5..10 mm); no controller is told
where the surface is.

- ``case1``: a soft, plastic-like surface (large deformation): hydroelastic modulus 1e5 Pa over
  a 10 mm compliant slab.
- ``case2``: a stiffer surface: 3e6 Pa. Against the 10 mm tip sphere the force grows like the
  square of the penetration, so the effective stiffness at the operating force grows like the
  square root of the modulus: 30x the modulus gives about 5.5x the stiffness (measured by the
  probe, :mod:`mfi_drake.station.probe`, and reported in run.json).
- ``incline``: a plane inclined by atan(1/2) about the world x axis (outward normal
  (0, -1, 2)/sqrt(5)), so that a force along the normal has ``F_y = -F_z / 2``: the paper's
  Fig. 8 force steps (z 0 -> 5 -> 10 N and y 0 -> -2.5 -> -5 N at 7 s and 15 s; the plotted y
  force is negative) are then both consistent with a frictionless push along the normal.
"""


import math
from dataclasses import dataclass, field

import numpy as np

from mfi_drake.control.trajectories import ForceProfileConfig, ForceStep, PointToPointConfig
from mfi_drake.errors import ConfigError, check_positive, check_vector, require
from mfi_drake.robot import panda
from mfi_drake.station.environment import SurfaceConfig
from mfi_drake.station.station import StationConfig

SCENARIOS = ("case1", "case2", "incline", "kelvin_voigt")

#: How far beyond the surface the desired motion ends (m), DIGEST section 9: 5..10 mm.
OVERSHOOT_BEYOND_SURFACE = 0.007


@dataclass
class ScenarioConfig:
    """One experiment: world, start, desired motion and force, duration."""

    name: str = "case1"
    station: StationConfig = field(default_factory=StationConfig)
    q0: list[float] = field(default_factory=lambda: panda.Q_HOME.tolist())  # rad
    # Desired tool orientation (roll, pitch, yaw; rad, world): pointing down, with the yaw the
    # tool has at Q_HOME (-pi/4, the flange's mounting), so no run starts with a twist.
    rpy_d: list[float] = field(default_factory=lambda: [math.pi, 0.0, -math.pi / 4])
    motion: PointToPointConfig = field(default_factory=PointToPointConfig)
    force: ForceProfileConfig = field(default_factory=ForceProfileConfig)
    duration: float = 4.0            # s, simulated time
    operating_force: float = 10.0    # N, where the probe measures the effective stiffness

    def validate(self, path: str) -> None:
        require(self.name in SCENARIOS, f"{path}.name",
                f"unknown scenario {self.name!r}; choose one of {list(SCENARIOS)}")
        self.station.validate(f"{path}.station")
        q0 = check_vector(self.q0, f"{path}.q0", 7)
        for i in range(7):
            require(panda.Q_MIN[i] <= q0[i] <= panda.Q_MAX[i], f"{path}.q0[{i}]",
                    f"must be within the joint limits [{panda.Q_MIN[i]}, {panda.Q_MAX[i]}] rad")
        check_vector(self.rpy_d, f"{path}.rpy_d", 3)
        self.motion.validate(f"{path}.motion")
        self.force.validate(f"{path}.force")
        check_positive(self.duration, f"{path}.duration")
        check_positive(self.operating_force, f"{path}.operating_force")
        start = tool_point_at(q0)
        first = np.asarray(self.motion.waypoints[0], dtype=float)
        require(np.linalg.norm(first - start) < 1e-3, f"{path}.motion.waypoints[0]",
                f"must be the tool point at q0, {np.round(start, 6).tolist()} (within 1 mm)")


def tool_point_at(q: np.ndarray) -> np.ndarray:
    """Tool point (m, world) at configuration q, from the model's kinematics."""
    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(q, dtype=float))
    return plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(context).translation()


def oscillate_beyond_surface(scenario: ScenarioConfig, depths: list[float],
                             v_contact: float = 0.01, dwell: float = 0.2) -> None:
    """Replaces a flat-surface scenario's motion (in place) by the approach followed by moves
    between ``depths`` (m beyond the surface along z) at ``v_contact`` (m/s), each held
    ``dwell`` s: a contact force that keeps varying, the excitation the estimator needs
    (Remark 5). Used by the estimator's closed-loop test and study."""
    motion = scenario.motion
    start = motion.waypoints[0]
    z_surface = scenario.station.surface.point[2]
    motion.waypoints = [start] + [[start[0], start[1], z_surface - d] for d in depths]
    motion.v_max = [motion.v_max[0]] + [v_contact] * (len(depths) - 1)
    motion.dwell = [dwell] * (len(depths) + 1)


def _contact_case(name: str, modulus: float) -> ScenarioConfig:
    start = tool_point_at(panda.Q_HOME)
    surface_z = round(float(start[2]) - 0.06, 4)  # surface 6 cm below the start
    surface = SurfaceConfig(point=[round(float(start[0]), 6), 0.0, surface_z],
                            normal=[0.0, 0.0, 1.0], hydroelastic_modulus=modulus,
                            slab_thickness=0.01)
    target = [float(start[0]), float(start[1]), surface_z - OVERSHOOT_BEYOND_SURFACE]
    motion = PointToPointConfig(waypoints=[start.tolist(), target], v_max=[0.1], a_max=[2.0],
                                dwell=[0.2, 0.0])
    force = ForceProfileConfig(z=[ForceStep(time=0.0, value=10.0, ramp=0.0)])
    return ScenarioConfig(name=name, station=StationConfig(surface=surface), motion=motion,
                          force=force, duration=4.0, operating_force=10.0)


def _incline() -> ScenarioConfig:
    start = tool_point_at(panda.Q_HOME)
    normal = np.array([0.0, -1.0, 2.0]) / math.sqrt(5.0)
    point = start - np.array([0.0, 0.0, 0.04])  # the plane passes 4 cm below the start
    surface = SurfaceConfig(point=np.round(point, 6).tolist(), normal=normal.tolist(),
                            hydroelastic_modulus=1.0e6, slab_thickness=0.01,
                            visual_size=[0.4, 0.4, 0.02])
    # Point-to-point per axis: down in z to 7 mm beyond the plane (along the normal), then
    # along y (up the slope) and back, while the force steps come at 7 s and 15 s.
    depth = np.dot(start - point, normal) + OVERSHOOT_BEYOND_SURFACE
    touch = start - depth * normal
    along = np.array([0.0, 2.0, 1.0]) / math.sqrt(5.0)  # in the plane, up the slope
    waypoints = [start.tolist(), touch.tolist(), (touch + 0.03 * along).tolist(),
                 (touch - 0.03 * along).tolist(), touch.tolist()]
    motion = PointToPointConfig(waypoints=waypoints, v_max=[0.05], a_max=[1.0],
                                dwell=[0.2, 2.0, 1.0, 1.0, 0.0])
    force = ForceProfileConfig(
        y=[ForceStep(time=7.0, value=-2.5), ForceStep(time=15.0, value=-5.0)],
        z=[ForceStep(time=7.0, value=5.0), ForceStep(time=15.0, value=10.0)])
    return ScenarioConfig(name="incline", station=StationConfig(surface=surface), motion=motion,
                          force=force, duration=20.0, operating_force=10.0)


def make_scenario(name: str) -> ScenarioConfig:
    """The default configuration of a named scenario."""
    if name == "case1":
        return _contact_case("case1", 1.0e5)
    if name == "case2":
        return _contact_case("case2", 3.0e6)
    if name == "incline":
        return _incline()
    if name == "kelvin_voigt":
        scenario = _contact_case("kelvin_voigt", 1.0e5)
        scenario.station.plate.enabled = True
        return scenario
    raise ConfigError("scenario", f"unknown scenario {name!r}; choose one of {list(SCENARIOS)}")
