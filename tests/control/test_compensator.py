"""DynamicCompensator (19)-(24): gains by hand, the target model on s = 0, the exact ZOH
against its closed form, the hold in contact."""

import math

import numpy as np
import pytest

from mfi_drake.control.compensator import (
    CompensatorConfig,
    DynamicCompensator,
    compensator_gains,
    zoh_input_gain,
)
from mfi_drake.errors import ConfigError

MD = np.array([1.0, 1.0, 1.0, 0.01, 0.01, 0.01])
KD = np.array([300.0, 300.0, 50.0, 0.5, 0.5, 0.5])
DD = 2.0 * np.sqrt(KD * MD)
KF = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])


def _fix(system, context, **values):
    for name, value in values.items():
        system.GetInputPort(name).FixValue(context, np.asarray(value, float))


def test_structure():
    compensator = DynamicCompensator()
    inputs = [compensator.get_input_port(i) for i in range(compensator.num_input_ports())]
    assert [(p.get_name(), p.size()) for p in inputs] == [
        ("e_pr", 6), ("e_pr_dot", 6), ("e_fr", 6), ("Md", 6), ("Dd", 6), ("Kd", 6), ("Kf", 6)]
    outputs = [compensator.get_output_port(i) for i in range(compensator.num_output_ports())]
    assert [(p.get_name(), p.size()) for p in outputs] == [("z", 6), ("z_dot", 6)]
    context = compensator.CreateDefaultContext()
    assert context.num_discrete_state_groups() == 1
    assert context.get_discrete_state(0).size() == 6
    timing = compensator.GetUniquePeriodicDiscreteUpdateAttribute()
    assert (timing.period_sec(), timing.offset_sec()) == (0.001, 0.0)
    z_out = compensator.GetOutputPort("z").get_index()
    for i in range(compensator.num_input_ports()):
        assert not compensator.HasDirectFeedthrough(i, z_out)
    assert compensator.HasDirectFeedthrough(compensator.GetInputPort("e_pr").get_index(),
                                            compensator.GetOutputPort("z_dot").get_index())


def test_gains_by_hand():
    K_pz, K_dz, K_fz = compensator_gains(MD, DD, KD, KF, -0.1, 0.1, 10.0)
    # z axis by hand: K_pz = (50/1 + (-0.1)(0.1))/10, K_dz = (2 sqrt(50) - 0.1 - 0.1)/10,
    # K_fz = -0.5/10; a rotational axis: (0.5/0.01 - 0.01)/10, (2 sqrt(0.005)/0.01 - 0.2)/10.
    assert K_pz[2] == pytest.approx(4.999)
    assert K_dz[2] == pytest.approx((2.0 * np.sqrt(50.0) - 0.2) / 10.0)
    assert K_fz[2] == pytest.approx(-0.05)
    assert K_pz[3] == pytest.approx(4.999)
    assert K_dz[3] == pytest.approx((2.0 * np.sqrt(0.005) / 0.01 - 0.2) / 10.0)
    np.testing.assert_array_equal(K_fz[[0, 1, 3, 4, 5]], 0.0)


def test_target_model_holds_on_the_manifold_algebraically():
    """With eq. 23's gains, s = 0 and s' = 0 give M_d e'' + D_d e' + K_d e + K_f e_f = 0 (24)."""
    compensator = DynamicCompensator()
    context = compensator.CreateDefaultContext()
    rng = np.random.default_rng(3)
    F1, F2 = np.full(6, 0.1), np.full(6, 10.0)
    for _ in range(5):
        z, e, e_f = rng.normal(size=(3, 6))
        context.SetDiscreteState(0, z)
        e_dot = -F1 * e - F2 * z                       # s = 0
        _fix(compensator, context, e_pr=e, e_pr_dot=e_dot, e_fr=e_f, Md=MD, Dd=DD, Kd=KD, Kf=KF)
        z_dot = compensator.GetOutputPort("z_dot").Eval(context)
        e_ddot = -F1 * e_dot - F2 * z_dot              # s' = 0
        residual = MD * e_ddot + DD * e_dot + KD * e + KF * e_f
        scale = np.abs(MD * e_ddot) + np.abs(DD * e_dot) + np.abs(KD * e) + np.abs(KF * e_f)
        np.testing.assert_allclose(residual, 0.0, atol=1e-12 * float(scale.max()))


