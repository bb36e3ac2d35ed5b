"""Tests of mfi_drake.control.trajectories: point-to-point motion, force profiles, the source
system."""

import math

import numpy as np
import pytest

from mfi_drake.control.trajectories import (
    DesiredTrajectory,
    DesiredTrajectorySource,
    ForceProfileConfig,
    ForceStep,
    PointToPointConfig,
    trapezoid_phases,
)
from mfi_drake.errors import ConfigError

PAPER = dict(v_max=[0.1], a_max=[2.0])  # Sec. IV
FIG8 = dict(v_max=[0.05], a_max=[1.0])  # Fig. 8


def _dense(trajectory, t_end, n=20001):
    times = np.linspace(0.0, t_end, n)
    out = trajectory.samples(times)
    return times, out[:, 0], out[:, 1], out[:, 2]


@pytest.mark.parametrize("limits", [PAPER, FIG8])
def test_trapezoid_respects_limits_and_reaches_waypoints(limits):
    waypoints = [[0.4, 0.0, 0.30], [0.4, 0.0, 0.20], [0.45, 0.05, 0.20], [0.45, 0.05, 0.199]]
    trajectory = DesiredTrajectory(PointToPointConfig(waypoints=waypoints, **limits))
    times, x, v, a = _dense(trajectory, trajectory.duration + 0.5)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= limits["v_max"][0] * (1 + 1e-12)
    assert np.linalg.norm(a, axis=1).max() <= limits["a_max"][0] * (1 + 1e-12)
    # Long segments reach the cruise speed; the final pose is the last waypoint at rest.
    assert speed.max() == pytest.approx(limits["v_max"][0], rel=1e-9)
    np.testing.assert_allclose(x[-1], waypoints[-1], atol=1e-12)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-12)
    # Every waypoint is passed (at rest: segments are rest to rest).
    for p in waypoints:
        assert np.min(np.linalg.norm(x - p, axis=1)) < 1e-6
    # Segment 1: 0.1 m at v, a -> duration L / v + v / a.
    v_max, a_max = limits["v_max"][0], limits["a_max"][0]
    first = 0.1 / v_max + v_max / a_max
    np.testing.assert_allclose(trajectory.motion(first)[0], waypoints[1], atol=1e-12)


def test_motion_is_continuous_and_consistent():
    trajectory = DesiredTrajectory(PointToPointConfig(
        waypoints=[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, -0.003]], **PAPER))
    times, x, v, a = _dense(trajectory, trajectory.duration + 0.1, n=40001)
    dt = times[1] - times[0]
    # Position and velocity continuous: no jumps larger than the limits allow over one step.
    assert np.abs(np.diff(x, axis=0)).max() <= 0.1 * dt * (1 + 1e-9)
    assert np.abs(np.diff(v, axis=0)).max() <= 2.0 * dt * (1 + 1e-9)
    # Velocity and acceleration are the finite differences of position and velocity (central,
    # away from the acceleration switches).
    v_fd = (x[2:] - x[:-2]) / (2 * dt)
    assert np.abs(v_fd - v[1:-1]).max() < 2.0 * dt
    a_fd = (v[2:] - v[:-2]) / (2 * dt)
    steady = np.all(a[2:] == a[:-2], axis=1)  # both neighbours in the same phase
    np.testing.assert_allclose(a_fd[steady], a[1:-1][steady], atol=1e-9)


def test_one_segment_by_hand():
    """0.1 m down at 0.1 m/s, 2 m/s^2: accelerate 0.05 s, cruise 0.95 s, decelerate 0.05 s
    (to 1.05 s); x = x0 - 1/2 a t^2 in the first phase, x0 - 2.5 mm - v (t - 0.05) cruising."""
    trajectory = DesiredTrajectory(PointToPointConfig(waypoints=[[0.5, 0, 0.3], [0.5, 0, 0.2]],
                                                      **PAPER))
    for t, z, vz, az in ((0.02, 0.3 - 0.5 * 2.0 * 0.02**2, -2.0 * 0.02, -2.0),
                         (0.5, 0.3 - 0.0025 - 0.1 * 0.45, -0.1, 0.0),
                         (1.03, 0.2 + 0.5 * 2.0 * 0.02**2, -2.0 * 0.02, 2.0),
                         (2.0, 0.2, 0.0, 0.0)):
        x, v, a = trajectory.motion(t)
        np.testing.assert_allclose(x, [0.5, 0.0, z], atol=1e-15, err_msg=f"t={t}")
        np.testing.assert_allclose(v, [0.0, 0.0, vz], atol=1e-15, err_msg=f"t={t}")
        np.testing.assert_allclose(a, [0.0, 0.0, az], atol=1e-15, err_msg=f"t={t}")
    assert trajectory.duration == pytest.approx(1.05)
    np.testing.assert_array_equal(trajectory.motion(-1.0)[0], [0.5, 0.0, 0.3])  # held start


