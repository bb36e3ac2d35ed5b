"""The Kelvin-Voigt plate (mfi_drake.station.kelvin_voigt), the environment's truth on every run
(mfi_drake.station.truth, the probe's curve and damping) and the estimator against it."""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import load_run_config
from mfi_drake.station.kelvin_voigt import PLATE_JOINT, KelvinVoigtConfig, truth_error_bounds
from mfi_drake.station.probe import contact_relaxation_time, fit_effective_stiffness, simulate_probe
from mfi_drake.station.station import AddStationPlant
from mfi_drake.station.truth import (
    environment_truth,
    estimator_errors,
    local_stiffness,
    truth_series,
)


def _station(case="kelvin_voigt"):
    return load_run_config(case, controller="c1").scenario.station


# -- tier 1: structure ----------------------------------------------------------------------


def test_plate_replaces_the_surface_with_a_slide_a_spring_and_damping():
    station = _station()
    assert station.plate.enabled
    plant, _ = AddStationPlant(DiagramBuilder(), station)
    joint = plant.GetJointByName(PLATE_JOINT)
    assert joint.default_damping() == pytest.approx(station.plate.D_e)
    np.testing.assert_allclose(joint.translation_axis(), [0.0, 0.0, 1.0])
    assert plant.num_positions() == 7 + 1
    context = plant.CreateDefaultContext()
    # At the default (q = 0) the spring holds the plate's weight: no net generalized force.
    plant.SetPositions(context, plant.GetModelInstanceByName("panda"), np.zeros(7))
    forces = plant.CalcGravityGeneralizedForces(context)
    from pydrake.multibody.tree import MultibodyForces
    spring = MultibodyForces(plant)
    plant.CalcForceElementsContribution(context, spring)
    index = joint.velocity_start()
    assert forces[index] + spring.generalized_forces()[index] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("name, value", [("K_e", 0.0), ("D_e", -1.0), ("plate_mass", 0.0),
                                         ("contact_modulus", -1.0), ("plate_size", [0.1, 0.1]),
                                         ("enabled", 1)])
def test_plate_config_names_the_field(name, value):
    config = dataclasses.replace(KelvinVoigtConfig(), **{name: value})
    with pytest.raises(ConfigError, match=rf"^station\.plate\.{name}: "):
        config.validate("station.plate")


# -- tier 2: the truth ----------------------------------------------------------------------


def test_local_stiffness_of_a_quadratic_law_and_truth_series():
    a = 10.0 / 0.006**2  # F = a delta^2: 10 N at 6 mm
    delta = np.linspace(0.0, 0.015, 3000)
    force = a * delta**2
    K = local_stiffness(delta, force, [5.0, 10.0, 20.0])
    np.testing.assert_allclose(K, 2.0 * np.sqrt(a * np.array([5.0, 10.0, 20.0])), rtol=0.01)
    station = _station("case1")
    truth = environment_truth(station, 10.0, (delta, force),
                              {"relaxation_time": 0.15})
    assert truth["kind"] == "hydroelastic" and truth["x_e"] is None
    assert np.isnan(truth["K_e"][0]) and truth["K_e"][2] == pytest.approx(K[1])
    assert truth["D_e"][2] == pytest.approx(0.15 * K[1])
    # Per sample: the truth at the noise-free normal force, NaN out of contact.
    F_true = np.zeros((4, 3))
    F_true[:, 2] = [0.0, 5.0, 10.0, 20.0]
    log = {"t": np.arange(4) * 1e-3, "F_true": F_true}
    Ke, De = truth_series(log, truth)
    assert np.isnan(Ke[0]).all() and np.isnan(Ke[:, :2]).all()
    np.testing.assert_allclose(Ke[1:, 2], K, rtol=0.01)
    np.testing.assert_allclose(De[1:, 2], 0.15 * Ke[1:, 2])


def test_estimator_errors_at_phase_ends_and_plateaus():
    t = np.arange(4000) * 1e-3
    F_true = np.zeros((4000, 3))
    F_true[500:, 2] = 10.0
    F_d = np.zeros((4000, 3))
    F_d[:, 2] = np.where(t < 2.0, 10.0, 12.0)
    Ke_hat = np.full((4000, 3), 3300.0)
    De_hat = np.full((4000, 3), 80.0)
    log = {"t": t, "F_true": F_true, "F_d": F_d, "Ke_hat": Ke_hat, "De_hat": De_hat,
           "in_contact": (F_true[:, 2] > 1.0).astype(float)}
    truth = environment_truth(_station(), 10.0, None)
    assert truth["kind"] == "kelvin_voigt" and truth["K_e"][2] == 3000.0
    Ke, De = truth_series(log, truth)
    errors = estimator_errors(log, truth, Ke, De)
    assert errors["contact_phases"][0]["Ke_error"] == pytest.approx(0.1)
    assert errors["contact_phases"][0]["De_error"] == pytest.approx(-0.2)
    assert [p["force"] for p in errors["force_plateaus"]] == [10.0, 12.0]
    assert errors["force_plateaus"][1]["Ke_error"] == pytest.approx(0.1)
    assert errors["force_plateaus"][1]["Ke_variation"] == 0.0
    assert np.isnan(errors["force_plateaus"][1]["Ke_data"])  # no x, F_ext in this log
    assert estimator_errors(log, None, Ke, De) is None
    # With the measured force and position of a 3000 N/m spring stepping from 10 to 12 N,
    # the fit of the samples in memory recovers the spring at the second plateau's end.
    x = np.zeros((4000, 3))
    x[:, 2] = 0.01 - F_true[:, 2] / 3000.0 - np.where(t < 2.0, 0.0, 2.0 / 3000.0)
    F_true[t >= 2.0, 2] = 12.0
    log.update(x=x, F_ext=F_true.copy(), F_true=F_true)
    plateau = estimator_errors(log, truth, *truth_series(log, truth))["force_plateaus"][1]
    assert plateau["Ke_data"] == pytest.approx(3000.0, rel=1e-3)
    assert plateau["Ke_error_data"] == pytest.approx(0.1, rel=1e-3)


