"""``mfi-drake bench [--duration S] [--json FILE] [--set KEY=VALUE ...]``: what each part of the
c1 closed loop on case1 costs, next to the physics.

In one process: the closed loop as ``simulate`` builds it (uninstrumented); the same diagram
with every Python callback timed (:mod:`.timer`); the physics floor and the replay floor
(:mod:`.floor`); the loop's mean step split into its parts (:mod:`.breakdown`); and the loop and
the replay floor advanced in turns (:func:`run_interleaved`). Times are CPU time of the
simulating thread. What each figure means and what was measured: docs/design/speed.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator

from mfi_drake.errors import ConfigError, json_safe
from mfi_drake.tools.bench.breakdown import (
    format_breakdown,
    logging_us_per_step,
    python_dispatch_us,
    step_breakdown,
)
from mfi_drake.tools.bench.floor import build_physics_floor, run_physics_floor
from mfi_drake.tools.bench.timer import (
    PLANT_OUTPUTS,
    CallbackTimer,
    loop_figures,
    python_leaf_classes,
    summary_us,
)

BENCH_SCENARIO = "case1"
BENCH_CONTROLLER = "c1"
#: Systems of the "controller step" target.
CONTROLLER_STEP_SYSTEMS = ("compensator", "controller")
TARGETS_US = {"controller_step_median": 50.0, "rls_step_median": 15.0,
              "replan_median": 250.0, "replan_p99": 1000.0}
#: Simulated seconds of the untimed warm-up run (kernels loaded or compiled, first replans).
WARM_UP_DURATION = 0.05
TARGET_FLOOR_RATIO = 2.0
#: The closed loop within 1.3x the replay floor, at real time or better (CPU time).
TARGET_REPLAY_RATIO = 1.3
TARGET_REAL_TIME_FACTOR = 1.0
_REPLAN_ROWS = (("wall_s", "update + Solve (wall)"), ("cpu_s", "update + Solve (CPU)"),
                ("osqp_setup_s", "OSQP setup_time"), ("osqp_solve_s", "OSQP solve_time"),
                ("osqp_polish_s", "OSQP polish_time"), ("osqp_run_s", "OSQP run_time"),
                ("event", "whole replan event"))


def run_closed_loop(config, timer: CallbackTimer | None = None) -> dict:
    """One run of ``config`` as ``simulate`` builds it (callbacks timed by ``timer`` if given):
    the times of ``AdvanceTo`` (:func:`.timer.loop_figures`), the final contact force, the
    replanner's solve times, the logged state for the replay floor and the log's widths."""
    from mfi_drake.run.simulation import build_run_diagram, collect_log, initialize_context

    if timer is not None:
        with timer.patch(python_leaf_classes()):
            handles = build_run_diagram(config)
    else:
        handles = build_run_diagram(config)
    context = initialize_context(handles, config)
    simulator = Simulator(handles.diagram, context)
    if timer is not None:
        from mfi_drake.station.station import station_plant

        plant = station_plant(handles.station)
        timer.attach_plant(plant, plant.GetMyContextFromRoot(context),
                           contact_results="F_true" in handles.log.columns)
    simulator.Initialize()
    replanner = handles.systems.get("replanner")
    if replanner is not None:
        replanner.stats.clear()  # the initialization solve is not a 1 ms-loop solve
    duration = config.scenario.duration
    start, start_cpu = time.perf_counter(), time.thread_time()
    simulator.AdvanceTo(duration)
    wall, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
    steps = int(round(duration / config.scenario.station.plant.time_step))
    result = loop_figures(wall, cpu, float(context.get_time()), steps)
    log = collect_log(handles, context)
    result["final_contact_force_N"] = float(np.linalg.norm(log["F_true"][-1]))
    if replanner is not None:
        result["replanner"] = replanner.solve_time_stats()
    result["state_log"] = (log["t"], np.hstack([log["q"], log["v"]]), log["tau"])
    result["log_widths"] = handles.log.widths
    return result


def run_interleaved(config, replay, chunks: int = 40) -> dict:
    """The closed loop and the replay floor advanced in turns, ``chunks`` slices each, so that
    both see the same load: CPU time per step of each and their ratio (total, and the median
    of the per-slice ratios)."""
    from mfi_drake.run.simulation import build_run_diagram, initialize_context

    handles = build_run_diagram(config)
    loop = Simulator(handles.diagram, initialize_context(handles, config))
    loop.Initialize()
    floor = build_physics_floor(config, replay)[0]
    duration = config.scenario.duration
    cpu = {"closed_loop": [], "replay_floor": []}
    for k in range(1, chunks + 1):
        for name, simulator in (("closed_loop", loop), ("replay_floor", floor)):
            start = time.thread_time()
            simulator.AdvanceTo(duration * k / chunks)
            cpu[name].append(time.thread_time() - start)
    steps = int(round(duration / config.scenario.station.plant.time_step))
    loop_s, floor_s = sum(cpu["closed_loop"]), sum(cpu["replay_floor"])
    slices = [a / b for a, b in zip(cpu["closed_loop"], cpu["replay_floor"], strict=True)
              if b > 0]
    return {"chunks": chunks, "closed_loop_per_step_cpu_us": 1e6 * loop_s / steps,
            "replay_floor_per_step_cpu_us": 1e6 * floor_s / steps,
            "closed_loop_real_time_factor_cpu": duration / loop_s,
            "ratio": loop_s / floor_s, "ratio_median_slice": float(np.median(slices))}


def _combined(systems: dict, names) -> dict:
    """Per-step statistics of the summed exclusive times of ``names``."""
    steps = defaultdict(int)
    for name in names:
        for step, ns in systems.get(name, {}).get("per_step_ns", {}).items():
            steps[step] += ns
    return summary_us(list(steps.values()))


def _loop_only(run: dict) -> dict:
    return {k: v for k, v in run.items() if k not in ("replanner", "state_log", "log_widths")}


def _measure(duration, overrides) -> dict:
    """Every run of the benchmark, in order: a warm-up, the plain loop, the instrumented loop,
    the physics floor, the replay floor and the two interleaved."""
    from mfi_drake.run.config import load_run_config

    def config_of(seconds):
        return load_run_config(BENCH_SCENARIO, overrides=overrides,
                               controller=BENCH_CONTROLLER, duration=seconds)

    config = config_of(duration)
    run_closed_loop(config_of(WARM_UP_DURATION))  # compiles or loads every kernel
    plain = run_closed_loop(config)
    timer = CallbackTimer(config.scenario.station.plant.time_step)
    instrumented = run_closed_loop(config_of(duration), timer)
    floor = run_physics_floor(config)
    floor_replay = run_physics_floor(config, replay=plain["state_log"])
    return {"config": config, "plain": plain, "timer": timer, "instrumented": instrumented,
            "floor": floor, "floor_replay": floor_replay,
            "interleaved": run_interleaved(config, plain["state_log"])}


def _replan_us(plain: dict, systems: dict) -> dict:
    """The replanner's own solve times in us, and its whole replan event (instrumented)."""
    replan = plain.get("replanner", {})
    replan_us = {key: {k: (v * 1e6 if k in ("median", "p99") and v is not None else v)
                       for k, v in value.items()}
                 for key, value in replan.items() if key.endswith("_s")}
    event = systems.get("replanner", {}).get("callbacks", {}).get("_replan", summary_us([]))
    return {**replan_us, "event": event}


