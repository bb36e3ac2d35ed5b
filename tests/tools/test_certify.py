"""Certificates (mfi_drake/tools/certify): each against synthetic signals with known answers
(Theorem 1, Theorem 2, Remark 6), then ``mfi-drake certify`` on real short c1 runs."""

import json
import math

import numpy as np
import pytest

from mfi_drake.control.estimator import lyapunov_v_theta, rls_step
from mfi_drake.control.target_model import TargetModelConfig, TargetModelScheduler, smoothstep
from mfi_drake.robot import panda
from mfi_drake.run.cli import main
from mfi_drake.tools import certify as C
from mfi_drake.tools.certify.remark6 import remark6_on_run

DT = 0.001
T = np.arange(0.0, 1.0 + DT / 2, DT)
LAMBDA_KS, K_R2, EPS = 1.0, 10.0, 0.05
A = 2.0 * LAMBDA_KS / K_R2                     # exponential rate of (29)
B = EPS * math.sqrt(2.0 / K_R2)                # sqrt(V) coefficient of (29)
CONSTANTS = C.Theorem2Constants(LAMBDA_KS, K_R2, EPS)


def comparison_solution(t, V0, slowdown=1.0):
    """V(t) of V' = -(A V + B sqrt(V)) / slowdown (the equality case of (29) for slowdown 1):
    with W = sqrt(V), W' = -(A W + B) / (2 slowdown)."""
    a, b = A / (2 * slowdown), B / (2 * slowdown)
    W = (math.sqrt(V0) + b / a) * np.exp(-a * t) - b / a
    return np.maximum(W, 0.0) ** 2


# -- Theorem 2 ---------------------------------------------------------------------------------
def test_theorem2_decreasing_V_at_the_bound_passes():
    V = comparison_solution(T, 1.0)
    result = C.theorem2_certificate(T, V, CONSTANTS, tolerance=1e-6)
    assert result["status"] == "pass"
    assert result["counts"]["steps_tested"] == len(T) - 1
    assert result["margin"] > -1e-6          # the equality case: margin ~ 0 (O(dt^2))
    assert abs(result["margin"]) < 1e-5


def test_theorem2_too_slow_decay_fails_from_the_start():
    V = comparison_solution(T, 1.0, slowdown=2.0)   # decays at half the guaranteed rate
    result = C.theorem2_certificate(T, V, CONSTANTS)
    assert result["status"] == "fail"
    assert result["counts"]["steps_violating"] == len(T) - 1
    # the worst excess is where V (hence the bound) is largest: the first step
    assert result["worst_time"] == pytest.approx(0.0)
    # excess at t = 0: V' - bound = (A + B)/2 (V0 = 1, slowdown 2)
    assert result["margin"] == pytest.approx(-(A + B) / 2, rel=1e-2)


def _decay_with_bump(start=0.6, width=0.02, height=0.05):
    V = np.exp(-5.0 * A * T)        # well inside the bound
    bump = np.array([smoothstep((t - start) / width) for t in T])
    return V + height * bump


def test_theorem2_growth_fails_at_the_right_time():
    V = _decay_with_bump()
    result = C.theorem2_certificate(T, V, CONSTANTS)
    assert result["status"] == "fail"
    assert 0.6 <= result["worst_time"] <= 0.62
    assert result["worst_time"] == pytest.approx(0.61, abs=0.002)   # steepest rise
    assert result["counts"]["steps_violating"] <= 21


def test_theorem2_layer_bound_from_the_proof():
    """Inside the layer the bound is -(2 lam/k'') V - (d/phi) |s_w|^2 + (d - eps) |s_w|: it is
    negative once |s_w| > phi (1 - eps/d), equals (29)'s exponential part plus -eps phi at
    the layer's edge, and with d = eps (bounds of zero) it asks V to decay everywhere."""
    phi, d, eps = 0.25, 20.0, 0.5
    n = np.array([0.0, 0.5 * phi, phi * (1 - eps / d), phi])
    V = np.full(4, 0.01)
    constants = C.Theorem2Constants(LAMBDA_KS, K_R2, eps)
    rate = C.theorem2_layer_bound_rate(V, n, np.full(4, d), phi, constants)
    base = -(2 * LAMBDA_KS / K_R2) * 0.01
    assert rate[0] == pytest.approx(base)
    assert rate[1] > base                                          # V may rise deep inside
    assert rate[2] == pytest.approx(base)                          # the turning radius
    assert rate[3] == pytest.approx(base - eps * phi)              # the edge
    zero_bounds = C.theorem2_layer_bound_rate(V, n, np.full(4, eps), phi, constants)
    assert np.all(zero_bounds <= base)


def test_theorem2_layer_steps_are_tested_and_catch_a_rising_V():
    """With ``layer`` the steps inside it are tested (not excluded): a V that holds within the
    layer bound passes with every step tested; one pushed up by an error beyond d - eps fails
    at the step where it starts."""
    n = len(T)
    s_w = np.full(n, 0.01)
    V = np.full(n, 1e-4)                       # constant: V' = 0 <= -a V + (d - eps - ...) s_w
    layer = C.BoundaryLayer(s_w, np.full(n, 5.0), 0.25)
    ok = C.theorem2_certificate(T, V, CONSTANTS, None, 1e-4, layer=layer)
    assert ok["status"] == "pass" and ok["counts"]["steps_tested_layer"] == n - 1
    small = C.BoundaryLayer(s_w, np.full(n, EPS), 0.25)  # d = eps: V must decay, it rises
    V2 = np.where(T < 0.5, 1e-4 * np.exp(-T), 1e-4 * np.exp(-0.5) + 0.01 * (T - 0.5))
    bad = C.theorem2_certificate(T, V2, CONSTANTS, None, 1e-4, layer=small)
    assert bad["status"] == "fail"
    assert bad["first_violation_time"] == pytest.approx(0.5, abs=2 * DT)


