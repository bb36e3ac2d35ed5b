"""Tests of the RLS environment estimator, (10)-(14) and Remarks 4-5: the equations against
closed forms (least squares, information forms, eigenvalues), the system one update at a time,
and physical outcomes on synthetic Kelvin-Voigt signals."""

import dataclasses

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from mfi_drake.control.estimator import (
    AddRlsEnvironmentEstimator,
    RlsConfig,
    RlsEnvironmentEstimator,
    contact_detector_step,
    covariance_frozen,
    lambda_max_sym3,
    latch,
    lyapunov_v_theta,
    rls_step,
    rls_update,
    xe_from_offset,
)
from mfi_drake.control.estimator.equations import AXIS_STATE, PARAMETERS, pack_parameters
from mfi_drake.errors import ConfigError

DT = 0.001
NOISE = 0.2  # N, uniform per axis, as measured in the paper (Sec. IV)


# ---------------------------------------------------------------------------------------------
# Helpers.


def _step(est, ctx, position, velocity, F_ext):
    """One periodic update with fixed inputs, written back into the context."""
    est.GetInputPort("tool_position").FixValue(ctx, np.asarray(position, dtype=float))
    est.GetInputPort("tool_velocity").FixValue(ctx, np.asarray(velocity, dtype=float))
    est.GetInputPort("F_ext").FixValue(ctx, np.asarray(F_ext, dtype=float))
    values = est.EvalUniquePeriodicDiscreteUpdate(ctx)
    ctx.get_mutable_discrete_state().SetFrom(values)
    ctx.SetTime(ctx.get_time() + DT)


def _outputs(est, ctx):
    return {name: est.GetOutputPort(name).Eval(ctx).copy()
            for name in ("Ke_hat", "De_hat", "xe_hat", "in_contact")}


class _SampledSignal(LeafSystem):
    """Plays back sampled tool position, velocity and F_ext (row k at t = k DT)."""

    def __init__(self, position, velocity, F_ext):
        super().__init__()
        self._rows = {"tool_position": position, "tool_velocity": velocity, "F_ext": F_ext}
        for name, rows in self._rows.items():
            self.DeclareVectorOutputPort(name, rows.shape[1], self._calc(rows),
                                         prerequisites_of_calc={self.time_ticket()})

    @staticmethod
    def _calc(rows):
        def calc(context, output: BasicVector):
            k = min(round(context.get_time() / DT), rows.shape[0] - 1)
            output.SetFromVector(rows[k])
        return calc


def _simulate(config, position, velocity, F_ext, probe_every=None):
    """Runs the estimator in a Diagram on a sampled signal; returns (estimator, context,
    probes) where probes are (t, theta, Gamma, x_latch) every ``probe_every`` samples."""
    builder = DiagramBuilder()
    source = builder.AddNamedSystem("signal", _SampledSignal(position, velocity, F_ext))
    est = AddRlsEnvironmentEstimator(builder, config)
    for name in ("tool_position", "tool_velocity", "F_ext"):
        builder.Connect(source.GetOutputPort(name), est.GetInputPort(name))
    diagram = builder.Build()
    assert est.get_name() == "estimator"
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    ctx = est.GetMyContextFromRoot(root)
    probes = []
    num = position.shape[0]
    step = probe_every or num
    # Updates fire at t = 0, DT, ...; stopping just after (k - 1) DT has consumed rows 0..k-1.
    for end in range(step, num + 1, step):
        simulator.AdvanceTo((end - 1) * DT + 0.5 * DT)
        probes.append((root.get_time(), est.get_theta(ctx), est.get_covariances(ctx),
                       est.get_latched_position(ctx)))
    return est, ctx, probes


def _kelvin_voigt_signal(duration, K, D, x_e, seed, t_ramp=0.3):
    """Approach from 1 mm outside the surface to a 2 mm deflection in ``t_ramp`` (cosine
    profile, peak 16 mm/s), then ``2 mm + 1 mm sin(2 pi 1.5 t)``; per axis, the same deflection
    profile and its own K_e, D_e, x_e. Unilateral Kelvin-Voigt force (8) on the tool,
    ``F_ext = K d + D d'`` for ``d > 0`` (d = x_e - x), plus +-0.2 N uniform noise."""
    t = np.arange(round(duration / DT)) * DT
    ramp = t < t_ramp
    w = 2.0 * np.pi * 1.5
    d = np.where(ramp, -1e-3 + 1.5e-3 * (1.0 - np.cos(np.pi * t / t_ramp)),
                 2e-3 + 1e-3 * np.sin(w * (t - t_ramp)))
    d_dot = np.where(ramp, 1.5e-3 * np.pi / t_ramp * np.sin(np.pi * t / t_ramp),
                     1e-3 * w * np.cos(w * (t - t_ramp)))
    K, D, x_e = (np.asarray(a, dtype=float)[None, :] for a in (K, D, x_e))
    position = x_e - d[:, None]
    velocity = -d_dot[:, None] * np.ones_like(x_e)
    force = np.where(d[:, None] > 0.0, K * d[:, None] + D * d_dot[:, None], 0.0)
    force = np.maximum(force, 0.0)  # a surface only pushes
    rng = np.random.default_rng(seed)
    force = force + rng.uniform(-NOISE, NOISE, size=force.shape)
    return position, velocity, force


# ---------------------------------------------------------------------------------------------
# Tier 1: structure.


def test_ports_event_and_state():
    est = RlsEnvironmentEstimator(RlsConfig())
    inputs = {est.get_input_port(i).get_name(): est.get_input_port(i).size()
              for i in range(est.num_input_ports())}
    outputs = {est.get_output_port(i).get_name(): est.get_output_port(i).size()
               for i in range(est.num_output_ports())}
    assert inputs == {"tool_position": 3, "tool_velocity": 3, "F_ext": 3}
    assert outputs == {"Ke_hat": 3, "De_hat": 3, "xe_hat": 3, "in_contact": 1, "Ke_last": 3,
                       "De_last": 3, "push_sign": 3}
    event = est.GetUniquePeriodicDiscreteUpdateAttribute()
    assert event.period_sec() == pytest.approx(1e-3)
    assert event.offset_sec() == 0.0
    ctx = est.CreateDefaultContext()
    assert ctx.num_discrete_state_groups() == 8  # the state, then one group per output
    assert ctx.num_continuous_states() == 0
    assert ctx.num_abstract_states() == 0
    for i in range(est.num_input_ports()):
        for o in range(est.num_output_ports()):
            assert not est.HasDirectFeedthrough(i, o)


