"""RobustModelReachingController (eqs. 20, 26, 27, 30, Theorem 2): structure, one step against a
hand computation, safety limits, free-space closed loop on the exact model."""

import numpy as np
import pytest
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from mfi_drake.control.compensator import DynamicCompensator
from mfi_drake.control.model_reaching import (
    ModelReachingConfig,
    RobustModelReachingController,
    joint_speed_guard,
)
from mfi_drake.control.model_reaching.equations import (
    cancellation_mask,
    contact_nulling_step,
    force_admission,
    force_gain_at_force_control,
)
from mfi_drake.control.target_model import (
    TargetModelConfig,
    TargetModelScheduler,
    admitted_in_full_at,
)
from mfi_drake.control.unified import ConnectCompensatorLoop
from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda, panda_data

INPUTS = [("state", 14), ("x_r", 3), ("xd_r", 3), ("xdd_r", 3), ("F_r", 3), ("F_ext", 3),
          ("M_ext", 3), ("z", 6), ("z_dot", 6), ("in_contact", 1)]
OUTPUTS = [("tau", 7), ("e_pr", 6), ("s", 6), ("errors", 18)]
Q_TEST = panda.Q_HOME + np.array([0.05, -0.1, 0.08, 0.1, -0.05, 0.1, 0.2])
V_TEST = np.array([0.1, -0.2, 0.15, 0.1, -0.3, 0.2, 0.25])
ALL_AXES = np.ones(6)


@pytest.fixture(scope="module")
def exact_controller():
    config = ModelReachingConfig(controller_model="G", friction_compensation=True)
    return RobustModelReachingController(config)


def _jacobian(plant, context, frame):
    J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame, np.zeros(3),
                                          plant.world_frame(), plant.world_frame())
    return np.vstack([J[3:], J[:3]])


def _inputs(p_WT):
    rng = np.random.default_rng(7)
    return dict(state=np.concatenate([Q_TEST, V_TEST]), x_r=p_WT + [0.01, -0.02, 0.015],
                xd_r=[0.05, 0.0, -0.02], xdd_r=[0.3, 0.1, -0.2], F_r=[0.0, 0.0, 5.0],
                F_ext=[1.0, -2.0, 8.0], M_ext=[0.1, -0.05, 0.02], z=0.01 * rng.normal(size=6),
                z_dot=0.1 * rng.normal(size=6))


def _fix_all(controller, context, values):
    for name, value in values.items():
        controller.GetInputPort(name).FixValue(context, np.asarray(value, float))


def _at_test_pose(c, q=Q_TEST):
    """``(context, scratch, frame, inputs)``: a context of the law ``c``, its plant's context
    at ``q``, the tool-tip frame and the test inputs with ``x_r`` at the tip there (not yet
    fixed: the caller may change them before :func:`_fix_all`)."""
    context = c.CreateDefaultContext()
    scratch = c.plant.CreateDefaultContext()
    c.plant.SetPositions(scratch, q)
    frame = c.plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    return context, scratch, frame, _inputs(frame.CalcPoseInWorld(scratch).translation())


def _friction(v):
    """[G] Table I friction, written out from the published coefficients."""
    phi1, phi2, phi3 = (np.asarray(c) for c in (panda_data.FRICTION_PHI1,
                                                 panda_data.FRICTION_PHI2,
                                                 panda_data.FRICTION_PHI3))
    return phi1 / (1 + np.exp(-phi2 * (v + phi3))) - phi1 / (1 + np.exp(-phi2 * phi3))


def _damped_pinv(J, config):
    """``J^T (J J^T + lambda^2 I)^-1`` with lambda from the SVD's smallest singular value."""
    sigma_min = np.linalg.svd(J, compute_uv=False).min()
    ratio = min(sigma_min / config.sigma_threshold, 1.0)
    lam_sq = (1.0 - ratio ** 2) * config.lambda_damping ** 2
    return J.T @ np.linalg.inv(J @ J.T + lam_sq * np.eye(6)), lam_sq


