"""The task-space operations shared by the law and the baselines, against independent oracles:
the orientation error against Drake's AngleAxis (up to and at a half turn), the damped
pseudo-inverse against numpy's SVD, the torque limits on hand cases."""

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RotationMatrix

from mfi_drake.control.task_space import (
    apply_torque_limits,
    damped_pseudo_inverse,
    orientation_error,
)

RNG = np.random.default_rng(5)


def _unit(a):
    return a / np.linalg.norm(a)


def _error(R, R_d, compiled=True):
    e = np.empty(3)
    (orientation_error if compiled else orientation_error.py_func)(R, R_d, e)
    return e


# The closed form's acos loses digits near pi (d angle = d cos / sin angle): 1e-9 rad there.
@pytest.mark.parametrize("angle, atol", [
    (0.3, 1e-14), (1e-8, 1e-14), (3.0, 1e-12), (np.pi - 2e-3, 1e-9),
    (np.pi - 5e-4, 1e-13), (np.pi - 1e-7, 1e-13),
])
def test_orientation_error_is_the_axis_angle_vector(angle, atol):
    """e = angle axis of R R_d^T for R = AngleAxis(angle, axis) R_d, and Drake's ToAngleAxis
    of R R_d^T agrees; on both sides of the half-turn switch (1e-3 rad from pi)."""
    for _ in range(20):
        axis = _unit(RNG.normal(size=3))
        R_d = RotationMatrix(AngleAxis(RNG.uniform(0.0, 3.0), _unit(RNG.normal(size=3))))
        R = (RotationMatrix(AngleAxis(angle, axis)) @ R_d).matrix()
        e = _error(R, R_d.matrix())
        np.testing.assert_allclose(e, angle * axis, rtol=0.0, atol=atol)
        drake = RotationMatrix(R @ R_d.matrix().T).ToAngleAxis()
        np.testing.assert_allclose(e, drake.angle() * drake.axis(), rtol=0.0, atol=atol)


def test_orientation_error_at_a_half_turn_is_drakes():
    """At exactly pi (R_d = I, so R R_d^T is R to the bit) the axis's sign is Drake's."""
    for axis in (np.array([1.0, 0.0, 0.0]), _unit(np.array([0.3, -0.5, 0.8])),
                 _unit(np.array([-0.2, 0.1, -0.9]))):
        R = RotationMatrix(AngleAxis(np.pi, axis)).matrix()
        drake = RotationMatrix(R).ToAngleAxis()
        for compiled in (True, False):
            e = _error(R, np.eye(3), compiled)
            np.testing.assert_allclose(e, drake.angle() * drake.axis(), rtol=0.0, atol=1e-14)
            assert abs(np.linalg.norm(e) - np.pi) < 1e-14


def test_orientation_error_of_nan_is_nan():
    R = np.full((3, 3), np.nan)
    assert np.all(np.isnan(_error(R, np.eye(3))))
    assert np.all(np.isnan(_error(R, np.eye(3), compiled=False)))


def _damped_oracle(J, sigma_threshold, lambda_max):
    """``J^T (J J^T + lambda^2 I)^-1`` with lambda from numpy's smallest singular value."""
    sigma_min = np.linalg.svd(J, compute_uv=False).min()
    ratio = min(sigma_min / sigma_threshold, 1.0)
    lam_sq = (1.0 - ratio ** 2) * lambda_max ** 2
    return J.T @ np.linalg.inv(J @ J.T + lam_sq * np.eye(J.shape[0])), lam_sq


def _with_singular_values(sigma, m=7):
    U = np.linalg.qr(RNG.normal(size=(len(sigma), len(sigma))))[0]
    V = np.linalg.qr(RNG.normal(size=(m, m)))[0][:len(sigma)]
    return U @ np.diag(sigma) @ V


@pytest.mark.parametrize("sigma, damped", [
    ([2.0, 1.5, 1.0, 0.8, 0.5, 0.3], False),     # fast path: the bound clears
    ([1.0, 1.0, 1.0, 0.06, 0.06, 0.06], False),  # bound misses, sigma_min clears: exact
    ([1.0, 0.8, 0.5, 0.3, 0.2, 0.04], True),     # below the threshold: damped
    ([1.0, 0.8, 0.5, 0.3, 0.2, 1e-5], True),     # next to a singularity
    ([1.0, 0.8, 0.5, 0.3, 0.2, 0.0], True),      # singular: lambda = lambda_max
])
def test_damped_pseudo_inverse_against_the_svd(sigma, damped):
    J = _with_singular_values(np.array(sigma))
    expected, expected_lam_sq = _damped_oracle(J, 0.05, 0.05)
    for compiled in (damped_pseudo_inverse, damped_pseudo_inverse.py_func):
        J_pinv = np.empty((7, 6))
        lam_sq = compiled(J, 0.05, 0.05, J_pinv)
        np.testing.assert_allclose(lam_sq, expected_lam_sq, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(J_pinv, expected, rtol=0.0,
                                   atol=1e-10 * np.abs(expected).max())
    assert (lam_sq > 0.0) == damped
    if not damped:
        np.testing.assert_allclose(J_pinv, np.linalg.pinv(J), rtol=0.0, atol=1e-10)
    assert np.abs(J_pinv).max() < 1.0 / 0.05 + 1e-9   # bounded by 1 / (2 lambda) or sigma


def test_damped_pseudo_inverse_degenerate_cases():
    J_pinv = np.empty((7, 6))
    assert damped_pseudo_inverse(np.eye(7)[:6], 0.05, 0.05, J_pinv) == 0.0
    np.testing.assert_array_equal(J_pinv, np.eye(7)[:, :6])
    assert damped_pseudo_inverse(np.zeros((6, 7)), 0.05, 0.05, J_pinv) == 0.05 ** 2
    np.testing.assert_array_equal(J_pinv, 0.0)
    J = RNG.normal(size=(6, 7))
    J[2, 3] = np.nan
    damped_pseudo_inverse(J, 0.05, 0.05, J_pinv)
    assert np.all(np.isnan(J_pinv))
    singular = np.eye(7)[:6]
    singular[5, 5] = 0.0
    assert damped_pseudo_inverse(singular, 0.05, 0.0, J_pinv) == 0.0  # no damping to help
    assert np.all(np.isnan(J_pinv))


def test_torque_limits_by_hand():
    tau_max = np.array([3.0, 3.0, 3.0, 3.0])
    previous = np.array([0.0, 0.0, 2.5, -2.5])
    tau = np.array([5.0, -5.0, 2.9, -4.0])
    out = np.empty(4)
    apply_torque_limits(tau, previous, tau_max, 1.0, out)
    np.testing.assert_array_equal(out, [1.0, -1.0, 2.9, -3.0])  # rate, rate, free, magnitude
    apply_torque_limits(np.array([0.2, 0.0, 9.0, 0.0]), previous, tau_max, 1.0, previous)
    np.testing.assert_array_equal(previous, [0.2, 0.0, 3.0, -1.5])  # in place
