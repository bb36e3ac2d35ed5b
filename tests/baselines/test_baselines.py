"""Baselines c3 (impedance), c4 (admittance) and impedance_classic (Franka's example law),
and every controller on every case for a short closed loop (the paper's Sec. IV)."""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from mfi_drake.baselines.impedance import (
    AdmittanceConfig,
    AdmittanceFilter,
    CartesianImpedanceClassic,
    ForceOnsetGate,
    ImpedanceClassicConfig,
    ImpedanceConfig,
    admittance_discretization,
    fixed_target_model,
    free_space_equilibrium_offset,
    gated_force,
)
from mfi_drake.control.interface import controller_subsystems
from mfi_drake.control.target_model import TargetModelConfig, TargetModelScheduler
from mfi_drake.control.trajectories import ForceStep
from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda
from mfi_drake.run.config import CONTROLLERS, load_run_config
from mfi_drake.run.simulation import build_run_diagram, run_simulation
from mfi_drake.scenarios.definitions import SCENARIOS, tool_point_at

# -- admittance filter (outer loop of c4) -------------------------------------------------------


def test_admittance_filter_ports_and_state():
    system = AdmittanceFilter(ImpedanceConfig())
    assert [system.get_input_port(i).get_name() for i in range(system.num_input_ports())] == [
        "x_d", "xd_d", "xdd_d", "F_d", "F_ext"]
    assert [system.get_output_port(i).get_name()
            for i in range(system.num_output_ports())] == ["x_c", "xd_c", "xdd_c"]
    context = system.CreateDefaultContext()
    assert context.num_discrete_state_groups() == 1
    assert context.get_discrete_state(0).size() == 9
    assert system.GetUniquePeriodicDiscreteUpdateAttribute().period_sec() == 0.001


def test_zoh_discretization_matches_the_critically_damped_step_response():
    """M e'' + D e' + K e = u with D = 2 sqrt(K M): e(t) = u/K (1 - (1 + w t) exp(-w t))."""
    M, K, u, h = 1.0, 50.0, -5.0, 0.001
    D = 2.0 * math.sqrt(K * M)
    Ad, Bd = admittance_discretization(M, D, K, h)
    w = math.sqrt(K / M)
    state = np.zeros(2)
    for k in range(1, 501):
        state = Ad @ state + Bd * u
        t = k * h
        expected = u / K * (1.0 - (1.0 + w * t) * math.exp(-w * t))
        assert state[0] == pytest.approx(expected, abs=1e-9)


def _filter_context(system, F_ext, F_d, x_d=(0.3, 0.0, 0.4)):
    context = system.CreateDefaultContext()
    system.GetInputPort("x_d").FixValue(context, np.asarray(x_d))
    system.GetInputPort("xd_d").FixValue(context, np.zeros(3))
    system.GetInputPort("xdd_d").FixValue(context, np.zeros(3))
    system.GetInputPort("F_d").FixValue(context, np.asarray(F_d, float))
    system.GetInputPort("F_ext").FixValue(context, np.asarray(F_ext, float))
    return context


def test_admittance_filter_settles_at_the_target_model_equilibrium():
    """Free space (F_ext = 0), F_d,z = 10 N: e_z -> K_f F_d / K_d = -0.5 * 10 / 50 = -0.1 m."""
    impedance = ImpedanceConfig()
    system = AdmittanceFilter(impedance)
    context = _filter_context(system, F_ext=[0, 0, 0], F_d=[0, 0, 10.0])
    simulator = Simulator(system, context)
    simulator.AdvanceTo(3.0)
    x_c = system.GetOutputPort("x_c").Eval(context)
    np.testing.assert_allclose(x_c, [0.3, 0.0, 0.4 - 0.1], atol=1e-5)
    np.testing.assert_allclose(system.GetOutputPort("xd_c").Eval(context), 0.0, atol=1e-4)
    assert free_space_equilibrium_offset(impedance.Kd, impedance.Kf,
                                         [0, 0, 10.0, 0, 0, 0])[2] == pytest.approx(-0.1)


def test_admittance_filter_does_not_move_when_the_force_matches():
    system = AdmittanceFilter(ImpedanceConfig())
    context = _filter_context(system, F_ext=[1.0, -2.0, 10.0], F_d=[0, 0, 10.0])
    Simulator(system, context).AdvanceTo(0.5)
    # K_f is zero on x and y and the z force error is zero: no deflection at all.
    np.testing.assert_array_equal(system.GetOutputPort("x_c").Eval(context), [0.3, 0.0, 0.4])