def test_theorem2_masks_report_not_applicable_samples():
    V = _decay_with_bump()
    V[100] = np.nan
    saturated = (T >= 0.595) & (T <= 0.625)
    result = C.theorem2_certificate(T, V, CONSTANTS,
                                    {"torque_saturation": saturated})
    assert result["status"] == "pass"
    assert result["counts"]["not_applicable"]["torque_saturation"] == int(saturated.sum())
    assert result["counts"]["not_applicable"]["non_finite"] == 1
    # every step touching a masked sample is out: 2 around the NaN, 31 + 1 around the window
    assert result["counts"]["steps_tested"] == len(T) - 1 - 2 - (int(saturated.sum()) + 1)


def test_theorem2_step_masks_drop_reset_steps_only():
    V = np.exp(-5.0 * A * T)
    V[600:] += 0.05                 # a jump between samples 599 and 600 (a re-anchored s)
    assert C.theorem2_certificate(T, V, CONSTANTS)["worst_time"] == \
        pytest.approx(0.599)
    reset = np.zeros(len(T) - 1, bool)
    reset[599] = True
    result = C.theorem2_certificate(T, V, CONSTANTS,
                                    steps_not_applicable={"reference_reset": reset})
    assert result["status"] == "pass"
    assert result["counts"]["steps_not_applicable"] == {"reference_reset": 1}
    assert result["counts"]["steps_tested"] == len(T) - 2


def test_theorem2_all_masked_is_not_applicable_not_a_pass():
    V = _decay_with_bump()
    result = C.theorem2_certificate(T, V, CONSTANTS,
                                    {"boundary_layer": np.ones(len(T), bool)})
    assert result["status"] == "not_applicable" and result["vacuous"]
    assert result["insufficient_coverage"]
    assert result["counts"]["steps_tested"] == 0


def test_theorem2_below_the_tested_fraction_of_a_phase_is_not_applicable():
    """The same passing signal, tested on 30 % of its contact phase: not applicable."""
    V = np.exp(-2.0 * (2 * LAMBDA_KS / K_R2) * T)
    contact = T >= 0.5
    layer = contact & (T < 0.85)                 # 70 % of the contact steps masked
    phases = {"contact_free": ~contact, "contact": contact}
    result = C.theorem2_certificate(T, V, CONSTANTS, {"boundary_layer": layer},
                                    phases=phases, min_tested_fraction=0.5)
    assert result["status"] == "not_applicable" and result["margin"] > 0
    assert result["tested_fraction"]["contact"] == pytest.approx(0.3, abs=0.01)
    assert result["tested_fraction"]["contact_free"] == pytest.approx(1.0, abs=0.01)
    assert "contact 30 %" in result["reason"]
    passing = C.theorem2_certificate(T, V, CONSTANTS, {"boundary_layer": layer},
                                     phases=phases, min_tested_fraction=0.25)
    assert passing["status"] == "pass"


def test_operational_space_kinematics_order_and_inertia():
    """x' = J_v q' matches the tool point's finite-difference velocity (rows [v; w] as s), and
    M_O is symmetric positive definite with the translational block of a few kg."""
    from pydrake.multibody.tree import JacobianWrtVariable  # noqa: F401 (pydrake loaded)

    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    v = np.array([0.1, -0.2, 0.15, 0.1, -0.3, 0.2, 0.4])
    q = np.array([panda.Q_HOME + v * t for t in (0.0, 1e-6)])
    M_O, x_dot, _ = C.operational_space_kinematics(q, np.array([v, v]), plant)
    positions = []
    for qi in q:
        plant.SetPositions(context, qi)
        positions.append(frame.CalcPoseInWorld(context).translation())
    np.testing.assert_allclose(x_dot[0], (positions[1] - positions[0]) / 1e-6, rtol=1e-4,
                               atol=1e-8)
    np.testing.assert_allclose(M_O[0], M_O[0].T, atol=1e-9)
    eig = np.linalg.eigvalsh(M_O[0])
    assert eig[0] > 0
    trans = np.linalg.eigvalsh(M_O[0][:3, :3])
    assert 0.5 < trans[0] and trans[-1] < 50.0   # kg


def test_lyapunov_v():
    s = np.array([[1.0, 0, 0, 0, 0, 2.0]])
    M = np.diag([2.0, 1, 1, 1, 1, 3.0])[None]
    assert C.lyapunov_v(s, M)[0] == pytest.approx(0.5 * (2.0 + 12.0))


# -- Theorem 1 ---------------------------------------------------------------------------------
def _rls_run(noise=0.05, seed=0, n=2000):
    """The discrete RLS (13) on exact Kelvin-Voigt data plus noise; returns the logged-style
    estimate (before each update), Gamma, data and residual of the true model."""
    rng = np.random.default_rng(seed)
    theta_true = np.array([3.0, 0.05, 0.5])             # [K L, D L, b] with L = 1 mm
    t = np.arange(n) * DT
    deflection = -(2.0 + 1.0 * np.sin(2 * np.pi * 1.5 * t))            # mm
    velocity = -(2 * np.pi * 1.5) * np.cos(2 * np.pi * 1.5 * t)        # mm/s
    phi = np.column_stack([deflection, velocity, np.ones(n)])
    F_e = phi @ theta_true + noise * rng.standard_normal(n)
    theta, Gamma = np.array([0.0, 0.001, 0.0]), np.diag([1000.0, 1000.0, 1000.0])
    V, thetas = np.zeros(n), np.zeros((n, 3))
    for k in range(n):
        thetas[k] = theta
        V[k] = lyapunov_v_theta(theta, Gamma, theta_true)
        theta, Gamma, _ = rls_step(theta, Gamma, phi[k], F_e[k], 0.9996, 0.9996, 1e4)
    w = F_e - phi @ theta_true
    return t, V, thetas, w