def _targets(results: dict) -> tuple[dict, dict]:
    """Each target's ``[value, limit]`` and whether it is met."""
    replan = results["replan_us"]
    targets = {
        "controller_step_median_us": [results["controller_step_us"]["median"],
                                      TARGETS_US["controller_step_median"]],
        "rls_step_median_us": [results["rls_step_us"]["median"],
                               TARGETS_US["rls_step_median"]],
        "replan_median_us": [replan.get("wall_s", {}).get("median", math.nan),
                             TARGETS_US["replan_median"]],
        "replan_p99_us": [replan.get("wall_s", {}).get("p99", math.nan),
                          TARGETS_US["replan_p99"]],
        "floor_ratio": [results["floor_ratio"], TARGET_FLOOR_RATIO],
        "floor_replay_ratio": [results["interleaved"]["ratio"], TARGET_REPLAY_RATIO],
    }
    met = {key: bool(value <= limit) for key, (value, limit) in targets.items()}
    rtf = results["closed_loop"]["real_time_factor_cpu"]
    targets["real_time_factor"] = [rtf, TARGET_REAL_TIME_FACTOR]
    met["real_time_factor"] = bool(rtf >= TARGET_REAL_TIME_FACTOR)
    return targets, met


def _breakdown(systems: dict, plain: dict, floor_replay: dict) -> dict:
    """The plain loop's mean step split into its parts (:func:`.breakdown.step_breakdown`)."""
    python = {name: data["per_step"]["mean"] for name, data in systems.items()
              if name != PLANT_OUTPUTS}
    calls = sum(stat["count"] for name, data in systems.items() if name != PLANT_OUTPUTS
                for stat in data["callbacks"].values() if stat["count"] > 1)
    plant_outputs = systems.get(PLANT_OUTPUTS, {}).get("per_step", {}).get("mean", 0.0)
    return step_breakdown(plain["per_step_cpu_us"], floor_replay["per_step_cpu_us"], python,
                          plant_outputs, calls / max(plain["steps"], 1), python_dispatch_us(),
                          logging_us_per_step(plain["log_widths"]))


