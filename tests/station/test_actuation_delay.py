"""The station's actuation delay (station.plant.actuation_delay_steps): the latency of an LCM
round trip in simulation, and c1's stability with one step of it (issue 19)."""

import numpy as np
import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation
from mfi_drake.station.actuation_delay import ActuationDelay
from mfi_drake.station.station import MakeStation, StationConfig


def test_delay_outputs_the_input_of_n_steps_ago_and_starts_full():
    delay = ActuationDelay(size=2, num_steps=3, period=0.001)
    context = delay.CreateDefaultContext()
    delay.get_input_port(0).FixValue(context, [7.0, -7.0])
    delay.ExecuteInitializationEvents(context)  # fills the register with the input then
    np.testing.assert_array_equal(delay.get_output_port(0).Eval(context), [7.0, -7.0])
    outputs = []
    for k in range(6):
        delay.get_input_port(0).FixValue(context, [float(k), -float(k)])
        outputs.append(delay.get_output_port(0).Eval(context).copy())
        context.SetDiscreteState(delay.EvalUniquePeriodicDiscreteUpdate(context))
    np.testing.assert_array_equal([o[0] for o in outputs], [7.0, 7.0, 7.0, 0.0, 1.0, 2.0])
    np.testing.assert_array_equal([o[1] for o in outputs], [-7.0, -7.0, -7.0, 0.0, -1.0, -2.0])


def test_station_with_delay_keeps_its_ports_and_rejects_bad_values():
    station = MakeStation(StationConfig())
    config = StationConfig()
    config.plant.actuation_delay_steps = 1
    delayed = MakeStation(config)
    assert delayed.HasSubsystemNamed("actuation_delay")
    assert not station.HasSubsystemNamed("actuation_delay")
    assert delayed.GetInputPort("actuation").size() == 7
    config.plant.actuation_delay_steps = -1
    with pytest.raises(ConfigError, match="station.plant.actuation_delay_steps"):
        MakeStation(config)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["case1", "case2"])  # case2: 1.37 % before issue 16's
# law (weighted robust term, layer damping capped at 50 N s/m), 0 % with it
def test_c1_stays_stable_with_one_step_of_actuation_delay(scenario):
    """c1 with one more step between its torque and the plant (2 s: contact at 0.83 s):
    contact is made and kept, from 0.3 s after contact on the torque never rides its rate
    limit (with two steps of delay it does on 46 % of the steps, joints up to 0.81 rad/s;
    57-93 % and 4.5-5.6 rad/s before issue 16's law: README), the joint speeds stay below
    1 rad/s and the normal force over the last 0.2 s is within 0.5 N of F_d = 10 N."""
    config = load_run_config(scenario, None, ["scenario.station.plant.actuation_delay_steps=1"],
                             controller="c1", duration=2.0)
    log, run = run_simulation(config)
    assert run["status"] == "completed"
    metrics = run["metrics"]
    first = metrics["first_contact_time"]
    assert first is not None and 0.8 < first < 0.86 and metrics["contact_losses"] == 0
    rate_step = config.model_reaching.tau_rate_max * config.model_reaching.period
    steps = np.abs(np.diff(log["tau"], axis=0)).max(axis=1)
    settled = log["t"][1:] >= first + 0.3
    assert np.mean(steps[settled] > 0.99 * rate_step) < 0.01
    assert np.abs(log["v"]).max() < 1.0
    last = log["t"] > log["t"][-1] - 0.2
    assert abs(np.mean(log["F_true"][last, 2]) - 10.0) < 0.5
