"""The ``bench`` command: every figure present, finite and positive (no timed assertions)."""

import json
import math

import pytest

from mfi_drake.run import cli
from mfi_drake.tools.bench import breakdown as bench_breakdown
from mfi_drake.tools.bench import closed_loop as bench

DURATION = 0.05  # s: ten replans, fifty control steps; the floor is in contact throughout


@pytest.fixture(scope="module")
def results():
    return bench.run_bench(DURATION)


def _positive(value, name):
    assert value is not None and math.isfinite(value) and value > 0, f"{name} = {value}"


def test_every_figure_is_finite_and_positive(results):
    for section in ("closed_loop", "physics_floor", "physics_floor_replay"):
        for key in ("wall_s", "cpu_s", "real_time_factor", "real_time_factor_cpu",
                    "per_step_us", "per_step_cpu_us"):
            _positive(results[section][key], f"{section}.{key}")
        assert results[section]["simulated_s"] == pytest.approx(DURATION)
    for key in ("floor_ratio", "floor_ratio_wall", "floor_replay_ratio"):
        _positive(results[key], key)
    for key in ("python_systems", "plant_outputs", "total"):
        _positive(results["instrumented_split_us"][key], key)
    _positive(results["instrumented_closed_loop_wall_s"], "instrumented wall")
    for name in ("controller_step_us", "rls_step_us", "python_systems_per_step_us"):
        for stat in ("median", "p99", "mean"):
            _positive(results[name][stat], f"{name}.{stat}")
    for key in ("wall_s", "osqp_solve_s", "osqp_run_s", "event"):
        for stat in ("median", "p99"):
            _positive(results["replan_us"][key][stat], f"replan {key}.{stat}")
    for key, (value, limit) in results["targets"].items():
        _positive(value, key)
        _positive(limit, key)
        assert isinstance(results["targets_met"][key], bool)


def test_the_breakdown_sums_to_the_measured_step(results):
    """Every part of the step (plant, each Python system, plant outputs, dispatch, logging,
    the Simulator's rest) adds up to the plain run's mean CPU per step."""
    breakdown = results["breakdown_us"]
    total = sum(breakdown["parts"].values()) + sum(breakdown["python_systems"].values())
    assert total == pytest.approx(results["closed_loop"]["per_step_cpu_us"], rel=1e-9)
    for name, value in breakdown["parts"].items():
        assert math.isfinite(value), name
        if "rest" not in name:
            assert value >= 0.0, name
    _positive(breakdown["parts"][bench_breakdown.PARTS[0]], "plant step")
    _positive(breakdown["dispatch_us_per_call"], "dispatch")
    assert breakdown["callbacks_per_step"] > 5  # about fifteen Python callbacks a step
    assert set(breakdown["python_systems"]) >= {"controller", "replanner", "estimator"}
    inter = results["interleaved"]
    for key in ("closed_loop_per_step_cpu_us", "replay_floor_per_step_cpu_us", "ratio",
                "ratio_median_slice", "closed_loop_real_time_factor_cpu"):
        _positive(inter[key], f"interleaved.{key}")
    assert results["targets"]["floor_replay_ratio"][0] == inter["ratio"]


def test_every_python_system_of_the_loop_is_timed(results):
    expected = {"controller", "compensator", "target_model", "estimator", "replanner",
                "ft_sensor", "tool_kinematics", "joint_friction", "desired_trajectory"}
    assert expected <= set(results["systems_per_step_us"])
    # The log derives F_true after the run: the Python truth is never evaluated in the loop.
    assert "contact_truth" not in results["systems_per_step_us"]
    steps = round(DURATION / 0.001)
    for name in expected:
        stat = results["systems_per_step_us"][name]
        _positive(stat["median"], name)
        assert stat["median"] <= stat["p99"]
        # Each system runs (or is evaluated) in every 1 ms step.
        assert stat["count"] >= steps - 1, name
    # The plant's outputs that Python systems read are evaluated (in C++) once per step.
    assert results["systems_per_step_us"][bench.PLANT_OUTPUTS]["count"] >= steps - 1
    # The replanner solves every 5 ms (and the count is its own record of them).
    assert results["replan_us"]["wall_s"]["count"] == pytest.approx(steps / 5, abs=1)