def test_admittance_filter_one_step_by_hand():
    impedance = ImpedanceConfig()
    system = AdmittanceFilter(impedance)
    context = _filter_context(system, F_ext=[0, 0, 4.0], F_d=[0, 0, 10.0])
    update = system.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    K_f = -0.5
    u = -K_f * (4.0 - 10.0)  # -3 N
    Ad, Bd = admittance_discretization(1.0, 2.0 * math.sqrt(50.0), 50.0, 0.001)
    assert update[2] == pytest.approx(Bd[0] * u)
    assert update[5] == pytest.approx(Bd[1] * u)
    assert update[8] == pytest.approx((u - 2.0 * math.sqrt(50.0) * update[5]
                                       - 50.0 * update[2]) / 1.0)
    np.testing.assert_array_equal(update[[0, 1, 3, 4]], 0.0)


def test_admittance_deflection_is_clamped():
    system = AdmittanceFilter(ImpedanceConfig(), AdmittanceConfig(deflection_max=0.05))
    context = _filter_context(system, F_ext=[0, 0, 0], F_d=[0, 0, 10.0])
    Simulator(system, context).AdvanceTo(2.0)
    assert system.GetOutputPort("x_c").Eval(context)[2] == pytest.approx(0.4 - 0.05)


# -- c3's fixed target model -------------------------------------------------------------------


def test_fixed_target_model_never_switches():
    impedance = ImpedanceConfig()
    config = fixed_target_model(TargetModelConfig(), impedance.Md, impedance.Kd, impedance.Kf)
    scheduler = TargetModelScheduler(config)
    context = scheduler.CreateDefaultContext()
    scheduler.GetInputPort("Ke_hat").FixValue(context, [0.0, 0.0, 1e4])  # above the switch
    scheduler.GetInputPort("in_contact").FixValue(context, [1.0])
    Simulator(scheduler, context).AdvanceTo(2.0)
    np.testing.assert_allclose(scheduler.GetOutputPort("Kd").Eval(context), impedance.Kd)
    np.testing.assert_allclose(scheduler.GetOutputPort("Kf").Eval(context), impedance.Kf)
    np.testing.assert_allclose(scheduler.GetOutputPort("Dd").Eval(context)[:3],
                               [2 * math.sqrt(300), 2 * math.sqrt(300), 2 * math.sqrt(50)])


def test_c3_logs_the_fixed_model_and_c4_the_free_space_inner_model():
    for controller, kd_z, kf_z in (("c3", 50.0, -0.5), ("c4", 300.0, 0.0)):
        config = load_run_config("case1", controller=controller, duration=0.01)
        log, run = run_simulation(config)
        assert run["status"] == "completed"
        np.testing.assert_allclose(log["Kd"][:, 2], kd_z)
        np.testing.assert_allclose(log["Kf"][:, 2], kf_z)
    handles = build_run_diagram(load_run_config("case1", controller="c4"))
    assert handles.controller.HasSubsystemNamed("admittance")
    assert not handles.controller.HasSubsystemNamed("replanner")


# -- Franka's Cartesian impedance example -------------------------------------------------------


def _classic(config=None):
    config = config or ImpedanceClassicConfig()
    q = panda.Q_HOME.copy()
    from pydrake.math import RollPitchYaw, RotationMatrix

    from mfi_drake.control.interface import initial_torque
    R_WD = RotationMatrix(RollPitchYaw([math.pi, 0.0, -math.pi / 4])).matrix()
    x0 = tool_point_at(q)
    return CartesianImpedanceClassic(config, R_WD, q, x0, initial_torque(q, "RL")), q, x0


def test_classic_law_at_rest_is_gravity_and_a_spring_by_hand():
    system, q, x0 = _classic()
    plant = panda.MakeControllerPlant("RL")
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    gravity = -plant.CalcGravityGeneralizedForces(context)
    np.testing.assert_allclose(system.compute_torque(q, np.zeros(7), x0), gravity, atol=1e-6)
    # Equilibrium 1 cm below: tau = G + J_v^T (200 N/m * 0.01 m) pulling down.
    from pydrake.multibody.tree import JacobianWrtVariable
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    J_v = plant.CalcJacobianTranslationalVelocity(context, JacobianWrtVariable.kV, frame,
                                                  np.zeros(3), plant.world_frame(),
                                                  plant.world_frame())
    tau = system.compute_torque(q, np.zeros(7), x0 - [0, 0, 0.01])
    np.testing.assert_allclose(tau, gravity + J_v.T @ [0, 0, -2.0], atol=1e-6)


