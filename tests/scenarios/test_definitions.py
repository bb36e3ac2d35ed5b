"""The shipped scenario files: each loads into its dataclasses and validates, its numbers are
the geometry docs/design/runs.md states (recomputed here from the model's kinematics), and
its surface is its stated material."""

import math

import numpy as np
import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import load_run_config
from mfi_drake.scenarios.definitions import (
    OVERSHOOT_BEYOND_SURFACE,
    SCENARIOS,
    SURFACE_MATERIALS,
    make_scenario,
    scenario_file,
    stated_material,
    tool_point_at,
)

FLAT = ("case1", "case2", "kelvin_voigt")


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_file_loads_and_validates(name):
    assert scenario_file(name).is_file()
    config = load_run_config(name)
    assert config.scenario.name == name
    scenario = make_scenario(name)
    assert scenario == config.scenario
    scenario.motion.waypoints.clear()  # a fresh object each time
    assert make_scenario(name).motion.waypoints


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_surface_is_the_stated_material(name):
    scenario = make_scenario(name)
    material = SURFACE_MATERIALS[name]
    assert stated_material(scenario) is material
    surface, tool = scenario.station.surface, scenario.station.tool_contact
    assert surface.hydroelastic_modulus == material.hydroelastic_modulus
    assert surface.relaxation_time == material.relaxation_time
    assert surface.friction == tool.friction == material.friction and tool.relaxation_time == 0
    assert scenario.station.plate.enabled == (name == "kelvin_voigt")


@pytest.mark.parametrize("name", FLAT)
def test_flat_surface_is_6_cm_below_the_start_and_the_motion_ends_7_mm_beyond(name):
    scenario = make_scenario(name)
    start = tool_point_at(scenario.q0)
    first, target = (np.asarray(p) for p in scenario.motion.waypoints)
    np.testing.assert_allclose(first, start, rtol=0, atol=1e-12)
    surface = scenario.station.surface
    assert surface.normal == [0.0, 0.0, 1.0]
    assert surface.point == [round(start[0], 6), 0.0, round(start[2] - 0.06, 4)]
    np.testing.assert_allclose(target, [*start[:2], surface.point[2] - OVERSHOOT_BEYOND_SURFACE],
                               rtol=0, atol=1e-12)


def test_incline_geometry():
    """A plane through 4 cm below the start with normal (0, -1, 2)/sqrt(5); down along the
    normal to 7 mm beyond it, then +-3 cm along the slope; force steps along the normal."""
    scenario = make_scenario("incline")
    start = tool_point_at(scenario.q0)
    normal = np.array([0.0, -1.0, 2.0]) / math.sqrt(5.0)
    surface = scenario.station.surface
    np.testing.assert_allclose(surface.normal, normal, rtol=0, atol=1e-15)
    point = start - [0.0, 0.0, 0.04]  # the plane (stored to 1 um)
    np.testing.assert_allclose(surface.point, np.round(point, 6), rtol=0, atol=1e-15)
    depth = np.dot(start - point, normal) + OVERSHOOT_BEYOND_SURFACE
    touch = start - depth * normal
    along = np.array([0.0, 2.0, 1.0]) / math.sqrt(5.0)
    expected = [start, touch, touch + 0.03 * along, touch - 0.03 * along, touch]
    np.testing.assert_allclose(scenario.motion.waypoints, expected, rtol=0, atol=1e-12)
    for y, z in zip(scenario.force.y, scenario.force.z, strict=True):
        assert y.time == z.time and y.value == -z.value / 2  # F parallel to the normal
    config = load_run_config("incline")
    assert config.target_model.Kd_contact == [300.0, 0.0, 0.0, 0.5, 0.5, 0.5]
    assert config.target_model.Kf_contact == [0.0, -0.5, -0.5, 0.0, 0.0, 0.0]
    assert load_run_config("case1").target_model.Kf_contact != config.target_model.Kf_contact


def test_an_unknown_scenario_is_refused():
    with pytest.raises(ConfigError, match="unknown scenario 'case3'"):
        make_scenario("case3")