def test_theorem1_rls_stays_within_its_least_squares_bound():
    t, V, thetas, w = _rls_run()
    onset = np.zeros(len(t), bool)
    onset[0] = True
    updated = np.ones(len(t), bool)
    bound = C.rls_residual_bound(V, w, onset, updated, np.zeros(len(t), bool), 0.9996, 0.9996)
    result = C.theorem1_certificate(t, V, bound, np.ones(len(t)), tolerance=1e-9)
    assert result["status"] == "pass"
    assert result["margin"] >= 0.0
    assert abs(thetas[-1, 0] / 3.0 - 1.0) < 0.05       # and the estimate converges
    # without noise the bound is V_theta(0) mu1^k: V_theta decays at least that fast
    t, V, _, w = _rls_run(noise=0.0)
    bound = C.rls_residual_bound(V, w, onset, updated, np.zeros(len(t), bool), 0.9996, 0.9996)
    np.testing.assert_allclose(bound, V[0] * 0.9996 ** np.arange(len(t)), rtol=1e-9)
    assert np.all(V <= bound * (1 + 1e-9))


def test_theorem1_growing_V_theta_fails_at_the_right_time():
    t, V, _, w = _rls_run()
    onset = np.zeros(len(t), bool)
    onset[0] = True
    bound = C.rls_residual_bound(V, w, onset, np.ones(len(t), bool),
                                 np.zeros(len(t), bool), 0.9996, 0.9996)
    # an estimate driven away from the truth around t = 1.2 s (what no RLS fit can do)
    k = int(round(1.2 / DT))
    grown = V + 3.0 * bound[k] * np.exp(-((t - 1.2) / 0.02) ** 2)
    result = C.theorem1_certificate(t, grown, bound, np.ones(len(t)))
    assert result["status"] == "fail"
    assert result["worst_time"] == pytest.approx(1.2, abs=0.01)
    assert result["counts"]["samples_above_bound"] > 0


def test_theorem1_non_finite_fails_and_no_contact_is_not_applicable():
    t = T
    V = np.ones(len(t))
    B = 2 * np.ones(len(t))
    V[500] = np.nan
    assert C.theorem1_certificate(t, V, B, np.ones(len(t)))["worst_time"] == pytest.approx(0.5)
    assert C.theorem1_certificate(t, V, B, np.ones(len(t)))["status"] == "fail"
    assert C.theorem1_certificate(t, V, B, np.zeros(len(t)))["status"] == "not_applicable"



def _rls_against_truth(theta_true, phi, noise, mu1=0.9996, rho_M=1e4, seed=0):
    """rls_step on data of a (possibly time-varying) truth theta_true (n, 3): V_theta at the
    truth before each update, the truth's residual, drift |Delta|_{Gamma^-1}, frozen flags."""
    rng = np.random.default_rng(seed)
    n = len(phi)
    F_e = np.sum(phi * np.vstack([theta_true[1:], theta_true[-1:]]), 1) \
        + noise * rng.standard_normal(n)
    theta, Gamma = theta_true[0] + [0.5, 0.02, -0.2], np.diag([1000.0, 1000.0, 1000.0])
    V, drift, frozen, error, lam = (np.zeros(n) for _ in range(5))
    for k in range(n):
        V[k] = lyapunov_v_theta(theta, Gamma, theta_true[k])
        if k + 1 < n:
            drift[k] = math.sqrt(lyapunov_v_theta(theta_true[k + 1], Gamma, theta_true[k]))
        lam[k] = np.linalg.eigvalsh(Gamma)[-1]
        frozen[k] = lam[k] >= rho_M
        error[k] = abs(theta[0] - theta_true[k, 0])
        theta, Gamma, _ = rls_step(theta, Gamma, phi[k], F_e[k], mu1, 0.9996, rho_M)
    w = F_e - np.sum(phi * np.vstack([theta_true[1:], theta_true[-1:]]), 1)
    return V, w, drift, frozen.astype(bool), error, lam


def _excited_regressor(n=2000):
    t = np.arange(n) * DT
    deflection = -(2.0 + 1.0 * np.sin(2 * np.pi * 1.5 * t))
    velocity = -(2 * np.pi * 1.5) * np.cos(2 * np.pi * 1.5 * t)
    return t, np.column_stack([deflection, velocity, np.ones(n)])


def test_theorem1_truth_bound_holds_for_a_drifting_truth_and_needs_its_drift_term():
    """A stiffness that ramps 3 -> 4.5 (normalised) over the run: V_theta at the moving truth
    stays within the bound with the drift term; the bound without it (the constant-truth
    recursion) is violated, so the drift term is what makes the check a theorem."""
    t, phi = _excited_regressor()
    truth = np.column_stack([3.0 + 1.5 * t / t[-1], np.full(len(t), 0.05),
                             np.full(len(t), 0.5)])
    V, w, drift, frozen, _, _ = _rls_against_truth(truth, phi, noise=0.05)
    onset = np.zeros(len(t), bool)
    onset[0] = True
    updated = np.ones(len(t), bool)
    B = C.rls_truth_bound(V, w, drift, onset, updated, frozen, 0.9996, 0.9996)
    assert C.theorem1_certificate(t, V, B, np.ones(len(t)), 1e-9)["status"] == "pass"
    B0 = C.rls_truth_bound(V, w, np.zeros(len(t)), onset, updated, frozen, 0.9996, 0.9996)
    assert C.theorem1_certificate(t, V, B0, np.ones(len(t)), 1e-9)["status"] == "fail"


def test_theorem1_without_ground_truth_is_not_applicable():
    result = C.theorem1_on_run({"x": np.zeros((3, 3))}, {"environment": {}}, None, 2, 0.05)
    assert result["status"] == "not_applicable"
    assert "no ground truth" in result["reason"]


