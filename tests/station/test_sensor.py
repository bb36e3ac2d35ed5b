"""F/T sensor: one sample of the compiled kernel against the closed forms of Newton-Euler on the
tool, the noise, the faults, the tare and the low-pass."""

import math

import numpy as np
import pytest
from pydrake.math import RollPitchYaw

from mfi_drake.robot import panda
from mfi_drake.station.sensor import (
    SENSOR_STATE,
    STATE_SIZE,
    SensorConfig,
    fault_events,
    filter_coefficient,
    sensor_parameters,
    sensor_sample_kernel,
)

TOOL_MASS, P_OC_T = 0.057, np.array([0.001, -0.002, 0.03])
GRAVITY = np.array([0.0, 0.0, -9.81])
NO_NOISE = np.full(6, 0.5)  # uniform samples at the middle: zero noise
NO_FAULT = np.array([0.99, 0.99, 0.5, 0.5])
RNG = np.random.default_rng(3)


def _reaction(R, F, M_T):
    """The weld reaction [moment; force] (tool frame) that holds the tool at rest under the
    external wrench (F, M_T at the tool point, world) and its weight: Newton-Euler about the
    tool frame's origin O, R_f = -(F + m g), R_m = -(M_T + p_OT x F + p_OC x m g)."""
    weight = TOOL_MASS * GRAVITY
    p_OT, p_OC = R @ panda.P_TOOL_TIP, R @ P_OC_T
    R_f = -(F + weight)
    R_m = -(M_T + np.cross(p_OT, F) + np.cross(p_OC, weight))
    return np.concatenate([R.T @ R_m, R.T @ R_f])


def _sample(config, R, reaction, samples, time=0.0, state=None):
    params = sensor_parameters(config, TOOL_MASS, P_OC_T, panda.P_TOOL_TIP, GRAVITY)
    state = np.zeros(STATE_SIZE) if state is None else state
    F, M = np.zeros(3), np.zeros(3)
    sensor_sample_kernel(np.ascontiguousarray(R).ravel(), reaction, samples, time, params,
                         state, F, M)
    return F, M, state


@pytest.mark.parametrize("compensated", [True, False])
def test_one_sample_is_the_external_wrench_at_the_tool_point(compensated):
    config = SensorConfig(noise_force=0.0, noise_torque=0.0, gravity_compensation=compensated)
    for _ in range(10):
        R = RollPitchYaw(*RNG.uniform(-np.pi, np.pi, 3)).ToRotationMatrix().matrix()
        F, M_T = RNG.normal(0, 10, 3), RNG.normal(0, 1, 3)
        measured_F, measured_M, _ = _sample(config, R, _reaction(R, F, M_T),
                                            np.concatenate([NO_NOISE, NO_FAULT]))
        weight = TOOL_MASS * GRAVITY
        expected_F = F if compensated else F + weight
        expected_M = M_T if compensated else M_T + np.cross(R @ (P_OC_T - panda.P_TOOL_TIP),
                                                            weight)
        np.testing.assert_allclose(measured_F, expected_F, atol=1e-12)
        np.testing.assert_allclose(measured_M, expected_M, atol=1e-12)


def test_bias_and_noise_scale_the_samples():
    R = np.eye(3)
    reaction = _reaction(R, np.zeros(3), np.zeros(3))
    uniform = SensorConfig(noise_force=0.2, noise_torque=0.005, bias_force=[1.0, 0.0, -1.0])
    F, M, _ = _sample(uniform, R, reaction, np.concatenate([np.ones(6), NO_FAULT]))
    np.testing.assert_allclose(F, [1.2, 0.2, -0.8], atol=1e-12)  # 2 * 1 - 1 = +1 of the scale
    np.testing.assert_allclose(M, [0.005] * 3, atol=1e-12)
    gaussian = SensorConfig(noise_distribution="gaussian", noise_force=0.2)
    F, _, _ = _sample(gaussian, R, reaction, np.concatenate([[-2.0, 0.0, 0.5, 0, 0, 0],
                                                             NO_FAULT]))
    np.testing.assert_allclose(F, [-0.4, 0.0, 0.1], atol=1e-12)


def test_a_dropped_sample_reads_nan_and_a_spike_has_its_force_and_direction():
    config = SensorConfig(noise_force=0.0, noise_torque=0.0, dropout_rate=0.2, spike_rate=0.5,
                          spike_force=20.0)
    R = np.eye(3)
    reaction = _reaction(R, np.array([0.0, 0.0, 5.0]), np.zeros(3))
    F, M, state = _sample(config, R, reaction, np.concatenate([NO_NOISE, [0.1, 0.0, 0.5, 0]]))
    assert np.all(np.isnan(F)) and np.all(np.isnan(M))
    view = SENSOR_STATE.view(state)
    assert (view.samples, view.dropouts, view.dropped, view.sampled) == (1, 1, 1, 0)
    # Not dropped, spike: z = 2 u - 1 = 0.5, phi = 2 pi 0.25 -> (0, sqrt(0.75), 0.5)
    F, _, state = _sample(config, R, reaction, np.concatenate([NO_NOISE, [0.5, 0.4, 0.75,
                                                                         0.25]]))
    np.testing.assert_allclose(F, [0.0, 20 * math.sqrt(0.75), 5.0 + 10.0], atol=1e-12)
    assert SENSOR_STATE.view(state).spikes == 1
    dropped, spike = fault_events([0.5, 0.4, 0.75, 0.25], config)
    assert not dropped
    np.testing.assert_allclose(spike, [0.0, 20 * math.sqrt(0.75), 10.0], atol=1e-12)
    assert fault_events([0.1, 0.0, 0.5, 0.5], config) == (True, None)


def test_tare_subtracts_the_mean_of_its_window():
    """Samples before tare_duration - period / 2 enter the running mean: during the tare the
    output is the sample less the mean so far; after it, less the final mean."""
    config = SensorConfig(noise_force=0.0, noise_torque=0.0, tare_duration=0.003)
    R, state = np.eye(3), np.zeros(STATE_SIZE)
    samples = np.concatenate([NO_NOISE, NO_FAULT])
    outputs = []
    for k, F_z in enumerate([1.0, 2.0, 3.0, 7.0, 7.0]):
        F, _, state = _sample(config, R, _reaction(R, np.array([0, 0, F_z]), np.zeros(3)),
                              samples, time=k * 0.001, state=state)
        outputs.append(F[2])
    np.testing.assert_allclose(outputs, [0.0, 0.5, 1.0, 5.0, 5.0], atol=1e-12)
    assert SENSOR_STATE.view(state).tare_samples == 3


def test_low_pass_is_first_order_from_the_first_sample():
    config = SensorConfig(noise_force=0.0, noise_torque=0.0, cutoff_frequency=50.0)
    alpha = filter_coefficient(config)
    tau = 1.0 / (2 * math.pi * 50.0)
    assert alpha == pytest.approx(0.001 / (tau + 0.001))
    R, state = np.eye(3), np.zeros(STATE_SIZE)
    samples = np.concatenate([NO_NOISE, NO_FAULT])
    F, _, state = _sample(config, R, _reaction(R, np.array([0, 0, 2.0]), np.zeros(3)),
                          samples, state=state)
    assert F[2] == pytest.approx(2.0)  # the first sample initialises the filter
    for k in range(1, 20):
        F, _, state = _sample(config, R, _reaction(R, np.array([0, 0, 10.0]), np.zeros(3)),
                              samples, state=state)
        assert F[2] == pytest.approx(10.0 - 8.0 * (1.0 - alpha) ** k, rel=1e-12)