@pytest.mark.slow
def test_probe_on_the_plate_sees_the_spring_within_two_percent():
    """Spring and contact in series, and the plate's mass: their effect on K_e is below 2 %
    from 2 N up (the stated truth is the spring)."""
    station = _station()
    delta, force = simulate_probe(station.surface, station.tool_contact, 10.0, 0.001,
                                  station.plate, force_max=20.0)
    for F in (2.0, 5.0, 10.0, 15.0):
        slope = fit_effective_stiffness(delta, force, F)
        assert slope == pytest.approx(station.plate.K_e, rel=0.02), (F, slope)
        assert slope < station.plate.K_e  # a series contact only softens
    bounds = truth_error_bounds(station.plate, 10.0, 1.0)
    assert abs(bounds["series_effect"]) < 0.01 and bounds["inertia_effect"] < 0.01


@pytest.mark.slow
def test_contact_damping_scales_with_the_sum_of_relaxation_times():
    """SAP's linear dissipation, measured by the probe with dissipation on: the damping is
    proportional to the sum of the two geometries' relaxation times (0.05 + 0.05 damps half
    as much as 0.1 + 0.1) and of the order of that sum times dF/d(delta)."""
    station = _station("case1")
    surface = dataclasses.replace(station.surface, relaxation_time=0.1)
    tool = dataclasses.replace(station.tool_contact, relaxation_time=0.1)
    full = contact_relaxation_time(surface, tool, 10.0, use_cache=False)
    half = contact_relaxation_time(dataclasses.replace(surface, relaxation_time=0.05),
                                   dataclasses.replace(tool, relaxation_time=0.05), 10.0,
                                   use_cache=False)
    assert full["configured_sum"] == pytest.approx(0.2)
    assert half["relaxation_time"] == pytest.approx(0.5 * full["relaxation_time"], rel=0.05)
    assert 0.4 * full["configured_sum"] < full["relaxation_time"] < full["configured_sum"]


# -- tier 3: closed loop --------------------------------------------------------------------


@pytest.mark.slow
def test_c1_on_the_plate_estimates_the_truth():
    """c1 presses the plate with a force stepping 10 -> 13 N: 1.5 s after contact the
    directional-forgetting estimate is within 5 % (K_e) and 25 % (D_e) of the exact truth,
    and run.json / the log carry that truth."""
    from mfi_drake.control.trajectories import ForceStep
    from mfi_drake.run.simulation import run_simulation

    cfg = load_run_config("kelvin_voigt", controller="c1")
    cfg.estimator.forgetting = "directional"
    cfg.scenario.force.z = [ForceStep(time=0.0, value=10.0),
                            ForceStep(time=1.5, value=13.0, ramp=0.2)]
    cfg.scenario.duration = 2.4
    log, run = run_simulation(cfg)
    assert run["status"] == "completed", run["error"]
    truth = run["environment"]["truth"]
    assert truth["kind"] == "kelvin_voigt" and truth["K_e"][2] == cfg.scenario.station.plate.K_e
    assert np.all(log["Ke_true"][log["in_contact"] > 0.5, 2] == 3000.0)
    phase = run["metrics"]["estimator_error"]["contact_phases"][-1]
    assert phase["time"] > run["metrics"]["first_contact_time"] + 1.4
    assert abs(phase["Ke_error"]) < 0.05, phase
    assert abs(phase["De_error"]) < 0.25, phase


def test_data_stiffness_recovers_a_linear_law_and_only_the_secant_of_a_held_quadratic_one():
    """Tier 2, against closed forms: on an excited Kelvin-Voigt contact the weighted fit is
    the law's K; on a quadratic law F = c delta^2 loaded from 0 and then held, the samples are
    the loading ramp and the hold, and the fit is neither the local slope 2 c delta at the
    hold nor 0: it is set by the history (here between the secant c delta and the slope)."""
    from mfi_drake.station.truth import data_stiffness

    normal = np.array([0.0, 0.0, 1.0])
    t = np.arange(0.0, 3.0, 1e-3)
    z = -0.002 - 0.001 * np.sin(2.0 * np.pi * t)
    zeros = np.zeros_like(t)
    kv = {"t": t, "x": np.column_stack([zeros, zeros, z]),
          "F_ext": np.column_stack([zeros, zeros, 3000.0 * -z + 20.0 * -np.gradient(z, t)])}
    assert data_stiffness(kv, normal, len(t) - 1, 0.9996, np.ones(t.size, bool)) == \
        pytest.approx(3000.0, rel=1e-9)
    c, delta_hold = 1.0e6, 0.003                     # N/m^2, m: 9 N held
    delta = np.minimum(t / 0.5, 1.0) * delta_hold    # 0.5 s ramp, then the hold
    quad = {"t": t, "x": np.column_stack([zeros, zeros, -delta]),
            "F_ext": np.column_stack([zeros, zeros, c * delta ** 2])}
    k_fit = data_stiffness(quad, normal, len(t) - 1, 0.9996, delta > 1e-4)
    secant, slope = c * delta_hold, 2.0 * c * delta_hold
    assert secant < k_fit < slope
    assert abs(k_fit / slope - 1.0) > 0.2  # the local truth is not what the data give