def _target_model_rk4(e0, de0, e_f, t_end, h):
    """Reference solution of M_d e'' + D_d e' + K_d e = -K_f e_f(t) (17)."""
    def f(t, y):
        e, de = y[:6], y[6:]
        return np.concatenate([de, (-DD * de - KD * e - KF * e_f(t)) / MD])
    y, t = np.concatenate([e0, de0]), 0.0
    for _ in range(round(t_end / h)):
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y, t = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + h
    return y[:6]


def test_error_on_the_manifold_follows_the_target_model():
    """Integrate the compensator with e(t) kept on s = 0 (e' = -F1 e - F2 z): e(t) must be the
    target model's response (17) to the force error, here a 5 N step plus a 2 Hz wave."""
    period = 1e-4
    compensator = DynamicCompensator(CompensatorConfig(period=period))
    context = compensator.CreateDefaultContext()
    F1, F2 = np.full(6, 0.1), np.full(6, 10.0)

    def e_f(t):
        return np.full(6, 5.0 + 2.0 * np.sin(2 * np.pi * 2.0 * t))

    e = np.array([0.01, -0.02, 0.005, 0.05, -0.03, 0.02])
    de0 = -F1 * e  # z(0) = 0 on s = 0
    _fix(compensator, context, Md=MD, Dd=DD, Kd=KD, Kf=KF)
    steps = round(1.0 / period)
    for k in range(steps):
        z = context.get_discrete_state(0).get_value()
        e_dot = -F1 * e - F2 * z
        _fix(compensator, context, e_pr=e, e_pr_dot=e_dot, e_fr=e_f(k * period))
        z_next = compensator.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
        context.SetDiscreteState(0, z_next.copy())
        e = e + period * e_dot
    expected = _target_model_rk4(np.array([0.01, -0.02, 0.005, 0.05, -0.03, 0.02]), de0, e_f,
                                 1.0, 1e-4)
    # z axis: steady state K_d e = 0.5 e_f -> about 0.05 m; first-order time stepping errors.
    assert abs(expected[2]) > 0.03
    np.testing.assert_allclose(e, expected, atol=2e-3 * 0.05 + 1e-5)


def _gains_by_hand(A, F1, F2):
    """(23) written out for the diagonal target model MD, DD, KD, KF."""
    return (KD / MD + A * F1) / F2, (DD / MD - F1 + A) / F2, KF / MD / F2


