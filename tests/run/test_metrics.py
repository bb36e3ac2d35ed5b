"""The comparison metrics against synthetic signals with known answers (mfi_drake.run.metrics)."""

import math

import numpy as np
import pytest

from mfi_drake.run.metrics import (
    contact_intervals,
    contact_mask,
    contact_metrics,
    count_contact_losses,
    rms,
    settling_time,
)

DT = 0.001


def _signal(*pieces):
    """Concatenates (duration s, value or callable of local time) pieces at 1 kHz."""
    parts = []
    for duration, value in pieces:
        n = int(round(duration / DT))
        local = np.arange(n) * DT
        parts.append(value(local) if callable(value) else np.full(n, float(value)))
    force = np.concatenate(parts)
    return np.arange(force.size) * DT, force


def test_hysteresis_ignores_chatter_between_the_thresholds():
    rng = np.random.default_rng(0)
    chatter = 0.05 + 0.45 * rng.random(500)  # always between off (0.05) and on (0.5)
    t, force = _signal((0.2, 0.0), (0.5, 10.0), (0.0, 0.0))
    force = np.concatenate([force, chatter])  # after contact: stays "in contact"
    mask = contact_mask(force)
    assert mask[-1] and count_contact_losses(mask) == 0
    assert not contact_mask(chatter).any()  # and never makes contact from free space


def test_a_known_bounce_is_counted_once():
    """Touch (30 N spike), lift off for 40 ms with noise chattering around the off threshold,
    touch again and settle at 10 N: one contact loss, one second contact."""
    rng = np.random.default_rng(1)
    t, force = _signal((0.3, 0.0), (0.02, 30.0), (0.04, 0.0), (0.5, 10.0))
    lifted = (t >= 0.32) & (t < 0.36)
    force[lifted] = 0.2 * rng.random(np.count_nonzero(lifted))  # 0..0.2 N: above/below 0.05
    mask = contact_mask(force)
    assert count_contact_losses(mask) == 1
    intervals = contact_intervals(t, mask)
    assert len(intervals) == 2
    assert intervals[0][0] == pytest.approx(0.3)
    assert intervals[1][1] == pytest.approx(t[-1])
    x = np.zeros((t.size, 3))
    m = contact_metrics(t, x, x, np.c_[np.zeros((t.size, 2)), force],
                        np.tile([0.0, 0.0, 10.0], (t.size, 1)), [0, 0, 1])
    assert m["contact_losses"] == 1
    assert m["second_contact_peak_force"] == pytest.approx(10.0)
    assert 0.0 < m["time_out_of_contact"] <= 0.04 + 1e-9


def test_two_bounces_count_two():
    t, force = _signal((0.1, 0.0), (0.05, 5.0), (0.05, 0.0), (0.05, 5.0), (0.05, 0.0),
                       (0.2, 5.0))
    assert count_contact_losses(contact_mask(force)) == 2


def test_known_overshoot_settling_and_steady_state_error():
    """First contact at 0.5 s, F = 10 + 5 exp(-(t - 0.5)/0.1): overshoot 5 N, settles into the
    0.5 N band when 5 exp(-s/0.1) = 0.5, s = 0.1 ln 10."""
    t, force = _signal((0.5, 0.0), (2.0, lambda s: 10.0 + 5.0 * np.exp(-s / 0.1)))
    F_true = np.c_[np.zeros((t.size, 2)), force]
    F_d = np.tile([0.0, 0.0, 10.0], (t.size, 1))
    x = np.zeros((t.size, 3))
    m = contact_metrics(t, x, x, F_true, F_d, [0, 0, 2.0])  # the normal is normalised
    assert m["first_contact_time"] == pytest.approx(0.5)
    assert m["peak_contact_force"] == pytest.approx(15.0)
    assert m["force_overshoot"] == pytest.approx(5.0)
    assert m["settling_time"] == pytest.approx(0.1 * math.log(10.0), abs=2 * DT)
    assert m["steady_state_force_error"] == pytest.approx(0.0, abs=1e-6)
    assert m["contact_losses"] == 0 and m["second_contact_peak_force"] is None