def test_initial_outputs_are_the_prior_and_covariance_is_gamma0():
    est = RlsEnvironmentEstimator(RlsConfig())
    ctx = est.CreateDefaultContext()
    out = _outputs(est, ctx)
    np.testing.assert_array_equal(out["Ke_hat"], 0.0)
    np.testing.assert_array_equal(out["De_hat"], 0.001)
    assert out["in_contact"][0] == 0.0
    np.testing.assert_array_equal(est.get_covariances(ctx)[1], np.diag([1000.0, 1000.0, 1000.0]))
    # Free-space sample: no RLS, prior held, xe_hat follows the tool.
    _step(est, ctx, [0.4, 0.1, 0.3], [0.0, 0.0, -0.05], [0.1, -0.1, 0.2])
    out = _outputs(est, ctx)
    np.testing.assert_array_equal(out["Ke_hat"], 0.0)
    np.testing.assert_allclose(out["xe_hat"], [0.4, 0.1, 0.3])
    assert est.get_rls_step_count(ctx) == 0


def test_yaml_overrides_defaults():
    config = yaml_load_typed(schema=RlsConfig, data="mu1: 0.999\nGamma0: [10.0, 20.0]\n")
    assert config.mu1 == 0.999 and config.Gamma0 == [10.0, 20.0]
    assert config.mu2 == 0.9996 and config.rho_M == 1e4
    config.validate("estimator")


# ---------------------------------------------------------------------------------------------
# Tier 2: the equations, one step and a few steps, against closed forms.

PRIOR_THETA = np.array([0.5, 0.02, -1.0])
PRIOR_GAMMA = np.diag([1000.0, 1000.0, 1000.0])


def _law(mu1, mu2, rho_M=np.inf, directional=False):
    return PARAMETERS.pack(mu1=mu1, mu2=mu2, rho_M=rho_M, directional=float(directional))


def _run_rls(phi, F_e, p, update=rls_update):
    """``update`` (:func:`rls_update` or its ``py_func``) over the samples from the prior."""
    theta, Gamma = PRIOR_THETA.copy(), PRIOR_GAMMA.ravel()  # Gamma row major
    theta_new, Gamma_new = np.empty(3), np.empty(9)
    for phi_k, F_k in zip(phi, F_e, strict=True):
        update(theta, Gamma, tuple(phi_k), float(F_k), p, theta_new, Gamma_new)
        theta, Gamma = theta_new.copy(), Gamma_new.copy()
    return theta, Gamma.reshape(3, 3)


