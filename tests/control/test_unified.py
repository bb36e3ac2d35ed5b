"""The paper's whole method in closed loop on the station (c1), and c2 ((10)-(30))."""

import numpy as np
import pytest

from mfi_drake.run.config import load_run_config
from mfi_drake.run.metrics import CONTACT_ON, contact_mask
from mfi_drake.run.simulation import run_simulation


def test_c1_diagram_has_every_component_by_name():
    from mfi_drake.run.simulation import build_run_diagram

    handles = build_run_diagram(load_run_config("case1", controller="c1"))
    assert handles.diagram.HasSubsystemNamed("c1")  # the controller Diagram, in the run's
    for name in ("estimator", "replanner", "target_model", "compensator", "controller"):
        assert handles.controller.HasSubsystemNamed(name), name
    handles = build_run_diagram(load_run_config("case1", controller="c2"))
    assert not handles.controller.HasSubsystemNamed("replanner")


@pytest.mark.parametrize("scenario, controller, cancelled, overrides", [
    ("case1", "c1", [0, 0, 1, 0, 0, 0], []),
    ("incline", "c1", [0, 1, 1, 0, 0, 0], []),
    ("case1", "c2", [0, 0, 1, 0, 0, 0], []),
    ("case1", "c4", [0, 0, 1, 0, 0, 0], []),  # the admittance filter's force axes
    ("case1", "c1", [1, 1, 1, 1, 1, 1], ["model_reaching.external_force=all",
                                         "replanner.environment_axes=all"]),
])
def test_the_force_axes_come_from_the_target_model(scenario, controller, cancelled, overrides):
    """The law cancels the measured force, and the replanner conforms to the estimate, only
    along the axes where the target model regulates the force (K_f != 0); ``all`` is the
    paper's literal form."""
    from mfi_drake.run.simulation import build_run_diagram

    config = load_run_config(scenario, controller=controller, overrides=overrides)
    handles = build_run_diagram(config)
    law = handles.controller.GetSubsystemByName("controller")
    np.testing.assert_array_equal(law.cancelled_axes, cancelled)
    if handles.controller.HasSubsystemNamed("replanner"):
        replanner = handles.controller.GetSubsystemByName("replanner")
        np.testing.assert_array_equal(replanner.conforming_axes, cancelled[:3])


@pytest.fixture(params=["case1", "case2"])
def c1_run(request, closed_loop):
    return request.param, *closed_loop(request.param, "c1", 3.0)


@pytest.mark.slow
def test_c1_tracks_the_approach_within_1_mm_rms(c1_run):
    _, _, log, run = c1_run
    first = run["metrics"]["first_contact_time"]
    assert first is not None
    assert run["metrics"]["free_space_rms_error"] < 1e-3


@pytest.mark.slow
def test_c1_settles_to_a_steady_contact_force_without_losing_contact(c1_run):
    _, _, log, run = c1_run
    force = log["F_true"][:, 2]
    mask = contact_mask(force)
    first = int(np.flatnonzero(force > CONTACT_ON)[0])
    assert mask[first:].all(), "contact lost after the first contact"
    last = log["t"] >= log["t"][-1] - 0.5
    # Steady: the last half second varies little and sits near the desired 10 N.
    assert np.std(force[last]) < 0.5
    assert abs(np.mean(force[last]) - 10.0) < 1.5


@pytest.mark.slow
def test_c1_target_model_moves_smoothly(c1_run):
    _, _, log, _ = c1_run
    Kd, Kf = log["Kd"][:, 2], log["Kf"][:, 2]
    assert Kd[0] == pytest.approx(300.0) and Kd[-1] == pytest.approx(50.0)
    assert Kf[-1] == pytest.approx(-0.5)
    # Never a step: at most a small change per 1 ms sample (the 250 N/m change over ~1 s).
    assert np.max(np.abs(np.diff(Kd))) < 1.0
    assert np.max(np.abs(np.diff(Kf))) < 0.01
    assert np.all(np.diff(Kd) <= 1e-12)  # stiffness only decreases: passive (Remark 6)


