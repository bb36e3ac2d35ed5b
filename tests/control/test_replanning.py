"""Tests of mfi_drake.control.replanner, the MPC replanner of (15)-(16): structure, each
equation in one step against a closed form written here (the double integration of the plan,
the normal equations and the KKT conditions of (15) with (16) substituted, the force model
(16)), and the system in short runs."""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from mfi_drake.control.replanner import (
    ANCHOR_VELOCITY_CHOICES,
    BOUNDS,
    PROBLEM,
    ReplannerConfig,
    TrajectoryReplanner,
)
from mfi_drake.control.replanner.equations import (
    anchor_velocity,
    empty_coefficients,
    force_bound,
    held_plan,
    horizon_matrices,
    pack_problem,
    position_weights,
    program_coefficients,
    unilateral_push_sign,
    warm_start,
)
from mfi_drake.control.trajectories import (
    DesiredTrajectory,
    ForceProfileConfig,
    ForceStep,
    PointToPointConfig,
)
from mfi_drake.errors import ConfigError

WIDE = dict(xd_min=[-10.0] * 3, xd_max=[10.0] * 3, xdd_min=[-1e4] * 3, xdd_max=[1e4] * 3,
            F_min=[-1e5] * 3, F_max=[1e5] * 3)
FREE = dict(Ke=np.zeros(3), De=np.full(3, 0.001), xe=np.zeros(3))  # the paper's prior
# z in contact with a floor at 0.275 m (5 mm deep), x and y free.
CONTACT = dict(Ke=np.array([0.0, 0.0, 5000.0]), De=np.array([0.001, 0.001, 20.0]),
               xe=np.array([0.0, 0.0, 0.275]))
R_PAPER = 1.0 / 2000.0**2


@pytest.fixture(scope="module")
def trajectory():
    """Down 0.1 m in z at 0.1 m/s, 2 m/s^2; F_d,z = 5 N from t = 0."""
    return DesiredTrajectory(
        PointToPointConfig(waypoints=[[0.5, 0.0, 0.3], [0.5, 0.0, 0.2]], v_max=[0.1],
                           a_max=[2.0]),
        ForceProfileConfig(z=[ForceStep(0.0, 5.0)]))


def _fix_inputs(system, context, x, v, Ke, De, xe):
    for name, value in (("tool_position", x), ("tool_velocity", v), ("Ke_hat", Ke),
                        ("De_hat", De), ("xe_hat", xe)):
        system.GetInputPort(name).FixValue(context, np.asarray(value, dtype=float))


def _replan_once(system, t, x, v, env, context=None):
    context = context if context is not None else system.CreateDefaultContext()
    context.SetTime(t)
    _fix_inputs(system, context, x, v, env["Ke"], env["De"], env["xe"])
    system.ExecuteForcedEvents(context, publish=False)
    return context


def _reference(system, context, t):
    context.SetTime(t)
    return list(system.GetOutputPort("reference").Eval(context).copy().reshape(4, 3))


def test_structure(trajectory):
    system = TrajectoryReplanner(ReplannerConfig(), trajectory)
    inputs = [system.get_input_port(i) for i in range(system.num_input_ports())]
    outputs = [system.get_output_port(i) for i in range(system.num_output_ports())]
    assert [p.get_name() for p in inputs] == [
        "tool_position", "tool_velocity", "Ke_hat", "De_hat", "xe_hat", "push_sign",
        "Kd", "Kf", "in_contact"]
    assert [p.get_name() for p in outputs] == ["reference"]  # [x_r; x_r'; x_r''; F_r]
    assert outputs[0].size() == 12
    sizes = {"Kd": 6, "Kf": 6, "in_contact": 1}
    assert all(p.size() == sizes.get(p.get_name(), 3) for p in inputs)
    context = system.CreateDefaultContext()
    assert context.num_abstract_states() == 1
    # counts, pure force axes active, held motion axes and their tip offsets
    assert context.num_discrete_state_groups() == 3
    assert system.get_plan(context).kind == "desired"
    assert system.get_fallback_count(context) == 0
    assert not system.HasAnyDirectFeedthrough()  # outputs depend on time and the plan only
    assert system.config.period == 0.005 and system.config.num_intervals == 10


def _replanner_in_diagram(trajectory, config, measured):
    builder = DiagramBuilder()
    system = builder.AddSystem(TrajectoryReplanner(config, trajectory))
    for name, value in (("tool_position", measured), ("tool_velocity", np.zeros(3)),
                        ("Ke_hat", FREE["Ke"]), ("De_hat", FREE["De"]), ("xe_hat", FREE["xe"])):
        source = builder.AddSystem(ConstantVectorSource(np.asarray(value, dtype=float)))
        builder.Connect(source.get_output_port(), system.GetInputPort(name))
    simulator = Simulator(builder.Build())
    return system, simulator


# --- closed forms written out here ------------------------------------------------------------


def _double_integration(t, h, x0, v0, a):
    """``(x, x', x'')`` at ``t`` (s from the plan's start) of one axis accelerating at ``a[k]``
    on ``[k h, (k+1) h)`` from ``(x0, v0)``: the first interval extended before 0, zero
    acceleration from ``N h`` on."""
    n = len(a)
    T = min(t, n * h)
    k = min(max(int(np.floor(T / h)), 0), n - 1)
    tau = T - k * h
    x = (x0 + v0 * T + sum(a[j] * (h * h / 2 + h * (T - (j + 1) * h)) for j in range(k))
         + 0.5 * a[k] * tau * tau)
    v = v0 + h * sum(a[:k]) + a[k] * tau
    if t >= n * h:
        return x + v * (t - T), v, 0.0
    return x, v, a[k]


