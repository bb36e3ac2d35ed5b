"""TargetModelScheduler (17), Remark 6: smooth switch, passivity margins, damping floor, each
against its closed form."""

import numpy as np
import pytest

from mfi_drake.control.target_model import (
    TargetModelConfig,
    TargetModelScheduler,
    damping_from_rule,
    smoothstep,
    smoothstep_slope,
)
from mfi_drake.errors import ConfigError

OUTPUTS = ["Md", "Dd", "Kd", "Kf", "Md_dot", "Kd_dot", "passivity_margin", "passive", "blend"]


def _run(scheduler, Ke_z, in_contact, steps):
    """Steps the scheduler with per-step inputs; returns {output: (steps + 1, n) array}."""
    context = scheduler.CreateDefaultContext()
    log = {name: [] for name in OUTPUTS}

    def record():
        for name in OUTPUTS:
            log[name].append(scheduler.GetOutputPort(name).Eval(context).copy())

    record()
    for k in range(steps):
        scheduler.GetInputPort("Ke_hat").FixValue(context, [0.0, 0.0, Ke_z(k)])
        scheduler.GetInputPort("in_contact").FixValue(context, [in_contact(k)])
        update = scheduler.EvalUniquePeriodicDiscreteUpdate(context)
        context.get_mutable_discrete_state().SetFrom(update)
        record()
    return {name: np.array(values) for name, values in log.items()}


def test_structure():
    scheduler = TargetModelScheduler()
    assert [(scheduler.get_input_port(i).get_name(), scheduler.get_input_port(i).size())
            for i in range(scheduler.num_input_ports())] == [("Ke_hat", 3), ("in_contact", 1)]
    sizes = {scheduler.get_output_port(i).get_name(): scheduler.get_output_port(i).size()
             for i in range(scheduler.num_output_ports())}
    assert sizes == {"Md": 6, "Dd": 6, "Kd": 6, "Kf": 6, "Md_dot": 6, "Kd_dot": 6,
                     "passivity_margin": 12, "passive": 1, "blend": 1}
    assert scheduler.GetUniquePeriodicDiscreteUpdateAttribute().period_sec() == 0.001
    for i in range(scheduler.num_input_ports()):
        for j in range(scheduler.num_output_ports()):
            assert not scheduler.HasDirectFeedthrough(i, j)