@pytest.mark.slow
def test_c1_on_the_incline_keeps_contact_and_tracks_the_force_steps():
    """Fig. 8 with the later dwells shortened: approach, contact at F_d = 0 with the paper's
    2 s dwell (the target model completes its switch to K_d,y = K_d,z = 0 in it), the desired
    slide along the slope and back, the first force step (y -2.5 N, z 5 N) at the bottom of
    the slope and the desired return under force, the second (-5 N, 10 N) at rest: the
    paper's order of events, steps at 5.6 s and 8 s instead of 7 s and 15 s. Once the first
    step has brought the tool into contact (within 0.5 s) contact is never lost, and the
    force tracks F_d within 1 N on y and z in the last 0.5 s before the second step and at
    the end."""
    from mfi_drake.control.trajectories import ForceStep

    config = load_run_config("incline", controller="c1", duration=10.0)
    config.scenario.motion.dwell = [0.2, 2.0, 0.2, 0.2, 0.0]
    step1, step2 = 5.6, 8.0
    config.scenario.force.y = [ForceStep(time=step1, value=-2.5), ForceStep(time=step2, value=-5.0)]
    config.scenario.force.z = [ForceStep(time=step1, value=5.0), ForceStep(time=step2, value=10.0)]
    config.validate()
    log, run = run_simulation(config)
    t, force, F_d = log["t"], log["F_true"], log["F_d"]
    mask = contact_mask(force[:, 2])
    after = t >= step1 + 0.5
    assert mask[after].all(), "contact lost after the first force step"
    for start, stop in ((step2 - 0.5, step2), (t[-1] - 0.5, t[-1] + 1.0)):
        window = (t >= start) & (t < stop)
        error = np.mean(force[window, 1:3], axis=0) - np.mean(F_d[window, 1:3], axis=0)
        assert np.all(np.abs(error) < 1.0), (start, error)
    # F_r never pulls: z pushes up, y pushes towards -y (the plane's normal (0, -1, 2)).
    assert np.all(log["F_r"][after, 2] >= -1e-6) and np.all(log["F_r"][after, 1] <= 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["case1", "case2"])
def test_c1_holds_a_constant_force_without_pushing_the_stuck_contact(closed_loop, scenario):
    """c1, 10 N held for 9 s with no tangential motion asked for: the stuck contact is not
    pushed towards the friction cone (mu F_n = 3 N): tangential force RMS after 5 s below
    0.5 N and the tool sinking less than 0.05 mm between 2 s and 10 s. With the paper's literal
    law (the measured force cancelled on x and y too) the tangential force walked up to
    2.7 N RMS and the tool sank 0.45 mm at constant normal force; on case2, with the force
    axes alone, a 10.6 Hz cycle held it at the cone (3.1 N) until the compensator's
    integration was held on x and y in contact; with that hold case1 still carried
    0.7-2.8 N (seeds 0-4), the push the held compensator kept from the approach, until the
    law took it back in contact (``model_reaching.contact_nulling_rate``: about 0.15 N on
    every seed; docs/design/model_reaching.md)."""
    _, log, _ = closed_loop(scenario, "c1", 10.0)
    t, F, x = log["t"], log["F_true"], log["x"]
    late = t >= 5.0
    tangential_rms = np.sqrt(np.mean(np.sum(F[late, :2] ** 2, axis=1)))
    assert tangential_rms < 0.5, tangential_rms
    sinking = x[np.searchsorted(t, 2.0), 2] - x[-1, 2]
    assert sinking < 0.05e-3, sinking
    assert abs(np.mean(F[late, 2]) - 10.0) < 0.5


@pytest.mark.slow
def test_c1_first_contact_peak_on_case2_is_at_most_30_n(closed_loop):
    """The scale of the paper's Fig. 6 (a 0-30 N axis for every controller on Case II): c1's
    first-contact peak on case2 at most 30 N, with no contact loss (measured 23.9 N on every
    seed; the passive impact of the arm's 3.2 kg at 0.1 m/s alone is 21.8 N, the drop test).
    With the measured force cancelled from the first touch, as (30) prints it, the tool is
    rigid against the surface until the switch: 46.7 N (63.8 N with the 10-sample contact
    debounce of 0.2; docs/design/model_reaching.md)."""
    _, _, run = closed_loop("case2", "c1", 3.0)
    assert run["metrics"]["contact_losses"] == 0
    assert run["metrics"]["peak_contact_force"] <= 30.0


