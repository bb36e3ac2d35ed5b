"""The paper's experiments as scenarios: case1, case2 (Sec. IV, Figs. 4-7), incline (Fig. 8)
and kelvin_voigt (case1 on a spring-damper plate, whose eq. (8) truth is exact).

A scenario fixes the world (the station: robot, unknown surface, sensor), the start and the
desired motion and force; no controller is told where the surface is. Each one is a YAML file
beside this module (``case1.yaml``, ...) read with ``yaml_load_typed``: its ``scenario``
section into a :class:`ScenarioConfig`, its ``material`` section into a
:class:`SurfaceMaterial`, whose contact parameters the surface and tool then take. The
numbers and their reasons: ``docs/design/contact_world.md`` and ``docs/design/runs.md``.
"""

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_load_typed

from mfi_drake.control.trajectories import ForceProfileConfig, PointToPointConfig
from mfi_drake.errors import check_positive, check_vector, require
from mfi_drake.robot import panda
from mfi_drake.station.station import StationConfig

SCENARIOS = ("case1", "case2", "incline", "kelvin_voigt")

#: How far beyond the surface the desired motion ends (m), the paper's Sec. IV: 5..10 mm.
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
    (Remark 5)."""
    motion = scenario.motion
    start = motion.waypoints[0]
    z_surface = scenario.station.surface.point[2]
    motion.waypoints = [start] + [[start[0], start[1], z_surface - d] for d in depths]
    motion.v_max = [motion.v_max[0]] + [v_contact] * (len(depths) - 1)
    motion.dwell = [dwell] * (len(depths) + 1)


@dataclass
class SurfaceMaterial:
    """What a scenario's surface stands for, and its contact parameters (SI units)."""

    stands_for: str = ""
    hydroelastic_modulus: float = 1.0e5      # Pa
    slab_thickness: float = 0.01             # m, compliant layer over a rigid core
    friction: float = 0.3                    # Coulomb (static = dynamic), the steel tip on it
    restitution: float | None = None         # stated, at the approach speed, reflected mass
    relaxation_time: float = 0.2             # s, SAP: the drop returns `restitution`
    hunt_crossley_dissipation: float = 5.0   # s/m, TAMSI: the drop returns `restitution`

    def apply(self, station: StationConfig) -> None:
        """Gives ``station``'s surface this material (in place). Drake combines a pair's
        friction as ``2 mu_A mu_B / (mu_A + mu_B)`` and sums its relaxation times, so the tool
        gets the same friction (the pair's is then the stated one) and no relaxation time."""
        station.surface = dataclasses.replace(
            station.surface, hydroelastic_modulus=self.hydroelastic_modulus,
            slab_thickness=self.slab_thickness, friction=self.friction,
            relaxation_time=self.relaxation_time,
            hunt_crossley_dissipation=self.hunt_crossley_dissipation)
        station.tool_contact = dataclasses.replace(station.tool_contact, friction=self.friction,
                                                   relaxation_time=0.0)

    def describes(self, station: StationConfig) -> bool:
        """Whether ``station``'s surface and tool have exactly this material's parameters."""
        mine = copy.deepcopy(station)
        self.apply(mine)
        return mine.surface == station.surface and mine.tool_contact == station.tool_contact


def scenario_file(name: str) -> Path:
    """The YAML file of a named scenario, shipped with the package."""
    require(name in SCENARIOS, "scenario",
            f"unknown scenario {name!r}; choose one of {list(SCENARIOS)}")
    return Path(__file__).with_name(f"{name}.yaml")


#: Each scenario's stated material (its file's ``material`` section).
SURFACE_MATERIALS = {name: yaml_load_typed(schema=SurfaceMaterial, filename=scenario_file(name),
                                           child_name="material") for name in SCENARIOS}


def stated_material(scenario: ScenarioConfig) -> SurfaceMaterial | None:
    """The stated material of a scenario's surface, or None when the surface's contact
    parameters are no longer the material's (changed by a config or an override)."""
    material = SURFACE_MATERIALS.get(scenario.name)
    if material is None or not material.describes(scenario.station):
        return None
    return material


def make_scenario(name: str) -> ScenarioConfig:
    """The default configuration of a named scenario: its file's ``scenario`` section, with
    the contact parameters of its ``material`` (stated once, there, so that
    :func:`stated_material` can tell when an override has changed them)."""
    scenario = yaml_load_typed(schema=ScenarioConfig, filename=scenario_file(name),
                               child_name="scenario")
    SURFACE_MATERIALS[name].apply(scenario.station)
    return scenario
