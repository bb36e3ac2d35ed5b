"""F/T sensor: the compiled sample kernel equals its numpy reference (tier 2)."""

import numpy as np
import pytest
from pydrake.math import RollPitchYaw
from pydrake.multibody.math import SpatialForce

from mfi_drake.robot import panda
from mfi_drake.station.sensor import (
    STATE_SIZE,
    SensorConfig,
    external_wrench_from_weld_reaction,
    sensor_parameters,
    sensor_sample_kernel,
    sensor_sample_reference,
)

TOOL_MASS, P_OC_T = 0.057, np.array([0.001, -0.002, 0.03])
GRAVITY = np.array([0.0, 0.0, -9.81])

CONFIGS = {
    "default": SensorConfig(),
    "gaussian, biased, filtered": SensorConfig(noise_distribution="gaussian",
                                               bias_force=[0.3, -0.2, 1.0],
                                               bias_torque=[0.01, 0.0, -0.02],
                                               cutoff_frequency=50.0),
    "faults and tare": SensorConfig(dropout_rate=0.2, spike_rate=0.3, spike_force=20.0,
                                    tare_duration=0.02, cutoff_frequency=100.0),
    "no compensation, no noise": SensorConfig(gravity_compensation=False, noise_force=0.0,
                                              noise_torque=0.0),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_kernel_equals_the_numpy_reference_over_a_run(name):
    config = CONFIGS[name]
    rng = np.random.default_rng(3)
    params = sensor_parameters(config, TOOL_MASS, P_OC_T, panda.P_TOOL_TIP, GRAVITY)
    state_ref, state = np.zeros(STATE_SIZE), np.zeros(STATE_SIZE)
    F, M = np.zeros(3), np.zeros(3)
    for k in range(400):
        R = np.ascontiguousarray(RollPitchYaw(*rng.uniform(-np.pi, np.pi, 3))
                                 .ToRotationMatrix().matrix())
        reaction = SpatialForce(rng.normal(0.0, 0.5, 3), rng.normal(0.0, 10.0, 3))
        noise = (rng.random(6) if config.noise_distribution == "uniform"
                 else rng.standard_normal(6))
        faults = rng.random(4)
        time = k * config.period
        true = external_wrench_from_weld_reaction(
            R, reaction, TOOL_MASS, P_OC_T, panda.P_TOOL_TIP, GRAVITY,
            config.gravity_compensation)
        state_ref, out_ref = sensor_sample_reference(true, noise, faults, time, state_ref,
                                                     config)
        sensor_sample_kernel(R.ravel(), reaction.get_coeffs(), np.concatenate([noise, faults]),
        time,
                      params, state, F, M)
        np.testing.assert_allclose(state, state_ref, rtol=0.0, atol=1e-10)
        np.testing.assert_allclose(np.concatenate([F, M]), out_ref, rtol=0.0, atol=1e-10)
    counters = state[8:12]
    assert counters[0] == 400
    if config.dropout_rate > 0:
        assert counters[1] > 0 and counters[2] > 0 and 0 < counters[3] <= 20  # tare: 20 ms