def test_free_space_values_at_start():
    out = _run(TargetModelScheduler(), lambda k: 0.0, lambda k: 0.0, 50)
    np.testing.assert_array_equal(out["Kd"][-1], [300, 300, 300, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(out["Kf"][-1], 0.0)
    # D_d = 2 sqrt(K_d / M_d) M_d (section 9): 2 sqrt(300) and 2 sqrt(0.005).
    np.testing.assert_allclose(out["Dd"][-1], [2 * np.sqrt(300)] * 3 + [2 * np.sqrt(0.005)] * 3)


def test_switch_is_smooth_and_completes_in_T_switch():
    cross = 100  # K^_e,z crosses 10 N/m at step 100 (0.1 s), then falls back (latched)
    out = _run(TargetModelScheduler(), lambda k: 25.0 if cross <= k < cross + 50 else 0.0,
               lambda k: 1.0, 1300)
    Kd_z, Kf_z = out["Kd"][:, 2], out["Kf"][:, 2]
    assert np.all(Kd_z[: cross + 1] == 300.0)
    # No step larger than the smoothstep's peak slope allows: 1.5 * 250 N/m / 1 s * 1 ms.
    assert np.max(np.abs(np.diff(Kd_z))) <= 1.5 * 250.0 * 0.001 * (1 + 1e-9)
    assert np.max(np.abs(np.diff(Kf_z))) <= 1.5 * 0.5 * 0.001 * (1 + 1e-9)
    # The second differences are small too (C1: no kink at the ends).
    assert np.max(np.abs(np.diff(Kd_z, 2))) < 0.01
    done = int(np.argmax(Kd_z <= 50.0 + 1e-9))
    assert 0.99 <= (done - cross) * 0.001 <= 1.01
    np.testing.assert_allclose(out["Kd"][-1], [300, 300, 50, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(out["Kf"][-1], [0, 0, -0.5, 0, 0, 0])
    assert np.all(np.diff(Kd_z) <= 0.0) and np.all(np.diff(Kf_z) <= 0.0)
    # The reported derivative matches the finite difference of the schedule.
    fd = np.diff(Kd_z) / 0.001
    np.testing.assert_allclose(out["Kd_dot"][:-1, 2], fd, atol=1.5 * 250 * 0.001 / 0.001 * 0.01)


def test_paper_schedule_is_passive():
    scheduler = TargetModelScheduler()
    assert scheduler.engage_is_passive
    out = _run(scheduler, lambda k: 20.0, lambda k: 1.0, 1100)
    assert np.all(out["passivity_margin"] >= 0.0)
    assert np.all(out["passive"] == 1.0)
    assert np.min(out["passivity_margin"][:, 8]) == 0.0  # K_d,z' < 0: margin -K_d' > 0 ...
    assert np.max(out["passivity_margin"][:, 8]) > 300.0  # ... up to 1.5 * 250 N/m/s


def test_fast_stiffness_increase_is_flagged_non_passive():
    config = TargetModelConfig(Kd_contact=[300, 300, 2000, 0.5, 0.5, 0.5], T_switch=0.1,
                               Kd_rate_max=[1e6] * 6)
    scheduler = TargetModelScheduler(config)
    assert not scheduler.engage_is_passive
    out = _run(scheduler, lambda k: 20.0, lambda k: 1.0, 150)
    assert np.min(out["passivity_margin"][:, 8]) < -1e4  # K_d' up to 1.5 * 1700 / 0.1 N/m/s
    assert np.any(out["passive"] == 0.0)
    assert out["passive"][-1] == 1.0  # passive again once the transition is over


def test_stiffness_increase_is_rate_limited():
    config = TargetModelConfig(Kd_contact=[300, 300, 2000, 0.5, 0.5, 0.5], T_switch=0.1)
    scheduler = TargetModelScheduler(config)
    assert scheduler.engage_duration == pytest.approx(1.5 * 1700 / 1000)
    out = _run(scheduler, lambda k: 20.0, lambda k: 1.0, 2700)
    assert np.max(out["Kd_dot"][:, 2]) <= 1000.0 * (1 + 1e-9)
    assert np.max(np.diff(out["Kd"][:, 2])) <= 1000.0 * 0.001 * (1 + 1e-9)
    assert out["Kd"][-1, 2] == pytest.approx(2000.0)


def test_damping_floor_on_force_axis():
    # Fig. 8 style: K_d,z -> 0 on a force-controlled axis; the rule alone would give D_d = 0.
    config = TargetModelConfig(Kd_contact=[300, 300, 0, 0.5, 0.5, 0.5])
    out = _run(TargetModelScheduler(config), lambda k: 20.0, lambda k: 1.0, 1010)
    assert out["Dd"][-1, 2] == pytest.approx(10.0)
    # The floor does not bind on the paper's contact values (2 sqrt(50) = 14.1 N s/m).
    assert damping_from_rule(1.0, 50.0, 1.0, 10.0) == pytest.approx(2 * np.sqrt(50))
    assert damping_from_rule(1.0, 0.0, 1.0, 10.0) == 10.0


def test_require_in_contact_and_release():
    config = TargetModelConfig(require_in_contact=True, release_on_contact_loss=True)
    out = _run(TargetModelScheduler(config), lambda k: 20.0, lambda k: 0.0, 200)
    assert np.all(out["blend"] == 0.0)  # K^_e high but no contact: no switch
    out = _run(TargetModelScheduler(config), lambda k: 20.0,
               lambda k: 1.0 if k < 1100 else 0.0, 2200)
    assert out["blend"][1100] == pytest.approx(1.0)
    assert out["blend"][-1] == 0.0  # released back to free space
    assert np.any(out["passive"][1100:] == 0.0)  # the way back raises K_d,z: flagged
    np.testing.assert_allclose(out["Kd"][-1], [300, 300, 300, 0.5, 0.5, 0.5])


def test_nan_estimate_does_not_latch():
    out = _run(TargetModelScheduler(), lambda k: float("nan"), lambda k: 1.0, 20)
    assert np.all(out["blend"] == 0.0)


def _closed_form(config, sigma, sigma_rate):
    """(17)'s schedule written out: X = X_free + h dX, h = 3 s^2 - 2 s^3, X' = 6 s (1 - s)
    sigma' dX, D_d = max(2 zeta sqrt(K_d M_d), D_d,min), margins [2 D_d - M_d'; -K_d']."""
    s = min(max(sigma, 0.0), 1.0)
    h, slope = 3 * s**2 - 2 * s**3, (6 * s * (1 - s) if 0.0 < sigma < 1.0 else 0.0)
    free = {n: np.array(getattr(config, n), float) for n in ("Md", "Kd", "Kf")}
    change = {n: np.array(getattr(config, f"{n}_contact"), float) - free[n] for n in free}
    Md, Kd, Kf = (free[n] + h * change[n] for n in ("Md", "Kd", "Kf"))
    Dd = np.maximum(2 * np.array(config.zeta) * np.sqrt(Kd * Md), config.Dd_min)
    Md_dot, Kd_dot = (slope * sigma_rate * change[n] for n in ("Md", "Kd"))
    margin = np.concatenate([2 * Dd - Md_dot, -Kd_dot])
    return {"Md": Md, "Dd": Dd, "Kd": Kd, "Kf": Kf, "Md_dot": Md_dot, "Kd_dot": Kd_dot,
            "passivity_margin": margin, "passive": [float(np.all(margin >= 0))], "blend": [h]}


@pytest.mark.parametrize("config", [
    TargetModelConfig(require_in_contact=True, release_on_contact_loss=True),
    TargetModelConfig(Md_contact=[2, 1, 0.5, 0.01, 0.02, 0.01],
                      Kd_contact=[300, 300, 2000, 0.5, 0.5, 0.0], T_switch=0.1,
                      Kd_rate_max=[1e6] * 6, require_in_contact=True,
                      release_on_contact_loss=True),
])
def test_every_output_follows_the_closed_form_through_engage_and_release(config):
    """Engage for 1.2 s, then release: at every step each output equals (17)'s schedule at
    sigma = the time since the latch over the (rate-limited) duration, clipped to [0, 1]."""
    scheduler = TargetModelScheduler(config)
    out = _run(scheduler, lambda k: 20.0, lambda k: 1.0 if k < 1200 else 0.0, 2600)
    T_on, T_off = scheduler.engage_duration, scheduler.release_duration
    sigma = 0.0
    for k in range(2601):
        latched = k < 1200
        rate = (1 / T_on if latched and sigma < 1 else -1 / T_off if not latched and sigma > 0
                else 0.0)
        expected = _closed_form(config, sigma, rate)
        for name in OUTPUTS:
            np.testing.assert_allclose(out[name][k], expected[name], rtol=1e-12, atol=1e-9,
                                       err_msg=f"{name}, step {k}")
        sigma = min(max(sigma + rate * 0.001, 0.0), 1.0)
    assert out["blend"][1150][0] == 1.0 and out["blend"][-1][0] == 0.0
    assert scheduler.CreateDefaultContext().num_discrete_state_groups() == 10


def test_smoothstep_and_its_slope_by_hand_and_by_finite_differences():
    assert smoothstep(0.0) == 0.0 and smoothstep(1.0) == 1.0 and smoothstep(0.5) == 0.5
    assert smoothstep(0.25) == pytest.approx(0.15625)
    assert smoothstep(-1.0) == 0.0 and smoothstep(2.0) == 1.0
    assert smoothstep_slope(-0.1) == 0.0 and smoothstep_slope(1.0) == 0.0
    assert smoothstep_slope(0.5) == 1.5  # the peak slope the rate limits use
    for sigma in np.linspace(0.05, 0.95, 19):
        fd = (smoothstep(sigma + 1e-6) - smoothstep(sigma - 1e-6)) / 2e-6
        assert smoothstep_slope(sigma) == pytest.approx(fd, rel=1e-8)


@pytest.mark.parametrize("field, value, match", [
    ("Md", [1, 1, 0, 0.01, 0.01, 0.01], "positive definite"),
    ("Md_contact", [1, 1, -1, 0.01, 0.01, 0.01], "positive definite"),
    ("Kd", [300, 300, -1, 0.5, 0.5, 0.5], "semi-definite"),
    ("Dd_min", [10, 10, -1, 0.02, 0.02, 0.02], "semi-definite"),
    ("T_switch", 0.0, "> 0"),
    ("switch_axis", 3, "0, 1 or 2"),
    ("Ke_switch", -1.0, ">= 0"),
    ("Kd_rate_max", [0.0] * 6, "positive definite"),
    ("Kf_contact", [0, 0, float("nan"), 0, 0, 0], "finite"),
])
def test_bad_config(field, value, match):
    with pytest.raises(ConfigError, match=match) as info:
        TargetModelScheduler(TargetModelConfig(**{field: value}))
    assert info.value.field == f"target_model.{field}"


def test_undamped_force_axis_is_rejected():
    config = TargetModelConfig(Kd_contact=[300, 300, 0, 0.5, 0.5, 0.5],
                               Dd_min=[10, 10, 0, 0.02, 0.02, 0.02])
    with pytest.raises(ConfigError, match="undamped") as info:
        config.validate("run.target_model")
    assert info.value.field == "run.target_model.Dd_min"
