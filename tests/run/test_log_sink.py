"""The run's single log sink and its derived signal (issue 20): what a run computes after the
run instead of at every step equals what the step-by-step evaluation gives, and the
per-signal views read the same values as the shared sink."""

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
    s_steps = [s_port.Eval(controller_context).copy()]  # the publish at t = 0
    for k in range(1, 901):
        simulator.AdvanceTo(k * 0.001)
        s_steps.append(s_port.Eval(controller_context).copy())
    log = collect_log(handles, context)
    assert log["s"].shape == (901, 6)
    assert not any(name in log for name in DERIVED_FROM)  # logged, not written
    assert set(LOG_SIGNALS) <= set(log)
    assert np.max(np.abs(log["F_true"][:, 2])) > 1.0  # the run reached the contact
    np.testing.assert_array_equal(log["s"], np.array(s_steps))
    # the per-signal views (handles.loggers) read the shared sink's columns and live values
    view = handles.loggers["tau"]
    np.testing.assert_array_equal(view.FindLog(context).data().T, log["tau"])
    live = view.get_input_port().Eval(view.GetMyContextFromRoot(context))
    np.testing.assert_array_equal(live, handles.controller.GetOutputPort("tau").Eval(
        controller_context))


def test_a_controller_without_s_logs_no_derived_signal():
    """The pd baseline exports no s: nothing is derived, s is NaN in the log."""
    config = load_run_config("case1", controller="pd", duration=0.005)
    handles = build_run_diagram(config)
    assert not any(name in handles.log.columns for name in ("s", *DERIVED_FROM))
    context = initialize_context(handles, config)
    simulator = Simulator(handles.diagram, context)
    simulator.AdvanceTo(0.005)
    log = collect_log(handles, context)
    assert log["s"].shape == (6, 6) and np.all(np.isnan(log["s"]))
    assert np.all(np.isfinite(log["tau"]))