def test_classic_equilibrium_filter_and_rate_limit():
    system, q, x0 = _classic()
    context = system.CreateDefaultContext()
    state = np.concatenate([q, np.zeros(7)])
    system.GetInputPort("state").FixValue(context, state)
    system.GetInputPort("x_d").FixValue(context, x0 - [0, 0, 0.1])
    tau0 = system.GetOutputPort("tau").Eval(context).copy()
    update = system.EvalUniquePeriodicDiscreteUpdate(context)
    tau1, x_eq1 = update.get_vector(0).get_value(), update.get_vector(1).get_value()
    np.testing.assert_allclose(x_eq1, x0 - [0, 0, 0.005 * 0.1])   # a = 0.005 per step
    assert np.max(np.abs(tau1 - tau0)) <= 1.0 + 1e-12             # 1 N m per 1 ms step


# -- the desired force of c3/c4 from the detected contact --------------------------------------


def test_gated_force_is_zero_before_contact_and_the_smoothstep_after():
    F_d = np.array([0.0, 0.0, 10.0])
    np.testing.assert_array_equal(gated_force(F_d, 5.0, -1.0, 1.0), 0.0)
    np.testing.assert_array_equal(gated_force(F_d, 0.8, 0.8, 1.0), 0.0)
    # h(0.5) = 3/4 - 2/8 = 0.5; h(0.25) = 3/16 - 2/64 = 0.15625
    np.testing.assert_allclose(gated_force(F_d, 1.3, 0.8, 1.0), [0, 0, 5.0])
    np.testing.assert_allclose(gated_force(F_d, 1.05, 0.8, 1.0), [0, 0, 1.5625])
    np.testing.assert_allclose(gated_force(F_d, 9.0, 0.8, 1.0), F_d)


def test_force_onset_gate_latches_the_first_contact_and_keeps_it():
    gate = ForceOnsetGate(ramp=0.5)
    context = gate.CreateDefaultContext()
    gate.GetInputPort("F_d").FixValue(context, [0.0, 0.0, 10.0])
    contact = gate.GetInputPort("in_contact")
    contact.FixValue(context, [0.0])
    simulator = Simulator(gate, context)
    simulator.AdvanceTo(0.2)
    np.testing.assert_array_equal(gate.get_output_port(0).Eval(context), 0.0)
    contact.FixValue(context, [1.0])
    simulator.AdvanceTo(0.2005)      # the update at 0.2 s sees in_contact: onset 0.2 s
    contact.FixValue(context, [0.0])  # a release does not take the force back
    simulator.AdvanceTo(0.45)
    np.testing.assert_allclose(gate.get_output_port(0).Eval(context), [0, 0, 5.0], atol=1e-9)
    simulator.AdvanceTo(1.0)
    np.testing.assert_allclose(gate.get_output_port(0).Eval(context), [0, 0, 10.0])


def test_the_printed_reading_stays_selectable():
    for reading, gated in (("contact", True), ("start", False)):
        config = load_run_config("case1", controller="c3", duration=0.01,
                                 overrides=[f"impedance.force_onset={reading}"])
        handles = build_run_diagram(config)
        inside = controller_subsystems(handles.controller)
        assert "controller" in inside
        assert ("force_onset" in inside) is gated
    with pytest.raises(ConfigError, match=r"impedance\.force_onset"):
        load_run_config("case1", overrides=["impedance.force_onset=later"])
    with pytest.raises(ConfigError, match=r"impedance\.force_ramp"):
        load_run_config("case1", overrides=["impedance.force_ramp=0"])


# -- configs -----------------------------------------------------------------------------------