def _expected_torque(config, inputs, bounds, P=ALL_AXES):
    """Eq. (30) by hand on Drake's plant of the controller's model: M from CalcMassMatrix, the
    Christoffel C from finite differences of M, J' from central differences of J, G from
    CalcGravityGeneralizedForces, J+ from the SVD, friction and the speed guard written out."""
    plant = panda.MakeControllerPlant(config.controller_model, config.mass_scale)
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    x = np.asarray(inputs["state"], float)
    q, v = x[:7], x[7:]
    plant.SetPositionsAndVelocities(context, x)
    X_WT = frame.CalcPoseInWorld(context)
    J = _jacobian(plant, context, frame)
    R_d = RollPitchYaw(np.pi, 0.0, config.tool_down_yaw).ToRotationMatrix()
    angle_axis = RotationMatrix(X_WT.rotation().matrix() @ R_d.matrix().T).ToAngleAxis()
    e_pr = np.concatenate([X_WT.translation() - inputs["x_r"],
                           angle_axis.angle() * angle_axis.axis()])
    e_pr_dot = J @ v - np.concatenate([inputs["xd_r"], np.zeros(3)])
    F1, F2, z = np.asarray(config.F1), np.asarray(config.F2), inputs["z"]
    s = e_pr_dot + F1 * e_pr + F2 * z
    xd_eq = np.concatenate([inputs["xd_r"], np.zeros(3)]) - F1 * e_pr - F2 * z
    xdd_eq = np.concatenate([inputs["xdd_r"], np.zeros(3)]) - F1 * e_pr_dot - F2 * inputs["z_dot"]
    J_pinv, _ = _damped_pinv(J, config)
    qd_eq = J_pinv @ xd_eq

    h = 1e-6
    J_plus, J_minus = [], []
    for sign, store in ((1, J_plus), (-1, J_minus)):
        plant.SetPositions(context, q + sign * h * v)
        store.append(_jacobian(plant, context, frame))
    Jdot = (J_plus[0] - J_minus[0]) / (2 * h)
    qdd_eq = J_pinv @ (xdd_eq - Jdot @ (qd_eq if config.jdot_correction else v))

    dM = np.zeros((7, 7, 7))  # dM[:, :, k] = dM/dq_k
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = 1e-6
        plant.SetPositions(context, q + dq)
        M_plus = plant.CalcMassMatrix(context)
        plant.SetPositions(context, q - dq)
        dM[:, :, k] = (M_plus - plant.CalcMassMatrix(context)) / 2e-6
    Gamma = 0.5 * (dM + dM.transpose(0, 2, 1) - dM.transpose(2, 1, 0))  # Gamma[i, j, k]
    C = np.einsum("ijk,k->ij", Gamma, v)
    plant.SetPositionsAndVelocities(context, x)
    np.testing.assert_allclose(C @ v, plant.CalcBiasTerm(context), atol=1e-7)  # Christoffel
    M = plant.CalcMassMatrix(context)
    G = -plant.CalcGravityGeneralizedForces(context)

    W = np.asarray(config.robust_axis_scale)          # |y|_W = |S y|, W = S^2
    d = min(config.d_max or np.inf, bounds["delta_MO"] * np.linalg.norm(np.sqrt(W) * xdd_eq)
            + bounds["delta_CO"] * np.linalg.norm(np.sqrt(W) * xd_eq) + bounds["delta_GO"]
            + bounds["delta_F"] + config.epsilon)
    phi = max(config.boundary_layer, d / config.layer_gain_max if config.layer_gain_max else 0.0)
    norm_s = max(np.linalg.norm(np.sqrt(W) * s), phi)
    sat = s / norm_s if norm_s > 0 else np.zeros(6)
    F6 = np.concatenate([inputs["F_ext"], inputs["M_ext"]])
    tau = (M @ qdd_eq + C @ qd_eq + G - J.T @ (P * F6 + np.asarray(config.K_s) * s
                                               + d * W * sat))
    if config.friction_compensation:
        tau += _friction(v)
    tau_0 = -np.asarray(config.K_null) * (q - np.asarray(config.q_null)) \
        - np.asarray(config.D_null) * v
    tau += (np.eye(7) - J.T @ J_pinv.T) @ tau_0
    if config.joint_speed_limit > 0:
        limit = config.joint_speed_limit * panda.V_MAX
        tau -= np.asarray(config.joint_speed_damping) * (v - np.clip(v, -limit, limit))
    return tau, e_pr, e_pr_dot, s


def test_structure(exact_controller):
    c = exact_controller
    assert [(c.get_input_port(i).get_name(), c.get_input_port(i).size())
            for i in range(c.num_input_ports())] == INPUTS
    assert [(c.get_output_port(i).get_name(), c.get_output_port(i).size())
            for i in range(c.num_output_ports())] == OUTPUTS
    context = c.CreateDefaultContext()
    assert [context.get_discrete_state(i).size()
            for i in range(context.num_discrete_state_groups())] == [7, 1, 9, 3]
    assert c.GetUniquePeriodicDiscreteUpdateAttribute().period_sec() == 0.001

    def feeds(inp, out):
        return c.HasDirectFeedthrough(c.GetInputPort(inp).get_index(),
                                      c.GetOutputPort(out).get_index())

    for out in ("e_pr", "s"):
        assert not feeds("z_dot", out)  # no algebraic loop through the compensator
    assert not feeds("z", "e_pr")
    assert feeds("state", "e_pr") and feeds("x_r", "e_pr") and not feeds("F_ext", "e_pr")
    assert feeds("z", "s")
    for inp in ("state", "x_r", "xd_r", "F_ext", "F_r", "M_ext"):
        assert feeds(inp, "errors")
    assert not feeds("z", "errors") and not feeds("z_dot", "errors")
    for name, _ in INPUTS:
        assert not feeds(name, "tau")