def _cost_residuals(h, x0, v0, v, desired, environment, weights):
    """Residuals whose half squared norm is (15) on one axis with (16) substituted, ``F_r =
    -(K (x_r - x_e) + D x_r')``, for knot velocities ``v`` (N): 8-point Gauss-Legendre on each
    interval (exact for the quartic integrand). ``desired``: callables ``(x_d(t), F_d(t))``;
    ``environment``: ``(K, D, x_e)``; ``weights``: ``(Q, R)``."""
    x_d, F_d = desired
    K, D, x_e = environment
    Q, R = weights
    nodes, quadrature = np.polynomial.legendre.leggauss(8)
    a = np.diff(np.concatenate([[v0], v])) / h
    rows = []
    for k in range(len(v)):
        for node, weight in zip(0.5 * (nodes + 1.0), 0.5 * quadrature * h, strict=True):
            t = (k + node) * h
            x, xd, _ = _double_integration(t, h, x0, v0, a)
            F = -(K * (x - x_e) + D * xd)
            rows += [np.sqrt(weight * Q) * (x - x_d(t)), np.sqrt(weight * R) * (F - F_d(t))]
    return np.array(rows)


def _least_squares(residuals, n):
    """``(A, b)`` with ``residuals(v) = A v + b`` (affine in the N knot velocities)."""
    b = residuals(np.zeros(n))
    A = np.column_stack([residuals(e) - b for e in np.eye(n)])
    return A, b


def _axis_oracle(trajectory, t0, i, x0, v0, env, Q=1.0, R=R_PAPER, h=0.005):
    """The residual function of axis ``i`` at ``t0`` (desired samples from ``trajectory``)."""
    desired = (lambda t: trajectory.motion(t0 + t)[0][i], lambda t: trajectory.force(t0 + t)[i])
    environment = (max(env["Ke"][i], 0.0), max(env["De"][i], 0.0), env["xe"][i])
    return lambda v: _cost_residuals(h, x0[i], v0[i], v, desired, environment, (Q, R))


def _problem(x0, v0, env, push=(0.0, 0.0, 0.0), Q=(1.0, 1.0, 1.0)):
    """The :data:`PROBLEM` vector of a replan (the paper's R)."""
    problem = np.empty(PROBLEM.size)
    pack_problem(*(np.asarray(value, dtype=float) for value in (
        x0, v0, env["Ke"], env["De"], env["xe"], push, Q, [R_PAPER] * 3)), problem)
    return problem


# --- one equation, one step -------------------------------------------------------------------


def test_horizon_rows_are_the_kinematics_and_the_quadrature_is_exact():
    """``Mx_knot`` gives the knot positions of the double integration, ``Dyn`` vanishes on
    them and ``Acc`` gives ``h a``; the quadrature integrates a quartic exactly."""
    h, n = 0.005, 6
    m = horizon_matrices(h, n)
    dv = np.random.default_rng(0).normal(scale=0.1, size=n)  # knot velocities less v0
    a = np.diff(np.concatenate([[0.0], dv])) / h
    dx = np.array([_double_integration((k + 1) * h, h, 0.0, 0.0, a)[0] for k in range(n)])
    np.testing.assert_allclose(m.Mx_knot @ dv, dx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.Dyn @ np.concatenate([dx, dv]), 0.0, atol=1e-15)
    np.testing.assert_allclose(m.Acc @ np.concatenate([dx, dv]), h * a, atol=1e-15)
    assert m.w_quad.sum() == pytest.approx(n * h)
    assert np.sum(m.w_quad * m.t_quad**4) == pytest.approx((n * h)**5 / 5, rel=1e-12)


def test_program_cost_and_rows_are_15_and_16(trajectory):
    """On plans that satisfy the kinematics, the program's cost ``1/2 Y^T H Y + g^T Y`` is
    (15) with (16) substituted, less its value on the constant-velocity motion, times the
    axis' scale; the box and the force rows bound ``x_r'`` and ``F_r`` (16) at the knots."""
    config = ReplannerConfig()
    m = horizon_matrices(config.period, config.num_intervals)
    n, h, col = config.num_intervals, config.period, m.col
    t0, x0, v0 = 0.3, np.array([0.5, 0.001, 0.272]), np.array([0.0, 0.01, -0.05])
    Q = np.array([0.5, 1.0, 2.0])
    problem = _problem(x0, v0, CONTACT, Q=Q)
    bounds = BOUNDS.pack(xd_min=config.xd_min, xd_max=config.xd_max, xdd_min=config.xdd_min,
                         xdd_max=config.xdd_max, F_min=config.F_min, F_max=config.F_max,
                         reach=config.unilateral_reach)
    c = empty_coefficients(n)
    program_coefficients(m, problem, bounds, trajectory.position_samples(t0 + m.t_quad),
                         trajectory.force_samples(t0 + m.t_quad), True, c)
    rng = np.random.default_rng(1)
    for i in range(3):
        residuals = _axis_oracle(trajectory, t0, i, x0, v0, CONTACT, Q=Q[i])
        J_free = 0.5 * np.sum(residuals(np.full(n, v0[i]))**2)
        for _ in range(3):
            v = v0[i] + rng.normal(0.0, 0.02, n)
            a = np.diff(np.concatenate([[v0[i]], v])) / h
            x = np.array([_double_integration(t, h, x0[i], v0[i], a)[0] for t in m.t_knot])
            Y = np.concatenate([x - x0[i] - v0[i] * m.t_knot, v - v0[i]]) / col
            cost = 0.5 * Y @ c.hessians[i] @ Y + c.g[2 * n * i:2 * n * (i + 1)] @ Y
            J = 0.5 * np.sum(residuals(v)**2)
            assert cost == pytest.approx(c.scale[i] * (J - J_free), rel=1e-9, abs=1e-12)
            rows = c.force_k[i] * Y[:n] + c.force_d[i] * Y[n:]
            F = -(CONTACT["Ke"][i] * (x - CONTACT["xe"][i]) + CONTACT["De"][i] * v)
            low, high = c.lb_F[n * i:n * (i + 1)], c.ub_F[n * i:n * (i + 1)]
            np.testing.assert_allclose((rows - low) / (high - low),
                                       (F - config.F_min[i]) / (config.F_max[i] - config.F_min[i]),
                                       rtol=1e-9)
            low, high = c.box_lb[n * i:n * (i + 1)], c.box_ub[n * i:n * (i + 1)]
            np.testing.assert_allclose(
                (Y[n:] - low) / (high - low),
                (v - config.xd_min[i]) / (config.xd_max[i] - config.xd_min[i]), rtol=1e-9)


