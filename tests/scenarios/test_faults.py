"""Fault-injection suite: what c1 survives.

- Bounded model error (eq. 7): plant [G] with the [G] joint friction, controller [RL]
  without friction compensation, on case1, case2 and incline (short runs into contact).
- Sensor faults: noise 0.5 N, bias 1 N with a tare, 1 % NaN dropouts, 20 N spikes at 0.5 %:
  no non-finite torque, torque and torque-rate limits, the run completes, counts in run.json.
- Contact faults: a surface 10x stiffer (modulus) than case2, a surface that steps away and
  comes back, starts near the elbow-stretched singularity: bounded joint velocities and
  torques.

c1 is used throughout (its replanner's force drift in contact, an open problem, is slow
enough not to matter over these short runs). Limits: ``|tau| <= TAU_MAX`` and
``|diff(tau)| <= TAU_RATE_MAX * 1 ms = 1 Nm`` per sample, ``|v| < V_MAX``.
"""

import json

import numpy as np
import pytest
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator

from mfi_drake.robot import panda
from mfi_drake.run import faults
from mfi_drake.run.metrics import contact_mask
from mfi_drake.run.simulation import run_simulation
from mfi_drake.station.environment import SurfaceConfig, surface_offset
from mfi_drake.station.sensor import SensorConfig, fault_events, spike_direction
from mfi_drake.station.station import MakeStation, StationConfig, station_plant

#: Force bands of the incline for the short run: the paper's first step (z 5 N, y -2.5 N)
#: brought forward to just after the contact.
INCLINE_EARLY_FORCE = ["scenario.force.z=[{time: 1.3, value: 5.0, ramp: 0.1}]",
                       "scenario.force.y=[{time: 1.3, value: -2.5, ramp: 0.1}]"]
SETTLED_WINDOW = 0.2   # s, the end of a run where it must have settled
V_SETTLED = 0.1        # rad/s, largest joint speed in that window (no limit cycle)


def run(config, tmp_path=None):
    log, report = run_simulation(config, tmp_path)
    if tmp_path is not None:  # what a user finds on disk
        report = json.loads((tmp_path / "run.json").read_text())
    return log, report


def normal_force(log, config):
    return log["F_true"] @ config.scenario.station.surface.unit_normal()


def assert_safe(log, report, allowed=()):
    """Completed, finite torques within the torque and torque-rate limits, |v| < V_MAX. The
    safety monitor may report only the rules in ``allowed`` (then "unsafe")."""
    rules = {v["rule"] for v in report["safety"]["violations"]}
    assert rules <= set(allowed), report["safety"]["violations"]
    assert report["status"] == ("unsafe" if rules else "completed"), report["error"]
    limits = faults.limit_violations(log["tau"])
    assert limits["nonfinite_rows"] == 0
    assert limits["torque_ratio"] <= 1.0 + 1e-9, limits
    assert limits["max_step"] <= limits["step_limit"] + 1e-9, limits
    assert report["metrics"]["nonfinite_torque_samples"] == 0
    v_peak = np.abs(log["v"]).max(axis=0)
    assert np.all(v_peak < panda.V_MAX), v_peak


def assert_settled_in_contact(log, config, force_tolerance=None):
    settled = log["t"] >= log["t"][-1] - SETTLED_WINDOW
    assert np.abs(log["v"][settled]).max() < V_SETTLED
    F_n = normal_force(log, config)
    assert np.all(contact_mask(F_n)[settled]), "contact lost at the end"
    if force_tolerance is not None:
        F_d = log["F_d"] @ config.scenario.station.surface.unit_normal()
        error = abs(F_n[settled].mean() - F_d[settled].mean())
        assert error < force_tolerance, (F_n[settled].mean(), F_d[settled].mean())


# -- pure functions and the station (fast) ----------------------------------------------------

def test_spike_direction_is_a_unit_vector_covering_the_sphere():
    rng = np.random.default_rng(0)
    directions = np.array([spike_direction(*rng.random(2)) for _ in range(4000)])
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(directions.mean(axis=0), 0.0, atol=0.05)  # uniform: mean 0