def test_one_step_matches_eq30_by_hand(exact_controller):
    c = exact_controller
    context = c.CreateDefaultContext()
    plant = c.plant
    scratch = plant.CreateDefaultContext()
    plant.SetPositions(scratch, Q_TEST)
    p_WT = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(scratch).translation()
    inputs = _inputs(p_WT)
    _fix_all(c, context, inputs)
    tau, e_pr, e_pr_dot, s = _expected_torque(c._config, inputs, c.model_error_bounds)
    np.testing.assert_allclose(c.GetOutputPort("e_pr").Eval(context), e_pr, atol=1e-12)
    np.testing.assert_allclose(c.GetOutputPort("s").Eval(context), s, atol=1e-12)
    errors = c.GetOutputPort("errors").Eval(context)  # the compensator's feed: e_pr, e_pr', e_fr
    np.testing.assert_array_equal(errors[:6], c.GetOutputPort("e_pr").Eval(context))
    np.testing.assert_allclose(errors[6:12], e_pr_dot, atol=1e-12)
    np.testing.assert_allclose(errors[12:], [1.0, -2.0, 3.0, 0.1, -0.05, 0.02], atol=1e-15)
    np.testing.assert_allclose(c.compute_torque(context), tau, atol=1e-5)
    # Through the discrete update, from a previous torque within one rate step.
    context.SetDiscreteState(0, tau + 0.4)
    updated = c.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    np.testing.assert_allclose(updated, tau, atol=1e-5)
    assert np.abs(tau).max() > 1.0  # a non-trivial torque


def test_torque_rate_and_magnitude_limits(exact_controller):
    c = exact_controller
    context = c.CreateDefaultContext()
    inputs = _inputs(np.zeros(3))
    inputs["F_ext"] = [3e4, -2e4, 5e4]  # demands torques far beyond the limits
    inputs["M_ext"] = [2e3, -1e3, 3e3]
    _fix_all(c, context, inputs)
    raw = c.compute_torque(context)
    assert np.all(np.abs(raw) > panda.TAU_MAX)
    context.SetDiscreteState(0, np.zeros(7))
    updated = c.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    np.testing.assert_allclose(np.abs(updated), 1000.0 * 0.001)  # 1 N m per 1 ms step
    near_limit = np.sign(raw) * (panda.TAU_MAX - 0.3)
    context.SetDiscreteState(0, near_limit)
    updated = c.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    np.testing.assert_allclose(updated, np.sign(raw) * panda.TAU_MAX)


@pytest.mark.parametrize("port", ["F_ext", "state", "z_dot"])
def test_nan_input_holds_previous_torque(exact_controller, port):
    c = exact_controller
    context = c.CreateDefaultContext()
    inputs = _inputs(np.zeros(3))
    inputs[port] = np.full(len(inputs[port]), np.nan)
    _fix_all(c, context, inputs)
    previous = np.linspace(-3.0, 3.0, 7)
    context.SetDiscreteState(0, previous)
    update = c.EvalUniquePeriodicDiscreteUpdate(context)
    np.testing.assert_array_equal(update.get_vector(0).get_value(), previous)
    assert update.get_vector(1).GetAtIndex(0) == 1.0  # counted


@pytest.mark.parametrize("field, value, match", [
    ("K_s", [15, 15, 15, 15, 15, -1], "positive semi-definite"),
    ("F2", [10, 10, 0, 10, 10, 10], "non-singular"),
    ("controller_model", "X", "one of"),
    ("boundary_layer", -0.1, ">= 0"),
    ("tau_max", [100, 87, 87, 87, 12, 12, 12], "must not exceed"),
    ("q_null", [0.0] * 7, "joint limits"),
    ("orientation_reference", "up", "tool_down"),
    ("external_force", "tangential", "one of"),
    ("tau_rate_max", 0.0, "> 0"),
    ("force_admission_time", 0.0, "> 0"),
    ("contact_nulling_rate", -1.0, ">= 0"),
    ("contact_nulling_rate", 1000.0, "below 1 / period"),
])
def test_bad_config(field, value, match):
    with pytest.raises(ConfigError, match=match) as info:
        ModelReachingConfig(**{field: value}).validate("model_reaching")
    assert info.value.field == f"model_reaching.{field}"


# -- closed loop: free space, the exact model ---------------------------------------------------
def _simulate(config, x_offset, v0, duration=1.0):
    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(time_step=0.001))
    panda.AddPanda(plant, "G")
    plant.Finalize()
    controller = builder.AddSystem(RobustModelReachingController(config))
    compensator = builder.AddSystem(DynamicCompensator())
    scheduler = builder.AddSystem(TargetModelScheduler())
    scratch = plant.CreateDefaultContext()
    plant.SetPositions(scratch, panda.Q_HOME)
    x0 = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(scratch).translation()

    def constant(value, port):
        source = builder.AddSystem(ConstantVectorSource(np.asarray(value, float)))
        builder.Connect(source.get_output_port(), port)

    builder.Connect(plant.get_state_output_port(), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("tau"), plant.get_actuation_input_port())
    constant(x0 + x_offset, controller.GetInputPort("x_r"))
    for name in ("xd_r", "xdd_r", "F_r", "F_ext", "M_ext"):
        constant(np.zeros(3), controller.GetInputPort(name))
    ConnectCompensatorLoop(builder, controller, compensator, scheduler)
    constant(np.zeros(3), scheduler.GetInputPort("Ke_hat"))
    constant([0.0], scheduler.GetInputPort("in_contact"))
    loggers = {}
    for name, port in (("x", plant.get_state_output_port()), ("s", controller.GetOutputPort("s")),
                       ("e_pr", controller.GetOutputPort("e_pr")),
                       ("tau", controller.GetOutputPort("tau"))):
        loggers[name] = builder.AddSystem(VectorLogSink(port.size(), 0.001))
        builder.Connect(port, loggers[name].get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, panda.Q_HOME)
    plant.SetVelocities(plant_context, v0)
    simulator.AdvanceTo(duration)
    logs = {name: logger.FindLog(context) for name, logger in loggers.items()}
    assert controller.nonfinite_count(controller.GetMyContextFromRoot(context)) == 0
    return {name: log.data() for name, log in logs.items()}, logs["x"].sample_times()