@pytest.mark.parametrize("key, value, field", [
    ("impedance.Kd", "[300, 300, -1, 0.5, 0.5, 0.5]", "impedance.Kd"),
    ("impedance.Md", "[1, 1, 0, 0.01, 0.01, 0.01]", "impedance.Md"),
    ("admittance.period", "0", "admittance.period"),
    ("admittance.deflection_max", "-0.1", "admittance.deflection_max"),
    ("impedance_classic.equilibrium_filter", "1.5", "impedance_classic.equilibrium_filter"),
    ("impedance_classic.delta_tau_max", "5", "impedance_classic.delta_tau_max"),
    ("impedance_classic.controller_model", "XX", "impedance_classic.controller_model"),
])
def test_bad_baseline_configs_name_the_field(key, value, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_run_config("case1", overrides=[f"{key}={value}"])


def test_impedance_rejects_an_undamped_axis():
    config = ImpedanceConfig(Kd=[300, 300, 0, 0.5, 0.5, 0.5], Dd_min=[10, 10, 0, .02, .02, .02])
    with pytest.raises(ConfigError, match=r"impedance\.Dd_min"):
        config.validate("impedance")


# -- every controller, every case, a short closed loop (0.2 s) ----------------------------------


def near_surface_config(scenario: str, controller: str, duration: float = 0.2):
    """The scenario with its surface moved to 3 mm from the start along its normal and the
    desired motion ending 7 mm beyond it (as the scenario's), no dwell, force from t = 0."""
    config = load_run_config(scenario, controller=controller, duration=duration)
    scenario_config = config.scenario
    surface = scenario_config.station.surface
    start = tool_point_at(np.asarray(scenario_config.q0))
    n = np.asarray(surface.normal, float) / np.linalg.norm(surface.normal)
    surface.point = (start - 0.003 * n).tolist()
    scenario_config.motion = dataclasses.replace(
        scenario_config.motion, waypoints=[start.tolist(), (start - 0.010 * n).tolist()],
        dwell=[], v_max=[0.1], a_max=[2.0])
    if scenario == "incline":
        scenario_config.force.y = [ForceStep(time=0.0, value=-2.5)]
        scenario_config.force.z = [ForceStep(time=0.0, value=5.0)]
    config.validate()
    return config


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_controller_runs_every_case_finite_and_within_limits(scenario, controller):
    config = near_surface_config(scenario, controller)
    if controller == "impedance_classic":  # no delay: see the test below
        config.scenario.station.plant.actuation_delay_steps = 0
    log, run = run_simulation(config)
    # Starting 3 mm from the surface some baselines saturate a wrist torque for 0.1 s (c2 on
    # the incline): the safety monitor then says "unsafe"; the run still ran whole.
    assert run["status"] in ("completed", "unsafe"), run["error"]
    assert run["simulated_time"] == pytest.approx(0.2)
    for name in ("q", "v", "tau", "x", "F_true"):
        assert np.all(np.isfinite(log[name])), name
    tau = log["tau"]
    assert np.all(np.abs(tau) <= panda.TAU_MAX + 1e-9)
    # The commanded torque moves by at most 1000 N m/s (one logged sample per 1 ms update).
    assert np.max(np.abs(np.diff(tau, axis=0))) <= panda.TAU_RATE_MAX * 0.001 + 1e-6
    assert np.max(np.abs(log["v"])) < panda.V_MAX.max()
    # Every controller reaches the surface 3 mm away, and none runs away.
    n = np.asarray(config.scenario.station.surface.normal, float)
    assert np.max(log["F_true"] @ (n / np.linalg.norm(n))) > 0.5
    start = np.asarray(config.scenario.motion.waypoints[0])
    assert np.max(np.linalg.norm(log["x"] - start, axis=1)) < 0.05


def test_impedance_classic_is_unstable_on_our_wrist_with_one_step_of_delay():
    """Franka's example law (rotational damping 2 sqrt(10) = 6.3 N m s/rad) with the default
    one step of actuation delay: about the tool axis our model has only the links' inertia
    (about 0.005 kg m^2: the URDF leaves out the rotor inertia Franka's torque loop hides), so
    D T_s / M ~ 1.3 > 1 at 1 kHz and joint 7 runs away within 0.2 s. Measured, not hidden:
    the test above runs it without the delay (``--set
    scenario.station.plant.actuation_delay_steps=0`` on the command line), and c1 lowers
    K_s about the tool axis for the same reason (docs/design/model_reaching.md)."""
    config = near_surface_config("case1", "impedance_classic")
    assert config.scenario.station.plant.actuation_delay_steps == 1
    log, _ = run_simulation(config)
    assert np.max(np.abs(log["v"][:, 6])) > panda.V_MAX[6]
