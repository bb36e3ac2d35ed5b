"""The run's single log sink and its derived signals: what a run computes after the run
instead of at every step equals what the step-by-step evaluation gives, and a signal's live
value is its input of the shared log."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import (
    DERIVED_FROM,
    LOG_SIGNALS,
    build_run_diagram,
    collect_log,
    initialize_context,
)


@pytest.mark.slow
def test_s_from_logged_inputs_equals_the_s_output_at_every_step():
    """s (eq. 20) from the logged state, x_r, xd_r and z is bit-identical to the controller's
    ``s`` output evaluated where a logger would read it, through the contact at 0.83 s."""
    config = load_run_config("case1", controller="c1", duration=0.9)
    handles = build_run_diagram(config)
    assert "s" not in handles.log.columns and "xd_r" in handles.log.columns
    assert handles.diagram.HasSubsystemNamed("log") and not handles.diagram.HasSubsystemNamed(
        "log_x")  # one sink, not one per signal
    context = initialize_context(handles, config)
    simulator = Simulator(handles.diagram, context)
    simulator.Initialize()
    s_port = handles.controller.GetOutputPort("s")
    controller_context = handles.controller.GetMyContextFromRoot(context)
    truth_port = handles.station.GetOutputPort("F_true")
    station_context = handles.station.GetMyContextFromRoot(context)
    s_steps = [s_port.Eval(controller_context).copy()]  # the publish at t = 0
    truth_steps = [truth_port.Eval(station_context).copy()]
    for k in range(1, 901):
        simulator.AdvanceTo(k * 0.001)
        s_steps.append(s_port.Eval(controller_context).copy())
        truth_steps.append(truth_port.Eval(station_context).copy())
    log = collect_log(handles, context)
    assert log["s"].shape == (901, 6)
    assert not any(name in log for name in DERIVED_FROM)  # logged, not written
    assert set(LOG_SIGNALS) <= set(log)
    assert np.max(np.abs(log["F_true"][:, 2])) > 1.0  # the run reached the contact
    np.testing.assert_array_equal(log["s"], np.array(s_steps))
    # F_true from the logged tau_contact and q equals the contact-results truth to round-off
    assert "F_true" not in handles.log.columns and "tau_contact" in handles.log.columns
    np.testing.assert_allclose(log["F_true"], np.array(truth_steps), rtol=0, atol=1e-11)
    np.testing.assert_array_equal(log["F_true"] == 0.0, np.array(truth_steps) == 0.0)
    # a signal's live value is its input of the shared log's Multiplexer
    live = handles.log.input_port("tau").Eval(handles.log.mux.GetMyContextFromRoot(context))
    np.testing.assert_array_equal(live, handles.controller.GetOutputPort("tau").Eval(
        controller_context))


def test_a_controller_without_s_logs_no_derived_signal():
    """The pd baseline exports no s: s is not derived, it is NaN in the log (F_true is, from
    the station's tau_contact, whatever the controller)."""
    config = load_run_config("case1", controller="pd", duration=0.005)
    handles = build_run_diagram(config)
    assert not any(name in handles.log.columns for name in ("s", "xd_r", "F_true"))
    assert "tau_contact" in handles.log.columns
    context = initialize_context(handles, config)
    simulator = Simulator(handles.diagram, context)
    simulator.AdvanceTo(0.005)
    log = collect_log(handles, context)
    assert log["s"].shape == (6, 6) and np.all(np.isnan(log["s"]))
    assert np.all(np.isfinite(log["tau"]))


def test_F_true_asked_for_by_name_is_logged_from_the_truth_system():
    """extra_logs=("F_true",) logs the contact_truth output itself (no derivation); so does a
    plant whose step is not the log's period (a log row is then not one step)."""
    config = load_run_config("case1", controller="pd", duration=0.005)
    handles = build_run_diagram(config, extra_logs=("F_true",))
    assert "F_true" in handles.log.columns and "tau_contact" not in handles.log.columns
    config = load_run_config("case1", controller="pd", duration=0.005,
                             overrides=["scenario.station.plant.time_step=0.0005"])
    handles = build_run_diagram(config)
    assert "F_true" in handles.log.columns and "tau_contact" not in handles.log.columns