@pytest.mark.slow
def test_free_space_step_follows_target_model():
    """A 2 cm + 2 cm step of x_r from rest: the tool follows the critically damped target model
    (M_d = 1 kg, K_d = 300 N/m, D_d = 2 sqrt(300) N s/m) and ends within 1 mm. The fixed
    bounds of (27) (d about 4 N): the measured ones are zero for the exact model, d = epsilon,
    and s ends at 3.7e-3 (inside the layer, held by the null-space coupling). With the fixed
    bounds (d 4.5 N, phi = d/50 = 0.09) s ends at 5.1e-4."""
    config = ModelReachingConfig(controller_model="G", bounds="fixed")
    offset = np.array([0.02, 0.0, -0.02])
    data, t = _simulate(config, offset, np.zeros(7))
    error = np.linalg.norm(data["e_pr"][:3], axis=0)
    omega = np.sqrt(300.0)
    model = np.linalg.norm(offset) * (1.0 + omega * t) * np.exp(-omega * t)
    assert np.max(np.abs(error - model)) < 0.1 * np.linalg.norm(offset)  # 2.8 mm
    assert error[-1] < 1e-3
    assert np.max(np.abs(data["e_pr"][3:, -1])) < 2e-3  # orientation held (rad)
    assert np.linalg.norm(data["s"][:, -1]) < 2e-3
    assert np.max(np.abs(data["tau"])) < panda.TAU_MAX.max()


@pytest.mark.slow
def test_free_space_reaching_obeys_theorem_2():
    """From a moving start (|s| ~ 1) V = 1/2 s^T M_O s decays within eq. (29) wherever the law
    acts unclipped (the torque-rate limit binds for the first ~20 ms) outside the boundary layer,
    and s reaches ~0 (the fixed bounds, d about 4 N: with the measured ones, zero for the exact
    model, d = epsilon and s ends at 7.7e-3 inside the layer). A fixed narrow layer (phi = 0.02
    on |s|_W; by default it widens with d) so that (29) is exercised outside it over many
    samples."""
    config = ModelReachingConfig(controller_model="G", bounds="fixed", boundary_layer=0.02,
                                 layer_gain_max=0.0)
    v0 = np.array([0.3, -0.2, 0.3, 0.3, -0.3, 0.3, 0.4])
    data, t = _simulate(config, np.zeros(3), v0)
    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    s = data["s"]
    V = np.empty(s.shape[1])
    k_r2 = 0.0
    W = np.asarray(config.robust_axis_scale)  # Theorem 2 in the weighted coordinates s_w = S s
    S_inv = 1.0 / np.sqrt(W)
    for k in range(s.shape[1]):
        plant.SetPositions(context, data["x"][:7, k])
        J = _jacobian(plant, context, frame)
        M_O = np.linalg.inv(J @ np.linalg.solve(plant.CalcMassMatrix(context), J.T))
        k_r2 = max(k_r2, float(np.linalg.eigvalsh(M_O * np.outer(S_inv, S_inv)).max()))
        V[k] = 0.5 * s[:, k] @ M_O @ s[:, k]
    assert np.linalg.norm(s[:, 0]) > 0.5
    assert np.linalg.norm(s[:, -1]) < 2e-3

    rate_limited = np.max(np.abs(np.diff(data["tau"], axis=1)), axis=0) >= 1.0 - 1e-9
    k0 = int(np.nonzero(rate_limited)[0].max()) + 2  # first sample the law acts unclipped
    assert t[k0] < 0.05
    lam = float(np.min(np.asarray(config.K_s) / W))
    eps = config.epsilon
    a, b = 2.0 * lam / k_r2, eps * np.sqrt(2.0 / k_r2)
    outside = np.linalg.norm(np.sqrt(W)[:, None] * s, axis=0) > config.boundary_layer
    window = 10
    checked = 0
    for k in range(k0, s.shape[1] - window):
        if not np.all(outside[k:k + window + 1]):
            continue
        # Comparison solution of (29): sqrt(V)' <= -a/2 sqrt(V) - b / 2.
        W0, dt = np.sqrt(V[k]), t[k + window] - t[k]
        W_bound = (W0 + b / a) * np.exp(-a * dt / 2.0) - b / a
        assert np.sqrt(V[k + window]) <= W_bound * (1.0 + 1e-6)
        assert np.all(np.diff(V[k:k + window + 1]) <= 0.0)
        checked += 1
    assert checked > 200
    assert V[-1] < 1e-6 * V[k0]


@pytest.mark.slow
def test_estimated_model_still_reaches_the_target():
    """The default controller model ("RL" inertials, tens of percent off the simulated "G"
    robot): the bounded model error (7) is absorbed by K_s, the robust term and the
    compensator state, and the tool still ends within 1 mm of x_r."""
    config = ModelReachingConfig()
    assert config.controller_model == "RL"
    data, _ = _simulate(config, np.array([0.02, 0.0, -0.02]), np.zeros(7))
    assert np.linalg.norm(data["e_pr"][:3, -1]) < 1e-3
    assert np.max(np.abs(data["e_pr"][3:, -1])) < 5e-3
    assert np.max(np.abs(np.diff(data["tau"][:, -100:], axis=1))) < 0.05  # no chattering


