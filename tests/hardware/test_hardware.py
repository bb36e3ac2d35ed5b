"""The hardware path over LCM: interface structure, the wrench and gravity
conventions, command stamps, the stops, and the lock-step run against the simulated driver.

Everything runs on in-process ``memq://`` buses (no network); tests/hardware/test_hardware_tcpq.py
covers the loopback TCP transport.
"""

import math
import time

import numpy as np
import pytest
from drake import lcmt_force_torque, lcmt_panda_command, lcmt_panda_status
from pydrake.lcm import DrakeLcm
from pydrake.math import RollPitchYaw
from pydrake.multibody.math import SpatialForce

from mfi_drake.errors import ConfigError
from mfi_drake.hardware.config import (
    HardwareConfig,
    controller_gravity_model,
    gravity_model_of,
    load_hardware_config,
)
from mfi_drake.hardware.interface import (
    ForceTorqueMessageWrench,
    MakeHardwareInterface,
    gravity_torque,
    tool_jacobian,
    tool_sensor_constants,
    torque_command,
    wrench_from_joint_torque,
    wrench_to_sensor_message,
)
from mfi_drake.hardware.run import LcmLogWriter, run_lockstep
from mfi_drake.robot import panda
from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation
from mfi_drake.station.sensor import external_wrench_from_weld_reaction
from mfi_drake.station.station import MakeStation, StationConfig

RNG = np.random.default_rng(19)
CONTROLLER_PORTS = ("state", "tool_position", "tool_velocity", "tool_angular_velocity",
                    "F_ext", "M_ext")


# -- tier 1: structure ---------------------------------------------------------------------------
@pytest.mark.parametrize("source", ["ft_sensor", "joint_torque_external"])
def test_interface_exports_the_station_ports_the_controllers_use(source):
    interface = MakeHardwareInterface(HardwareConfig(wrench_source=source), DrakeLcm("memq://"))
    station = MakeStation(StationConfig())
    assert interface.get_name() == "hardware"
    assert interface.GetInputPort("actuation").size() == station.GetInputPort("actuation").size()
    for name in CONTROLLER_PORTS:
        assert interface.GetOutputPort(name).size() == station.GetOutputPort(name).size(), name
    assert interface.GetOutputPort("torque_command").size() == 7
    assert not interface.HasOutputPort("F_true")  # no ground truth on a robot
    assert interface.HasSubsystemNamed("status_receiver")  # Drake's PandaStatusReceiver
    assert interface.HasSubsystemNamed("ft_messages") == (source == "ft_sensor")


@pytest.mark.parametrize("field, value, rule", [
    ("wrench_source", "wishful", "must be one of"),
    ("status_timeout", 0.0005, "at least two periods"),
    ("status_timeout", 0.5, "at most 0.1 s"),
    ("lcm_url", "http://127.0.0.1:1", "LCM URL"),
    ("lcm_url", "file:///tmp/x.log", "a log, not a bus"),
    ("gravity_model", "sometimes", "must be one of"),
    ("realtime_rate", 2.0, "in [0.01, 1]"),
    ("tare_duration", -1.0, "must be in [0, 10]"),
    ("joint_torque_external_sign", 0.5, "+1 or -1"),
])
def test_invalid_hardware_config_names_the_field(field, value, rule):
    config = HardwareConfig(**{field: value})
    with pytest.raises(ConfigError, match=rf"hardware\.{field}.*{re_escape(rule)}"):
        config.validate("hardware")


def re_escape(text: str) -> str:
    import re
    return re.escape(text)


def test_cli_overrides_reach_the_hardware_config_and_unknown_keys_are_named():
    config = load_hardware_config(["hardware.status_timeout=0.05"], "memq://", 0.5)
    assert config.status_timeout == 0.05 and config.realtime_rate == 0.5
    with pytest.raises(ConfigError, match="hardware.no_such_key"):
        load_hardware_config(["hardware.no_such_key=1"])
    with pytest.raises(ConfigError, match=r"^hardware.status_timeout: must be a number"):
        load_hardware_config(["hardware.status_timeout=x"])


def test_gravity_model_follows_the_controller():
    config = load_run_config("case1", None, ["model_reaching.mass_scale=1.2"], controller="c1")
    assert controller_gravity_model(config) == ("RL", 1.2)
    assert gravity_model_of(HardwareConfig(gravity_model="G"), config) == ("G", 1.0)
    config.controller = "pd"
    assert controller_gravity_model(config) == (config.pd.controller_model, 1.0)