def run_bench(duration: float | None = None, overrides: list[str] | None = None) -> dict:
    """Every figure of the benchmark (times in microseconds unless named ``_s``)."""
    runs = _measure(duration, overrides)
    config, plain, instrumented = runs["config"], runs["plain"], runs["instrumented"]
    floor, floor_replay, timer = runs["floor"], runs["floor_replay"], runs["timer"]
    systems = timer.per_system()
    python_total = _combined(systems, [name for name in systems if name != PLANT_OUTPUTS])
    results = {
        "scenario": BENCH_SCENARIO, "controller": BENCH_CONTROLLER,
        "duration_s": config.scenario.duration,
        "tip_resolution_hint_m": config.scenario.station.tool_contact.tip_resolution_hint,
        "closed_loop": _loop_only(plain),
        "instrumented_closed_loop_wall_s": instrumented["wall_s"],
        "instrumented_closed_loop": _loop_only(instrumented),
        "clock_overhead_ns": timer.clock_overhead_ns,
        "physics_floor": floor,
        "floor_ratio": plain["cpu_s"] / floor["cpu_s"],
        "floor_ratio_wall": plain["wall_s"] / floor["wall_s"],
        "physics_floor_replay": floor_replay,
        "floor_replay_ratio": plain["cpu_s"] / floor_replay["cpu_s"],
        "interleaved": runs["interleaved"],
        "systems_per_step_us": {name: data["per_step"] for name, data in systems.items()},
        "callbacks_per_call_us": {name: data["callbacks"] for name, data in systems.items()},
        "python_systems_per_step_us": python_total,
        "controller_step_us": _combined(systems, CONTROLLER_STEP_SYSTEMS),
        "rls_step_us": systems.get("estimator", {}).get("callbacks", {}).get(
            "_update", summary_us([])),
        "replan_us": _replan_us(plain, systems),
        "replan_iterations": plain.get("replanner", {}).get("iterations"),
    }
    # The instrumented run's mean CPU per step: Python systems, plant outputs, the rest.
    timed_mean = sum(data["per_step"]["mean"] for data in systems.values())
    results["instrumented_split_us"] = {
        "python_systems": python_total["mean"],
        "plant_outputs": systems.get(PLANT_OUTPUTS, {}).get("per_step", {}).get("mean", 0.0),
        "rest": instrumented["per_step_cpu_us"] - timed_mean,
        "total": instrumented["per_step_cpu_us"]}
    results["breakdown_us"] = _breakdown(systems, plain, floor_replay)
    results["targets"], results["targets_met"] = _targets(results)
    return results