def test_initialization_latches_initial_orientation_and_gravity_torque():
    config = ModelReachingConfig(controller_model="G", orientation_reference="initial")
    controller = RobustModelReachingController(config)
    context = controller.CreateDefaultContext()
    inputs = _inputs(np.zeros(3))
    _fix_all(controller, context, inputs)
    controller.ExecuteInitializationEvents(context)
    plant = controller.plant
    scratch = plant.CreateDefaultContext()
    plant.SetPositions(scratch, Q_TEST)
    R = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(scratch).rotation().matrix()
    np.testing.assert_allclose(context.get_discrete_state(2).get_value(), R.reshape(-1))
    np.testing.assert_allclose(context.get_discrete_state(0).get_value(),
                               -plant.CalcGravityGeneralizedForces(scratch), atol=1e-12)
    np.testing.assert_allclose(controller.GetOutputPort("e_pr").Eval(context)[3:], 0.0,
                               atol=1e-7)


def test_constructor_q0_and_rpy_d():
    rpy_d = [np.pi, 0.0, 0.3]
    controller = RobustModelReachingController(ModelReachingConfig(controller_model="G"),
                                               q0=panda.Q_HOME, rpy_d=rpy_d)
    context = controller.CreateDefaultContext()
    np.testing.assert_allclose(
        context.get_discrete_state(2).get_value(),
        RollPitchYaw(rpy_d).ToRotationMatrix().matrix().reshape(-1))
    plant = controller.plant
    scratch = plant.CreateDefaultContext()
    plant.SetPositions(scratch, panda.Q_HOME)
    np.testing.assert_allclose(context.get_discrete_state(0).get_value(),
                               -plant.CalcGravityGeneralizedForces(scratch), atol=1e-12)
    with pytest.raises(ConfigError) as info:
        RobustModelReachingController(ModelReachingConfig(), rpy_d=[0.0, 0.0])
    assert info.value.field == "model_reaching.rpy_d"


def test_joint_speed_guard_acts_only_on_the_excess():
    limit = np.full(7, 1.0)
    damping = np.full(7, 10.0)
    tau = np.full(7, 2.0)
    joint_speed_guard(np.full(7, 0.9), limit, damping, tau)
    np.testing.assert_array_equal(tau, 2.0)
    v = np.array([1.5, -2.0, 0.0, 1.0, -1.0, 0.2, 3.0])
    tau = np.zeros(7)
    joint_speed_guard.py_func(v, limit, damping, tau)
    np.testing.assert_allclose(tau, [-5.0, 10.0, 0.0, 0.0, 0.0, 0.0, -20.0])


NEAR_SINGULAR = np.array([0.226, -0.202, 2.498, -0.07, 1.344, 2.299, -2.733])  # sigma_min 0.029
CASES = {  # name: (config overrides, q, v)
    "default": ({}, Q_TEST, V_TEST),
    "exact model, friction": ({"controller_model": "G", "friction_compensation": True},
                              Q_TEST, V_TEST),
    "J' q' (no correction)": ({"jdot_correction": False}, Q_TEST, V_TEST),
    "speed guard active": ({"joint_speed_limit": 0.05}, Q_TEST, 3.0 * V_TEST),
    "pure sign law": ({"boundary_layer": 0.0, "layer_gain_max": 0.0}, Q_TEST, V_TEST),
    "fixed layer": ({"layer_gain_max": 0.0}, Q_TEST, V_TEST),
    "heavier model": ({"mass_scale": 1.3, "bounds": "fixed"}, Q_TEST, V_TEST),
    "near-singular (damped J+)": ({}, NEAR_SINGULAR, V_TEST),
}


@pytest.mark.parametrize("case", list(CASES))
def test_torque_law_against_drake_by_hand(case):
    """(30) in each reading against the hand computation on Drake's plant (M, C from M's
    finite differences, G, J and J' by central differences, J+ from the SVD): 1e-5 of the
    torque's scale, the finite differences' error."""
    overrides, q, v = CASES[case]
    config = ModelReachingConfig(**overrides)
    c = RobustModelReachingController(config)
    context, scratch, frame, inputs = _at_test_pose(c, q)
    inputs["state"] = np.concatenate([q, v])
    _fix_all(c, context, inputs)
    expected, e_pr, _, s = _expected_torque(config, inputs, c.model_error_bounds)
    np.testing.assert_allclose(c.GetOutputPort("e_pr").Eval(context), e_pr, atol=1e-12)
    np.testing.assert_allclose(c.GetOutputPort("s").Eval(context), s, atol=1e-12)
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(c.compute_torque(context), expected, rtol=0, atol=1e-5 * scale)
    if case == "near-singular (damped J+)":
        assert _damped_pinv(_jacobian(c.plant, scratch, frame), config)[1] > 0.0
    if case == "speed guard active":
        assert np.any(np.abs(v) > 0.05 * panda.V_MAX)


