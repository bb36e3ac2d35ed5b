"""The station's actuation delay (station.plant.actuation_delay_steps): the latency of an LCM
round trip in simulation (the wired station alone has none), and c1's stability with one step
of it."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import VectorLogSink

from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation
from mfi_drake.station.actuation_delay import ActuationDelay
from mfi_drake.station.station import MakeStation, StationConfig, station_plant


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
    """One step is the default (a real Panda's); 0 builds no delay stage."""
    assert StationConfig().plant.actuation_delay_steps == 1
    delayed = MakeStation(StationConfig())
    config = StationConfig()
    config.plant.actuation_delay_steps = 0
    station = MakeStation(config)
    assert delayed.HasSubsystemNamed("actuation_delay")
    assert not station.HasSubsystemNamed("actuation_delay")
    assert delayed.GetInputPort("actuation").size() == 7
    config.plant.actuation_delay_steps = -1
    with pytest.raises(ConfigError, match="station.plant.actuation_delay_steps"):
        MakeStation(config)


class _GravityHoldWithKick(LeafSystem):
    """A controller stand-in: a periodic update (1 ms, discrete state ``tau``, a state output
    as the model-reaching law's) that holds the arm's gravity and adds 1 N m on joint 7 in
    the one update at ``kick_time``; it records the state each update reads."""

    def __init__(self, kick_time: float):
        super().__init__()
        self._plant = panda.MakeControllerPlant("G")
        self._scratch = self._plant.CreateDefaultContext()
        self._kick_time, self.read = kick_time, []
        self._state = self.DeclareVectorInputPort("state", 14)
        # The default torque holds gravity at the start, as the law's (its q0): the delay's
        # register is filled from it (initialization events are simultaneous).
        self._plant.SetPositions(self._scratch, panda.Q_HOME)
        self._tau = self.DeclareDiscreteState(
            -self._plant.CalcGravityGeneralizedForces(self._scratch))
        self.DeclareStateOutputPort("tau", self._tau)
        self.DeclarePeriodicDiscreteUpdateEvent(0.001, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._update)

    def _update(self, context, discrete_state):
        x = self._state.Eval(context).copy()
        self.read.append((round(context.get_time() * 1000), x))
        self._plant.SetPositions(self._scratch, x[:7])
        tau = -self._plant.CalcGravityGeneralizedForces(self._scratch)
        if abs(context.get_time() - self._kick_time) < 1e-9:
            tau[6] += 1.0
        discrete_state.get_mutable_vector(self._tau).SetFromVector(tau)


@pytest.mark.parametrize("delay", [0, 1])
def test_the_wired_station_has_no_latency_and_each_delay_step_adds_one(delay):
    """The station's plant steps in an unrestricted update (its sampled output ports are
    abstract state), which Drake runs before the discrete updates of the same instant: a
    controller's update at ``t_k`` reads ``x_(k+1)``, and the torque it computes drives the
    plant from ``t_(k+1)``, so a torque computed from ``x_j`` first shows in ``x_(j+1)`` (no
    latency). With ``actuation_delay_steps = 1`` it shows in ``x_(j+2)``: one step, the LCM
    path's (tests/hardware/test_hardware.py's lock-step)."""
    config = StationConfig()
    config.plant.joint_friction = False  # the arm at rest stays at rest to round-off
    config.plant.actuation_delay_steps = delay
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(config))
    kick = 0.003
    controller = builder.AddNamedSystem("controller", _GravityHoldWithKick(kick))
    builder.Connect(station.GetOutputPort("state"), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("tau"), station.GetInputPort("actuation"))
    logger = builder.AddNamedSystem("log", VectorLogSink(14, 0.001))
    builder.Connect(station.GetOutputPort("state"), logger.get_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant = station_plant(station)
    plant.SetPositions(plant.GetMyMutableContextFromRoot(context),
                       plant.GetModelInstanceByName("panda"), panda.Q_HOME)
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    simulator.AdvanceTo(0.010)
    logged = logger.FindLog(context).data().T  # x_k at t_k = k ms
    read = dict(controller.read[1:])           # update time (ms) -> the state it read
    for k in range(0, 8):
        np.testing.assert_array_equal(read[k], logged[k + 1])  # the update at t_k reads x_(k+1)
    j = round(kick * 1000) + 1                 # the kicked torque is computed from x_j = x_4
    moved = [k for k in range(len(logged)) if abs(logged[k][13]) > 1e-6]
    assert moved[0] == j + 1 + delay, (moved[:3], j)


@pytest.mark.slow
@pytest.mark.parametrize("scenario, ft_cutoff", [("case1", 0.0), ("case2", 0.0), ("case2", 100.0)])
def test_c1_stays_stable_with_one_step_of_actuation_delay(scenario, ft_cutoff):
    """c1 with one step between a state and the torque computed from it, the LCM path's
    latency (the wired station alone has none: tests/hardware/test_hardware.py's lock-step),
    2 s, contact at 0.83 s: contact is made and kept, from 0.3 s after contact on the torque
    rides its rate limit on fewer than 1 % of the steps, the joint speeds stay below 1 rad/s
    and the normal force over the last 0.2 s is within 0.5 N of F_d = 10 N (with two steps
    of delay c1 rides its rate limit on 46 % of the steps: docs/hardware.md).

    On case2 (the stiff surface) the contact's friction sticks the tip, and the law feeds the
    measured wrench straight into the torque (eq. 30's ``J^T F_ext``): before the weighted
    robust law (weighted robust term, layer damping capped at 50 N s/m) that made a 333 Hz lateral
    oscillation ride the rate limit on 1.37 % of the settled steps; with it 0 %. The F/T
    sensor's first-order low-pass at 100 Hz (``station.sensor.cutoff_frequency``; on a robot
    ``hardware.ft_cutoff_frequency``, 100 Hz by default) is checked too
    (analysis/delay_oscillation.py).
    """
    overrides = ["scenario.station.plant.actuation_delay_steps=1"]
    if ft_cutoff:
        overrides.append(f"scenario.station.sensor.cutoff_frequency={ft_cutoff}")
    config = load_run_config(scenario, None, overrides, controller="c1", duration=2.0)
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