@pytest.mark.parametrize("env", [FREE, CONTACT], ids=["free", "contact"])
def test_unconstrained_optimum_solves_the_normal_equations(trajectory, env):
    """With no bound active, OSQP's solution of the program is the minimiser of (15) with (16)
    substituted: the normal equations ``A^T A v = -A^T b`` of the residuals written here."""
    system = TrajectoryReplanner(ReplannerConfig(**WIDE), trajectory)
    t0, x0, v0 = 0.3, np.array([0.5, 0.001, 0.27]), np.array([0.0, 0.01, -0.1])
    ok, v = system.solve(t0, x0, v0, env["Ke"], env["De"], env["xe"])
    assert ok
    n = system.config.num_intervals
    for i in range(3):
        A, b = _least_squares(_axis_oracle(trajectory, t0, i, x0, v0, env), n)
        expected = np.linalg.solve(A.T @ A, -A.T @ b)
        np.testing.assert_allclose(v[:, i], expected, rtol=0, atol=1e-7, err_msg=f"axis {i}")


def test_an_active_acceleration_bound_meets_the_kkt_conditions(trajectory):
    """Half a millimetre below a still ``x_d`` over two intervals: unconstrained, the plan
    would brake at -82 m/s^2 in the second interval. With ``x''_min = -40`` the solution is the
    minimiser of (15) on ``a_1 = -40`` (its KKT system solved here), whose multiplier has the
    sign that holds the bound active, the other bounds inactive."""
    a_min, h = -40.0, 0.005
    config = ReplannerConfig(**dict(WIDE, xdd_min=[a_min, -1e4, -1e4]), horizon=2 * h)
    system = TrajectoryReplanner(config, trajectory)
    t0 = 0.3
    x_d0, xd_d0, _ = trajectory.motion(t0)
    x0 = x_d0 - [0.0005, 0.0, 0.0]
    ok, v = system.solve(t0, x0, xd_d0, **FREE)
    assert ok
    A, b = _least_squares(_axis_oracle(trajectory, t0, 0, x0, xd_d0, FREE), 2)
    H, g = A.T @ A, A.T @ b
    assert np.diff(np.linalg.solve(H, -g))[0] / h < 2.0 * a_min  # unconstrained: beyond
    c = np.array([-1.0, 1.0])  # (v_2 - v_1) / h >= a_min, held at equality
    kkt = np.block([[H, c[:, None]], [c[None, :], np.zeros((1, 1))]])
    v_kkt, mu = np.split(np.linalg.solve(kkt, np.concatenate([-g, [a_min * h]])), [2])
    assert -mu[0] > 0.0  # H v + g = lambda c with lambda >= 0: the bound is what binds
    assert abs((v_kkt[0] - xd_d0[0]) / h) < 1e4 and np.all(np.abs(v_kkt) < 10.0)
    np.testing.assert_allclose(v[:, 0], v_kkt, rtol=0, atol=1e-7)


def test_held_plan_is_the_double_integration_and_F_r_the_force_model():
    """``held_plan`` and its samples against the double integration of the accelerations
    written out (within, before and after the horizon) and ``F_r`` against (16),
    ``-(K^_e (x_r - x^_e) + D^_e x_r')``, clipped to 0 where it would pull against the push
    sign (z here)."""
    h, n, t0 = 0.005, 6, 0.3
    rng = np.random.default_rng(3)
    x0, v0, a = rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.1, 3), rng.normal(0.0, 2.0, (n, 3))
    v0[2], a[:, 2] = 0.05, -20.0  # z leaves the surface x_e = x0 (a pull), then comes back
    env = dict(Ke=np.array([-50.0, 3000.0, 5000.0]), De=np.array([2.0, -1.0, 20.0]),
               xe=x0 + [0.0, 0.001, 0.0])
    push = np.array([0.0, 0.0, 1.0])
    plan = held_plan(t0, h, _problem(x0, v0, env, push=push), v0 + h * np.cumsum(a, axis=0))
    K, D = np.maximum(env["Ke"], 0.0), np.maximum(env["De"], 0.0)
    clipped = 0
    for t in [t0 - 0.002, t0, t0 + 0.0013, t0 + 0.0171, t0 + 0.0299, t0 + 0.05]:
        x_r, xd_r, xdd_r, F_r = plan.sample(t)
        for i in range(3):
            expected = _double_integration(t - t0, h, x0[i], v0[i], a[:, i])
            np.testing.assert_allclose([x_r[i], xd_r[i], xdd_r[i]], expected, rtol=0,
                                       atol=1e-13)
        F = -(K * (x_r - env["xe"]) + D * xd_r)
        pulls = push * F < 0.0
        clipped += pulls.sum()
        np.testing.assert_allclose(F_r, np.where(pulls, 0.0, F), rtol=1e-12, atol=1e-12)
    assert 0 < clipped < 6