def test_fault_events_follow_the_rates():
    config = SensorConfig(dropout_rate=0.2, spike_rate=0.5, spike_force=20.0)
    assert fault_events([0.1, 0.0, 0.5, 0.5], config) == (True, None)  # dropped: no spike
    dropped, spike = fault_events([0.5, 0.4, 0.5, 0.0], config)
    assert not dropped and np.linalg.norm(spike) == pytest.approx(20.0)
    assert fault_events([0.5, 0.6, 0.5, 0.0], config) == (False, None)


def test_surface_offset_is_piecewise_linear_and_held():
    times, offsets = [1.0, 1.1, 2.0, 2.1], [0.0, -0.02, -0.02, 0.0]
    assert surface_offset(0.5, times, offsets) == (0.0, 0.0)
    o, rate = surface_offset(1.05, times, offsets)
    assert o == pytest.approx(-0.01) and rate == pytest.approx(-0.2)
    assert surface_offset(1.5, times, offsets) == (pytest.approx(-0.02), 0.0)
    assert surface_offset(3.0, times, offsets) == (0.0, 0.0)


@pytest.mark.parametrize("scale", [0.8, 1.3])
def test_mass_scale_scales_gravity_and_inertia(scale):
    plants = [panda.MakeControllerPlant("RL", s) for s in (1.0, scale)]
    values = []
    for plant in plants:
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, panda.Q_HOME)
        values.append((plant.CalcGravityGeneralizedForces(context),
                       plant.CalcMassMatrix(context)))
    np.testing.assert_allclose(values[1][0], scale * values[0][0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(values[1][1], scale * values[0][1], rtol=1e-9, atol=1e-12)


def _station_run(sensor: SensorConfig, duration: float, seed: int = 0, surface=None,
                 joint_friction=False):
    """The station alone, arm held by its exact gravity torque; (F_ext samples, sensor counts,
    station, context)."""
    config = StationConfig(surface=surface or SurfaceConfig(point=[0.3, 0.0, 0.0]),
                           sensor=sensor)
    config.plant.joint_friction = joint_friction
    station = MakeStation(config)
    plant = station_plant(station)
    context = station.CreateDefaultContext()
    station.SetRandomContext(context, RandomGenerator(seed))
    plant_context = plant.GetMyMutableContextFromRoot(context)
    arm = plant.GetModelInstanceByName("panda")
    plant.SetPositions(plant_context, arm, panda.Q_HOME)
    station.GetInputPort("actuation").FixValue(
        context, -plant.CalcGravityGeneralizedForces(plant_context)[:7])
    simulator = Simulator(station, context)
    samples = []
    steps = int(round(duration / sensor.period))
    for k in range(1, steps + 1):
        simulator.AdvanceTo(k * sensor.period)
        samples.append(station.GetOutputPort("F_ext").Eval(context).copy())
    sensor_system = station.GetSubsystemByName("ft_sensor")
    counts = sensor_system.run_metrics(sensor_system.GetMyContextFromRoot(context))
    return np.array(samples), counts, station, context


def test_dropouts_and_spikes_are_counted_seeded_and_visible_on_the_output():
    sensor = SensorConfig(noise_force=0.0, dropout_rate=0.2, spike_rate=0.1, spike_force=20.0)
    F, counts, _, _ = _station_run(sensor, 0.3)
    nan_rows = int(np.count_nonzero(np.isnan(F).any(axis=1)))
    assert nan_rows == counts["dropouts"]
    assert np.isnan(F).any(axis=1).sum() == np.isnan(F).all(axis=1).sum()  # whole wrench
    spikes = np.linalg.norm(F[~np.isnan(F).any(axis=1)], axis=1) > 10.0
    assert int(np.count_nonzero(spikes)) == counts["spikes"]
    n = counts["samples"]
    for rate, count in ((0.2, counts["dropouts"]), (0.8 * 0.1, counts["spikes"])):
        assert abs(count - rate * n) < 5 * np.sqrt(n * rate * (1 - rate)) + 1, (rate, count)
    again = _station_run(sensor, 0.3)[1]
    other = _station_run(sensor, 0.3, seed=7)[1]
    assert again == counts
    assert other != counts


def test_tare_removes_the_bias_at_rest():
    sensor = SensorConfig(noise_force=0.2, bias_force=[1.0, -2.0, 3.0], tare_duration=0.05)
    F, counts, _, _ = _station_run(sensor, 0.15)
    assert counts["tare_samples"] == 50
    np.testing.assert_allclose(counts["tare_offset_force"], [1.0, -2.0, 3.0], atol=0.1)
    np.testing.assert_allclose(F[60:].mean(axis=0), 0.0, atol=0.05)
    untared = _station_run(SensorConfig(noise_force=0.2, bias_force=[1.0, -2.0, 3.0]), 0.05)[0]
    np.testing.assert_allclose(untared.mean(axis=0), [1.0, -2.0, 3.0], atol=0.1)


def test_moving_surface_follows_its_prescribed_offset_with_friction_on():
    surface = SurfaceConfig(point=[0.3, 0.0, 0.0], motion_times=[0.02, 0.12],
                            motion_offsets=[0.0, -0.01])
    _, _, station, context = _station_run(SensorConfig(), 0.2, surface=surface,
                                          joint_friction=True)
    plant = station_plant(station)
    slide = plant.GetJointByName("surface_slide")
    plant_context = plant.GetMyContextFromRoot(context)
    assert slide.get_translation(plant_context) == pytest.approx(-0.01, abs=1e-4)
    assert plant.num_positions() == 8 and station.GetOutputPort("state").size() == 14


# -- bounded model error -----------------------------------------------------------------------

MODEL_ERROR_CASES = [
    pytest.param("case1", 1.5, [], 3.0, id="case1"),
    pytest.param("case2", 1.5, [], 4.0, id="case2"),
    pytest.param("incline", 1.8, INCLINE_EARLY_FORCE, None, id="incline"),
]


@pytest.mark.slow
@pytest.mark.parametrize("scenario, duration, overrides, force_tolerance", MODEL_ERROR_CASES)
def test_c1_with_alternate_model_and_unmodelled_friction_is_stable(
        scenario, duration, overrides, force_tolerance):
    config = faults.model_error(scenario, duration=duration, overrides=overrides)
    assert config.model_reaching.controller_model == "RL"
    assert config.scenario.station.plant.joint_friction
    assert not config.model_reaching.friction_compensation
    log, report = run(config)
    assert_safe(log, report)
    metrics = report["metrics"]
    assert metrics["first_contact_time"] is not None
    assert metrics["free_space_rms_error"] < 1e-3  # m: eq. (7)'s bounded error stays small
    assert metrics["peak_contact_force"] < 80.0
    assert_settled_in_contact(log, config, force_tolerance)


# -- sensor faults -----------------------------------------------------------------------------

SENSOR_CASES = {
    "noise": dict(noise=0.5, bias=0.0, tare=0.0, dropout_rate=0.0, spike_rate=0.0),
    "bias_tare": dict(noise=0.2, bias=1.0, tare=0.1, dropout_rate=0.0, spike_rate=0.0),
    "dropouts": dict(noise=0.2, bias=0.0, tare=0.0, dropout_rate=0.01, spike_rate=0.0),
    "spikes": dict(noise=0.2, bias=0.0, tare=0.0, dropout_rate=0.0, spike_rate=0.005),
    "all": dict(noise=0.5, bias=1.0, tare=0.1, dropout_rate=0.01, spike_rate=0.005),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SENSOR_CASES))
def test_c1_under_sensor_faults_is_safe_and_reports_the_counts(tmp_path, name):
    fault = SENSOR_CASES[name]
    config = faults.sensor_faults(faults.model_error("case1", duration=1.2), spike_force=20.0,
                                  **fault)
    log, report = run(config, tmp_path)
    assert_safe(log, report)
    counts = report["metrics"]["sensor"]
    n = counts["samples"]
    assert n == 1200
    for key, rate in (("dropouts", fault["dropout_rate"]), ("spikes", fault["spike_rate"])):
        expected = rate * n
        assert abs(counts[key] - expected) <= 5 * np.sqrt(expected) + 1, (key, counts)
        if rate > 0:
            assert counts[key] > 0
    # Every NaN sample is skipped (and counted) by the estimator, once.
    assert report["metrics"]["estimator"]["nan_events"] == counts["dropouts"]
    assert int(np.count_nonzero(np.isnan(log["F_ext"]).any(axis=1))) == counts["dropouts"]
    if fault["tare"] > 0:
        assert counts["tare_samples"] >= 95
        # A spike inside the tare window may shift the offset by spike_force / 100.
        tolerance = 0.1 + (0.25 if fault["spike_rate"] > 0 else 0.0)
        np.testing.assert_allclose(counts["tare_offset_force"], [fault["bias"]] * 3,
                                   atol=tolerance)
    assert_settled_in_contact(log, config, force_tolerance=1.5)


# -- contact faults ----------------------------------------------------------------------------

@pytest.mark.slow
def test_c1_on_a_surface_ten_times_stiffer_than_case2(tmp_path):
    config = faults.stiff_surface(10.0, duration=1.5)
    assert config.scenario.station.surface.hydroelastic_modulus == pytest.approx(3.0e7)
    log, report = run(config, tmp_path)
    assert_safe(log, report)
    assert report["metrics"]["first_contact_time"] is not None
    assert report["metrics"]["peak_contact_force"] < 150.0
    assert_settled_in_contact(log, config, force_tolerance=3.0)


@pytest.mark.slow
def test_c1_when_the_surface_steps_away_and_comes_back():
    leave, back, ramp = 1.2, 1.6, 0.1
    # The returning surface (0.2 m/s) knocks the tool off (a bounce of ~30 mm); the arm
    # comes back and re-contacts ~0.7 s later (2.3 s; 2.1 s with the 10-sample contact
    # debounce of 0.2), then its tip slips +-0.1 mm along x until about 2.8 s: give it until
    # 3.2 s to settle.
    config = faults.stepping_surface(leave=leave, back=back, depth=0.02, ramp=ramp,
                                     duration=3.2)
    log, report = run(config)
    assert_safe(log, report)
    mask = contact_mask(normal_force(log, config))
    t = log["t"]
    assert mask[(t > 1.0) & (t < leave)].all()                  # in contact before
    assert not mask[(t > leave + ramp + 0.1) & (t < back)].any()  # lost while away
    assert report["metrics"]["contact_losses"] >= 1
    assert mask[t > back + ramp].any()                          # made again
    assert_settled_in_contact(log, config, force_tolerance=2.0)  # and settled


@pytest.mark.slow
def test_c1_from_a_start_near_the_stretched_elbow_singularity():
    # Arm stretched forward (q2 = 1, q4 = -0.3): sigma_min(J) = 0.024 < sigma_threshold.
    q0 = [0.0, 1.0, 0.0, -0.3, 0.0, 1.3, np.pi / 4]
    config = faults.near_singular_start(q0=q0, duration=1.2)
    log, report = run(config)
    # The stretched start folds into joint 4's upper limit (-0.0698 rad, at 0.56 s): the
    # monitor says so; speeds and torques stay within the Panda's limits.
    assert_safe(log, report, allowed=("joint_limit",))
    assert report["metrics"]["first_contact_time"] is not None
    assert np.abs(log["v"][log["t"] >= 1.0]).max() < 0.2


@pytest.mark.slow
def test_c1_from_a_start_near_singular_with_motion_along_the_arm():
    """From the upper-arm-vertical near-singular start (q2 = 0, q4 = -0.3, sigma_min = 0.024)
    the tool is asked to move straight down at 0.1 m/s, which needs more joint speed than the
    arm has. Without the controller's joint-speed guard c1 diverged (|v| > 3 rad/s at 0.77 s,
    ~47 rad/s at 1 s, torques clipped at their limits). With it the joint speeds stay below
    V_MAX: safety wins over the task, which lags (the tool is still above the surface)."""
    config = faults.near_singular_start(duration=1.0)
    log, report = run(config)
    assert_safe(log, report, allowed=("joint_limit",))  # joint 4 at its limit at 0.41 s
    assert np.abs(log["v"]).max() < 0.8 * panda.V_MAX.min()