def test_estimator_with_a_huge_rho_M_and_fast_forgetting_keeps_theorem1():
    """Negative control 4 (rho_M = 1e12, mu1 = 0.9, an unexcited contact: constant deflection,
    no velocity): Theorem 1 still holds -- V_theta is bounded, which is all it promises -- and
    the estimate does not run away here, but the error bound it implies,
    sqrt(lambda_max(Gamma) B), grows from about 1e2 to about 1e7: the guarantee goes vacuous,
    it is not violated. (docs/guarantees.md: this control does not fail.)"""
    n = 1500
    phi = np.column_stack([np.full(n, -2.0), np.zeros(n), np.ones(n)])
    truth = np.tile([3.0, 0.05, 0.5], (n, 1))
    t = np.arange(n) * DT
    onset = np.zeros(n, bool)
    onset[0] = True
    bounds = {}
    for mu1, rho_M in ((0.9996, 1e4), (0.9, 1e12)):
        V, w, drift, frozen, error, lam = _rls_against_truth(truth, phi, 0.05, mu1, rho_M)
        B = C.rls_truth_bound(V, w, drift, onset, np.ones(n, bool), frozen, mu1, 0.9996)
        assert C.theorem1_certificate(t, V, B, np.ones(n), 1e-9)["status"] == "pass"
        bounds[mu1] = math.sqrt(lam.max() * np.nanmax(B))
        assert error.max() < 0.6            # |K~| stays below its initial 0.5 (+ noise)
    assert bounds[0.9] > 1e4 * bounds[0.9996]

# -- Remark 6 ----------------------------------------------------------------------------------
def _schedule(config: TargetModelConfig, start=0.3):
    """The scheduler's matrices along its own engage transition starting at ``start``."""
    scheduler = TargetModelScheduler(config)
    sigma = np.clip((T - start) / scheduler.engage_duration, 0.0, 1.0)
    Md, Dd, Kd, _ = (np.array(m) for m in zip(*(scheduler.matrices(s) for s in sigma),
                                              strict=True))
    return scheduler, Md, Dd, Kd


def test_passivity_of_the_paper_schedule():
    scheduler, Md, Dd, Kd = _schedule(TargetModelConfig())
    result = C.passivity_certificate(T, Md, Dd, Kd)
    assert scheduler.engage_is_passive
    assert result["status"] == "pass"
    assert result["stiffness_increase_time"] is None
    assert result["counts"]["steps_violating_stiffness"] == 0


def test_passivity_catches_a_stiffness_increase_at_its_time():
    config = TargetModelConfig(Kd_contact=[300.0, 300.0, 600.0, 0.5, 0.5, 0.5], T_switch=0.2,
                               Kd_rate_max=[1e6] * 6)
    scheduler, Md, Dd, Kd = _schedule(config, start=0.5)
    result = C.passivity_certificate(T, Md, Dd, Kd)
    assert not scheduler.engage_is_passive
    assert result["status"] == "fail"
    assert result["worst_axis"] == 2
    # steepest rise of the smoothstep: the middle of the transition, 1.5 * 300 / 0.2 N/m/s
    assert result["stiffness_increase_time"] == pytest.approx(0.6, abs=0.002)
    assert result["stiffness_margin"] == pytest.approx(-1.5 * 300 / 0.2, rel=1e-3)


def test_passivity_catches_an_inertia_increase_faster_than_2_Dd():
    Md = np.ones((len(T), 6))
    Md[:, 0] = 1.0 + 50.0 * np.clip(T - 0.4, 0.0, 0.1)       # M_d' = 50 kg/s for 0.1 s
    Dd = 10.0 * np.ones((len(T), 6))
    Kd = 300.0 * np.ones((len(T), 6))
    result = C.passivity_certificate(T, Md, Dd, Kd)
    assert result["status"] == "fail"
    assert result["damping_margin"] == pytest.approx(2 * 10.0 - 50.0, rel=1e-6)
    assert 0.4 <= result["worst_time"] < 0.5


def test_passivity_without_a_target_model_is_not_applicable():
    nan = np.full((len(T), 6), np.nan)
    assert C.passivity_certificate(T, nan, nan, nan)["status"] == "not_applicable"


def _target_model_response(Kd_of_t, Dd=8.0, Md=1.0, Kf=-0.5, substeps=20, injected=None):
    """Integrates M e'' + D e' + K(t) e = -K_f e_f + F_inj(t) on three axes (e_f a sine),
    sampled at 1 ms; ``injected(t)`` (3,) a force outside the port (as a reaching term)."""
    h = DT / substeps
    e, ed = np.array([0.01, -0.005, 0.002]), np.zeros(3)
    E, ED, EF, KD, FI = [], [], [], [], []
    for t in T:
        ef = np.array([1.0, 0.5, -1.0]) * math.sin(2 * math.pi * 2 * t)
        E.append(e.copy())
        ED.append(ed.copy())
        EF.append(ef)
        KD.append(Kd_of_t(t))
        FI.append(np.zeros(3) if injected is None else injected(t))
        for j in range(substeps):
            tj = t + j * h
            ef_j = np.array([1.0, 0.5, -1.0]) * math.sin(2 * math.pi * 2 * tj)
            f_j = np.zeros(3) if injected is None else injected(tj)
            acc = (-Kf * ef_j - Dd * ed - Kd_of_t(tj) * e + f_j) / Md
            ed = ed + h * acc
            e = e + h * ed
    n = len(T)
    ones = np.ones((n, 3))
    out = (np.array(E), np.array(ED), Md * ones, np.array(KD)[:, None] * ones, Kf * ones,
           np.array(EF))
    return out if injected is None else out + (np.sum(np.array(ED) * np.array(FI), 1),)