def test_warm_start_is_the_held_plan_shifted():
    """The guess from a held plan shifted by ``s`` intervals: knot velocities ``v_{s+1..}``
    (the last repeated), relative to the new anchor, and knot positions that satisfy the
    kinematics (the trapezoid rule on the velocity deviations)."""
    h, n = 0.005, 5
    m = horizon_matrices(h, n)
    rng = np.random.default_rng(4)
    x0, v0 = rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.1, 3)
    plan = held_plan(0.0, h, _problem(x0, v0, FREE), v0 + rng.normal(0.0, 0.01, (n, 3)))
    v0_new = rng.normal(0.0, 0.1, 3)
    for shift in (0, 1, 3, n, n + 2):
        Y = np.zeros(6 * n)
        warm_start(m.Mx_knot, m.col, plan.v, shift + 1, v0_new, Y)
        for i in range(3):
            Y_i = Y[2 * n * i:2 * n * (i + 1)]
            dv = Y_i[n:] * m.col[n]
            rows = np.minimum(np.arange(shift + 1, shift + 1 + n), n)
            np.testing.assert_allclose(v0_new[i] + dv, plan.v[rows, i], rtol=0, atol=1e-15)
            dx = np.cumsum(0.5 * h * (np.concatenate([[0.0], dv[:-1]]) + dv))
            np.testing.assert_allclose(Y_i[:n] * m.col[0], dx, rtol=1e-12, atol=1e-15)


def test_velocity_anchor():
    """At rest against a surface while the plan still moves at 0.1 m/s (the moment of
    contact): "mismatch" takes the measured z velocity, the plan's on x and y."""
    planned, measured = np.array([0.0, 0.0, -0.1]), np.array([0.001, 0.0, -0.002])
    expected = {"mismatch": [0.0, 0.0, -0.002], "plan": planned, "measured": measured}
    for mode, value in expected.items():
        out = np.empty(3)
        anchor_velocity(planned, measured, ANCHOR_VELOCITY_CHOICES.index(mode), 0.02, out)
        np.testing.assert_array_equal(out, value, err_msg=mode)


def test_push_sign_and_position_weights():
    """The push sign is the estimate's where non-zero, else the desired force's, and 0 in free
    space; the position weight is ``Q K_d / (K_d + Q_stiffness)``, 0 on a pure force axis."""
    out = np.empty(3)
    unilateral_push_sign(np.array([0.0, -2.0, 3.0]), np.array([5.0, 5.0, -1.0]),
                         np.array([100.0, 100.0, 0.0]), out)
    np.testing.assert_array_equal(out, [1.0, -1.0, 0.0])
    position_weights(np.array([1.0, 1.0, 2.0]), np.array([300.0, 50.0, -1.0, 1.0, 1.0, 1.0]),
                     300.0, out)
    np.testing.assert_allclose(out, [0.5, 50.0 / 350.0, 0.0])


def test_unilateral_force_bound_forbids_a_pull_and_stays_reachable():
    """A signed axis keeps ``s F_r >= 0`` where the constant-velocity motion already pushes
    (the rest of ``[F_min, F_max]`` kept); 1 cm off the surface (a 50 N pull planned) it asks
    for half the acceleration bound towards the surface, never for a pull beyond that."""
    K, D, a_max, reach = 5000.0, 20.0, 3.0, 0.5
    for t in 0.005 * np.arange(1, 11):
        assert force_bound(0.0, 1.0, t, K, D, a_max, reach, -50.0, 50.0) == (-50.0, 50.0)
        assert force_bound(1.0, 1.0, t, K, D, a_max, reach, -50.0, 50.0) == (0.0, 50.0)
        assert force_bound(-1.0, -1.0, t, K, D, a_max, reach, -50.0, 50.0) == (-50.0, 0.0)
        low, high = force_bound(1.0, -50.0, t, K, D, a_max, reach, -50.0, 50.0)
        assert high == 50.0
        assert low == pytest.approx(min(0.0, -50.0 + reach * (K * t * t / 2 + D * t) * a_max))


# --- the system -------------------------------------------------------------------------------


def test_plan_velocity_anchor_keeps_the_reference_velocity_continuous(trajectory):
    """With the "plan" anchor: x_r(t0) = x(t0) and x_r'(t0) = the held plan's velocity at t0,
    so the measured velocity is not fed back into the reference (no limit cycle)."""
    measured = np.array([0.5, 0.0, 0.301])
    system, simulator = _replanner_in_diagram(
        trajectory, ReplannerConfig(anchor_velocity="plan"), measured)
    context = system.GetMyContextFromRoot(simulator.get_mutable_context())
    simulator.Initialize()
    previous = system.get_plan(context)
    for k in range(1, 10):
        simulator.AdvanceTo(k * 0.005 + 0.002)
        plan = system.get_plan(context)
        x_r, xd_r, _, _ = plan.sample(plan.t0)
        np.testing.assert_allclose(x_r, measured, atol=1e-12)
        np.testing.assert_allclose(xd_r, previous.sample(plan.t0, trajectory)[1],
                                   atol=1e-12)
        previous = plan
    # The measured velocity (0) is not the anchor: the plan moves toward x_d 1 mm below.
    assert previous.sample(previous.t0)[1][2] < -1e-4


def test_periodic_updates_every_5ms_in_a_diagram(trajectory):
    """Closed loop in a Diagram: fixed inputs from sources, simulated for 0.1 s. The plan is
    re-solved at every multiple of 5 ms and re-anchored each time to the measured position
    and (with anchor_velocity = "measured") velocity."""
    builder = DiagramBuilder()
    system = builder.AddSystem(TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured"),
                                                   trajectory))
    measured = np.array([0.5, 0.0, 0.301])  # 1 mm above x_d(0), at rest
    for name, value in (("tool_position", measured), ("tool_velocity", np.zeros(3)),
                        ("Ke_hat", FREE["Ke"]), ("De_hat", FREE["De"]), ("xe_hat", FREE["xe"])):
        source = builder.AddSystem(ConstantVectorSource(np.asarray(value, dtype=float)))
        builder.Connect(source.get_output_port(), system.GetInputPort(name))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    context = system.GetMyContextFromRoot(root)
    simulator.Initialize()
    assert system.get_plan(context).t0 == 0.0
    for k in range(1, 20):
        simulator.AdvanceTo(k * 0.005 + 0.002)
        plan = system.get_plan(context)
        assert plan.t0 == pytest.approx(k * 0.005, abs=1e-12)
        # Re-anchored: at the replanning instant the reference equals the measurement...
        x_r, xd_r, _, _ = plan.sample(plan.t0)
        np.testing.assert_allclose(x_r, measured, atol=1e-12)
        np.testing.assert_allclose(xd_r, 0.0, atol=1e-12)
        # ...and the output port (at the context time, 2 ms later) is the plan's value there.
        np.testing.assert_allclose(system.GetOutputPort("reference").Eval(context)[:3],
                                   plan.sample(root.get_time())[0], atol=1e-15)
    simulator.AdvanceTo(0.1)
    # Initialization + the periodic event at t = 0, then one per 5 ms up to 0.095 s.
    assert system.get_solve_count(context) == 21
    assert system.get_fallback_count(context) == 0
    metrics = system.run_metrics(context)
    assert metrics["solve_count"] == 21 and metrics["solve_time"]["wall_s"]["count"] == 21
    # x_d(t) moves down: the plan moves the reference down from the measurement.
    assert system.GetOutputPort("reference").Eval(context)[5] < 0.0  # x_r'_z


