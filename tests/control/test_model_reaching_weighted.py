"""The law's equations one step each against closed forms, Drake or finite differences: (20),
(26), (27), the boundary layer, the robust term in weighted task coordinates (W = S^2), (30)'s
joint-space motion and model torque; the weighted bounds of (27) and the sensor's share of
delta_F."""

import numpy as np
import pytest

from mfi_drake.control.model_reaching import ModelReachingConfig
from mfi_drake.control.model_reaching.bounds import (
    measure_model_error_bounds,
    sensor_error_bound,
)
from mfi_drake.control.model_reaching.equations import (
    equivalent_task_motion,
    joint_equivalent_motion,
    layer_width,
    reaching_force,
    rigid_body_torque,
    robust_gain,
    sliding_variable,
    weighted_norm,
)
from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain
from mfi_drake.station.sensor import SensorConfig

W = np.array([1.0, 1.0, 1.0, 0.01, 0.01, 0.01])
RNG = np.random.default_rng(3)
E_PR, E_PR_DOT, Z, Z_DOT = (RNG.normal(size=6) for _ in range(4))
F1, F2 = np.full(6, 0.1), np.array([10.0, 10.0, 10.0, 8.0, 8.0, 8.0])


def test_sliding_variable_and_equivalent_motion():
    """(20) and (26): s = x' - x'_eq, and s' = x'' - x''_eq when e_pr'' = x'' - [x_r''; 0]."""
    s = np.empty(6)
    sliding_variable(E_PR, E_PR_DOT, Z, F1, F2, s)
    np.testing.assert_array_equal(s, E_PR_DOT + F1 * E_PR + F2 * Z)
    xd_r, xdd_r = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0])
    xd_eq, xdd_eq = equivalent_task_motion.py_func(E_PR, E_PR_DOT, Z, Z_DOT, xd_r, xdd_r, F1,
                                                   F2)
    x_dot = E_PR_DOT + np.concatenate([xd_r, np.zeros(3)])   # e_pr' = x' - [x_r'; 0]
    np.testing.assert_allclose(x_dot - xd_eq, s, atol=1e-15)
    np.testing.assert_allclose(xdd_eq, np.concatenate([xdd_r, np.zeros(3)]) - F1 * E_PR_DOT
                               - F2 * Z_DOT, atol=1e-15)


def test_robust_gain_and_layer_width_on_hand_cases():
    """(27) at equality and its cap; phi = max(phi_min, d / gain_max), 0 gain: fixed."""
    delta = np.array([0.5, 0.25, 2.0, 1.0])
    assert robust_gain(2.0, 4.0, delta, 0.5, np.inf) == 0.5 * 2 + 0.25 * 4 + 2 + 1 + 0.5
    assert robust_gain.py_func(2.0, 4.0, delta, 0.5, 3.0) == 3.0
    assert layer_width(10.0, 0.02, 50.0) == pytest.approx(0.2)
    assert layer_width(0.5, 0.02, 50.0) == 0.02
    assert layer_width.py_func(10.0, 0.02, 0.0) == 0.02


def test_weighted_direction_is_the_unit_vector_of_the_weighted_coordinates():
    """S (W s / |s|_W) = s_w / |s_w|: unit length in the weighted coordinates outside the
    layer, the linear s / phi inside; W = 1 is the paper's s / |s|; s = 0 gives 0, not NaN."""
    s = np.array([0.01, -0.02, 0.0, 0.5, 0.3, -0.1])
    S, K_s, d = np.sqrt(W), np.array([15.0, 15, 15, 15, 15, 1]), 4.0
    outside = (reaching_force(s, d, 0.001, K_s, W) - K_s * s) / (d * W)
    np.testing.assert_allclose(S * outside, S * s / np.linalg.norm(S * s))
    assert np.linalg.norm(S * outside) == pytest.approx(1.0)
    inside = reaching_force.py_func(s, d, 1.0, K_s, W)
    np.testing.assert_allclose(inside, K_s * s + d * W * s / 1.0)
    unweighted = reaching_force(s, 1.0, 0.0, np.zeros(6), np.ones(6))
    np.testing.assert_allclose(unweighted, s / np.linalg.norm(s))
    np.testing.assert_array_equal(reaching_force(np.zeros(6), d, 0.0, K_s, W), 0.0)
    assert weighted_norm(s, W) == pytest.approx(np.sqrt(3 * 0.0 + 0.01 ** 2 + 0.02 ** 2
                                                        + 0.01 * (0.25 + 0.09 + 0.01)))


