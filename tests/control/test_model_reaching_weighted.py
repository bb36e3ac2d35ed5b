"""The robust term in weighted task coordinates (W = S^2), the weighted bounds of (27) and the
sensor's share of delta_F: structure and one step (docs: model_reaching.equations)."""

import numpy as np
import pytest

from mfi_drake.control.model_reaching import ModelReachingConfig
from mfi_drake.control.model_reaching.bounds import (
    measure_model_error_bounds,
    sensor_error_bound,
)
from mfi_drake.control.model_reaching.equations import saturated_direction, weighted_norm
from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda
from mfi_drake.station.sensor import SensorConfig

W = np.array([1.0, 1.0, 1.0, 0.01, 0.01, 0.01])


def test_weighted_direction_is_the_unit_vector_of_the_weighted_coordinates():
    """S (W s / |s|_W) = s_w / |s_w|: unit length in the weighted coordinates outside the
    layer, the linear s / phi inside; W = 1 is the paper's s / |s|."""
    s = np.array([0.01, -0.02, 0.0, 0.5, 0.3, -0.1])
    S = np.sqrt(W)
    outside = saturated_direction(s, 0.001, W)
    # the weighted robust force S^-1 (W sat) = S sat is s_w / |s_w|, s_w = S s
    np.testing.assert_allclose(S * outside, S * s / np.linalg.norm(S * s))
    assert np.linalg.norm(S * outside) == pytest.approx(1.0)
    inside = saturated_direction(s, 1.0, W)
    np.testing.assert_allclose(inside, s / 1.0)
    np.testing.assert_allclose(saturated_direction(s, 0.0), s / np.linalg.norm(s))
    assert weighted_norm(s, W) == pytest.approx(np.sqrt(3 * 0.0 + 0.01 ** 2 + 0.02 ** 2
                                                        + 0.01 * (0.25 + 0.09 + 0.01)))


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