def test_bounds_hold_and_the_plan_is_anchored(trajectory):
    config = ReplannerConfig(anchor_velocity="measured", F_min=[-50.0, -50.0, -20.0],
                             F_max=[50.0, 50.0, 20.0])
    system = TrajectoryReplanner(config, trajectory)
    t0, x0, v0 = 0.3, np.array([0.5, 0.002, 0.2735]), np.array([0.0, 0.15, -0.1])
    context = _replan_once(system, t0, x0, v0, CONTACT)
    assert system.get_fallback_count(context) == 0
    plan = system.get_plan(context)
    assert plan.kind == "qp" and plan.t0 == t0
    x_r, xd_r, _, F_r = _reference(system, context, t0)
    np.testing.assert_allclose(x_r, x0, atol=1e-12)  # x_r(t0) = x(t0)
    np.testing.assert_allclose(xd_r, v0, atol=1e-12)  # and x_r'(t0) = x'(t0)
    # 1.5 mm deep at 0.1 m/s gives 9.5 N; the plan may not exceed 20 N anywhere on the knots.
    tol_v, tol_a, tol_F = 1e-4, 1e-4 / 0.005, 1e-3
    assert np.all(plan.v[1:] <= 0.2 + tol_v) and np.all(plan.v[1:] >= -0.2 - tol_v)
    assert np.all(np.abs(plan.a) <= 3.0 + tol_a)
    times = t0 + system.horizon.t_knot
    forces = np.array([_reference(system, context, t)[3] for t in times])
    assert np.all(forces <= 20.0 + tol_F) and np.all(forces >= -20.0 - tol_F)
    # The acceleration bound is active (the plan turns y round as hard as allowed).
    assert np.abs(plan.a[:, 1]).max() == pytest.approx(3.0, abs=tol_a)


def test_contact_plan_conforms_to_the_environment(trajectory):
    """Eq. (16): K (x_r - x_e) + D x_r' = -F_r, everywhere on the horizon, not only at knots."""
    system = TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured"), trajectory)
    context = _replan_once(system, 0.3, np.array([0.5, 0.0, 0.272]),
                           np.array([0.0, 0.0, -0.05]), CONTACT)
    assert system.get_plan(context).kind == "qp"
    K, D, xe = CONTACT["Ke"], CONTACT["De"], CONTACT["xe"]
    for t in np.linspace(0.3, 0.3 + system.config.horizon, 37):
        x_r, xd_r, _, F_r = _reference(system, context, t)
        np.testing.assert_allclose(K * (x_r - xe) + D * xd_r, -F_r, atol=1e-9)
    # The floor pushes up (F_r,z > 0) and the plan trades position for force with the
    # paper's weights: it retracts from 3 mm deep (15 N) towards F_d = 5 N.
    x_end, _, _, F_end = _reference(system, context, 0.3 + system.config.horizon)
    assert F_end[2] > 0.0
    assert x_end[2] > 0.272


def test_free_space_plan_follows_the_desired_motion(trajectory):
    system = TrajectoryReplanner(ReplannerConfig(), trajectory)
    t0 = 0.3
    x_d0, xd_d0, _ = trajectory.motion(t0)
    context = _replan_once(system, t0, x_d0, xd_d0, FREE)
    for t in t0 + system.horizon.t_knot:
        x_r, xd_r, _, F_r = _reference(system, context, t)
        x_d, xd_d, _ = trajectory.motion(t)
        np.testing.assert_allclose(x_r, x_d, atol=2e-6)
        np.testing.assert_allclose(xd_r, xd_d, atol=2e-3)
        assert np.abs(F_r).max() < 1e-3  # F_r = -D_e x_r' with D_e = 0.001: about 0
    # From a 2 mm offset the plan closes the gap within the bounds.
    context = _replan_once(system, t0, x_d0 + [0.0, 0.002, 0.0], xd_d0, FREE)
    t_end = t0 + system.config.horizon
    gap_end = _reference(system, context, t_end)[0][1] - trajectory.motion(t_end)[0][1]
    assert abs(gap_end) < 0.5 * 0.002


# A stuck frictional contact as the estimator reads it: friction as a stiff x, y "surface".
FRICTION_READ = dict(Ke=np.array([20000.0, 25000.0, 5000.0]),
                     De=np.array([300.0, 400.0, 20.0]), xe=np.array([0.49998, 0.00003, 0.275]))