def test_joint_equivalent_motion_inverts_the_task_map():
    """(30) with a full-rank J and J+ its pseudo-inverse: J q'_eq = x'_eq and
    J q''_eq + J' w = x''_eq, w = q'_eq (the correction) or q'."""
    J, Jdot, v = RNG.normal(size=(6, 7)), RNG.normal(size=(6, 7)), RNG.normal(size=7)
    xd_eq, xdd_eq = RNG.normal(size=6), RNG.normal(size=6)
    J_pinv = np.linalg.pinv(J)
    for correction in (True, False):
        qd_eq, qdd_eq = joint_equivalent_motion(J_pinv, Jdot, v, xd_eq, xdd_eq, correction)
        np.testing.assert_allclose(J @ qd_eq, xd_eq, atol=1e-12)
        w = qd_eq if correction else v
        np.testing.assert_allclose(J @ qdd_eq + Jdot @ w, xdd_eq, atol=1e-12)


def test_rigid_body_torque_is_drakes_model_terms():
    """M(q) q''_eq + C(q, q') q'_eq + G(q) against Drake: CalcMassMatrix, the Christoffel term
    from CalcBiasTerm ((c(v + w) - c(v - w)) / 4 = C(q, v) w) and the gravity force."""
    plant = panda.MakeControllerPlant("RL")
    chain = SerialChain.from_plant(plant)
    context = plant.CreateDefaultContext()
    q = RNG.uniform(panda.Q_MIN, panda.Q_MAX)
    v, qd_eq, qdd_eq = RNG.normal(size=7), RNG.normal(size=7), RNG.normal(size=7)
    plant.SetPositions(context, q)
    bias = []
    for u in (v + qd_eq, v - qd_eq):
        plant.SetVelocities(context, u)
        bias.append(plant.CalcBiasTerm(context))
    expected = (plant.CalcMassMatrix(context) @ qdd_eq + (bias[0] - bias[1]) / 4
                - plant.CalcGravityGeneralizedForces(context))
    tau = rigid_body_torque(chain.arrays, q, v, qd_eq, qdd_eq)
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_weighted_bounds_rescale_the_rotational_error():
    """delta_GO in the weighted norm |S^-1 Jbar^T dG|: with W = 1 it is the paper's (2.72 N
    for RL vs G at Q_HOME, 48 samples); with rotation weighted 0.01 the moments count as
    forces at 0.1 m (10.8 N). The exact model stays 0 in any metric."""
    one = measure_model_error_bounds("RL", 1.0, False, "G", False, panda.Q_HOME, samples=8)
    weighted = measure_model_error_bounds("RL", 1.0, False, "G", False, panda.Q_HOME,
                                          samples=8, axis_weight=W)
    exact = measure_model_error_bounds("G", 1.0, False, "G", False, panda.Q_HOME, samples=8,
                                       axis_weight=W)
    assert one["axis_weight"] == [1.0] * 6 and weighted["axis_weight"] == W.tolist()
    assert 1.5 < one["delta_GO"] < 3.0
    assert 3.0 * one["delta_GO"] < weighted["delta_GO"] < 10.0 * one["delta_GO"]
    assert weighted["delta_MO"] > one["delta_MO"] and weighted["delta_CO"] > one["delta_CO"]
    assert all(exact[n] < 1e-9 for n in ("delta_MO", "delta_CO", "delta_GO", "delta_F"))


def test_sensor_error_enters_delta_F():
    """The +-0.2 N, +-0.005 N m uniform noise: delta_F_sensor = |S^-1 e| = sqrt(3 0.2^2 +
    3 0.005^2 / 0.01) = 0.357 N, added to the friction part; gaussian: 4 sigma; bias adds."""
    e = sensor_error_bound(SensorConfig())
    np.testing.assert_allclose(e, [0.2] * 3 + [0.005] * 3)
    gauss = sensor_error_bound(SensorConfig(noise_distribution="gaussian", bias_force=[1, 0, 0]))
    np.testing.assert_allclose(gauss, [1.8, 0.8, 0.8, 0.02, 0.02, 0.02])
    b = measure_model_error_bounds("G", 1.0, False, "G", False, panda.Q_HOME, samples=2,
                                   axis_weight=W, sensor_error=e)
    assert b["delta_F_sensor"] == pytest.approx(np.sqrt(3 * 0.04 + 3 * 0.005 ** 2 / 0.01))
    assert b["delta_F"] == pytest.approx(b["delta_F_friction"] + b["delta_F_sensor"])


def test_axis_weight_must_be_positive():
    config = ModelReachingConfig(robust_axis_scale=[1, 1, 1, 0.01, 0.01, 0.0])
    with pytest.raises(ConfigError, match="model_reaching.robust_axis_scale"):
        config.validate()