def test_one_step_is_the_exact_zero_order_hold():
    """z+ = exp(A h) z + (exp(A h) - 1) / A u, u = K_pz e + K_dz e' + K_fz e_f held over h."""
    compensator = DynamicCompensator()
    context = compensator.CreateDefaultContext()
    z0 = np.array([0.1, -0.2, 0.3, 0.0, 0.01, -0.02])
    context.SetDiscreteState(0, z0)
    e, de, ef = np.full(6, 0.01), np.full(6, -0.1), np.full(6, 2.0)
    _fix(compensator, context, e_pr=e, e_pr_dot=de, e_fr=ef, Md=MD, Dd=DD, Kd=KD, Kf=KF)
    K_pz, K_dz, K_fz = _gains_by_hand(-0.1, 0.1, 10.0)
    u = K_pz * e + K_dz * de + K_fz * ef
    h = 0.001
    expected = math.exp(-0.1 * h) * z0 + (1.0 - math.exp(-0.1 * h)) / 0.1 * u
    updated = compensator.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    np.testing.assert_allclose(updated, expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(compensator.GetOutputPort("z_dot").Eval(context),
                               -0.1 * z0 + u, rtol=1e-13)
    np.testing.assert_array_equal(compensator.GetOutputPort("z").Eval(context), z0)


def test_many_steps_follow_the_closed_form_solution():
    """With a constant input, k exact-ZOH steps are z(kh) = exp(A kh) z0 + (exp(A kh) - 1)/A u
    (z0 + kh u where A = 0), whatever h."""
    A = np.array([-0.1, -2.0, 0.0, -0.05, -0.5, -10.0])
    config = CompensatorConfig(A=A.tolist(), period=0.004)
    compensator = DynamicCompensator(config)
    context = compensator.CreateDefaultContext()
    z0 = np.array([0.3, -0.1, 0.2, 0.05, -0.4, 0.1])
    context.SetDiscreteState(0, z0)
    e = np.array([0.01, -0.02, 0.005, 0.02, 0.01, -0.03])
    _fix(compensator, context, e_pr=e, e_pr_dot=np.zeros(6), e_fr=np.zeros(6), Md=MD, Dd=DD,
         Kd=KD, Kf=KF)
    u = _gains_by_hand(A, 0.1, 10.0)[0] * e
    steps = 500
    for _ in range(steps):
        z = compensator.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
        context.SetDiscreteState(0, z.copy())
    t = steps * config.period
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = np.where(A == 0.0, z0 + t * u, np.exp(A * t) * z0 + np.expm1(A * t) / A * u)
    np.testing.assert_allclose(context.get_discrete_state(0).get_value(), expected,
                               rtol=1e-11, atol=1e-14)


def test_zoh_input_gain_closed_form():
    assert zoh_input_gain(0.0, 0.001) == 0.001
    assert zoh_input_gain(-0.1, 0.001) == pytest.approx((math.exp(-1e-4) - 1.0) / -0.1,
                                                        rel=1e-12)


@pytest.mark.parametrize("contact_hold, Kf_z, held", [
    ("motion_axes", -0.25, 0.5),   # half way through the switch: x, y at half rate
    ("motion_axes", -0.5, 1.0),    # switched: x, y held
    ("motion_axes", 0.0, 0.0),     # free space: nothing held
    ("none", -0.5, 0.0),           # the paper's (19)
])
def test_integration_is_held_on_the_motion_axes_in_step_with_the_switch(contact_hold, Kf_z,
                                                                       held):
    compensator = DynamicCompensator(CompensatorConfig(contact_hold=contact_hold),
                                     Kf_force=[0, 0, -0.5, 0, 0, 0])
    context = compensator.CreateDefaultContext()
    z = np.array([0.1, -0.2, 0.3, 0.05, 0.01, -0.02])
    context.SetDiscreteState(0, z)
    e, de, ef = np.full(6, 0.01), np.full(6, -0.1), np.full(6, 2.0)
    Kf = np.array([0.0, 0.0, Kf_z, 0.0, 0.0, 0.0])
    _fix(compensator, context, e_pr=e, e_pr_dot=de, e_fr=ef, Md=MD, Dd=DD, Kd=KD, Kf=Kf)
    K_pz, K_dz, _ = _gains_by_hand(-0.1, 0.1, 10.0)
    free = -0.1 * z + K_pz * e + K_dz * de + Kf / MD / 10.0 * ef
    scale = np.array([1.0 - held] * 2 + [1.0] * 4)
    np.testing.assert_allclose(compensator.GetOutputPort("z_dot").Eval(context), scale * free,
                               rtol=1e-13)


def test_nonfinite_input_holds_z():
    compensator = DynamicCompensator()
    context = compensator.CreateDefaultContext()
    z0 = np.arange(6) * 0.1
    context.SetDiscreteState(0, z0)
    _fix(compensator, context, e_pr=[np.nan] * 6, e_pr_dot=np.zeros(6), e_fr=np.zeros(6),
         Md=MD, Dd=DD, Kd=KD, Kf=KF)
    updated = compensator.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).get_value()
    np.testing.assert_array_equal(updated, z0)


@pytest.mark.parametrize("field, value, match", [
    ("F2", [10.0, 10.0, 0.0, 10.0, 10.0, 10.0], "non-singular"),
    ("A", [-0.1, -0.1, 0.2, -0.1, -0.1, -0.1], "negative semi-definite"),
    ("F1", [0.1] * 5, "6 numbers"),
    ("A", [float("nan")] * 6, "finite"),
    ("period", 0.0, "> 0"),
])
def test_bad_config(field, value, match):
    config = CompensatorConfig(**{field: value})
    with pytest.raises(ConfigError, match=match) as info:
        DynamicCompensator(config)
    assert info.value.field == f"compensator.{field}"