def test_only_the_force_axes_conform_to_the_estimate(trajectory):
    """With ``force_axes`` z only (the target model's K_f != 0 axes), x and y plan as with no
    environment (K^_e = D^_e = 0: F_r = 0) whatever the estimate says, and z conforms to it
    as before; ``environment_axes = "all"`` keeps the estimate on every axis (the paper)."""
    x0, v0, t0 = np.array([0.50001, -0.00002, 0.272]), np.array([0.0, 0.0, -0.05]), 0.3
    masked = TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured"), trajectory,
                                 force_axes=[False, False, True])
    context = _replan_once(masked, t0, x0, v0, FRICTION_READ)
    no_environment = dict(FRICTION_READ, Ke=FRICTION_READ["Ke"] * [0, 0, 1],
                          De=FRICTION_READ["De"] * [0, 0, 1])
    plain = TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured"), trajectory)
    context_plain = _replan_once(plain, t0, x0, v0, no_environment)
    literal = TrajectoryReplanner(
        ReplannerConfig(anchor_velocity="measured", environment_axes="all"), trajectory,
        force_axes=[False, False, True])
    context_literal = _replan_once(literal, t0, x0, v0, FRICTION_READ)
    K, D, xe = FRICTION_READ["Ke"], FRICTION_READ["De"], FRICTION_READ["xe"]
    for t in np.linspace(t0, t0 + masked.config.horizon, 11):
        reference = np.array(_reference(masked, context, t))
        np.testing.assert_allclose(reference, _reference(plain, context_plain, t), atol=1e-12)
        x_r, xd_r, _, F_r = reference
        np.testing.assert_array_equal(F_r[:2], 0.0)
        np.testing.assert_allclose(K[2] * (x_r[2] - xe[2]) + D[2] * xd_r[2], -F_r[2],
                                   atol=1e-9)
        x_r, xd_r, _, F_r = _reference(literal, context_literal, t)
        np.testing.assert_allclose(K * (x_r - xe) + D * xd_r, -F_r, atol=1e-9)
    with pytest.raises(ConfigError, match="3 entries"):
        TrajectoryReplanner(ReplannerConfig(), trajectory, force_axes=[True] * 6)


def test_pure_force_axes_take_the_desired_force(trajectory):
    """z a pure force axis (the target model's contact K_d,z = 0, K_f,z != 0): once the
    target model's K_d input is 0 there, a replan gives F_r = F_d and x_r = x_d on z whatever
    the estimate says (an over-estimated surface the tool is pressed into); with K_d,z > 0
    (free space, the switch) or ``force_reference = "planned"`` z conforms to the estimate."""
    x0, v0, t0 = np.array([0.5, 0.0, 0.2745]), np.array([0.0, 0.0, -0.01]), 0.3
    env = dict(Ke=np.array([0.0, 0.0, 23000.0]), De=np.array([0.0, 0.0, 20.0]),
               xe=np.array([0.5, 0.0, 0.275]))
    Kd_contact = np.array([300.0, 300.0, 0.0, 0.5, 0.5, 0.5])
    Kd_free = np.array([300.0, 300.0, 300.0, 0.5, 0.5, 0.5])

    def replan(config, Kd):
        system = TrajectoryReplanner(config, trajectory, force_axes=[False, False, True],
                                     pure_force_axes=[False, False, True])
        context = system.CreateDefaultContext()
        system.GetInputPort("Kd").FixValue(context, Kd)
        return system, _replan_once(system, t0, x0, v0, env, context)

    system, context = replan(ReplannerConfig(anchor_velocity="measured"), Kd_contact)
    np.testing.assert_array_equal(system.desired_reference_axes, [False, False, True])
    for t in np.linspace(t0, t0 + system.config.horizon, 11):
        x_r, xd_r, xdd_r, F_r = _reference(system, context, t)
        x_d, xd_d, xdd_d = trajectory.motion(t)
        assert F_r[2] == trajectory.force(t)[2] == 5.0
        assert (x_r[2], xd_r[2], xdd_r[2]) == (x_d[2], xd_d[2], xdd_d[2])
    K, D, xe = env["Ke"][2], env["De"][2], env["xe"][2]
    for config, Kd in ((ReplannerConfig(anchor_velocity="measured"), Kd_free),
                       (ReplannerConfig(anchor_velocity="measured",
                                        force_reference="planned"), Kd_contact)):
        system, context = replan(config, Kd)
        x_r, xd_r, _, F_r = _reference(system, context, t0)
        assert x_r[2] == pytest.approx(x0[2], abs=1e-12)  # re-anchored (16)
        np.testing.assert_allclose(K * (x_r[2] - xe) + D * xd_r[2], -F_r[2], atol=1e-9)
        assert abs(F_r[2] - 5.0) > 1.0


def test_held_motion_axes_follow_the_desired_motion_from_the_tip(trajectory):
    """x, y held (K_f^force = 0 there), z a force axis: in contact, once the K_f input has
    begun the switch, a replan with ``motion_in_contact = "from_tip"`` gives x and y the
    desired motion from where the tip is, ``x_r(t) = x(t0) + x_d(t) - x_d(t0)``, ``x_r' =
    x_d'``, ``x_r'' = x_d''``, ``F_r = F_d``, over the period; z is planned as before. Out of
    contact, before the switch, or with ``"planned"`` the axes are planned (re-anchored at the
    tip with the plan's velocity)."""
    x0, v0, t0 = np.array([0.5004, -0.0003, 0.2745]), np.array([0.0, 0.0, -0.01]), 0.3
    env = dict(Ke=np.array([0.0, 0.0, 23000.0]), De=np.array([0.0, 0.0, 20.0]),
               xe=np.array([0.5, 0.0, 0.275]))
    Kf_force = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])

    def replan(config, Kf_z, contact):
        system = TrajectoryReplanner(config, trajectory, force_axes=[False, False, True],
                                     held_axes=[True, True, False], Kf_force=Kf_force)
        context = system.CreateDefaultContext()
        system.GetInputPort("Kf").FixValue(context, [0.0, 0.0, Kf_z, 0.0, 0.0, 0.0])
        system.GetInputPort("in_contact").FixValue(context, [float(contact)])
        return system, _replan_once(system, t0, x0, v0, env, context)

    system, context = replan(ReplannerConfig(motion_in_contact="from_tip"), -0.01, True)
    x_d0 = trajectory.motion(t0)[0]
    for t in np.linspace(t0, t0 + system.config.period, 6):
        x_r, xd_r, xdd_r, F_r = _reference(system, context, t)
        x_d, xd_d, xdd_d = trajectory.motion(t)
        np.testing.assert_allclose(x_r[:2], x0[:2] + x_d[:2] - x_d0[:2], atol=1e-15)
        np.testing.assert_array_equal(xd_r[:2], xd_d[:2])
        np.testing.assert_array_equal(xdd_r[:2], xdd_d[:2])
        np.testing.assert_array_equal(F_r[:2], trajectory.force(t)[:2])
    planned = _reference(system, context, t0 + system.config.period)
    for config, Kf_z, contact in ((ReplannerConfig(motion_in_contact="from_tip"), -0.01, False),
                                  (ReplannerConfig(motion_in_contact="from_tip"), 0.0, True),
                                  (ReplannerConfig(motion_in_contact="planned"), -0.01, True)):
        other_system, other = replan(config, Kf_z, contact)
        x_r, xd_r, _, _ = _reference(other_system, other, t0 + other_system.config.period)
        # the plan moves the tip back toward x_d (0.4 mm away in x): not the held reference
        assert abs(x_r[0] - planned[0][0]) > 1e-6
        np.testing.assert_allclose(x_r[2], planned[0][2], atol=1e-12)  # z planned the same