def test_energy_balance_of_the_target_model_closes():
    """On the target model itself V_e' = P + S: the excess stays at integration error."""
    e, ed, Md, Kd, Kf, ef = _target_model_response(lambda t: 300.0)
    result = C.energy_balance_certificate(
        T, e, ed, ef, C.TargetModelLog(Md, Kd, Kf, 8.0 * np.ones_like(Md)), tolerance=1e-5)
    assert result["status"] == "pass"
    assert abs(result["excess_final"]) < 1e-5
    assert result["schedule_energy"] < -1e-3        # the damping's dissipation is supplied


def test_energy_balance_is_not_the_passivity_test():
    """A stiffness increase breaks passivity (Remark 6) but not the balance: its energy is
    the schedule term 1/2 e^T K_d' e, supplied on the right-hand side."""
    def Kd(t):
        return 300.0 + 3000.0 * smoothstep((t - 0.5) / 0.05)

    e, ed, Md, Kd_arr, Kf, ef = _target_model_response(Kd, Dd=0.5)
    result = C.energy_balance_certificate(
        T, e, ed, ef, C.TargetModelLog(Md, Kd_arr, Kf, 0.5 * np.ones_like(Md)), tolerance=1e-4)
    assert result["status"] == "pass"
    Md6, Kd6 = np.hstack([Md, Md]), np.hstack([Kd_arr, Kd_arr])
    assert C.passivity_certificate(T, Md6, np.full_like(Md6, 0.5), Kd6)["status"] == "fail"


def test_energy_balance_catches_energy_from_outside_the_port():
    """A force outside the port (what a reaching term that does not vanish is) from 0.5 s on:
    the balance fails there and the reported reaching energy matches the excess."""
    def push(t):
        return np.array([0.0, 0.0, 2.0]) * (t >= 0.5)

    e, ed, Md, Kd, Kf, ef, R = _target_model_response(lambda t: 300.0, injected=push)
    result = C.energy_balance_certificate(
        T, e, ed, ef, C.TargetModelLog(Md, Kd, Kf, 8.0 * np.ones_like(Md)), R, tolerance=1e-4)
    assert result["status"] == "fail"
    assert result["worst_time"] >= 0.5
    assert result["reaching_energy"] == pytest.approx(result["excess_final"], rel=0.05,
                                                      abs=1e-5)


def test_energy_balance_skips_storage_resets():
    e, ed, Md, Kd, Kf, ef = _target_model_response(lambda t: 300.0)
    e = e.copy()
    e[600:] += 0.05                             # a re-anchoring jump between 599 and 600
    jumps = np.zeros(len(T) - 1, bool)
    jumps[599] = True
    model = C.TargetModelLog(Md, Kd, Kf)
    assert C.energy_balance_certificate(T, e, ed, ef, model)["status"] == "fail"
    result = C.energy_balance_certificate(T, e, ed, ef, model, jumps=jumps, tolerance=1e-3)
    assert result["counts"]["not_applicable"]["storage_reset"] == 1


def test_energy_balance_leaves_out_the_axis_steps_where_24_is_not_claimed():
    """The balance is a sum over axes: a (step, axis) mask removes exactly those terms. The
    push on z from 0.5 s fails the balance; masked on z from 0.5 s it passes, its reaching
    energy reported under the mask's reason; the same push on x is still caught when z is
    masked."""
    def push_z(t):
        return np.array([0.0, 0.0, 2.0]) * (t >= 0.5)

    e, ed, Md, Kd, Kf, ef, R = _target_model_response(lambda t: 300.0, injected=push_z)
    model = C.TargetModelLog(Md, Kd, Kf, 8.0 * np.ones_like(Md))
    R_axes = ed * np.array([push_z(t) for t in T])          # the push's power per axis
    mask = np.zeros((len(T) - 1, 3), bool)
    mask[T[:-1] >= 0.5 - 1e-9, 2] = True
    assert C.energy_balance_certificate(T, e, ed, ef, model, R_axes,
                                        tolerance=1e-4)["status"] == "fail"
    held = C.energy_balance_certificate(T, e, ed, ef, model, R_axes, tolerance=1e-4,
                                        axes_not_applicable={"force_not_admitted": mask})
    assert held["status"] == "pass" and abs(held["excess_final"]) < 1e-4
    assert held["counts"]["not_applicable"]["force_not_admitted"] == np.count_nonzero(mask[:, 2])
    assert held["reaching_energy_not_applicable"]["force_not_admitted"] == pytest.approx(
        float(np.sum(R)) * DT, rel=0.05)
    assert held["counts"]["axis_steps_tested_fraction"] == pytest.approx(1 - mask.mean())

    def push_x(t):
        return np.array([2.0, 0.0, 0.0]) * (t >= 0.5)

    e, ed, Md, Kd, Kf, ef, R = _target_model_response(lambda t: 300.0, injected=push_x)
    caught = C.energy_balance_certificate(T, e, ed, ef, model, R, tolerance=1e-4,
                                          axes_not_applicable={"force_not_admitted": mask})
    assert caught["status"] == "fail" and caught["worst_time"] >= 0.5