def test_short_segment_is_triangular():
    length = 0.002  # < v^2 / a = 0.005 m
    phases = trapezoid_phases(length, 0.1, 2.0)
    assert len(phases) == 2
    peak = math.sqrt(length * 2.0)
    trajectory = DesiredTrajectory(PointToPointConfig(
        waypoints=[[0, 0, 0], [0, 0, -length]], **PAPER))
    _, _, v, _ = _dense(trajectory, trajectory.duration)
    assert np.abs(v[:, 2]).max() == pytest.approx(peak, rel=1e-3)
    assert trajectory.duration == pytest.approx(2 * math.sqrt(length / 2.0), rel=1e-12)


def test_per_segment_limits_and_dwell():
    config = PointToPointConfig(waypoints=[[0, 0, 0], [0, 0.1, 0], [0, 0.1, 0.1]],
                                v_max=[0.1, 0.05], a_max=[2.0, 1.0], dwell=[0.5, 1.0, 0.0])
    trajectory = DesiredTrajectory(config)
    np.testing.assert_allclose(trajectory.motion(0.4)[0], [0, 0, 0], atol=1e-15)  # start dwell
    end_first = 0.5 + 0.1 / 0.1 + 0.1 / 2.0
    np.testing.assert_allclose(trajectory.motion(end_first + 0.5)[0], [0, 0.1, 0], atol=1e-12)
    _, _, v, _ = _dense(trajectory, trajectory.duration)
    assert np.abs(v[:, 2]).max() == pytest.approx(0.05, rel=1e-9)  # second segment's v_max
    assert trajectory.duration == pytest.approx(end_first + 1.0 + 0.1 / 0.05 + 0.05 / 1.0)


def test_force_steps_and_ramps():
    # Fig. 8: z 0 -> 5 N at 7 s, 5 -> 10 N at 15 s; y ramps to -2.5 N over 1 s.
    force = ForceProfileConfig(z=[ForceStep(7.0, 5.0), ForceStep(15.0, 10.0)],
                               y=[ForceStep(7.0, -2.5, 1.0), ForceStep(15.0, -5.0, 0.5)])
    trajectory = DesiredTrajectory(PointToPointConfig(waypoints=[[0, 0, 0]]), force)
    expect = {0.0: [0, 0, 0], 6.999: [0, 0, 0], 7.0: [0, 0, 5], 7.5: [0, -1.25, 5],
              8.0: [0, -2.5, 5], 14.99: [0, -2.5, 5], 15.0: [0, -2.5, 10],
              15.25: [0, -3.75, 10], 20.0: [0, -5.0, 10], -1.0: [0, 0, 0]}
    for t, value in expect.items():
        np.testing.assert_allclose(trajectory.force(t), value, atol=1e-12, err_msg=f"t={t}")
    times = np.array(sorted(expect))
    np.testing.assert_allclose(trajectory.force_samples(times),
                               [expect[t] for t in times], atol=1e-12)
    assert trajectory.duration == pytest.approx(15.5)


def test_source_system_ports_and_values():
    trajectory = DesiredTrajectory(
        PointToPointConfig(waypoints=[[0.5, 0, 0.3], [0.5, 0, 0.2]], **PAPER),
        ForceProfileConfig(z=[ForceStep(0.5, 5.0)]))
    source = DesiredTrajectorySource(trajectory)
    assert source.num_input_ports() == 0
    names = [source.get_output_port(i).get_name() for i in range(source.num_output_ports())]
    assert names == ["x_d", "xd_d", "xdd_d", "F_d"]
    assert all(source.get_output_port(i).size() == 3 for i in range(4))
    context = source.CreateDefaultContext()
    assert context.num_total_states() == 0
    context.SetTime(0.6)
    x, v, a = trajectory.motion(0.6)
    np.testing.assert_allclose(source.GetOutputPort("x_d").Eval(context), x)
    np.testing.assert_allclose(source.GetOutputPort("xd_d").Eval(context), v)
    np.testing.assert_allclose(source.GetOutputPort("xdd_d").Eval(context), a)
    np.testing.assert_allclose(source.GetOutputPort("F_d").Eval(context), [0, 0, 5.0])
    assert source.GetOutputPort("xd_d").Eval(context)[2] == pytest.approx(-0.1)


def test_source_outputs_are_the_sample_of_each_context_time():
    """Each context gets its own time's sample (a cache entry on the time, no memo on the
    system), on every kind of phase: before t = 0, dwell, acceleration, cruise, ramps."""
    config = PointToPointConfig(waypoints=[[0.5, 0, 0.3], [0.5, 0.05, 0.2], [0.45, 0.05, 0.2]],
                                dwell=[0.1, 0.2, 0.0], **PAPER)
    force = ForceProfileConfig(z=[ForceStep(0.5, 5.0, 0.25), ForceStep(1.5, 8.0)],
                               x=[ForceStep(0.3, -1.0, 1.0)])
    trajectory = DesiredTrajectory(config, force)
    source = DesiredTrajectorySource(trajectory)
    ports = [source.GetOutputPort(name) for name in ("x_d", "xd_d", "xdd_d", "F_d")]
    contexts = [source.CreateDefaultContext() for _ in range(2)]
    for t in np.concatenate([[-0.5], trajectory.breakpoints, [0.3, 0.5, 0.625, 1.3, 1.5]]):
        contexts[0].SetTime(float(t))
        contexts[1].SetTime(float(t) + 0.2)
        for context in contexts:
            expected = trajectory.samples([context.get_time()])[0]
            for row, port in enumerate(ports):
                np.testing.assert_array_equal(port.Eval(context), expected[row])
    contexts[0].SetTime(0.625)  # half way through the 0.25 s ramp to 5 N; x at -0.325 N
    np.testing.assert_allclose(ports[3].Eval(contexts[0]), [-0.325, 0.0, 2.5], atol=1e-12)