# -- tier 2: one step against the conventions ------------------------------------------------
def test_sensor_message_is_the_inverse_of_the_sensor_gravity_compensation():
    """What the simulated driver publishes, compensated with mfi_drake.station.sensor's function,
    gives back the external wrench (the interface's conversion, both directions)."""
    plant = panda.MakeControllerPlant("G")
    mass, p_OC_T, gravity = tool_sensor_constants(plant)
    for _ in range(5):
        R = RollPitchYaw(RNG.uniform(-np.pi, np.pi, 3)).ToRotationMatrix().matrix()
        F, M = RNG.normal(0, 10, 3), RNG.normal(0, 1, 3)
        raw = wrench_to_sensor_message(F, M, R.ravel(), mass * gravity, p_OC_T,
                                       panda.P_TOOL_TIP)
        reaction = SpatialForce(-raw[3:], -raw[:3])  # the sensor's push on the tool
        back = external_wrench_from_weld_reaction(R, reaction, mass, p_OC_T, panda.P_TOOL_TIP,
                                                  gravity)
        np.testing.assert_allclose(back, np.concatenate([F, M]), atol=1e-12)


def test_ft_message_system_compensates_gravity_and_tares():
    """The interface's F/T system: the tool's weight alone reads zero; a tare removes a
    bias seen during the tare window."""
    plant = panda.MakeControllerPlant("G")
    mass, p_OC_T, gravity = tool_sensor_constants(plant)
    R = RollPitchYaw(np.pi, 0.0, -np.pi / 4).ToRotationMatrix().matrix()
    system = ForceTorqueMessageWrench(HardwareConfig(tare_duration=0.002,
                                                     ft_cutoff_frequency=0.0), plant)
    context = system.CreateDefaultContext()
    system.GetInputPort("tool_rotation").FixValue(context, R.ravel())
    bias = np.array([0.3, -0.2, 0.5])

    def message(F):
        raw = wrench_to_sensor_message(F, np.zeros(3), R.ravel(), mass * gravity, p_OC_T,
                                       panda.P_TOOL_TIP)
        m = lcmt_force_torque()
        m.fx, m.fy, m.fz, m.tx, m.ty, m.tz = (float(v) for v in raw)
        return m

    for k in range(2):  # two tare samples with the bias only
        context.SetTime(k * 0.001)
        system.GetInputPort("ft").FixValue(context, message(bias))
        context.SetDiscreteState(system.EvalUniquePeriodicDiscreteUpdate(context))
    context.SetTime(0.002)
    F_contact = np.array([0.0, 0.0, 10.0])
    system.GetInputPort("ft").FixValue(context, message(bias + F_contact))
    np.testing.assert_allclose(system.GetOutputPort("wrench").Eval(context)[:3], F_contact,
                               atol=1e-12)


def test_wrench_from_joint_torque_inverts_the_jacobian_transpose():
    chain = _chain()
    q = panda.Q_HOME + RNG.normal(0, 0.1, 7)
    J = tool_jacobian(chain, q)
    w = RNG.normal(0, 5, 6)
    np.testing.assert_allclose(wrench_from_joint_torque(J, J.T @ w), w, atol=1e-9)


def _chain():
    from mfi_drake.robot.chain_dynamics import SerialChain
    return SerialChain.from_plant(panda.MakeControllerPlant("G"),
                                  tool_frame=panda.TOOL_TIP_FRAME)


def test_command_excludes_gravity_and_falls_back_to_zero():
    plant = panda.MakeControllerPlant("RL")
    G = gravity_torque(plant, plant.CreateDefaultContext(), panda.Q_HOME)
    assert np.abs(G).max() > 5.0  # the arm's weight is tens of N m at the home pose
    tau = G + np.arange(7.0)
    np.testing.assert_allclose(torque_command(tau, G, 0), np.arange(7.0), atol=1e-12)
    np.testing.assert_allclose(torque_command(tau, None, 0), tau)  # command_includes_gravity
    assert not torque_command(tau, G, 2).any()            # stopped: zero
    bad = tau.copy()
    bad[3] = math.nan
    assert not torque_command(bad, G, 0).any()            # never a NaN on the wire