def _kelvin_voigt_samples(num, seed=0):
    """Normalised regressors ``[deflection (mm), velocity (mm/s), 1]`` of a 1.5 Hz oscillation
    and the forces of a known theta plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(num) * DT
    phi = np.column_stack([-(2.0 + np.sin(2 * np.pi * 1.5 * t)),
                           -2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t), np.ones(num)])
    return phi, phi @ np.array([3.0, 0.05, 0.5]) + 0.1 * rng.standard_normal(num)


def _weighted_least_squares(phi, F_e, mu1, mu2):
    """The minimiser of (12) with the weights ``mu2 mu1^(N-1-k)`` on sample k and the prior
    ``mu1^N (theta - theta0)^T Gamma0^-1 (theta - theta0)``, by ``np.linalg.lstsq``; and the
    covariance, the inverse of the information."""
    num = len(F_e)
    weights = mu2 * mu1 ** np.arange(num - 1, -1, -1)
    prior = mu1**num * np.linalg.inv(PRIOR_GAMMA)
    root = np.linalg.cholesky(prior).T
    A = np.vstack([root, np.sqrt(weights)[:, None] * phi])
    y = np.concatenate([root @ PRIOR_THETA, np.sqrt(weights) * F_e])
    theta = np.linalg.lstsq(A, y, rcond=None)[0]
    return theta, np.linalg.inv(prior + phi.T @ (weights[:, None] * phi))


@pytest.mark.parametrize("interpreted", [False, True])
def test_rls_without_forgetting_is_batch_least_squares(interpreted):
    """mu1 = mu2 = 1 and no bound: the recursion gives the least-squares fit of all the samples
    (with the prior as data) and ``Gamma`` the inverse of their information."""
    phi, F_e = _kelvin_voigt_samples(400)
    update = rls_update.py_func if interpreted else rls_update
    theta, Gamma = _run_rls(phi, F_e, _law(1.0, 1.0), update)
    theta_ls, Gamma_ls = _weighted_least_squares(phi, F_e, 1.0, 1.0)
    np.testing.assert_allclose(theta, theta_ls, rtol=1e-7)
    np.testing.assert_allclose(Gamma, Gamma_ls, rtol=1e-6, atol=1e-12)
    assert abs(theta[0] / 3.0 - 1.0) < 0.02  # and it is the truth, within the noise


def test_rls_with_forgetting_is_exponentially_weighted_least_squares():
    phi, F_e = _kelvin_voigt_samples(600, seed=1)
    theta, Gamma = _run_rls(phi, F_e, _law(0.99, 0.8))
    theta_ls, Gamma_ls = _weighted_least_squares(phi, F_e, 0.99, 0.8)
    np.testing.assert_allclose(theta, theta_ls, rtol=1e-7)
    np.testing.assert_allclose(Gamma, Gamma_ls, rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(Gamma, Gamma.T)
    # Forgetting weighs the last samples: a different fit from the unweighted one.
    assert not np.allclose(theta, _weighted_least_squares(phi, F_e, 1.0, 1.0)[0], rtol=1e-3)


def _information_form(theta, Gamma, phi, F_e, mu1, mu2):
    """(13) in information form: Gamma_k^-1 = mu1 Gamma^-1 + mu2 phi phi^T,
    theta_k = theta + mu2 Gamma_k phi eps (weighted least squares (12))."""
    Gamma_new = np.linalg.inv(mu1 * np.linalg.inv(Gamma) + mu2 * np.outer(phi, phi))
    eps = F_e - phi @ theta
    return theta + mu2 * Gamma_new @ phi * eps, Gamma_new, eps


def test_rls_step_matches_information_form():
    theta = np.array([1.2, 0.015, 0.3])
    Gamma = np.array([[900.0, 30.0, 5.0], [30.0, 400.0, -2.0], [5.0, -2.0, 100.0]])
    phi = np.array([-2.3, -8.0, 1.0])
    theta_new, Gamma_new, eps = rls_step(theta, Gamma, phi, -7.1, 0.9996, 0.9996, 1e4)
    theta_ref, Gamma_ref, eps_ref = _information_form(theta, Gamma, phi, -7.1, 0.9996, 0.9996)
    assert eps == pytest.approx(eps_ref)
    np.testing.assert_allclose(theta_new, theta_ref, rtol=1e-10)
    np.testing.assert_allclose(Gamma_new, Gamma_ref, rtol=1e-9)
    np.testing.assert_array_equal(Gamma_new, Gamma_new.T)


def test_frozen_covariance_uses_the_a_posteriori_gain():
    theta = np.array([100.0, 1.0, 0.0])
    Gamma = np.diag([1e4, 50.0, 0.0])  # lambda_max == rho_M: frozen
    phi = np.array([1e-3, 2e-2, 1.0])
    theta_new, Gamma_new, eps = rls_step(theta, Gamma, phi, 3.0, 0.9996, 0.9996, 1e4)
    np.testing.assert_array_equal(Gamma_new, Gamma)
    assert eps == 3.0 - phi @ theta
    expected = theta + Gamma @ phi * eps / (1.0 / 0.9996 + phi @ Gamma @ phi)
    np.testing.assert_allclose(theta_new, expected, rtol=1e-12)
    assert abs(3.0 - phi @ theta_new) < abs(eps)  # contractive for any gain


def test_covariance_bound_rho_M_holds_without_excitation():
    """phi = 0: forgetting inflates Gamma by 1/mu1 per step until rho_M, then it is frozen, so
    lambda_max(Gamma) < rho_M / mu1 (Theorem 1's condition); theta does not move and V_theta
    (14) does not grow."""
    theta, Gamma = np.array([2.5, 0.018, 0.1]), PRIOR_GAMMA.copy()
    theta_true = np.array([3.0, 0.02, 0.0])
    v_start = lyapunov_v_theta(theta, Gamma, theta_true)
    frozen_steps, num = 0, 8000
    for _ in range(num):
        frozen_steps += covariance_frozen(Gamma.ravel(), 1e4)
        theta, Gamma, _ = rls_step(theta, Gamma, np.zeros(3), 0.0, 0.9996, 0.9996, 1e4)
        assert np.linalg.eigvalsh(Gamma)[-1] < 1e4 / 0.9996
    np.testing.assert_array_equal(theta, [2.5, 0.018, 0.1])
    assert lyapunov_v_theta(theta, Gamma, theta_true) <= v_start
    # ceil(ln(10) / -ln(0.9996)) = 5756 steps of growth from 1000 to rho_M, then frozen.
    assert frozen_steps == num - int(np.ceil(np.log(10.0) / -np.log(0.9996)))


def _directional_information_form(theta, Gamma, phi, F_e, mu1, mu2):
    """Directional forgetting (Kulhavy) in information form: the information about
    phi^T theta, 1 / (phi^T Gamma phi), is discounted by mu1 and the sample added with weight
    mu2: Gamma_k^-1 = Gamma^-1 - (1 - mu1) phi phi^T / r + mu2 phi phi^T."""
    r = phi @ Gamma @ phi
    information = np.linalg.inv(Gamma) - (1.0 - mu1) * np.outer(phi, phi) / r
    Gamma_new = np.linalg.inv(information + mu2 * np.outer(phi, phi))
    eps = F_e - phi @ theta
    return theta + mu2 * Gamma_new @ phi * eps, Gamma_new, eps


def test_directional_step_matches_information_form_and_forgets_only_along_phi():
    rng = np.random.default_rng(8)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        Gamma = A @ A.T + 0.1 * np.eye(3)
        theta, phi = rng.normal(size=3) * 10.0, rng.normal(size=3)
        F_e = float(rng.normal())
        theta_new, Gamma_new, eps = rls_step(theta, Gamma, phi, F_e, 0.99, 0.98, 1e6,
                                             directional=True)
        theta_ref, Gamma_ref, eps_ref = _directional_information_form(theta, Gamma, phi, F_e,
                                                                      0.99, 0.98)
        assert eps == pytest.approx(eps_ref)
        np.testing.assert_allclose(theta_new, theta_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Gamma_new, Gamma_ref, rtol=1e-8, atol=1e-12)
        assert np.linalg.eigvalsh(Gamma_new)[0] > 0.0
        # Nothing changes along a direction w the sample does not excite (w^T Gamma phi = 0).
        w = np.cross(Gamma @ phi, rng.normal(size=3))
        assert w @ Gamma_new @ w == pytest.approx(w @ Gamma @ w, rel=1e-9)
    # The parameter update is the exponential law's (only Gamma differs).
    theta_exp, _, _ = rls_step(theta, Gamma, phi, F_e, 0.99, 0.98, 1e6)
    np.testing.assert_allclose(theta_new, theta_exp, rtol=1e-12)
    # No excitation at all: nothing moves.
    theta_0, Gamma_0, _ = rls_step(theta, Gamma, np.zeros(3), 3.0, 0.99, 0.98, 1e6,
                                   directional=True)
    np.testing.assert_array_equal(theta_0, theta)
    np.testing.assert_array_equal(Gamma_0, Gamma)


def test_lambda_max_and_the_freeze_test_match_eigvalsh():
    rng = np.random.default_rng(3)
    for _ in range(200):
        A = rng.normal(size=(3, 3)) * rng.uniform(0.01, 100.0, size=3)
        Gamma = A @ A.T
        lam = np.linalg.eigvalsh(Gamma)[-1]
        assert lambda_max_sym3(Gamma.ravel()) == pytest.approx(lam, rel=1e-9)
        for rho in (0.9 * lam, 1.1 * lam, 0.5 * np.trace(Gamma)):
            assert covariance_frozen(Gamma.ravel(), rho) == (lam >= rho)
    assert lambda_max_sym3(np.diag([1.0, 5.0, 2.0]).ravel()) == 5.0


@pytest.mark.parametrize("interpreted", [False, True])
def test_contact_detector_hysteresis_and_debounce(interpreted):
    p = PARAMETERS.pack(force_on=1.0, force_off=0.5, samples_on=3, samples_off=2)
    step = contact_detector_step.py_func if interpreted else contact_detector_step
    state = (False, 0, 0)
    trace = []
    for norm in [1.5, 1.5, 0.2, 1.5, 1.5, 1.5, 0.7, 0.4, 0.7, 0.4, 0.4, 0.9]:
        state = step(*state, norm, p)
        trace.append(state)
    # An interrupted run does not count; 0.7 N (between thresholds) keeps contact; two
    # consecutive samples below 0.5 N release it; 0.9 N does not re-make it.
    assert [s[0] for s in trace] == [False, False, False, False, False, True,
                                     True, True, True, True, False, False]
    assert [s[1] for s in trace[:6]] == [1, 2, 0, 1, 2, 0]
    assert [s[2] for s in trace[5:]] == [0, 0, 1, 0, 1, 0, 0]


def test_latch_sets_the_offset_from_the_window_means():
    """b0 = F_e - D^ x' - K^ (x - x_latch) on the window means, Gamma = Gamma(0), the push
    sign of the mean force on the tool."""
    cfg = RlsConfig(contact_samples_on=4, Gamma0=[10.0, 20.0], Gamma0_offset=30.0)
    p = pack_parameters(cfg)
    L = cfg.length_scale
    axis = AXIS_STATE.zeros()
    view = AXIS_STATE.view(axis)
    view.theta, view.Gamma = [2000.0 * L, 15.0 * L, 0.0], np.ones((3, 3))
    view.x_latch, view.sum_x, view.sum_v, view.sum_F = 0.3, 4 * 0.2995, 4 * -0.01, 4 * -2.0
    latch(axis, p)
    assert view.theta[2] == pytest.approx(-2.0 - 15.0 * -0.01 - 2000.0 * (0.2995 - 0.3))
    np.testing.assert_array_equal(view.Gamma, np.diag([10.0, 20.0, 30.0]))
    assert view.push_sign == 1.0  # F_ext = -F_e = +2 N
    view.sum_F = 4 * 0.1  # below push_sign_threshold: no sign
    latch(axis, pack_parameters(dataclasses.replace(cfg, Gamma0_offset=0.0)))
    assert view.push_sign == 0.0 and view.theta[2] == 0.0  # the paper's two parameters


def test_rest_position_makes_the_kelvin_voigt_model_equal_the_fit():
    x_latch, K, D, b = 0.3, 3000.0, 20.0, 1.2
    x_e = xe_from_offset(x_latch, K, b, 0.005)
    for x, v in ((0.299, 0.01), (0.2985, -0.02)):
        phi_theta = K * (x - x_latch) + D * v + b
        assert K * (x - x_e) + D * v == pytest.approx(phi_theta, rel=1e-12)
    assert xe_from_offset(x_latch, K, 100.0, 0.005) == pytest.approx(x_latch - 0.005)
    assert xe_from_offset(x_latch, 0.0, b, 0.005) == x_latch


def test_directional_forgetting_without_noise_does_not_move_at_all():
    """At the true theta with noise-free data and a constant regressor the a-priori error is
    round-off: theta stays put to 1e-9 relative over 20 s, and Gamma converges (to
    ``r = phi^T Gamma phi = (1 - mu1) / mu2``) instead of growing."""
    cfg = RlsConfig(forgetting="directional")
    L = cfg.length_scale
    theta_true = np.array([3000.0 * L, 20.0 * L, 0.7])
    theta, Gamma = theta_true.copy(), PRIOR_GAMMA.ravel()  # Gamma row major
    theta_new, Gamma_new = np.empty(3), np.empty(9)
    phi = (2.0, 0.0, 1.0)  # 2 mm deflection at rest, normalised
    F_e = float(np.dot(phi, theta_true))
    p = pack_parameters(cfg)
    for _ in range(20_000):
        rls_update(theta, Gamma, phi, F_e, p, theta_new, Gamma_new)
        theta, theta_new, Gamma, Gamma_new = theta_new, theta, Gamma_new, Gamma
    np.testing.assert_allclose(theta, theta_true, rtol=1e-9)
    Gamma = Gamma.reshape(3, 3)
    assert np.dot(phi, Gamma @ phi) == pytest.approx((1 - cfg.mu1) / cfg.mu2, rel=1e-3)
    assert np.linalg.eigvalsh(Gamma)[-1] <= 1000.0 * (1 + 1e-9)


# ---------------------------------------------------------------------------------------------
# Tier 2: one update of the system.

@pytest.mark.parametrize("forgetting", ["exponential", "directional"])
def test_one_update_latches_then_one_rls_step_matches_by_hand(forgetting):
    config = RlsConfig(contact_samples_on=1, forgetting=forgetting)
    L = config.length_scale  # phi = [(x - x_latch) / L, x' / L, 1], theta = [K L, D L, b]
    est = RlsEnvironmentEstimator(config)
    ctx = est.CreateDefaultContext()
    p1, v1, F1 = np.array([0.45, -0.02, 0.30]), np.array([0.0, 0.001, -0.01]), np.array(
        [0.3, -0.2, 4.0])
    _step(est, ctx, p1, v1, F1)
    assert est.is_in_contact(ctx) and est.get_contact_onset_count(ctx) == 1
    np.testing.assert_array_equal(est.get_latched_position(ctx), p1)
    # Latch: b = F_e - D^ x' - K^ (x - x_latch) with the prior K^ = 0, D^ = 0.001.
    theta = est.get_theta(ctx)
    np.testing.assert_allclose(theta[:, 0], 0.0)
    np.testing.assert_allclose(theta[:, 1], 0.001)
    np.testing.assert_allclose(theta[:, 2], -F1 - 0.001 * v1)
    np.testing.assert_allclose(est.get_normalised_theta(ctx), theta * [L, L, 1.0])
    np.testing.assert_array_equal(est.get_covariances(ctx),
                                  np.tile(np.diag([1000.0, 1000.0, 1000.0]), (3, 1, 1)))
    assert est.get_rls_step_count(ctx) == 0
    out = _outputs(est, ctx)
    assert out["in_contact"][0] == 1.0
    np.testing.assert_allclose(out["xe_hat"], p1)  # K^ = 0: no offset correction yet

    # Second sample: one RLS step per axis with phi = [x - x_latch, x', 1], F_e = -F_ext.
    p2, v2, F2 = p1 + [1e-4, -2e-4, -5e-4], np.array([0.002, -0.001, -0.02]), np.array(
        [0.25, -0.1, 5.5])
    Gamma0 = np.diag([1000.0, 1000.0, 1000.0])
    theta_n = theta * [L, L, 1.0]
    step = _information_form if forgetting == "exponential" else _directional_information_form
    expected = [step(theta_n[i], Gamma0, np.array([(p2[i] - p1[i]) / L, v2[i] / L, 1.0]),
                     -F2[i], 0.9996, 0.9996) for i in range(3)]
    _step(est, ctx, p2, v2, F2)
    assert est.get_rls_step_count(ctx) == 1
    np.testing.assert_allclose(est.get_normalised_theta(ctx), [e[0] for e in expected],
                               rtol=1e-8)
    np.testing.assert_allclose(est.get_covariances(ctx), [e[1] for e in expected], rtol=1e-8)
    out = _outputs(est, ctx)
    th = np.array([e[0] for e in expected]) / [L, L, 1.0]  # SI [K_e, D_e, b]
    np.testing.assert_allclose(est.get_theta(ctx), th, rtol=1e-8)
    np.testing.assert_allclose(out["Ke_hat"], np.maximum(th[:, 0], 0.0), rtol=1e-8)
    np.testing.assert_allclose(out["De_hat"], np.maximum(th[:, 1], 0.0), rtol=1e-8)
    # x^_e = x_latch - b/K^ (clipped to 5 mm): K^ (x - x^_e) + D^ x' = phi^T theta.
    for i in range(3):
        if th[i, 0] > 0.0 and abs(th[i, 2] / th[i, 0]) < 0.005:
            assert out["xe_hat"][i] == pytest.approx(p1[i] - th[i, 2] / th[i, 0])


def test_latch_uses_first_sample_of_the_debounce_window():
    est = RlsEnvironmentEstimator(RlsConfig(contact_samples_on=3))
    ctx = est.CreateDefaultContext()
    positions = [[0.0, 0.0, 0.300], [0.0, 0.0, 0.2999], [0.0, 0.0, 0.2998], [0.0, 0.0, 0.2997]]
    forces = [[0, 0, 0.5], [0, 0, 1.2], [0, 0, 1.5], [0, 0, 1.8]]
    for k, (p, f) in enumerate(zip(positions, forces, strict=True)):
        _step(est, ctx, p, [0, 0, -0.1], f)
        assert est.is_in_contact(ctx) == (k == 3)
    np.testing.assert_allclose(est.get_latched_position(ctx), positions[1])
    # b from the window means: F_e = -1.5, x' = -0.1, D^ = 0.001, K^ = 0.
    assert est.get_theta(ctx)[2, 2] == pytest.approx(-1.5 + 0.001 * 0.1)


def _contact_story(num_axes, seed):
    """Inputs through every branch of the update: free space with noise, an approach, contact
    with a varying deflection, NaN and inf samples, force norms exactly at the thresholds, a
    lift-off, a tool pushed into the held surface with no force, and a re-contact 10 mm
    lower."""
    rng = np.random.default_rng(seed)
    rows = []

    def add(x_e, depth, d_dot, force_scale, count):
        for _ in range(count):
            d = depth + 1e-4 * rng.normal()
            position = x_e - d
            force = np.where(d > 0.0, 3000.0 * d + 20.0 * d_dot, 0.0) * force_scale
            rows.append((position, np.full(num_axes, -d_dot) + 1e-3 * rng.normal(size=num_axes),
                         force + rng.uniform(-NOISE, NOISE, num_axes)))

    def at_threshold(x_e, norm, count):  # |F_ext| exactly at a detector threshold
        for _ in range(count):
            rows.append((x_e - 1e-3, np.zeros(num_axes), np.eye(num_axes)[-1] * norm))

    x_e = 0.3 + 0.1 * rng.normal(size=num_axes)
    add(x_e, -3e-3, 0.0, 1.0, 40)  # free space
    at_threshold(x_e, 1.0, 3)
    for k in range(300):  # approach, then a varying deflection
        add(x_e, -1e-3 + 3e-3 * min(k / 100.0, 1.0) + 1e-3 * np.sin(0.05 * k), 0.01, 1.0, 1)
    rows.append((np.full(num_axes, np.nan), np.zeros(num_axes), np.zeros(num_axes)))
    rows.append((x_e, np.full(num_axes, np.inf), np.zeros(num_axes)))
    add(x_e, 2e-3, 0.0, 1.0, 100)
    at_threshold(x_e, 0.5, 3)
    add(x_e, -5e-3, 0.0, 1.0, 40)  # lift off: release
    add(x_e, 5e-3, 0.0, 0.0, 5)  # inside the held surface, no force: it moved
    add(x_e - 0.01, 2e-3, -0.005, 1.0, 200)  # re-contact 10 mm lower
    return rows


@pytest.mark.parametrize("config, num_axes", [
    (RlsConfig(), 3),
    (RlsConfig(forgetting="exponential"), 3),
    (RlsConfig(Gamma0_offset=0.0, contact_samples_on=3, Ke_min=-1e9), 3),
    (RlsConfig(rho_M=1001.0, mu1=0.9, forgetting="exponential"), 3),  # frozen at rho_M
    (RlsConfig(contact_samples_on=4, contact_samples_off=3), 2),
    (RlsConfig(rho_M=1001.0, mu1=0.9), 3),  # closed-form lambda_max, never frozen
])
def test_every_branch_keeps_the_estimate_finite_and_gamma_bounded(config, num_axes):
    """Through every branch of the update: the counters, the contact flag against the detector
    run on the same force norms, Gamma symmetric, positive semi-definite and below
    rho_M / mu1, and the outputs finite."""
    est = RlsEnvironmentEstimator(config, num_axes)
    ctx = est.CreateDefaultContext()
    p = pack_parameters(config)
    detector = (False, 0, 0)
    for x, v, F_ext in _contact_story(num_axes, seed=num_axes):
        _step(est, ctx, x, v, F_ext)
        if np.all(np.isfinite(np.concatenate([x, v, F_ext]))):
            detector = contact_detector_step(*detector, float(np.linalg.norm(F_ext)), p)
        assert est.is_in_contact(ctx) == detector[0]
        Gamma = est.get_covariances(ctx)
        np.testing.assert_array_equal(Gamma, np.swapaxes(Gamma, 1, 2))
        lam = np.linalg.eigvalsh(Gamma)
        assert np.all(lam[:, 0] >= -1e-9 * lam[:, -1])
        assert np.all(lam[:, -1] < config.rho_M / config.mu1)
        for value in _outputs(est, ctx).values():
            assert np.all(np.isfinite(value))
    assert est.get_nan_event_count(ctx) == 2 and est.get_contact_onset_count(ctx) == 2
    assert est.get_rls_step_count(ctx) > 100
    # The exponential law winds up to a low rho_M; directional forgetting does not wind up.
    assert np.all(est.get_freeze_counts(ctx) > 0) == (config.rho_M < 2000.0
                                                      and config.forgetting == "exponential")


# ---------------------------------------------------------------------------------------------
# Tier 3: physical outcomes on synthetic signals.

K_TRUE = np.array([3000.0, 1500.0, 3000.0])
D_TRUE = np.array([20.0, 10.0, 25.0])
XE_TRUE = np.array([0.45, -0.05, 0.02])


@pytest.mark.slow
def test_converges_on_kelvin_voigt_signal():
    """12 s of a 2 +- 1 mm, 1.5 Hz deflection after a 16 mm/s approach: K_e within 2 %,
    D_e within 10 %, x_e within 0.05 mm (the latch alone is 0.1 mm inside the surface)."""
    signal = _kelvin_voigt_signal(12.0, K_TRUE, D_TRUE, XE_TRUE, seed=7)
    est, ctx, _ = _simulate(RlsConfig(), *signal)
    out = _outputs(est, ctx)
    assert out["in_contact"][0] == 1.0 and est.get_contact_onset_count(ctx) == 1
    np.testing.assert_allclose(out["Ke_hat"], K_TRUE, rtol=0.02)
    np.testing.assert_allclose(out["De_hat"], D_TRUE, rtol=0.10)
    np.testing.assert_allclose(out["xe_hat"], XE_TRUE, atol=5e-5)
    latch_error = XE_TRUE - est.get_latched_position(ctx)
    assert np.all(latch_error > 5e-5)  # 0.1 mm here: why x_e must be refined
    assert est.get_nan_event_count(ctx) == 0
    assert np.all(est.get_freeze_counts(ctx) == 0)


@pytest.mark.slow
def test_paper_two_parameter_law_is_biased_by_the_latch():
    """Gamma0_offset = 0 is the paper's law exactly (b = 0, x^_e = x_latch); on the same
    signal the latch error biases K^_e high by several percent (the reason for the offset)."""
    signal = _kelvin_voigt_signal(6.0, K_TRUE[:1].repeat(3), D_TRUE[:1].repeat(3),
                                  XE_TRUE, seed=7)
    est, ctx, _ = _simulate(RlsConfig(Gamma0_offset=0.0), *signal)
    out = _outputs(est, ctx)
    np.testing.assert_array_equal(est.get_theta(ctx)[:, 2], 0.0)
    np.testing.assert_array_equal(est.get_covariances(ctx)[:, 2, :], 0.0)
    np.testing.assert_array_equal(out["xe_hat"], est.get_latched_position(ctx))
    assert np.all(out["Ke_hat"] > 1.03 * K_TRUE[0])


def test_noise_alone_never_makes_contact():
    """Free-space motion with +-0.2 N uniform noise on every axis (norm <= 0.35 N)."""
    rng = np.random.default_rng(11)
    num = 5000
    t = np.arange(num) * DT
    position = np.stack([0.4 + 0.05 * t, 0.02 * np.sin(t), 0.3 - 0.01 * t], axis=1)
    velocity = np.gradient(position, DT, axis=0)
    force = rng.uniform(-NOISE, NOISE, size=(num, 3))
    est, ctx, _ = _simulate(RlsConfig(), position, velocity, force)
    assert est.get_contact_onset_count(ctx) == 0 and not est.is_in_contact(ctx)
    assert est.get_rls_step_count(ctx) == 0
    np.testing.assert_array_equal(_outputs(est, ctx)["Ke_hat"], 0.0)


@pytest.mark.slow
def test_sixty_seconds_at_constant_deflection_stay_bounded():
    """Contact, then 60 s at a constant 2 mm deflection (no excitation of K-vs-offset or D):
    forgetting inflates Gamma until rho_M, then it freezes; estimates and V_theta (14)
    stay bounded and V_theta does not grow beyond the noise floor (the approach alone
    identifies K_e within 3 % with the normalised regressor, so V_theta starts there). The
    paper's exponential forgetting (directional forgetting does not wind up at all: see
    test_directional_forgetting_holds_still_through_a_minute_without_excitation)."""
    config = RlsConfig(forgetting="exponential")
    num, t_ramp = 60_500, 0.2
    t = np.arange(num) * DT
    ramp = t < t_ramp
    d = np.where(ramp, -0.5e-3 + 1.25e-3 * (1.0 - np.cos(np.pi * t / t_ramp)), 2e-3)
    d_dot = np.where(ramp, 1.25e-3 * np.pi / t_ramp * np.sin(np.pi * t / t_ramp), 0.0)
    position = np.stack([np.full(num, 0.4), np.full(num, 0.0), XE_TRUE[2] - d], axis=1)
    velocity = np.stack([np.zeros(num), np.zeros(num), -d_dot], axis=1)
    force_z = np.where(d > 0.0, np.maximum(3000.0 * d + 20.0 * d_dot, 0.0), 0.0)
    rng = np.random.default_rng(5)
    force = np.stack([np.zeros(num), np.zeros(num), force_z], axis=1)
    force += rng.uniform(-NOISE, NOISE, size=force.shape)
    est, ctx, probes = _simulate(config, position, velocity, force, probe_every=500)

    bound = config.rho_M / config.mu1  # at most one step of growth past rho_M
    scale = np.array([config.length_scale, config.length_scale, 1.0])  # theta -> Gamma's coords
    v_theta = []
    for _, theta, Gamma, x_latch in probes:
        for axis in range(3):
            lam = np.linalg.eigvalsh(Gamma[axis])
            assert lam[-1] <= bound and lam[0] >= -1e-9 * lam[-1]
            assert np.all(np.isfinite(theta[axis]))
        b_true = 3000.0 * (x_latch[2] - XE_TRUE[2])
        v_theta.append(lyapunov_v_theta(theta[2] * scale, Gamma[2],
                                        np.array([3000.0, 20.0, b_true]) * scale))
    # z: the approach leaves lambda_max(Gamma) ~ 0.6 (normalised regressor), which grows by
    # 1/mu1 per step to rho_M in ln(1e4 / 0.6) / -ln(mu1) ~ 24 000 steps, then stays frozen;
    # x, y (phi ~ [0, 0, 1]) from Gamma(0) in about 5 700 steps.
    freezes = est.get_freeze_counts(ctx)
    assert np.all(freezes[:2] > 50_000) and freezes[2] > 30_000
    v_theta = np.array(v_theta)
    assert np.all(np.isfinite(v_theta))
    # theta~ ~ N(0, sigma^2 Gamma) gives V_theta ~ sigma^2 chi^2(3), sigma^2 = NOISE^2 / 3 (N^2):
    # at most ten times its mean over the whole minute (no drift while frozen).
    sigma2 = NOISE**2 / 3.0
    assert v_theta[4:].max() <= 10 * 3 * sigma2
    K_hat = np.array([theta[2, 0] for _, theta, _, _ in probes])
    np.testing.assert_allclose(K_hat[2:], 3000.0, rtol=0.03)  # from 1 s on, through the minute
    theta_end = est.get_theta(ctx)[2]
    # The force is still predicted: K^ (x - x_latch) + b^ matches 6 N within the noise.
    predicted = theta_end[0] * (position[-1, 2] - est.get_latched_position(ctx)[2]) + theta_end[2]
    assert predicted == pytest.approx(-force_z[-1], abs=0.1)


def _identify_then_hold(forgetting, hold_seconds, seed=4, noise=NOISE):
    """Synthetic Kelvin-Voigt data with known theta on z: a 0.3 s approach, 2.7 s of a
    2 +- 1 mm, 1.5 Hz deflection (excitation), then ``hold_seconds`` at a constant 2 mm
    deflection (no excitation). Returns the estimator, its context and the probes (every
    0.5 s) from the simulated diagram."""
    excite, t_ramp = 3.0, 0.3
    num = round((excite + hold_seconds) / DT)
    t = np.arange(num) * DT
    w = 2.0 * np.pi * 1.5
    d = np.where(t < t_ramp, -1e-3 + 1.5e-3 * (1.0 - np.cos(np.pi * t / t_ramp)),
                 2e-3 + 1e-3 * np.sin(w * (t - t_ramp)))
    d_dot = np.where(t < t_ramp, 1.5e-3 * np.pi / t_ramp * np.sin(np.pi * t / t_ramp),
                     1e-3 * w * np.cos(w * (t - t_ramp)))
    # Hold: from the first crossing of 2 mm after `excite` s (continuous deflection).
    hold_start = excite + (np.pi - (w * (excite - t_ramp)) % (2 * np.pi)) / w
    hold = t >= hold_start
    d[hold], d_dot[hold] = 2e-3, 0.0
    zeros = np.zeros(num)
    position = np.stack([np.full(num, 0.4), zeros, XE_TRUE[2] - d], axis=1)
    velocity = np.stack([zeros, zeros, -d_dot], axis=1)
    force_z = np.where(d > 0.0, np.maximum(3000.0 * d + 20.0 * d_dot, 0.0), 0.0)
    rng = np.random.default_rng(seed)
    force = np.stack([zeros, zeros, force_z], axis=1)
    force += rng.uniform(-noise, noise, size=force.shape)
    est, ctx, probes = _simulate(RlsConfig(forgetting=forgetting), position, velocity, force,
                                 probe_every=500)
    return est, ctx, probes, hold_start


@pytest.mark.slow
def test_directional_forgetting_holds_still_through_a_minute_without_excitation():
    """After 3 s of excitation the estimate is identified; then 60 s at a constant deflection
    with the +-0.2 N noise. Directional forgetting: Gamma stays bounded by what the data gave
    (no wind-up, never frozen) and K^_e, D^_e do not move (a drift is a trend over the minute:
    both stay within 0.5 % and 5 % of their value at the start of the hold, and within 1 % /
    10 % of the truth). The paper's exponential law on the same data winds Gamma up towards
    the rho_M freeze (Gamma grows by over two decades in 30 s)."""
    est, ctx, probes, hold_start = _identify_then_hold("directional", 60.0)
    t = np.array([p[0] for p in probes])
    K = np.array([p[1][2, 0] for p in probes])
    D = np.array([p[1][2, 1] for p in probes])
    lam = np.array([np.linalg.eigvalsh(p[2][2])[-1] for p in probes])
    start = int(np.searchsorted(t, hold_start + 0.5))
    np.testing.assert_allclose(K[start:], K[start], rtol=0.005)
    np.testing.assert_allclose(D[start:], D[start], rtol=0.05)
    np.testing.assert_allclose(K[start:], 3000.0, rtol=0.01)
    np.testing.assert_allclose(D[start:], 20.0, rtol=0.10)
    assert lam[start:].max() <= 1.01 * lam[start]  # no wind-up
    assert np.all(est.get_freeze_counts(ctx) == 0)
    _, _, probes_exp, _ = _identify_then_hold("exponential", 30.0)
    lam_exp = np.array([np.linalg.eigvalsh(p[2][2])[-1] for p in probes_exp])
    assert lam_exp[-1] >= 100.0 * lam_exp[start]  # winds up (on its way to rho_M)


def test_nan_input_holds_estimate_and_counts():
    est = RlsEnvironmentEstimator(RlsConfig(contact_samples_on=1))
    ctx = est.CreateDefaultContext()
    _step(est, ctx, [0.4, 0.0, 0.300], [0, 0, -0.01], [0, 0, 2.0])
    for k in range(50):
        _step(est, ctx, [0.4, 0.0, 0.300 - 1e-5 * k], [0, 0, -0.01], [0, 0, 2.0 + 0.03 * k])
    state_before = ctx.get_discrete_state(0).get_value().copy()
    out_before = _outputs(est, ctx)
    for bad in ([[np.nan, 0, 0.3], [0, 0, 0], [0, 0, 3.0]],
                [[0.4, 0, 0.3], [0, np.inf, 0], [0, 0, 3.0]],
                [[0.4, 0, 0.3], [0, 0, 0], [0, 0, -np.inf]]):
        _step(est, ctx, *bad)
    assert est.get_nan_event_count(ctx) == 3
    state_after = ctx.get_discrete_state(0).get_value()
    changed = np.flatnonzero(state_after != state_before)
    assert len(changed) == 1  # only the counter
    for name, value in _outputs(est, ctx).items():
        np.testing.assert_array_equal(value, out_before[name])
        assert np.all(np.isfinite(value))
    _step(est, ctx, [0.4, 0.0, 0.2994], [0, 0, -0.01], [0, 0, 3.6])
    assert est.get_rls_step_count(ctx) == 51


def test_release_outputs_prior_and_recontact_relatches():
    config = RlsConfig()
    est = RlsEnvironmentEstimator(config)
    ctx = est.CreateDefaultContext()
    rng = np.random.default_rng(2)
    K, D = 3000.0, 20.0

    def press(x_e, duration, phase=0.0):
        for k in range(int(duration / DT)):
            t = k * DT
            d = 2e-3 + 1e-3 * np.sin(2 * np.pi * 1.5 * t + phase)
            d_dot = 1e-3 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t + phase)
            _step(est, ctx, [0.4, 0.0, x_e - d], [0, 0, -d_dot],
                  [0, 0, K * d + D * d_dot] + rng.uniform(-NOISE, NOISE, 3))

    press(0.30, 2.0)
    Ke_in_contact = _outputs(est, ctx)["Ke_hat"][2]
    assert Ke_in_contact > 1000.0
    xe_first = _outputs(est, ctx)["xe_hat"].copy()
    theta_first = est.get_theta(ctx).copy()
    for _ in range(config.contact_samples_off + 5):  # lift off
        _step(est, ctx, [0.4, 0.0, 0.305], [0, 0, 0], rng.uniform(-NOISE, NOISE, 3))
    out = _outputs(est, ctx)
    assert out["in_contact"][0] == 0.0
    np.testing.assert_array_equal(out["Ke_hat"], config.Ke_prior)
    np.testing.assert_array_equal(out["De_hat"], config.De_prior)
    np.testing.assert_array_equal(out["xe_hat"], xe_first)  # last contact's estimate held
    np.testing.assert_array_equal(est.get_theta(ctx)[:, :2], theta_first[:, :2])

    press(0.29, 0.02)  # the surface is now 10 mm lower: a fresh latch there
    assert est.get_contact_onset_count(ctx) == 2
    assert abs(est.get_latched_position(ctx)[2] - 0.29) < 3e-3
    assert _outputs(est, ctx)["Ke_hat"][2] >= 0.5 * Ke_in_contact  # warm start
    press(0.29, 2.0, phase=0.1)
    assert _outputs(est, ctx)["xe_hat"][2] == pytest.approx(0.29, abs=1e-3)


# ---------------------------------------------------------------------------------------------
# Bad input.

BAD_FIELDS = [
    ("mu1", 0.0), ("mu1", 1.01), ("mu2", 0.0), ("mu2", 2.5), ("rho_M", -1.0),
    ("Gamma0", [0.0, 1000.0]), ("Gamma0", [1000.0, -1.0]), ("Gamma0", [2e4, 1000.0]),
    ("Gamma0", [1000.0]), ("Gamma0_offset", -1e-3), ("Gamma0_offset", 2e4), ("period", 0.0),
    ("contact_force_on", 0.0), ("contact_force_off", -0.1), ("contact_force_off", 1.5),
    ("contact_samples_on", 0), ("contact_samples_off", 2.5), ("De_prior", -1.0),
    ("xe_correction_max", 0.0), ("mu1", float("nan")), ("Ke_prior", -1.0),
    ("Ke_min", float("inf")), ("De_min", float("nan")), ("contact_samples_on", True),
    ("period", -0.001), ("forgetting", "none"),
]


@pytest.mark.parametrize("name, value", BAD_FIELDS)
def test_validate_names_the_field(name, value):
    config = dataclasses.replace(RlsConfig(), **{name: value})
    with pytest.raises(ConfigError, match=rf"^estimator\.{name}: ") as info:
        config.validate("estimator")
    assert info.value.field == f"estimator.{name}"
    with pytest.raises(ConfigError, match=rf"estimator\.{name}"):
        RlsEnvironmentEstimator(config)


def test_default_config_is_valid():
    RlsConfig().validate("estimator")


def test_last_estimate_is_held_for_the_planner_until_the_world_contradicts_it():
    """Ke_last / De_last keep the last contact's estimate after a release (the MPC plans with
    it), push_sign is the direction the floor pushed (+z only), and a tool standing where that
    estimate predicts a push while no force is measured drops it back to the prior."""
    config = RlsConfig()
    est = RlsEnvironmentEstimator(config)
    ctx = est.CreateDefaultContext()
    rng = np.random.default_rng(3)
    K, D = 3000.0, 20.0
    np.testing.assert_array_equal(est.GetOutputPort("push_sign").Eval(ctx), 0.0)
    np.testing.assert_array_equal(est.GetOutputPort("Ke_last").Eval(ctx), config.Ke_prior)
    for k in range(2000):
        t = k * DT
        d = 2e-3 + 1e-3 * np.sin(2 * np.pi * 1.5 * t)
        d_dot = 1e-3 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
        _step(est, ctx, [0.4, 0.0, 0.30 - d], [0, 0, -d_dot],
              [0, 0, K * d + D * d_dot] + rng.uniform(-NOISE, NOISE, 3))
    Ke_in_contact = _outputs(est, ctx)["Ke_hat"].copy()
    np.testing.assert_array_equal(est.GetOutputPort("push_sign").Eval(ctx), [0.0, 0.0, 1.0])
    for _ in range(config.contact_samples_off + 5):  # lift off, 5 mm above the surface
        _step(est, ctx, [0.4, 0.0, 0.305], [0, 0, 0], rng.uniform(-NOISE, NOISE, 3))
    assert _outputs(est, ctx)["in_contact"][0] == 0.0
    np.testing.assert_array_equal(_outputs(est, ctx)["Ke_hat"], config.Ke_prior)
    np.testing.assert_allclose(est.GetOutputPort("Ke_last").Eval(ctx), Ke_in_contact)
    assert est.GetOutputPort("Ke_last").Eval(ctx)[2] > 1000.0
    # 5 mm inside the held surface (a 15 N push predicted) and no force: the surface moved.
    _step(est, ctx, [0.4, 0.0, 0.295], [0, 0, 0], rng.uniform(-NOISE, NOISE, 3))
    np.testing.assert_array_equal(est.GetOutputPort("Ke_last").Eval(ctx), config.Ke_prior)
    np.testing.assert_array_equal(est.GetOutputPort("De_last").Eval(ctx), config.De_prior)