def test_settling_time_is_nan_when_the_error_never_settles():
    t = np.arange(1000) * DT
    error = np.sin(2 * np.pi * 5 * t)  # 1 N amplitude, never inside 0.5 N for good
    assert math.isnan(settling_time(t, error, 0.5, 0))
    assert settling_time(t, np.zeros_like(t), 0.5, 0) == 0.0
    # Inside the band only for the last 0.1 s: not settled (min_hold 0.2 s); 0.3 s: settled.
    late = np.where(t < 0.9, 1.0, 0.0)
    assert math.isnan(settling_time(t, late, 0.5, 0))
    assert settling_time(t, np.where(t < 0.7, 1.0, 0.0), 0.5, 100) == pytest.approx(0.6)


def test_known_rms_and_free_space_window():
    """A 3 mm constant error in z plus a 4 mm x sine (RMS 4/sqrt 2) before contact at 1 s; the
    error after contact does not count."""
    t = np.arange(2000) * DT
    x_d = np.zeros((t.size, 3))
    x = np.zeros((t.size, 3))
    x[:, 2] = 0.003
    x[:, 0] = 0.004 * np.sin(2 * np.pi * 10 * t)
    x[t >= 1.0] = 0.5  # huge error in contact: ignored
    force = np.where(t >= 1.0, 10.0, 0.0)
    m = contact_metrics(t, x, x_d, np.c_[np.zeros((t.size, 2)), force],
                        np.tile([0.0, 0.0, 10.0], (t.size, 1)), [0, 0, 1], x_r=x_d + 0.001)
    expected = math.sqrt(0.003**2 + 0.004**2 / 2)
    assert m["free_space_rms_error"] == pytest.approx(expected, rel=1e-3)
    assert m["free_space_rms_reference_error"] == pytest.approx(
        math.sqrt(0.002**2 + 0.001**2 + 0.001**2 + 0.004**2 / 2), rel=2e-3)
    assert rms(np.array([3.0, -3.0, 3.0])) == pytest.approx(3.0)
    assert math.isnan(rms(np.zeros((0, 3))))


def test_impact_speed_from_the_position_log():
    t = np.arange(1000) * DT
    x = np.zeros((t.size, 3))
    x[:, 2] = 0.1 - 0.1 * t  # moving down at 0.1 m/s
    force = np.where(t >= 0.5, 10.0, 0.0)
    m = contact_metrics(t, x, x, np.c_[np.zeros((t.size, 2)), force],
                        np.tile([0.0, 0.0, 10.0], (t.size, 1)), [0, 0, 1])
    assert m["impact_speed"] == pytest.approx(0.1)


def test_no_contact_gives_none_for_the_contact_metrics():
    t = np.arange(100) * DT
    zeros = np.zeros((t.size, 3))
    m = contact_metrics(t, zeros, zeros, zeros, zeros, [0, 0, 1])
    assert m["first_contact_time"] is None and m["contact_losses"] == 0
    for key in ("force_overshoot", "settling_time", "steady_state_force_error",
                "time_out_of_contact", "second_contact_peak_force", "impact_speed"):
        assert m[key] is None


def test_inclined_normal_projects_the_force():
    """A 10 N push along the incline's normal (0, -1, 2)/sqrt 5 reads 10 N normal force."""
    n = np.array([0.0, -1.0, 2.0]) / math.sqrt(5.0)
    t = np.arange(500) * DT
    F = np.outer(np.where(t >= 0.1, 10.0, 0.0), n)
    m = contact_metrics(t, np.zeros((t.size, 3)), np.zeros((t.size, 3)), F,
                        np.tile(10.0 * n, (t.size, 1)), [0.0, -1.0, 2.0])
    assert m["peak_contact_force"] == pytest.approx(10.0)
    assert m["force_overshoot"] == pytest.approx(0.0, abs=1e-9)