def test_unadmitted_and_held_axis_steps_follow_the_switch():
    """``force_not_admitted``: in contact, on the force axes, while ``w = K_f / K_f^force`` is
    below 1 (either end of a step). ``integration_held``: the translational axes with
    ``K_f^force = 0`` once ``w > 0``, in contact or not (the compensator holds on ``w``)."""
    n = 8
    Kf_force = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])
    Kf = np.zeros((n, 6))
    Kf[:, 2] = [0.0, 0.0, 0.0, -0.1, -0.3, -0.5, -0.5, -0.5]
    contact = np.array([0, 0, 1, 1, 1, 1, 1, 0], bool)
    unadmitted = C.unadmitted_force_steps(Kf[:, :3], Kf_force[:3], contact)
    assert unadmitted.shape == (n - 1, 3) and not unadmitted[:, :2].any()
    # samples in contact with w < 1: 2, 3, 4; a step is masked when either end is
    assert unadmitted[:, 2].tolist() == [False, True, True, True, True, False, False]
    # admitted in full at 20 % of the switch's progress: only sample 2 (w = 0) is partial
    early = C.unadmitted_force_steps(Kf[:, :3], Kf_force[:3], contact, full=0.2)
    assert early[:, 2].tolist() == [False, True, True, False, False, False, False]
    held = C.held_integration_steps(Kf, Kf_force)
    # samples with w > 0: 3..7 on x and y, never on the force axis z
    assert held[:, 0].tolist() == [False, False, True, True, True, True, True]
    assert (held[:, 1] == held[:, 0]).all() and not held[:, 2].any()


def test_reference_resets_and_piecewise_derivative():
    resets = C.reference_resets(T, 0.005)
    assert np.count_nonzero(resets) == 200 and resets[0] and resets[5] and not resets[4]
    jumps = np.concatenate([[0.0], np.cumsum(0.01 * resets)])      # across each reset step
    y = (0.2 * T + jumps)[:, None]
    dy = C.piecewise_derivative(T, y, resets)
    assert np.isnan(dy[0, 0])         # a reset at the first step: no one-sided difference
    np.testing.assert_allclose(dy[1:], 0.2, rtol=1e-6)
    assert np.max(np.abs(np.gradient(y[:, 0], T) - 0.2)) > 1.0     # a plain difference fails


# -- reaching ----------------------------------------------------------------------------------
def test_reaching_time_of_an_exponential():
    s_norm = np.exp(-T / 0.1)
    result = C.reaching_certificate(T, s_norm, 0.05)
    assert result["status"] == "pass"
    assert result["reach_time"] == pytest.approx(0.1 * math.log(20.0), abs=DT)
    assert result["margin"] > 0


def test_reaching_fails_when_s_never_settles():
    s_norm = 0.2 + 0.1 * np.sin(20 * T)
    result = C.reaching_certificate(T, s_norm, 0.05)
    assert result["status"] == "fail" and result["margin"] < 0
    late = np.where(T > 0.95, 0.01, 1.0)       # settles, but only 50 ms before the end
    assert C.reaching_certificate(T, late, 0.05, dwell=0.1)["status"] == "fail"
    assert C.reaching_certificate(T, late, 0.05, dwell=0.02)["status"] == "pass"