@pytest.mark.slow
def test_force_admitted_in_step_needs_the_motion_axes_held_on_the_tip(closed_loop):
    """case2, c1, 2.2 s, with the force admitted in step with the whole 1 s switch
    (``model_reaching.force_admission_time=1.0``) and 0.2's 10-sample contact debounce (with
    the default 3 samples the cycle does not start on this seed): with the motion axes
    planned as in free space, the replanner's bang-bang plan re-anchored on the stuck tip
    slips it at the friction cone (a 10.6 Hz cycle, x moving by tenths of a mm, F_x swinging
    by several N) until the switch is done; with the desired motion from the tip
    (``replanner.motion_in_contact=from_tip``) the tip stays stuck. The first-contact peak is
    then about 36 N (63.8 N with the force cancelled in full)."""
    windows = {}
    for motion in ("planned", "from_tip"):
        _, log, run = closed_loop("case2", "c1", 2.2, overrides=(
            "model_reaching.force_admission=target_model",
            "model_reaching.force_admission_time=1.0",
            "estimator.contact_samples_on=10",
            f"replanner.motion_in_contact={motion}"))
        during = (log["t"] >= 1.0) & (log["t"] < 2.0)
        windows[motion] = (np.std(log["x"][during, 0]), np.std(log["F_true"][during, 0]),
                           run["metrics"]["peak_contact_force"])
    assert windows["planned"][0] > 0.1e-3 and windows["planned"][1] > 1.0
    assert windows["from_tip"][0] < 0.01e-3 and windows["from_tip"][1] < 0.5
    assert windows["from_tip"][2] < 40.0


@pytest.mark.slow
def test_force_admitted_over_the_impact_keeps_the_normal_axis_off_the_rate_limit(closed_loop):
    """case2, c1, 2 s, the F/T sensor's 100 Hz low-pass (the hardware path's filter). With the
    force admitted in step with the 1 s switch (``model_reaching.force_admission_time=1.0``),
    the un-admitted part is resisted only by the reaching law while the switch runs, and
    joint torques ride their rate limit on several percent of the steps from 0.3 s after
    contact; admitted in full 20 ms into the switch (the default) they ride it on fewer than
    1 %, the first-contact peak staying below 40 N (about 31 N behind this filter, 23.9 N
    without it) with no contact loss."""
    riding, peaks = {}, {}
    for time in (1.0, 0.02):
        config, log, run = closed_loop("case2", "c1", 2.0, overrides=(
            "scenario.station.sensor.cutoff_frequency=100.0",
            "model_reaching.force_admission=target_model",
            f"model_reaching.force_admission_time={time}"))
        metrics = run["metrics"]
        assert metrics["contact_losses"] == 0
        rate_step = config.model_reaching.tau_rate_max * config.model_reaching.period
        steps = np.abs(np.diff(log["tau"], axis=0)).max(axis=1)
        settled = log["t"][1:] >= metrics["first_contact_time"] + 0.3
        riding[time] = np.mean(steps[settled] > 0.99 * rate_step)
        peaks[time] = metrics["peak_contact_force"]
    assert riding[1.0] > 0.01 and riding[0.02] < 0.01, riding
    assert peaks[0.02] < 40.0, peaks


@pytest.mark.slow
def test_without_the_contact_nulling_the_held_compensator_pushes_the_stuck_contact(closed_loop):
    """The control of the hold above: case1, c1, 10 s, ``model_reaching.contact_nulling_rate=0``.
    The compensator, held on the motion axes in contact, keeps the push it learnt on the
    approach (joint friction and model error at 0.1 m/s), which the stuck contact carries
    once the arm stops: the tangential force after 5 s is above the 0.5 N the nulled law
    stays well below (measured 1.23 N, seed 0)."""
    _, log, _ = closed_loop("case1", "c1", 10.0,
                            overrides=("model_reaching.contact_nulling_rate=0",))
    late = log["t"] >= 5.0
    assert np.sqrt(np.mean(np.sum(log["F_true"][late, :2] ** 2, axis=1))) > 0.5