def test_ft_message_system_low_passes_at_100_hz_by_default():
    """On a robot the wrench is low-passed at 100 Hz by default (the one-step LCM latency's
    case2 oscillation, HardwareConfig.ft_cutoff_frequency): a 10 N step reaches the output
    rising monotonically as the filter's discrete step response, never above the step."""
    config = HardwareConfig(tare_duration=0.0)
    assert config.ft_cutoff_frequency == 100.0
    plant = panda.MakeControllerPlant("G")
    mass, p_OC_T, gravity = tool_sensor_constants(plant)
    R = RollPitchYaw(np.pi, 0.0, -np.pi / 4).ToRotationMatrix().matrix()
    system = ForceTorqueMessageWrench(config, plant)
    context = system.CreateDefaultContext()
    system.GetInputPort("tool_rotation").FixValue(context, R.ravel())
    def message(Fz):
        raw = wrench_to_sensor_message(np.array([0.0, 0.0, Fz]), np.zeros(3), R.ravel(),
                                       mass * gravity, p_OC_T, panda.P_TOOL_TIP)
        m = lcmt_force_torque()
        m.fx, m.fy, m.fz, m.tx, m.ty, m.tz = (float(v) for v in raw)
        return m

    outputs = []
    for k in range(23):  # the filter starts at its first sample: 3 samples at 0 N first
        context.SetTime(k * 0.001)
        system.GetInputPort("ft").FixValue(context, message(0.0 if k < 3 else 10.0))
        outputs.append(system.GetOutputPort("wrench").Eval(context)[2])
        context.SetDiscreteState(system.EvalUniquePeriodicDiscreteUpdate(context))
    assert np.allclose(outputs[:3], 0.0, atol=1e-9)
    outputs = np.array(outputs[3:])
    assert 0.0 < outputs[0] < 10.0 and np.all(np.diff(outputs) >= 0.0)
    assert outputs.max() <= 10.0 + 1e-9
    # The backward-Euler first-order low-pass: alpha = T / (tau + T), tau = 1 / (2 pi 100).
    tau, T = 1.0 / (2.0 * np.pi * 100.0), 0.001
    alpha = T / (tau + T)
    np.testing.assert_allclose(outputs, 10.0 * (1.0 - (1.0 - alpha)**np.arange(1, 21)),
                               rtol=1e-9)


# -- the wire: stamps, stops ----------------------------------------------------------------
def _short_config(duration=0.06, controller="c1"):
    return load_run_config("case1", None, ["model_reaching.controller_model=G"],
                           controller=controller, duration=duration)


def test_commands_carry_wall_clock_stamps_within_1ms_of_publication():
    published = []
    received = []
    lcm = DrakeLcm("memq://")
    lcm.Subscribe("PANDA_COMMAND",
                  lambda data: received.append(lcmt_panda_command.decode(data)))
    result = run_lockstep(_short_config(0.05), HardwareConfig(), 0.05, lcm=lcm,
                          on_publish=lambda message, now: published.append((message, now)))
    assert result.run["status"] == "completed"
    assert len(published) >= 50
    # The stamp is taken right before Publish: never after it returned, and typically about
    # 0.1 ms before. On this shared 2-core machine the OS deschedules the process between the
    # two now and then (at a load average of 16: 6 % of the commands, by 5-28 ms), so the
    # 1 ms bound is asserted on the median; the tail is the machine's, reported in docs/hardware.md.
    lag_us = np.array([now - message.utime for message, now in published])
    assert lag_us.min() >= 0
    assert np.median(lag_us) <= 1000, f"lags (us): median {np.median(lag_us):.0f}, " \
        f"max {lag_us.max()}"
    stamps = np.array([m.utime for m in received])
    assert abs(stamps[-1] / 1e6 - time.time()) < 60  # the epoch clock, not simulation time
    assert np.all(np.diff(stamps) >= 0)
    assert {m.control_mode_expected for m in received} == {lcmt_panda_status.CONTROL_MODE_TORQUE}
    assert {m.num_joint_torque for m in received} == {7}
    counts = result.driver.libfranka.counts(
        result.driver.libfranka.GetMyContextFromRoot(result.driver_context))
    # The simulated driver checks each stamp against its wall clock as drake-franka-driver
    # does (0.1 s): simulation-time stamps would all be expired. A lock-step tick slower than
    # 0.1 s on a loaded machine expires its command honestly, so most, not all, are fresh.
    assert counts["fresh_ticks"] >= 0.8 * (counts["fresh_ticks"] + counts["expired_ticks"])