def test_exclusive_times_do_not_double_count(results):
    # Nested Evals are charged once: the per-system totals add up to less than the wall time
    # of the instrumented run (which also holds the plant's physics and the loggers).
    total_s = sum(stat["mean"] * stat["count"] for stat in
                  results["systems_per_step_us"].values()) / 1e6
    assert 0 < total_s < results["instrumented_closed_loop_wall_s"]
    python = results["python_systems_per_step_us"]
    assert python["mean"] * python["count"] / 1e6 <= total_s


def test_the_floor_presses_with_the_operating_force(results):
    force = results["physics_floor"]["contact_force_N"]
    # Started at the probe's equilibrium penetration with the balancing joint set-point.
    assert 8.0 < force["min"] <= force["max"] < 12.0


def test_the_replay_floor_follows_the_closed_loop(results):
    # Replaying c1's torques and motion reproduces its state: the tool ends where c1's did,
    # so the replay floor simulates the same contact (free space here: no force either way).
    replay = results["physics_floor_replay"]["contact_force_N"]
    assert abs(replay["final"] - results["closed_loop"]["final_contact_force_N"]) < 1.0


def test_cli_prints_and_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--duration", "0.02", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "physics floor" in printed and "targets (" in printed
    assert "by part (sums to the measured total)" in printed and "side by side" in printed
    data = json.loads(out.read_text())
    assert data["scenario"] == "case1" and data["controller"] == "c1"
    assert set(data["targets"]) == set(data["targets_met"])


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert cli.main(["bench", "--duration", "-1"]) == cli.EXIT_USAGE
    existing = tmp_path / "taken.json"
    existing.write_text("{}")
    assert cli.main(["bench", "--json", str(existing)]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "--duration" in err and "--json" in err


def test_in_contact_the_replay_floor_reproduces_the_c1_contact_force():
    # 1.2 s: c1 touches the surface at about 0.8 s and presses; the replay of its torques and
    # motion through Drake's C++ systems alone must press on the same surface as hard.
    results = bench.run_bench(1.2)
    c1_force = results["closed_loop"]["final_contact_force_N"]
    replay = results["physics_floor_replay"]["contact_force_N"]["final"]
    assert c1_force > 3.0
    assert abs(replay - c1_force) < 0.2 * c1_force
    assert 8.0 < results["physics_floor"]["contact_force_N"]["final"] < 12.0


def test_median_us_per_call_calls_each_index_once_and_is_positive():
    from mfi_drake.tools.bench.timer import median_us_per_call

    seen = []

    def work(k):
        seen.append(k)
        sum(range(2000))  # some CPU work per call

    value = median_us_per_call(work, 25, batch=10)
    assert seen == list(range(25))   # batches of 10, 10 and a last one of 5
    assert math.isfinite(value) and value > 0.0


def test_a_negative_rest_is_explained_not_hidden():
    """The rest is what the other parts leave of the plain run's total; when the three runs
    behind the parts saw different loads it can be negative, and the table says why."""
    quiet = bench_breakdown.step_breakdown(800.0, 350.0, {"controller": 100.0}, 20.0, 12.0, 2.0,
                                           4.0)
    busy = bench_breakdown.step_breakdown(500.0, 350.0, {"controller": 200.0}, 20.0, 12.0, 2.0,
                                          4.0)
    assert quiet["parts"][bench_breakdown.PARTS[4]] == pytest.approx(302.0)
    assert busy["parts"][bench_breakdown.PARTS[4]] == pytest.approx(-98.0)
    assert not any("negative" in line for line in bench_breakdown.format_breakdown(quiet))
    assert any("negative" in line for line in bench_breakdown.format_breakdown(busy))