@pytest.mark.parametrize("case", ["velocity", "force"])
def test_infeasible_bounds_take_the_fallback(trajectory, case):
    # relax_force_bounds=False: a failed solve takes the fallback at once (force case).
    config = ReplannerConfig(anchor_velocity="measured", relax_force_bounds=False)
    x_ok, v_ok = np.array([0.5, 0.0, 0.29]), np.array([0.0, 0.0, -0.1])
    if case == "velocity":
        # Anchored at 1 m/s: 0.005 s at 3 m/s^2 cannot bring it inside +-0.2 m/s.
        bad = dict(x=x_ok, v=np.array([0.0, 0.0, -1.0]), env=FREE)
    else:
        # 2 cm deep in a 1e5 N/m floor: 2000 N, far above F_max = 50 N within the horizon.
        config = dataclasses.replace(config, horizon=0.02)
        bad = dict(x=np.array([0.5, 0.0, 0.255]), v=v_ok,
                   env=dict(Ke=np.array([0, 0, 1e5]), De=np.array([0.001, 0.001, 50.0]),
                            xe=np.array([0, 0, 0.275])))
    system = TrajectoryReplanner(config, trajectory)
    # No plan yet: the fallback is the desired trajectory (x_r = x_d, F_r = F_d).
    context = _replan_once(system, 0.3, bad["x"], bad["v"], bad["env"])
    assert system.get_fallback_count(context) == 1
    assert system.get_plan(context).kind == "desired"
    x_r, _, _, F_r = _reference(system, context, 0.301)
    np.testing.assert_allclose(x_r, trajectory.motion(0.301)[0])
    np.testing.assert_allclose(F_r, trajectory.force(0.301))
    # With a plan: it is kept (shifted in time) while its horizon lasts, then dropped.
    context = _replan_once(system, 0.3, x_ok, v_ok, FREE)
    good = system.get_plan(context)
    assert good.kind == "qp"
    n = system.config.num_intervals
    for k in range(1, n + 2):
        _replan_once(system, 0.3 + 0.005 * k, bad["x"], bad["v"], bad["env"], context)
        expected = good if 0.3 + 0.005 * (k + 1) <= good.t_end + 1e-12 else None
        if expected is not None:
            assert system.get_plan(context) is good or system.get_plan(context).t0 == good.t0
        else:
            assert system.get_plan(context).kind == "desired"
    assert system.get_fallback_count(context) == n + 1  # this context: the n + 1 bad ones
    assert system.get_solve_count(context) == 1
    stats = system.solve_time_stats()
    assert stats["wall_s"]["count"] == n + 3
    assert stats["wall_s"]["median"] > 0.0 and stats["osqp_run_s"]["p99"] > 0.0


def test_unreachable_force_bounds_are_relaxed_not_the_plan_kept(trajectory):
    """2 cm deep in a 1e5 N/m floor (2000 N, F_max = 50 N unreachable within the horizon):
    with ``relax_force_bounds`` (default) the program is solved once more without the force
    bounds. The plan then leaves the surface as fast as the acceleration bound allows (the
    force cost of (15) dominates), F_r falls over the horizon, and the replan counts as
    relaxed, not as a fallback."""
    config = ReplannerConfig(anchor_velocity="measured", horizon=0.02)
    system = TrajectoryReplanner(config, trajectory)
    env = dict(Ke=np.array([0, 0, 1e5]), De=np.array([0.001, 0.001, 50.0]),
               xe=np.array([0, 0, 0.275]))
    context = _replan_once(system, 0.3, np.array([0.5, 0.0, 0.255]),
                           np.array([0.0, 0.0, -0.1]), env)
    assert system.get_fallback_count(context) == 0
    assert system.get_relaxed_count(context) == 1 and system.get_solve_count(context) == 1
    plan = system.get_plan(context)
    assert plan.kind == "qp"
    np.testing.assert_allclose(plan.a[:, 2], config.xdd_max[2], rtol=1e-3)
    # F_r on the braking motion x = x0 + v0 t + a t^2 / 2 (16): above F_max throughout.
    t = system.horizon.t_knot
    x, v = 0.255 - 0.1 * t + 0.5 * config.xdd_max[2] * t**2, -0.1 + config.xdd_max[2] * t
    F = [_reference(system, context, 0.3 + tk)[3][2] for tk in t]
    np.testing.assert_allclose(F, -(1e5 * (x - 0.275) + 50.0 * v), rtol=1e-6)
    assert min(F) > config.F_max[2]
    # A feasible replan afterwards writes the force bounds back (not left relaxed).
    _replan_once(system, 0.305, np.array([0.5, 0.0, 0.29]), np.array([0.0, 0.0, -0.1]), FREE,
                 context)
    assert system.get_relaxed_count(context) == 1 and system.get_solve_count(context) == 2
    assert np.isfinite(system.program.force_rows.upper_bound()).all()