# -- real runs through the CLI -----------------------------------------------------------------
ZERO_BOUNDS = ["--set", "model_reaching.bounds=fixed"] + [
    arg for name in ("delta_MO", "delta_CO", "delta_GO", "delta_F")
    for arg in ("--set", f"model_reaching.{name}=0")]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Short case1 c1 runs (contact at ~0.84 s): the exact model (controller [G], a plant without
    the joint friction it does not model; 1.5 s); a fast stiffness
    increase at the switch (K_d,z 300 -> 600 N/m in 0.1 s, rate limits off; 1.5 s); and two
    0.3 s negative controls: no reaching (K_s = 0, d = 0) and bounds too small (all delta = 0
    with a 1.5x mass error)."""
    root = tmp_path_factory.mktemp("certify")
    paths = {name: root / name for name in ("exact", "stiffening", "no_reaching", "small",
                                            "default", "default_zero")}
    common = ["simulate", "--scenario", "case1", "--controller", "c1"]
    # the default run (RL model, G plant with friction, measured bounds) and the same run
    # with every delta = 0 (bounds too small for its own model error)
    assert main(common + ["--duration", "1.5", "--out", str(paths["default"])]) == 0
    assert main(common + ["--duration", "1.5", "--out", str(paths["default_zero"])]
                + ZERO_BOUNDS) == 0
    assert main(common + ["--duration", "1.5", "--out", str(paths["exact"]),
                          "--set", "model_reaching.controller_model=G",
                          "--set", "scenario.station.plant.joint_friction=false",
                          # the least-squares check applies to exponential forgetting only
                          "--set", "estimator.forgetting=exponential"]) == 0
    assert main(common + ["--duration", "1.5", "--out", str(paths["stiffening"]),
                          "--set", "target_model.Kd_contact=[300, 300, 600, 0.5, 0.5, 0.5]",
                          "--set", "target_model.T_switch=0.1",
                          "--set", "target_model.Kd_rate_max=[1e6, 1e6, 1e6, 1e6, 1e6, 1e6]"]
                ) == 0
    assert main(common + ["--duration", "0.3", "--out", str(paths["no_reaching"]),
                          "--set", "model_reaching.K_s=[0, 0, 0, 0, 0, 0]",
                          "--set", "model_reaching.epsilon=0"] + ZERO_BOUNDS) == 0
    assert main(common + ["--duration", "0.3", "--out", str(paths["small"]),
                          "--set", "model_reaching.mass_scale=1.5"] + ZERO_BOUNDS) == 0
    return paths


def _certificate(path):
    return json.loads((path / "certificate.json").read_text())


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "on the stated materials Theorem 2 fails on the exact-model run: margin -0.035 W at "
    "0.938 s (the contact) with the default law and delay, -0.043 W at 0.908 s with the "
    "literal law (every axis cancelled from the first touch, no nulling) and no delay: "
    "d = 0.857 N (epsilon + the sensor's bound) does not cover what the rebounding contact "
    "adds (the dead-plastic surfaces of 0.2 passed); not tuned"))
def test_certify_the_exact_model_run_is_tested_in_the_layer(runs, capsys):
    """With the exact model the model-error bounds are 0 and d = epsilon + the sensor's error
    bound (0.5 + 0.357 N, phi = 0.02): s stays inside the boundary layer, where Theorem 2 is
    now tested by its layer bound (it used to be untested there: "not applicable"), and holds.
    Without the sensor's share of delta_F it failed (the +-0.2 N noise is a disturbance the
    law cannot cancel: 209 of 1126 steps, margin -1.9e-3 W)."""
    exact = runs["exact"]
    assert main(["certify", str(exact)]) == 0
    certificate = _certificate(exact)
    assert (exact / "certificate.png").stat().st_size > 10_000
    assert certificate["verdict"] == "pass" and certificate["failed"] == []
    results = certificate["certificates"]
    assert set(results) == set(C.CERTIFICATES)
    t2 = results["theorem2"]
    assert t2["controller_model"] == "G"
    assert t2["d_range"] == pytest.approx([0.857, 0.857], abs=1e-3)
    assert t2["phi_range"] == pytest.approx([0.02, 0.02])
    assert t2["counts"]["steps_tested_layer"] > 0.5 * t2["steps_total"]
    assert min(t2["tested_fraction"].values()) > 0.5
    assert t2["counts"]["steps_violating"] == 0
    assert all(t2["model_error_bounds"][n] < 1e-9 for n in ("delta_MO", "delta_GO"))
    assert t2["model_error_bounds"]["source"] == "measured" and t2["bounds_cover_model_error"]
    assert sum(t2["counts"]["not_applicable"].values()) <= t2["counts"]["samples"]
    # the log's truth (Ke_true, De_true) has no x_e for the estimated offset: Theorem 1 says
    # so; the least-squares replay holds
    assert results["theorem1"]["status"] == "not_applicable"
    assert "no x_e" in results["theorem1"]["reason"]
    assert results["least_squares"]["status"] == "pass"
    assert results["least_squares"]["max_Ke_mismatch"] < 1e-3
    assert results["passivity"]["status"] == "pass"
    assert results["energy_balance"]["status"] == "pass"
    assert results["reaching"]["status"] == "pass"
    assert "holds" in capsys.readouterr().out
    # an earlier certificate is kept unless --force
    before = (exact / "certificate.json").read_text()
    assert main(["certify", str(exact)]) == 2
    assert (exact / "certificate.json").read_text() == before
    assert main(["certify", str(exact), "--force"]) == 0


@pytest.mark.slow
def test_theorem2_holds_on_the_default_run_and_fails_with_its_bounds_zeroed(runs):
    """The default c1 case1 run (RL model on the G plant with friction; bounds measured in the
    weighted coordinates, d about 23.6 N at rest; boundary layer 0.25): Theorem 2 holds on
    every tested step, outside the layer by (29) and inside by the layer bound, on more than
    half of the contact-free and of the contact steps. The same run with every delta = 0
    (d = epsilon) fails from the first steps: the gravity error of the RL model pushes V up."""
    assert main(["certify", str(runs["default"])]) == 0
    t2 = _certificate(runs["default"])["certificates"]["theorem2"]
    assert t2["status"] == "pass" and t2["margin"] > 0.0
    assert t2["counts"]["steps_violating"] == 0 and t2["bounds_cover_model_error"]
    assert min(t2["tested_fraction"].values()) > 0.5
    assert t2["premise_27_at_rest"]["holds"] and 20.0 < t2["d_range"][0] < 30.0
    bounds = t2["model_error_bounds"]
    assert bounds["delta_F_sensor"] == pytest.approx(0.357, abs=1e-3)
    assert main(["certify", str(runs["default_zero"])]) == 1
    zero = _certificate(runs["default_zero"])["certificates"]["theorem2"]
    assert zero["status"] == "fail" and not zero["bounds_cover_model_error"]
    assert zero["first_violation_time"] < 0.01
    assert zero["counts"]["steps_violating"] > 0.5 * zero["counts"]["steps_tested"]


@pytest.mark.slow
def test_case2_energy_balance_is_judged_where_24_is_claimed(tmp_path):
    """c1 on case2, 3 s. With the measured force cancelled from the first touch, as (30)
    prints it (``force_admission=full``), and 0.2's 10-sample contact debounce, the impact
    drives the torque-rate limit (the force
    rises several N per ms): on those samples the law is not applied as computed, Theorem 2
    does not apply, and the reaching term puts about 0.9 mJ into the target model's storage.
    The balance leaves them out (as it leaves out the held motion axes in contact) and
    passes; judged on every sample, the same log fails: the check still sees what the masks
    leave out. The default run (the force admitted once the switch has begun) passes, and so
    does a run with the force admitted in step with the whole switch, whose un-admitted
    (step, axis) pairs are left out too."""
    common = ["simulate", "--scenario", "case2", "--controller", "c1", "--duration", "3.0"]
    paths = {name: tmp_path / name for name in ("default", "printed", "in_step")}
    assert main(common + ["--out", str(paths["default"])]) == 0
    assert main(common + ["--out", str(paths["printed"]),
                          "--set", "model_reaching.force_admission=full",
                          "--set", "estimator.contact_samples_on=10"]) == 0
    assert main(common + ["--out", str(paths["in_step"]),
                          "--set", "model_reaching.force_admission_time=1.0",
                          "--set", "replanner.motion_in_contact=from_tip"]) == 0
    for name in paths:
        assert main(["certify", str(paths[name])]) == 0, name
        assert _certificate(paths[name])["certificates"]["energy_balance"]["status"] == "pass"
    energy = _certificate(paths["printed"])["certificates"]["energy_balance"]
    skipped = energy["counts"]["not_applicable"]
    assert skipped["rate_saturation"] > 0 and skipped["integration_held"] > 0
    assert energy["reaching_energy_not_applicable"]["rate_saturation"] > 0.5e-3
    log, run = C.load_run(paths["printed"])
    t = np.asarray(log["t"], float)
    x_dot = C.operational_space_kinematics(np.asarray(log["q"], float),
                                           np.asarray(log["v"], float))[1]
    _, unmasked = remark6_on_run(t, log, run["config"], x_dot, "c1", C.CertifyTolerances())
    assert unmasked["status"] == "fail" and unmasked["worst_time"] > 0.8
    in_step = _certificate(paths["in_step"])["certificates"]["energy_balance"]
    assert in_step["counts"]["not_applicable"]["force_not_admitted"] > 0


@pytest.mark.slow
def test_negative_control_growing_estimator_error_keeps_theorem_1_on_a_run(tmp_path):
    """Negative control 4 on a real run (kelvin_voigt: the truth is exact, x_e known):
    exponential forgetting with rho_M = 1e12 and mu1 = 0.9 on a contact at constant force.
    The error of K^_e grows after the onset in the directions Gamma winds up in (measured:
    302 N/m 10 ms after it, 3654 N/m = 1.2 K_true at 1.58 s and still growing; the default
    estimator stays within 357 N/m after its first 10 ms), beyond the initial error K_true,
    but V_theta = theta~^T Gamma^-1 theta~ stays within the proof's bound: Theorem 1 holds,
    and the error stays below the bound it implies, sqrt(lambda_max(Gamma) B) (92e3 N/m).
    Theorem 1 bounds V_theta, not the error: it cannot fail on the implemented law
    (docs/guarantees.md)."""
    out = tmp_path / "grow"
    assert main(["simulate", "--scenario", "kelvin_voigt", "--controller", "c1",
                 "--duration", "1.6", "--out", str(out),
                 "--set", "estimator.forgetting=exponential", "--set", "estimator.rho_M=1e12",
                 "--set", "estimator.mu1=0.9",
                 # the world the figures above were measured in; the control is about the
                 # estimator's wind-up, which the actuation delay does not enter
                 "--set", "scenario.station.plant.actuation_delay_steps=0"]) == 0
    main(["certify", str(out)])
    t1 = _certificate(out)["certificates"]["theorem1"]
    assert t1["status"] == "pass" and t1["counts"]["samples_above_bound"] == 0
    assert t1["Ke_error_max"] > t1["K_true_final"]   # beyond the initial error (K_true)
    assert t1["Ke_error_max"] <= t1["Ke_error_bound_max"]


@pytest.mark.slow
def test_negative_control_non_passive_schedule_fails_passivity_at_the_switch(runs, tmp_path):
    fast = runs["stiffening"]
    out = tmp_path / "cert.json"
    assert main(["certify", str(fast), "--out", str(out)]) == 1
    certificate = json.loads(out.read_text())
    assert out.with_suffix(".png").exists()
    assert "passivity" in certificate["failed"]
    passivity = certificate["certificates"]["passivity"]
    assert passivity["worst_axis"] == 2
    # the steepest stiffening is mid-transition (0.1 s), after the switch latched in contact
    run = json.loads((fast / "run.json").read_text())
    first_contact = run["metrics"]["first_contact_time"]
    assert first_contact < passivity["stiffness_increase_time"] < first_contact + 0.3
    assert passivity["stiffness_margin"] == pytest.approx(-1.5 * 300 / 0.1, rel=0.02)
    # the closed loop's energy balance supplies the schedule term: not a second passivity test
    assert certificate["certificates"]["energy_balance"]["status"] == "pass"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["no_reaching", "small"])
def test_negative_controls_fail_theorem_2_from_the_start(runs, name):
    """No reaching (K_s = 0, d = 0) and bounds too small for a 1.5x mass error: V rises
    against (29) from the first step (gravity is mis-compensated at rest)."""
    assert main(["certify", str(runs[name])]) == 1
    certificate = _certificate(runs[name])
    t2 = certificate["certificates"]["theorem2"]
    assert "theorem2" in certificate["failed"] and t2["margin"] < -0.1
    assert t2["first_violation_time"] < 0.01
    assert certificate["certificates"]["reaching"]["status"] == "fail"
    if name == "small":
        assert not t2["bounds_cover_model_error"]
        assert t2["model_error_bounds_measured"]["delta_GO"] > 10.0


@pytest.mark.slow
def test_certify_tolerance_option_changes_the_verdict(runs, tmp_path):
    out = tmp_path / "strict.json"
    assert main(["certify", str(runs["default"]), "--out", str(tmp_path / "plain.json")]) == 0
    assert main(["certify", str(runs["default"]), "--out", str(out),
                 "--tolerance", "s_reach=1e-6"]) == 1
    certificate = json.loads(out.read_text())
    assert certificate["failed"] == ["reaching"]
    assert certificate["certificates"]["reaching"]["tolerance"] == 1e-6
    assert certificate["tolerances"]["s_reach"] == 1e-6


def test_certify_bad_input_exits_2(tmp_path, capsys):
    assert main(["certify", str(tmp_path / "missing")]) == 2
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "run.npz").write_bytes(b"not a zip file")
    (broken / "run.json").write_text("{}")
    assert main(["certify", str(broken)]) == 2
    partial = tmp_path / "partial"
    partial.mkdir()
    np.savez(partial / "run.npz", t=np.arange(3.0))
    (partial / "run.json").write_text(json.dumps({"config": {}, "environment": {}}))
    assert main(["certify", str(partial)]) == 2
    err = capsys.readouterr().err
    assert "partial/run.npz:q: array missing from the log" in err
    assert main(["certify", str(partial), "--tolerance", "energy=-1"]) == 2
    assert main(["certify", str(partial), "--tolerance", "bogus=1"]) == 2
    assert main(["certify", str(partial), "--tolerance", "min_tested_fraction=2"]) == 2
