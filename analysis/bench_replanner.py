"""Benchmark of the MPC replanner (15)-(16): replan wall time and OSQP's own times.

A realistic contact case, closed loop at 1 kHz without Drake's plant: a tool obeying the
time-varying target model (17) exactly (an ideal inner controller) tracks the replanned
``(x_r, F_r)``; a Kelvin-Voigt floor (8) at ``z = 0`` gives the contact force; the estimate
``K^_e, D^_e`` is the free-space prior until first contact, then converges to the truth over
0.1 s with ``x^_e`` latched at contact (Remark 4). The desired motion goes down 7.5 mm beyond
the surface (Sec. IV), then moves 5 cm in y in contact while ``F_d,z`` steps 0 -> 5 -> 10 N
(Fig. 8 style). The replanner runs every 5 ms: ``--replans`` solves in all.

Then the same replans again through the replanner as a Drake system (``run_event``): the
whole unrestricted update event (its update + Solve, and the rest: port reads, anchoring,
warm start, the plan, Drake's state copies) and the four outputs read once per 1 ms step.

Usage: python analysis/bench_replanner.py [--replans 2000] [--horizon 0.1] [--eps 1e-4]
       [--no-polish] [--stiffness 5000] [--estimate-jitter 1e-3]
Prints median / p99 of the replan wall and CPU (thread) time (coefficient update + Solve), of
OSQP's setup_time, solve_time, polish_time and run_time, of the event and of the per-step
outputs (CPU), the iteration counts and the number of fallbacks. ``--estimate-jitter 1e-3``
changes K^_e, D^_e every period as the RLS estimate does in the loop (every coefficient is
then rewritten each period).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mfi_drake.control.replanner import ReplannerConfig, TrajectoryReplanner
from mfi_drake.control.trajectories import (
    DesiredTrajectory,
    ForceProfileConfig,
    ForceStep,
    PointToPointConfig,
)


def make_trajectory() -> DesiredTrajectory:
    motion = PointToPointConfig(
        waypoints=[[0.0, 0.0, 0.02], [0.0, 0.0, -0.0075], [0.0, 0.05, -0.0075]],
        v_max=[0.1], a_max=[2.0], dwell=[0.1, 1.0, 1.0])
    force = ForceProfileConfig(z=[ForceStep(2.0, 5.0, 0.0), ForceStep(5.0, 10.0, 0.0)])
    return DesiredTrajectory(motion, force)


def make_config(horizon: float, eps: float, polish: bool, **osqp) -> ReplannerConfig:
    return ReplannerConfig(horizon=horizon, eps_abs=eps, eps_rel=eps, polish=polish, **osqp)


def run(replans: int, horizon: float, eps: float, polish: bool, stiffness: float,
        warm_start: bool = True, estimate_jitter: float = 0.0, record: list | None = None,
        **osqp) -> dict:
    trajectory = make_trajectory()
    config = make_config(horizon, eps, polish, **osqp)
    replanner = TrajectoryReplanner(config, trajectory)
    h, dt = config.period, 0.001
    steps_per_replan = int(round(h / dt))
    K_true, D_true = stiffness, 20.0  # N/m, N s/m: the floor
    # Target model (17) per axis: C1 free-space gains, then K_d,z = 50, K_f,z = -0.5.
    M_d, K_d = 1.0, np.array([300.0, 300.0, 300.0])
    K_f = np.zeros(3)
    x, v = np.array(trajectory.motion(0.0)[0]), np.zeros(3)
    t_contact = None
    plan = None
    rng = np.random.default_rng(0)
    fallbacks = 0
    for j in range(replans):
        t0 = j * h
        if t_contact is None:
            Ke, De, xe = np.zeros(3), np.full(3, 0.001), np.zeros(3)
        else:
            ramp = min((t0 - t_contact) / 0.1, 1.0)
            Ke = np.array([0.0, 0.0, ramp * K_true])
            De = np.array([0.001, 0.001, 0.001 + ramp * (D_true - 0.001)])
            xe = np.zeros(3)
            # An RLS estimate moves a little every sample: relative jitter on K^_e, D^_e.
            Ke = Ke * (1.0 + estimate_jitter * rng.standard_normal(3))
            De = De * (1.0 + estimate_jitter * rng.standard_normal(3))
        guess = None
        if warm_start and plan is not None:  # previous knot velocities, shifted one interval
            guess = np.vstack([plan.v[2:], plan.v[-1:]])
        if record is not None:  # the replan's inputs, for run_event
            record.append((t0, x.copy(), v.copy(), Ke.copy(), De.copy(), xe.copy()))
        ok, vel = replanner.solve(t0, x, v, Ke, De, xe, guess)
        if ok:
            plan = replanner.plan(t0, x, v, vel, Ke, De, xe)
        else:
            fallbacks += 1
        for s in range(steps_per_replan):
            t = t0 + s * dt
            if plan is None:
                x_r, xd_r, xdd_r = trajectory.motion(t)
                F_r = trajectory.force(t)
            else:
                x_r, xd_r, xdd_r, F_r = plan.sample(t)
            F_ext = np.zeros(3)
            if x[2] < 0.0:
                F_ext[2] = max(-(K_true * x[2] + D_true * v[2]), 0.0)  # floor pushes up
                if t_contact is None:
                    t_contact = t
                    K_d = np.array([300.0, 300.0, 50.0])
                    K_f = np.array([0.0, 0.0, -0.5])
            D_d = 2.0 * np.sqrt(K_d * M_d)
            e, ed = x - x_r, v - xd_r
            acc = xdd_r + (-D_d * ed - K_d * e - K_f * (F_ext - F_r)) / M_d
            v = v + dt * acc
            x = x + dt * v
    stats = replanner.solve_time_stats()
    stats["fallbacks"] = fallbacks
    stats["final_force_z_N"] = float(F_ext[2])
    stats["final_position_m"] = x.tolist()
    return stats


def run_event(inputs: list, config: ReplannerConfig) -> dict:
    """The replanner as a Drake system (``config``: ``run``'s; it always warm-starts), replaying
    the inputs ``run`` recorded: per replan, the unrestricted update event as the Simulator runs
    it (``CalcForcedUnrestrictedUpdate`` into a copy of the state, then the copy written back:
    Drake's two state copies included) and, for each of the five 1 ms steps of the period, one
    evaluation of the reference output (what the controller and the loggers read). Thread CPU times
    (s) per event and per step."""
    trajectory = make_trajectory()
    system = TrajectoryReplanner(config, trajectory)
    context = system.CreateDefaultContext()
    scratch = system.CreateDefaultContext().get_mutable_state()  # the Simulator's update copy
    ports = [system.GetInputPort(name) for name in
             ("tool_position", "tool_velocity", "Ke_hat", "De_hat", "xe_hat")]
    outputs = [system.GetOutputPort("reference")]  # [x_r; x_r'; x_r''; F_r], one evaluation
    h, dt = system.config.period, 0.001
    event, step = [], []
    for t0, *values in inputs:
        context.SetTime(t0)
        for port, value in zip(ports, values, strict=True):
            port.FixValue(context, value)
        start = time.thread_time()
        system.CalcForcedUnrestrictedUpdate(context, scratch)  # copies the state in first
        context.SetAbstractState(0, scratch.get_abstract_state(0).get_value())  # write back
        context.SetDiscreteState(0, scratch.get_discrete_state().get_vector(0).value())
        event.append(time.thread_time() - start)
        for k in range(int(round(h / dt))):
            context.SetTime(t0 + k * dt)
            start = time.thread_time()
            for port in outputs:
                port.Eval(context)
            step.append(time.thread_time() - start)
    solve = system.stats.cpu
    return {"event_cpu_s": event, "event_solve_cpu_s": solve,
            "event_rest_cpu_s": list(np.subtract(event, solve)), "outputs_per_step_cpu_s": step}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replans", type=int, default=2000)
    parser.add_argument("--horizon", type=float, default=ReplannerConfig.horizon)
    parser.add_argument("--eps", type=float, default=ReplannerConfig.eps_abs)
    parser.add_argument("--no-polish", action="store_true")
    parser.add_argument("--stiffness", type=float, default=5000.0)
    parser.add_argument("--scaling", type=int, default=ReplannerConfig.scaling)
    parser.add_argument("--rho", type=float, default=ReplannerConfig.rho)
    parser.add_argument("--check-termination", type=int,
                        default=ReplannerConfig.check_termination)
    parser.add_argument("--no-warm-start", action="store_true")
    parser.add_argument("--estimate-jitter", type=float, default=0.0,
                        help="relative noise on K^_e, D^_e in contact (e.g. 1e-3): the"
                             " estimate then changes every period, as an RLS estimate does")
    parser.add_argument("--json", action="store_true", help="print the raw stats as JSON")
    args = parser.parse_args()
    start = time.perf_counter()
    inputs = []
    osqp = dict(scaling=args.scaling, rho=args.rho, check_termination=args.check_termination)
    stats = run(args.replans, args.horizon, args.eps, not args.no_polish, args.stiffness,
                warm_start=not args.no_warm_start, estimate_jitter=args.estimate_jitter,
                record=inputs, **osqp)
    elapsed = time.perf_counter() - start
    config = make_config(args.horizon, args.eps, not args.no_polish, **osqp)
    for key, values in run_event(inputs, config).items():
        stats[key] = {"median": float(np.median(values)),
                      "p99": float(np.percentile(values, 99)), "count": len(values)}
    if args.json:
        print(json.dumps(stats, indent=2))
        return
    us = 1e6
    print(f"replans {stats['wall_s']['count']}, horizon {args.horizon:g} s, eps {args.eps:g}, "
          f"polish {not args.no_polish}, rho {args.rho:g}, scaling {args.scaling}, warm start "
          f"{not args.no_warm_start}, K_e {args.stiffness:g} N/m, jitter {args.estimate_jitter:g}, "
          f"total {elapsed:.2f} s")
    for key, label in (("wall_s", "replan wall (update + Solve)"),
                       ("cpu_s", "replan CPU (update + Solve)"),
                       ("osqp_setup_s", "OSQP setup_time"), ("osqp_solve_s", "OSQP solve_time"),
                       ("osqp_polish_s", "OSQP polish_time"), ("osqp_run_s", "OSQP run_time"),
                       ("event_cpu_s", "whole event CPU (in Drake)"),
                       ("event_solve_cpu_s", "  its update + Solve CPU"),
                       ("event_rest_cpu_s", "  the rest of the event CPU"),
                       ("outputs_per_step_cpu_s", "4 outputs per 1 ms step CPU")):
        s = stats[key]
        print(f"  {label:30s} median {s['median'] * us:8.1f} us   p99 {s['p99'] * us:8.1f} us")
    it = stats["iterations"]
    print(f"  {'OSQP iterations':30s} median {it['median']:8.0f}      p99 {it['p99']:8.0f}")
    print(f"  fallbacks {stats['fallbacks']}, final F_ext,z {stats['final_force_z_N']:.2f} N, "
          f"final x {np.round(stats['final_position_m'], 4).tolist()}")


if __name__ == "__main__":
    main()