def test_a_model_that_is_not_a_serial_chain_with_the_tool_frame_is_refused():
    from pydrake.multibody.tree import RevoluteJoint, SpatialInertia

    plant = MultibodyPlant(time_step=0.0)
    parent = plant.world_body()
    for i in range(7):  # seven revolute joints, no tool_tip frame
        body = plant.AddRigidBody(f"link{i}", SpatialInertia.SolidBoxWithMass(1, .1, .1, .1))
        plant.AddJoint(RevoluteJoint(f"joint{i}", parent.body_frame(), body.body_frame(),
                                     [0.0, 0.0, 1.0]))
        parent = body
    plant.Finalize()
    with pytest.raises(ConfigError, match="serial chain of revolute joints") as info:
        RobustModelReachingController(ModelReachingConfig(bounds="fixed"), plant=plant)
    assert info.value.field == "model_reaching.plant"


CASE1_AXES = [False, False, True, False, False, False]  # K_f != 0: z (case1, case2)
CANCELLATION_CASES = {  # name: (external_force, force_axes, the expected diagonal P)
    "case1: z": ("force_axes", CASE1_AXES, [0, 0, 1, 0, 0, 0]),
    "incline: y, z": ("force_axes", [False, True, True, False, False, False],
                      [0, 1, 1, 0, 0, 0]),
    "the paper's law": ("all", CASE1_AXES, [1, 1, 1, 1, 1, 1]),
    "no target model given": ("force_axes", None, [1, 1, 1, 1, 1, 1]),
}


@pytest.mark.parametrize("case", list(CANCELLATION_CASES))
def test_the_law_cancels_the_measured_force_only_along_the_force_axes(case):
    """(25)/(30) with the cancellation mask P (equations, "External force"). Nothing else in
    the law reads F_ext or M_ext, so ``tau(F) - tau(0) = -J^T P [F_ext; M_ext]`` exactly, J
    from Drake's plant; the compiled kernel equals the plant reference with the same P."""
    mode, axes, P = CANCELLATION_CASES[case]
    c = RobustModelReachingController(ModelReachingConfig(external_force=mode), force_axes=axes)
    np.testing.assert_array_equal(c.cancelled_axes, P)
    context, scratch, frame, inputs = _at_test_pose(c)
    _fix_all(c, context, inputs)
    tau = c.compute_torque(context)
    expected = _expected_torque(c._config, inputs, c.model_error_bounds, np.asarray(P, float))[0]
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-5 * np.abs(expected).max())
    for name in ("F_ext", "M_ext"):
        c.GetInputPort(name).FixValue(context, np.zeros(3))
    J = _jacobian(c.plant, scratch, frame)
    F6 = np.concatenate([inputs["F_ext"], inputs["M_ext"]])
    np.testing.assert_allclose(tau - c.compute_torque(context), -J.T @ (np.asarray(P) * F6),
                               rtol=0.0, atol=1e-9)


def test_force_admission_is_the_fraction_of_the_force_gain_reached():
    """Closed form: w_i = K_f,i(t) / K_f,i^force clipped to [0, 1], 0 on a pure motion axis;
    K_f^force is the contact K_f where set, else the free-space one (c3's fixed model)."""
    Kf_force = force_gain_at_force_control([0, 0, 0, 0, 0, 0], [0, 0, -0.5, 0, 0, 0])
    np.testing.assert_array_equal(Kf_force, [0, 0, -0.5, 0, 0, 0])
    np.testing.assert_array_equal(
        force_gain_at_force_control([0, 0, -0.5, 0, 0, 0], [0, 0, -0.5, 0, 0, 0]), Kf_force)
    for Kf_z, w in ((0.0, 0.0), (-0.125, 0.25), (-0.5, 1.0), (-0.7, 1.0), (0.1, 0.0)):
        np.testing.assert_allclose(force_admission([-1, 0, Kf_z, 0, 0, 0], Kf_force),
                                   [0, 0, w, 0, 0, 0], rtol=0, atol=1e-15)


def test_force_admitted_over_a_time_is_full_at_the_switchs_progress_then():
    """Closed form: admitted over ``tau`` of a switch of duration T, the force is in full once
    the smoothstep progress reaches ``h(tau / T) = 3 (tau/T)^2 - 2 (tau/T)^3``; below that
    ``w = progress / h(tau / T)``. A time at or beyond T is in step with the switch. A K_d
    increase the rate limit stretches stretches T, and so the time."""
    tm = TargetModelConfig()
    full = admitted_in_full_at(0.04, tm)
    assert full == pytest.approx(3 * 0.04 ** 2 - 2 * 0.04 ** 3, rel=1e-12)
    assert admitted_in_full_at(1.0, tm) == admitted_in_full_at(5.0, tm) == 1.0
    with pytest.raises(ConfigError, match="> 0"):
        admitted_in_full_at(0.0, tm)
    Kf_force = [0, 0, -0.5, 0, 0, 0]
    for progress, w in ((0.0, 0.0), (0.5 * full, 0.5), (full, 1.0), (0.3, 1.0)):
        np.testing.assert_allclose(force_admission([0, 0, -0.5 * progress, 0, 0, 0], Kf_force,
                                                   full), [0, 0, w, 0, 0, 0], atol=1e-12)
    slow = TargetModelConfig(Kd_contact=[300, 300, 600, 0.5, 0.5, 0.5],
                             Kd_rate_max=[150.0] * 6)   # T = 1.5 * 300 / 150 = 3 s
    assert admitted_in_full_at(0.04, slow) == pytest.approx(3 * (0.04 / 3) ** 2
                                                            - 2 * (0.04 / 3) ** 3, rel=1e-12)
    with pytest.raises(ConfigError, match=r"\(0, 1\]") as info:
        RobustModelReachingController(ModelReachingConfig(), Kf_force=Kf_force,
                                      admitted_in_full=0.0)
    assert info.value.field == "model_reaching.admitted_in_full"