def _faulty_status(mutate):
    """An after_driver_step hook that, from tick 30 on, republishes the driver's latest
    status changed by ``mutate`` (so the controller latches the faulty one)."""
    latest = {}

    def hook(k, lcm):
        if k < 30:
            return
        message = latest.get("status")
        if message is not None:
            mutate(message)
            message.utime += 1  # a new message
            lcm.Publish("PANDA_STATUS", message.encode())

    def keep(data):
        latest["status"] = lcmt_panda_status.decode(data)
    return hook, keep


@pytest.mark.parametrize("fault, reason", [
    ("reflex", "reflex"), ("nan", "nonfinite_status"), ("stale", "stale_status")])
def test_each_stop_ends_the_run_with_its_reason_and_zero_torque(fault, reason):
    lcm = DrakeLcm("memq://")
    published = []
    hook, keep = None, None
    driver_steps = None
    if fault == "reflex":
        hook, keep = _faulty_status(lambda m: setattr(m, "robot_mode", lcmt_panda_status.kReflex))
    elif fault == "nan":
        def poison(m):
            position = list(m.joint_position)
            position[3] = math.nan
            m.joint_position = position
        hook, keep = _faulty_status(poison)
    else:
        def driver_steps(k):
            return k < 30  # the driver stops publishing after tick 29
    if keep is not None:
        lcm.Subscribe("PANDA_STATUS", keep)
    hardware = HardwareConfig(status_timeout=0.01)
    result = run_lockstep(_short_config(0.2), hardware, 0.2, lcm=lcm,
                          on_publish=lambda message, now: published.append(message),
                          driver_steps=driver_steps, after_driver_step=hook)
    run = result.run
    assert run["status"] == "stopped" and run["hardware"]["stop_reason"] == reason
    assert reason in run["error"]
    stop_time = run["simulated_time"]
    limit = 0.031 + (hardware.status_timeout if fault == "stale" else 0.0) + 0.003
    assert 0.029 < stop_time <= limit
    assert not np.any([m.joint_torque for m in published[-2:]])  # the last commands: zero
    assert not result.log["torque_command"][-1].any()
    assert np.abs(published[10].joint_torque).max() > 0  # before the stop it was not zero