def test_samples_do_not_depend_on_the_order_of_the_times():
    """The phase search moves forward through increasing times and restarts where they
    decrease: any order gives each time's own sample."""
    config = PointToPointConfig(waypoints=[[0.5, 0, 0.3], [0.5, 0.05, 0.2], [0.45, 0.05, 0.2]],
                                dwell=[0.1, 0.2, 0.0], **PAPER)
    force = ForceProfileConfig(z=[ForceStep(0.5, 5.0, 0.25), ForceStep(1.5, 8.0)],
                               x=[ForceStep(0.3, -1.0, 1.0)])
    trajectory = DesiredTrajectory(config, force)
    rising = np.sort(np.concatenate([np.linspace(-0.5, trajectory.duration + 0.5, 501),
                                     trajectory.breakpoints, [0.3, 0.5, 0.75, 1.3, 1.5]]))
    one_by_one = np.array([trajectory.samples([t])[0] for t in rising])
    for times, index in ((rising, slice(None)), (rising[::-1], slice(None, None, -1))):
        np.testing.assert_array_equal(trajectory.samples(times), one_by_one[index])
    x_out, F_out = np.full((rising.size, 3), np.nan), np.full((rising.size, 3), np.nan)
    trajectory.samples_into(rising, x_out, F_out)
    np.testing.assert_array_equal(x_out, one_by_one[:, 0])
    np.testing.assert_array_equal(F_out, one_by_one[:, 3])


@pytest.mark.parametrize("config, field", [
    (PointToPointConfig(v_max=[0.0]), "trajectory.motion.v_max[0]"),
    (PointToPointConfig(a_max=[-1.0]), "trajectory.motion.a_max[0]"),
    (PointToPointConfig(a_max=[1.0, 2.0, 3.0]), "trajectory.motion.a_max"),
    (PointToPointConfig(waypoints=[[0, 0]]), "trajectory.motion.waypoints[0]"),
    (PointToPointConfig(waypoints=[]), "trajectory.motion.waypoints"),
    (PointToPointConfig(dwell=[1.0]), "trajectory.motion.dwell"),
    (PointToPointConfig(dwell=[0.0, -1.0]), "trajectory.motion.dwell[1]"),
    (PointToPointConfig(waypoints=[[0, 0, float("nan")]]), "trajectory.motion.waypoints[0]"),
])
def test_bad_motion_config(config, field):
    with pytest.raises(ConfigError) as info:
        DesiredTrajectory(config)
    assert info.value.field == field


@pytest.mark.parametrize("force, field", [
    (ForceProfileConfig(z=[ForceStep(2.0, 5.0), ForceStep(2.0, 1.0)]),
     "trajectory.force.z[1].time"),
    (ForceProfileConfig(z=[ForceStep(3.0, 5.0), ForceStep(1.0, 1.0)]),
     "trajectory.force.z[1].time"),
    (ForceProfileConfig(y=[ForceStep(1.0, 5.0, 2.0), ForceStep(2.0, 1.0)]),
     "trajectory.force.y[1].time"),
    (ForceProfileConfig(x=[ForceStep(1.0, 5.0, -0.1)]), "trajectory.force.x[0].ramp"),
    (ForceProfileConfig(x=[ForceStep(-1.0, 5.0)]), "trajectory.force.x[0].time"),
    (ForceProfileConfig(x=[ForceStep(1.0, float("inf"))]), "trajectory.force.x[0].value"),
])
def test_bad_force_config(force, field):
    with pytest.raises(ConfigError) as info:
        DesiredTrajectory(PointToPointConfig(), force)
    assert info.value.field == field


def test_source_rejects_non_trajectory():
    with pytest.raises(ConfigError, match="trajectory"):
        DesiredTrajectorySource("not a trajectory")


def test_configs_load_from_yaml():
    from pydrake.common.yaml import yaml_load_typed

    motion = yaml_load_typed(schema=PointToPointConfig, data="""
waypoints: [[0.5, 0.0, 0.3], [0.5, 0.0, 0.2]]
v_max: [0.05]
a_max: [1.0]
""")
    force = yaml_load_typed(schema=ForceProfileConfig, data="""
z:
  - {time: 7.0, value: 5.0}
  - {time: 15.0, value: 10.0, ramp: 0.5}
""")
    trajectory = DesiredTrajectory(motion, force)
    assert trajectory.force(16.0)[2] == pytest.approx(10.0)
    assert trajectory.motion(100.0)[0][2] == pytest.approx(0.2)