@pytest.mark.parametrize("Kf_z, full", [(0.0, 1.0), (-0.2, 1.0), (-0.5, 1.0), (-0.001, 0.01),
                                        (-0.2, 0.01)])
def test_the_law_cancels_the_force_in_step_with_the_target_models_force_gain(Kf_z, full):
    """With the target model's K_f as input, (30)'s cancellation is w P [F_ext; M_ext]:
    tau(F) - tau(0) = -J^T (w P F) exactly (J from Drake's plant), w = K_f,z / -0.5 on z,
    over ``full`` and at most 1 when the force is admitted in full early in the switch."""
    axes = [False, False, True, False, False, False]
    c = RobustModelReachingController(ModelReachingConfig(), force_axes=axes,
                                      Kf_force=[0, 0, -0.5, 0, 0, 0], admitted_in_full=full)
    context, scratch, frame, inputs = _at_test_pose(c)
    inputs["Kf"] = [0.0, 0.0, Kf_z, 0.0, 0.0, 0.0]
    _fix_all(c, context, inputs)
    tau = c.compute_torque(context)
    for name in ("F_ext", "M_ext"):
        c.GetInputPort(name).FixValue(context, np.zeros(3))
    J = _jacobian(c.plant, scratch, frame)
    F6 = np.concatenate([inputs["F_ext"], inputs["M_ext"]])
    w = min(Kf_z / -0.5 / full, 1.0)
    np.testing.assert_allclose(tau - c.compute_torque(context),
                               -J.T @ (w * np.asarray(axes, float) * F6), rtol=0.0, atol=1e-9)


def test_contact_nulling_step_integrates_the_uncancelled_force_in_contact_only():
    """Closed form, one period T: on an uncancelled axis in contact F_null -= rate T F_ext;
    out of contact F_null *= 1 - rate T; on a cancelled axis F_null = 0; a non-finite sample
    (a dropout) changes nothing. Held against a constant force the sum is rate T k F."""
    cancel = np.array([0.0, 0.0, 1.0])
    F_null = np.array([0.5, -0.25, 0.3])
    contact_nulling_step(F_null, np.array([2.0, -1.0, 7.0]), cancel, 2.0, 0.001, True)
    np.testing.assert_allclose(F_null, [0.5 - 0.004, -0.25 + 0.002, 0.0], rtol=0, atol=1e-15)
    before = F_null.copy()
    contact_nulling_step(F_null, np.array([np.nan, 0.0, 0.0]), cancel, 2.0, 0.001, True)
    np.testing.assert_array_equal(F_null, before)
    contact_nulling_step(F_null, np.array([9.0, 9.0, 9.0]), cancel, 2.0, 0.001, False)
    np.testing.assert_allclose(F_null, before * (1 - 0.002), rtol=0, atol=1e-15)
    F_null[:] = 0.0
    for _ in range(100):
        contact_nulling_step(F_null, np.array([1.0, 0.0, 0.0]), cancel, 2.0, 0.001, True)
    assert F_null[0] == pytest.approx(-0.2, rel=1e-12)


def test_the_law_takes_the_nulled_push_back_on_the_uncancelled_axes():
    """The nulled push enters (30) on the axes P leaves out: tau(F_null) - tau(0) =
    -J^T ((I - P) [F_null; 0]) exactly (J from Drake's plant); on P's axes it enters nothing.
    The state starts at 0 and the update moves it only with ``in_contact`` connected and
    above 0.5."""
    axes = [False, False, True, False, False, False]
    c = RobustModelReachingController(ModelReachingConfig(), force_axes=axes)
    context, scratch, frame, inputs = _at_test_pose(c)
    _fix_all(c, context, inputs)
    np.testing.assert_array_equal(c.nulled_force(context), np.zeros(3))
    tau0 = c.compute_torque(context)
    F_null = np.array([0.7, -0.4, 5.0])
    context.SetDiscreteState(3, F_null)
    J = _jacobian(c.plant, scratch, frame)
    expected = -J.T @ np.concatenate([F_null * [1.0, 1.0, 0.0], np.zeros(3)])
    np.testing.assert_allclose(c.compute_torque(context) - tau0, expected, rtol=0, atol=1e-9)
    context.SetDiscreteState(3, np.zeros(3))
    updated = c.EvalUniquePeriodicDiscreteUpdate(context).get_vector(3).get_value()
    np.testing.assert_array_equal(updated, np.zeros(3))
    c.GetInputPort("in_contact").FixValue(context, [1.0])
    updated = c.EvalUniquePeriodicDiscreteUpdate(context).get_vector(3).get_value()
    F = np.asarray(inputs["F_ext"], float)
    np.testing.assert_allclose(updated, -2.0 * 0.001 * F * [1.0, 1.0, 0.0], rtol=0, atol=1e-15)