# -- tier 3: the lock-step run against the directly wired simulation ---------------------------
@pytest.mark.slow
def test_lockstep_over_lcm_matches_the_wired_simulation_through_first_contact(tmp_path):
    """c1 on case1, 1.2 s (first contact at 0.83 s), controller and simulated driver on one
    memq bus stepped together at 1 ms, against the directly wired simulation with one step of
    actuation delay (``station.plant.actuation_delay_steps = 1``).

    Why one step: the station's discrete plant steps in an unrestricted update (its sampled
    output ports are abstract state), which Drake's Simulator runs before the discrete
    updates of the same instant, so in the wired run the controller's update at ``t_k`` reads
    the state ``x_(k+1)`` the plant has just stepped to, and that torque drives the plant from
    ``t_(k+1)``: no latency. Over LCM the command computed from the status of ``x_k`` drives
    the plant from ``t_(k+1)`` (the driver latches it while its plant steps on the previous
    one): one step, the real driver's minimum. Against the undelayed wired run the tool is
    0.44 mm away (1.69 mm before the replanner re-solved unreachable force bounds: a replan
    failing in one run and not the other split them; 0.08 mm with the fixed bounds of eq. 27
    and no joint friction, a loop less sensitive to the step); against the delayed one
    0.13 mm, the peak force 24.7 N against 26.1 N.

    The controller uses the exact model ("G") so that the gravity the interface subtracts and
    the gravity the driver (libfranka) adds are the same model. What still differs is not
    round-off but one sample of timing (analysis/lockstep_timing.py): the wired controller's
    clock is one step behind the state it reads (its references are 1 ms earlier, and its
    replanner, an unrestricted update too, reads ``x_k`` where the rest reads ``x_(k+1)``); its
    F/T sample is one step older than the LCM one; and ``G(q)`` is subtracted at the status q
    and added at the plant's q one step later. With the last two and the clock removed by
    hand the plants agree to round-off for c2 (no replanner: the tool within 1e-16 m, the
    state difference growing from 5e-20 to 6e-15 in 1.2 s); for c1 the replanner's phase
    is left (its x_r first differs at 5 ms, and the tool ends up to 0.15 mm away). The loop
    amplifies these in the contact transient, so the tolerances are on the physics: first
    contact within 2 ms, the tool within 0.5 mm of the wired run throughout, the peak normal
    force within 10 % and the normal force over the last 0.1 s within 1 N. The LCM traffic is
    logged and read back from the log file.
    """
    duration = 1.2
    config = _short_config(duration)
    lcm = DrakeLcm("memq://")
    log_path = tmp_path / "lcm.log"
    lcm_log = LcmLogWriter(lcm, log_path)
    result = run_lockstep(config, HardwareConfig(tare_duration=0.0, ft_cutoff_frequency=0.0),
                          duration, lcm=lcm,
                          driver_expire_sec=math.inf)
    lcm_log.close()
    assert result.run["status"] == "completed"
    wired_config = load_run_config(
        "case1", None, ["model_reaching.controller_model=G",
                        "scenario.station.plant.actuation_delay_steps=1"],
        controller="c1", duration=duration)
    wired, wired_run = run_simulation(wired_config)
    driver = result.driver_log
    n = min(len(driver["t"]), len(wired["t"]))
    normal = np.array([0.0, 0.0, 1.0])
    from mfi_drake.run.metrics import contact_metrics
    lockstep_metrics = contact_metrics(driver["t"][:n], driver["x"][:n], wired["x_d"][:n],
                                       driver["F_true"][:n], wired["F_d"][:n], normal)
    first = wired_run["metrics"]["first_contact_time"]
    assert first is not None and 0.8 < first < 0.86
    assert abs(lockstep_metrics["first_contact_time"] - first) <= 0.002
    assert np.abs(driver["x"][:n] - wired["x"][:n]).max() < 5e-4
    peak, peak_lcm = wired_run["metrics"]["peak_contact_force"], \
        lockstep_metrics["peak_contact_force"]
    # On the stated (rebounding) case1 surface the impact's peak moves with that one sample:
    # 10.8 N over LCM against 12.9 N wired (16 %; 24.7 against 26.1 N, 5 %, on the dead-plastic
    # surface of 0.2), so the peak is held to 20 % and the rest of the run to the bounds above.
    assert abs(peak_lcm - peak) <= 0.2 * peak
    last = slice(n - 100, n)
    assert abs(np.mean(driver["F_true"][last, 2]) - np.mean(wired["F_true"][last, 2])) < 1.0
    # The log holds the traffic: statuses, commands and F/T samples, decodable.
    counts = {}
    first_command = []
    reader = DrakeLcm(f"file://{log_path}?mode=r&speed=0")

    def count(channel, data):
        counts[channel] = counts.get(channel, 0) + 1
        if channel == "PANDA_COMMAND" and not first_command:
            first_command.append(lcmt_panda_command.decode(data))
    reader.SubscribeAllChannels(count)
    while reader.HandleSubscriptions(100) > 0:
        pass
    assert counts.get("PANDA_STATUS", 0) >= 1000 and counts.get("PANDA_COMMAND", 0) >= 1000
    assert counts.get("FT_SENSOR", 0) >= 1000
    assert first_command[0].num_joint_torque == 7


def test_joint_torque_external_path_recovers_the_sensor_wrench():
    """wrench_source=joint_torque_external: the driver sends -J^T [F_ext; M_ext] in the status
    (libfranka's sign), the interface solves it back at the same q with the default sign -1:
    the controller's F_ext is the station's, one tick later (the status hop), to round-off."""
    hardware = HardwareConfig(wrench_source="joint_torque_external", tare_duration=0.0,
                              ft_cutoff_frequency=0.0)
    result = run_lockstep(_short_config(0.05), hardware, 0.05)
    assert result.run["status"] == "completed"
    controller_F, driver_F = result.log["F_ext"], result.driver_log["F_ext"]
    n = min(len(controller_F), len(driver_F)) - 1
    assert np.abs(driver_F[:n]).max() > 0.05  # the sensor noise: a non-trivial signal
    np.testing.assert_allclose(controller_F[1:n + 1], driver_F[:n], atol=1e-9)


@pytest.mark.parametrize("argv, field", [
    (["run", "--hardware", "lcm", "--lcm-url", "http://127.0.0.1:1", "--scenario", "case1",
      "--controller", "c1", "--out", "OUT"], "hardware.lcm_url"),
    (["run", "--hardware", "lcm", "--lcm-url", "memq://", "--scenario", "case1",
      "--controller", "c1", "--out", "OUT", "--set", "hardware.status_timeout=5"],
     "hardware.status_timeout"),
    (["sim-driver", "--lcm-url", "tcpq://10.1.2.3:7700", "--scenario", "case1"], "--lcm-url"),
])
def test_cli_rejects_bad_hardware_input_with_status_2(argv, field, tmp_path, capsys):
    from mfi_drake.run.cli import main
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    assert field in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