def _system_lines(results: dict, rows) -> list[str]:
    lines = ["per 1 ms step, exclusive time of each Python LeafSystem (us):",
             f"  {'system':<22}{'median':>9}{'p99':>9}{'mean':>9}"]
    total = results["python_systems_per_step_us"]
    for name, stat in [*rows, ("all Python systems", total)]:
        lines.append(f"  {name:<22}{stat['median']:9.1f}{stat['p99']:9.1f}{stat['mean']:9.1f}")
    return lines


def _callback_lines(results: dict, rows) -> list[str]:
    lines = ["per callback, exclusive time per call (us) and calls per 1 ms step:",
             f"  {'system':<22}{'callback':<26}{'median':>9}{'p99':>9}{'calls':>7}"]
    steps = max(results["closed_loop"]["steps"], 1)
    for name, _ in rows:
        callbacks = results["callbacks_per_call_us"].get(name, {})
        for callback, stat in sorted(callbacks.items(), key=lambda kv: -kv[1]["median"]):
            if stat["count"] > 1:  # not the initialisation events
                lines.append(f"  {name:<22}{callback:<26}{stat['median']:9.1f}"
                             f"{stat['p99']:9.1f}{stat['count'] / steps:7.2f}")
    return lines


def _replan_lines(results: dict) -> list[str]:
    lines = ["replanner solve (us):"]
    for key, label in _REPLAN_ROWS:
        stat = results["replan_us"].get(key)
        if stat:
            lines.append(f"  {label:<26} median {stat['median']:8.1f}  p99 {stat['p99']:8.1f}")
    return lines


def _loop_lines(results: dict) -> list[str]:
    loop, floor = results["closed_loop"], results["physics_floor"]
    replay, split = results["physics_floor_replay"], results["instrumented_split_us"]
    lines = ["loops (CPU time of the simulating thread; wall time in brackets):"]
    for label, data in (("closed loop", loop), ("physics floor", floor), ("floor, replay", replay)):
        lines.append(f"  {label:<14}{data['cpu_s']:7.2f} s ({data['wall_s']:.2f} s), "
                     f"{data['per_step_cpu_us']:7.1f} us/step ({data['per_step_us']:.1f}), "
                     f"real-time factor {data['real_time_factor_cpu']:.2f} "
                     f"({data['real_time_factor']:.2f})")
    return lines + [
        f"  floor: JointStiffnessController pressing with "
        f"{floor['contact_force_N']['min']:.1f}..{floor['contact_force_N']['max']:.1f} N; "
        f"instrumented closed loop {results['instrumented_closed_loop_wall_s']:.2f} s wall",
        f"  floor, replay: the same controller replaying the c1 run (its torques as "
        f"feedforward, its motion tracked: contact force {replay['contact_force_N']['min']:.1f}"
        f"..{replay['contact_force_N']['max']:.1f} N at the tenths of the run)",
        f"  c1's own contact force at the end: {loop['final_contact_force_N']:.1f} N",
        f"  ratio closed loop / floor: {results['floor_ratio']:.2f} "
        f"({results['floor_ratio_wall']:.2f} wall); / replay floor: "
        f"{results['floor_replay_ratio']:.2f}",
        "  instrumented run, mean CPU per step: Python systems "
        f"{split['python_systems']:.0f} us, plant outputs they read "
        f"{split['plant_outputs']:.0f} us, rest (plant step, loggers, Simulator) "
        f"{split['rest']:.0f} us of {split['total']:.0f} us"]