def test_cancellation_mask_rejects_a_wrong_size():
    with pytest.raises(ValueError, match="6 entries"):
        cancellation_mask("force_axes", [True, False, True])
    np.testing.assert_array_equal(cancellation_mask("all", [False] * 6), np.ones(6))


def test_orientation_error_near_pi_is_drakes_axis_angle():
    """Within 1e-3 rad of a half turn (the quaternion branch) e_pr[3:] is Drake's axis-angle
    vector of R R_d^T, with |e_pr[3:]| ~ pi."""
    plant = panda.MakeControllerPlant("RL")
    scratch = plant.CreateDefaultContext()
    plant.SetPositions(scratch, Q_TEST)
    X_WT = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(scratch)
    R = X_WT.rotation().matrix()
    flip = RotationMatrix.MakeXRotation(np.pi - 2e-4).matrix()
    R_d = flip.T @ R  # R R_d^T = R R^T flip = flip: a rotation of pi - 2e-4 about x
    c = RobustModelReachingController(rpy_d=RollPitchYaw(RotationMatrix(R_d)).vector())
    context = c.CreateDefaultContext()
    inputs = _inputs(X_WT.translation())
    _fix_all(c, context, inputs)
    e_pr = c.GetOutputPort("e_pr").Eval(context)
    R_d_state = context.get_discrete_state(2).get_value().reshape(3, 3)
    drake = RotationMatrix(R @ R_d_state.T).ToAngleAxis()
    np.testing.assert_allclose(e_pr[3:], drake.angle() * drake.axis(), atol=1e-12)
    assert abs(np.linalg.norm(e_pr[3:]) - (np.pi - 2e-4)) < 1e-9


# -- the measured model-error bounds of (27) ---------------------------------------------------
def test_measured_bounds_vanish_for_the_exact_model_and_grow_with_the_error():
    from mfi_drake.control.model_reaching.bounds import measure_model_error_bounds

    names = ("delta_MO", "delta_CO", "delta_GO", "delta_F")
    exact = measure_model_error_bounds("G", 1.0, False, "G", False, Q_TEST, samples=8)
    assert all(exact[n] < 1e-9 for n in names)
    rl = measure_model_error_bounds("RL", 1.0, False, "G", False, Q_TEST, samples=8)
    heavy = measure_model_error_bounds("G", 1.5, False, "G", False, Q_TEST, samples=8)
    friction = measure_model_error_bounds("G", 1.0, False, "G", True, Q_TEST, samples=8)
    assert rl["delta_GO"] > 0.5 and rl["delta_MO"] > 0.05       # RL is tens of % off G
    assert heavy["delta_GO"] > 5.0 * rl["delta_GO"]              # +50 % on every link
    assert friction["delta_F"] > 1.0 and friction["delta_GO"] < 1e-9
    # Against the direct definition at one sample: |Jbar^T dG| with Jbar^T = Lambda J M^-1.
    one = measure_model_error_bounds("G", 1.5, False, "G", False, Q_TEST, samples=1)
    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, Q_TEST)
    J = _jacobian(plant, context, plant.GetFrameByName(panda.TOOL_TIP_FRAME))
    M = plant.CalcMassMatrix(context)
    Jbar_T = np.linalg.inv(J @ np.linalg.solve(M, J.T)) @ J @ np.linalg.inv(M)
    dG = -0.5 * plant.CalcGravityGeneralizedForces(context)     # (1.5 - 1) G
    assert one["delta_GO"] == pytest.approx(np.linalg.norm(Jbar_T @ dG), rel=1e-9)


def test_the_controller_reports_its_bounds_and_fixed_ones_are_the_config():
    fixed = RobustModelReachingController(ModelReachingConfig(bounds="fixed", delta_GO=7.0))
    assert fixed.model_error_bounds["delta_GO"] == 7.0
    assert fixed.model_error_bounds["source"] == "fixed"
    measured = RobustModelReachingController(ModelReachingConfig(bounds_samples=4))
    report = measured.run_metrics(measured.CreateDefaultContext())["model_error_bounds"]
    assert report["source"] == "measured" and report["controller_model"] == "RL"
    assert report["delta_GO"] > 0.5


def test_measured_bounds_skip_near_singular_configurations():
    """Near a singularity Lambda and J+ are unbounded: those samples are skipped and counted;
    with none left the controller falls back to the fixed numbers and says so."""
    from mfi_drake.control.model_reaching.bounds import measure_model_error_bounds

    stretched = [0.0, 1.0, 0.0, -0.3, 0.0, 1.3, np.pi / 4]       # sigma_min(J) = 0.024
    kept = measure_model_error_bounds("RL", 1.0, False, "G", False, stretched, samples=48)
    assert 0 < kept["samples_near_singular"] < 48
    assert kept["delta_GO"] < 50.0                                 # not the 710 N of q0 itself
    upright = [0.0, 0.0, 0.0, -0.3, 0.0, 1.3, np.pi / 4]
    controller = RobustModelReachingController(ModelReachingConfig(bounds_samples=8),
                                               q0=upright)
    assert controller.model_error_bounds["source"].startswith("fixed: every sampled")
    assert controller.model_error_bounds["delta_GO"] == ModelReachingConfig().delta_GO