def test_negative_estimates_are_clamped(trajectory):
    system = TrajectoryReplanner(ReplannerConfig(), trajectory)
    x0, v0 = np.array([0.5, 0.0, 0.29]), np.array([0.0, 0.0, -0.1])
    negative = dict(Ke=np.array([-100.0, 0.0, 0.0]), De=np.array([-1.0, 0.001, 0.001]),
                    xe=np.zeros(3))
    zero = dict(Ke=np.zeros(3), De=np.array([0.0, 0.001, 0.001]), xe=np.zeros(3))
    ok1, v1 = system.solve(0.3, x0, v0, **negative)
    ok2, v2 = system.solve(0.3, x0, v0, **zero)
    assert ok1 and ok2
    np.testing.assert_allclose(v1, v2, atol=1e-9)


def test_reused_program_matches_a_fresh_one(trajectory):
    """The program is built once and only partly rewritten (H and force rows only when an
    axis' K^_e, D^_e change): every solve must equal a solve on a freshly built program."""
    reused = TrajectoryReplanner(ReplannerConfig(**WIDE), trajectory)
    x0, v0 = np.array([0.5, 0.001, 0.272]), np.array([0.0, 0.01, -0.05])
    sequence = [FREE, CONTACT, CONTACT, dict(CONTACT, Ke=np.array([0.0, 0.0, 8000.0])), FREE]
    for k, env in enumerate(sequence):
        t0 = 0.3 + 0.005 * k
        ok, v = reused.solve(t0, x0, v0, env["Ke"], env["De"], env["xe"])
        fresh = TrajectoryReplanner(ReplannerConfig(**WIDE), trajectory)
        ok_fresh, v_fresh = fresh.solve(t0, x0, v0, env["Ke"], env["De"], env["xe"])
        assert ok and ok_fresh
        np.testing.assert_allclose(v, v_fresh, atol=1e-9, err_msg=f"step {k}")


def test_a_plan_off_the_surface_never_pulls_and_heads_back(trajectory):
    """Anchored 2 mm above a floor the tool was pushed up by (push_sign z = +1): the plan's
    F_r is never a pull (clipped to 0 off the surface) and it accelerates towards the floor."""
    system = TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured"), trajectory)
    context = system.CreateDefaultContext()
    system.GetInputPort("push_sign").FixValue(context, np.array([0.0, 0.0, 1.0]))
    t0, x0 = 0.3, np.array([0.5, 0.0, 0.277])
    _replan_once(system, t0, x0, np.zeros(3), CONTACT, context)
    assert system.get_fallback_count(context) == 0
    for t in np.linspace(t0, t0 + system.config.horizon, 21):
        assert _reference(system, context, t)[3][2] >= 0.0
    x_end = _reference(system, context, t0 + system.config.horizon)[0]
    assert x_end[2] < x0[2]
    # Without the push sign (and F_d,z = 5 N > 0 gives the same sign) the bound is also there;
    # with unilateral off the same plan pulls.
    free = TrajectoryReplanner(ReplannerConfig(anchor_velocity="measured", unilateral=False),
                               trajectory)
    context = _replan_once(free, t0, x0, np.zeros(3), CONTACT)
    assert _reference(free, context, t0 + 0.005)[3][2] < 0.0


# --- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize("changes, field", [
    (dict(horizon=0.0123), "replanner.horizon"),
    (dict(horizon=-0.01), "replanner.horizon"),
    (dict(horizon=0.002), "replanner.horizon"),
    (dict(period=0.0), "replanner.period"),
    (dict(Q=[1.0, -1.0, 1.0]), "replanner.Q"),
    (dict(R=[1.0, 0.0, 1.0]), "replanner.R"),
    (dict(R=[1.0, 1.0]), "replanner.R"),
    (dict(xd_min=[0.3, -0.2, -0.2]), "replanner.xd_min"),
    (dict(xdd_min=[-3.0, 4.0, -3.0]), "replanner.xdd_min"),
    (dict(F_min=[-50.0, -50.0, 60.0]), "replanner.F_min"),
    (dict(F_max=[50.0, 50.0]), "replanner.F_max"),
    (dict(max_iter=0), "replanner.max_iter"),
    (dict(eps_abs=-1.0), "replanner.eps_abs"),
    (dict(environment_axes="xy"), "replanner.environment_axes"),
    (dict(force_reference="desired"), "replanner.force_reference"),
])
def test_bad_config_is_rejected_with_the_field(trajectory, changes, field):
    config = dataclasses.replace(ReplannerConfig(), **changes)
    with pytest.raises(ConfigError) as info:
        TrajectoryReplanner(config, trajectory)
    assert info.value.field == field


def test_zero_Q_is_allowed_and_bad_trajectory_rejected(trajectory):
    TrajectoryReplanner(ReplannerConfig(Q=[0.0, 1.0, 1.0]), trajectory)
    TrajectoryReplanner(ReplannerConfig(horizon=0.1), trajectory)
    with pytest.raises(ConfigError, match="trajectory"):
        TrajectoryReplanner(ReplannerConfig(), trajectory=None)


def test_config_loads_from_yaml(trajectory):
    from pydrake.common.yaml import yaml_load_typed

    config = yaml_load_typed(schema=ReplannerConfig, data="""
period: 0.005
horizon: 0.1
R: [2.5e-7, 2.5e-7, 2.5e-7]
F_max: [40.0, 40.0, 40.0]
polish: false
""")
    assert config.num_intervals == 20 and config.F_max == [40.0] * 3 and not config.polish
    TrajectoryReplanner(config, trajectory)