def _side_by_side_lines(results: dict) -> list[str]:
    loop, replay = results["closed_loop"], results["physics_floor_replay"]
    inter = results["interleaved"]
    return [
        "side by side (one run, CPU time per 1 ms step):",
        f"  c1 closed loop                          {loop['per_step_cpu_us']:8.1f} us, "
        f"real-time factor {loop['real_time_factor_cpu']:.2f} (target >= "
        f"{TARGET_REAL_TIME_FACTOR:g})",
        f"  replay floor (plant alone, c1's motion) {replay['per_step_cpu_us']:8.1f} us: "
        f"closed loop / replay floor {results['floor_replay_ratio']:.2f} "
        f"(target <= {TARGET_REPLAY_RATIO:g}; the two runs one after the other)",
        f"  interleaved (the two advanced in turns, {inter['chunks']} slices each: the "
        f"same load): closed loop {inter['closed_loop_per_step_cpu_us']:.1f} us, replay "
        f"floor {inter['replay_floor_per_step_cpu_us']:.1f} us per step; ratio "
        f"{inter['ratio']:.2f} (median of the slices {inter['ratio_median_slice']:.2f}), "
        f"closed-loop real-time factor {inter['closed_loop_real_time_factor_cpu']:.2f}"]


def _target_lines(results: dict) -> list[str]:
    lines = ["targets (CPU time; floor_replay_ratio: the interleaved one; the replan "
             "figures are the replanner's own wall times):"]
    for key, (value, limit) in results["targets"].items():
        relation = ">=" if key == "real_time_factor" else "<="
        verdict = "met" if results["targets_met"][key] else "NOT met"
        lines.append(f"  {key:<28}{value:10.2f}  (target {relation} {limit:g}): {verdict}")
    return lines


def format_report(results: dict) -> str:
    """The human-readable table ``mfi-drake bench`` prints."""
    rows = sorted(results["systems_per_step_us"].items(), key=lambda kv: -kv[1]["mean"])
    sections = [
        [f"bench: {results['scenario']}/{results['controller']}, "
         f"{results['duration_s']:g} s simulated, tip resolution hint "
         f"{1e3 * results['tip_resolution_hint_m']:g} mm"],
        _system_lines(results, rows), _callback_lines(results, rows), _replan_lines(results),
        _loop_lines(results), format_breakdown(results["breakdown_us"]),
        _side_by_side_lines(results), _target_lines(results)]
    return "\n\n".join("\n".join(section) for section in sections)


def _without_key(value, key: str):
    """``value`` with every dict entry named ``key`` dropped, at any depth."""
    if isinstance(value, dict):
        return {k: _without_key(v, key) for k, v in value.items() if k != key}
    if isinstance(value, list | tuple):
        return [_without_key(v, key) for v in value]
    return value


def _cmd_bench(args) -> int:
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration", f"must be > 0 (got {args.duration:g})")
    if args.json is not None:
        path = Path(args.json)
        if path.exists() and path.is_dir():
            raise ConfigError("--json", f"{path} is a directory; name a file")
        if path.exists():
            raise ConfigError("--json", f"{path} exists; results are never overwritten")
    results = run_bench(args.duration, args.set)
    print(format_report(results))
    if args.json is not None:  # the raw per-step samples stay out of the file
        clean = json_safe(_without_key(results, "per_step_ns"))
        Path(args.json).write_text(json.dumps(clean, indent=2) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``bench`` (see the module docstring)."""
    parser = subparsers.add_parser(
        "bench", help="time each system of case1/c1 against the physics floor")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated time, s (default: the scenario's)")
    parser.add_argument("--json", default=None, help="also write every figure to this file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config field (repeatable)")
    parser.set_defaults(func=_cmd_bench)
    return parser
