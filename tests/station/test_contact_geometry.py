"""The surface's collision representation: a compliant half space carries the same
force law as the compliant box it replaced; bad choices are rejected by name."""

import dataclasses

import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import load_run_config
from mfi_drake.station.probe import effective_stiffness
from mfi_drake.station.station import MakeStation, station_plant


@pytest.mark.parametrize("key, value", [("scenario.station.surface.geometry", "sphere"),
                                        ("scenario.station.tool_contact.tip", "soft"),
                                        ("scenario.station.tool_contact.tip_modulus", "-1")])
def test_bad_contact_representation_is_rejected_by_field(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_run_config("case1", overrides=[f"{key}={value}"])


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["case1", "case2"])
def test_half_space_and_box_give_the_same_force_law(scenario):
    """The same pressure field (E depth / h) on either geometry: the probe's stiffness and
    penetration at 10 N agree (the study found them identical to 0.1 N/m)."""
    station = load_run_config(scenario).scenario.station
    results = {}
    for geometry in ("half_space", "box"):
        surface = dataclasses.replace(station.surface, geometry=geometry)
        results[geometry] = effective_stiffness(surface, station.tool_contact, 10.0,
                                                use_cache=False)
    assert results["half_space"]["stiffness"] == pytest.approx(
        results["box"]["stiffness"], rel=1e-3)
    assert results["half_space"]["penetration_at_operating_force"] == pytest.approx(
        results["box"]["penetration_at_operating_force"], abs=2e-5)


def test_moving_surface_as_a_half_space_builds_on_its_slide():
    """The contact fault (a surface on a prismatic slide) works with the half space too."""
    config = load_run_config("case1", overrides=[
        "scenario.station.surface.geometry=half_space",
        "scenario.station.surface.motion_times=[0.0, 1.0]",
        "scenario.station.surface.motion_offsets=[0.0, -0.01]"])
    plant = station_plant(MakeStation(config.scenario.station))
    assert plant.HasModelInstanceNamed("surface")
    assert plant.num_positions() == 8
