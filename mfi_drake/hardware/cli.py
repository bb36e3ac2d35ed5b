"""``mfi-drake sim-driver`` and ``mfi-drake run --hardware lcm``.

``sim-driver --scenario S --lcm-url URL``: the scenario's simulated station as a Panda driver
on the bus (:mod:`mfi_drake.hardware.driver`) in real time; with a ``tcpq://127.0.0.1:P``
URL it first starts the loopback hub (:mod:`mfi_drake.hardware.tcpq_hub`) as a child process.
``run --hardware lcm --lcm-url URL --scenario S --controller C --out DIR``: the controller
against whatever driver answers on the bus (:func:`mfi_drake.hardware.run.run_hardware`).
``--set hardware.<key>=<value>`` sets a :class:`mfi_drake.hardware.config.HardwareConfig`
field (e.g. ``hardware.wrench_source=joint_torque_external``); other ``--set`` keys are the
run config's, as for ``simulate``.
"""

from __future__ import annotations

import json
import sys

from mfi_drake.errors import EXIT_FAIL, EXIT_OK, ConfigError

#: s the hub sim-driver hosts keeps relaying after the driver ends, while clients remain
#: (a controller that outlives the driver then stops on the stale status instead of aborting
#: in LCM's tcpq client: :func:`mfi_drake.hardware.tcpq_hub.main`).
HUB_LINGER = 60.0


def _add_common(parser) -> None:
    parser.add_argument("--scenario", required=True, help="case1, case2 or incline")
    parser.add_argument("--lcm-url", required=True,
                        help="tcpq://127.0.0.1:PORT (loopback hub), memq:// or, on a robot "
                             "network, udpm://239.241.129.92:20185?ttl=0")
    parser.add_argument("--config", help="YAML file layered over the scenario's defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field; hardware.<key> sets the hardware config")
    parser.add_argument("--duration", type=float, help="s")
    parser.add_argument("--realtime-rate", type=float, default=None,
                        help="target real-time rate (default 1; below 1 only for rehearsals)")
    parser.add_argument("--paced", action="store_true",
                        help="rehearsal only: controller and sim-driver wait for each other's "
                             "messages (lock-step over the bus) instead of real time")


def _configs(args, controller: str | None):
    from mfi_drake.hardware.config import load_hardware_config, split_overrides
    from mfi_drake.run.config import load_run_config

    run_sets, hardware_sets = split_overrides(args.set)
    config = load_run_config(args.scenario, args.config, run_sets, controller=controller,
                             seed=getattr(args, "seed", None), duration=args.duration)
    hardware = load_hardware_config(hardware_sets, args.lcm_url, args.realtime_rate)
    if args.paced:
        hardware.paced = True
    return config, hardware


def _cmd_sim_driver(args) -> int:
    from mfi_drake.hardware.run import run_sim_driver, start_hub_if_tcpq

    config, hardware = _configs(args, controller=None)
    if args.idle_exit <= 0:
        raise ConfigError("--idle-exit", f"must be > 0 (got {args.idle_exit:g})")
    duration = args.duration if args.duration is not None else config.scenario.duration + 60.0
    hub = None
    try:
        hub = (start_hub_if_tcpq(hardware.lcm_url, linger=HUB_LINGER) if not args.no_hub
               else None)
    except ValueError as error:
        raise ConfigError("--lcm-url", str(error)) from None
    try:
        print(f"sim-driver: {config.scenario.name} on {hardware.lcm_url} (status "
              f"{hardware.status_channel}, command {hardware.command_channel}, F/T "
              f"{hardware.ft_channel})", flush=True)
        report = run_sim_driver(config, hardware, duration, idle_exit=args.idle_exit)
    finally:
        if hub is not None:
            hub.terminate()  # it exits once the controller has disconnected (HUB_LINGER)
    print(json.dumps(report, indent=2))
    return EXIT_OK


def _cmd_run(args) -> int:
    from mfi_drake.hardware.run import run_hardware
    from mfi_drake.run.cli import progress_bar
    from mfi_drake.run.output import check_output_path

    out = check_output_path(args.out)  # a valid, writable place
    if out.exists() and any(out.iterdir()):
        raise ConfigError("--out", f"{out} exists and is not empty: choose a new folder")
    config, hardware = _configs(args, controller=args.controller)
    _, run = run_hardware(config, hardware, out,
                          progress=progress_bar(f"{args.scenario}/{args.controller} (lcm)"))
    ticks = run["hardware"]["tick_wall_time"]
    print(f"{run['status']}: {run['simulated_time']:.3f} s in {run['wall_time']:.1f} s wall; "
          f"stop reason {run['hardware']['stop_reason']}; ticks {ticks.get('ticks', 0)}, "
          f"median {ticks.get('median_ms', float('nan')):.3f} ms, p99 "
          f"{ticks.get('p99_ms', float('nan')):.3f} ms, worst "
          f"{ticks.get('worst_ms', float('nan')):.3f} ms, over 1 period "
          f"{ticks.get('over_period', 0)}; wrote {out}/run.npz, run.json, lcm.log")
    if run["status"] != "completed":
        print(f"error: {run['error']}", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


def add_subcommand(sub) -> None:
    driver = sub.add_parser("sim-driver", help="the simulated station as a Panda LCM driver")
    _add_common(driver)
    driver.add_argument("--idle-exit", type=float, default=2.0,
                        help="end after the controller is silent this long (s, wall)")
    driver.add_argument("--no-hub", action="store_true",
                        help="with tcpq://, do not start the loopback hub (one is running)")
    driver.set_defaults(func=_cmd_sim_driver)

    run = sub.add_parser("run", help="run a controller against a Panda over LCM")
    _add_common(run)
    run.add_argument("--hardware", required=True, choices=["lcm"])
    run.add_argument("--controller", required=True, help="c1, c2, ...")
    run.add_argument("--out", required=True, help="new folder for run.npz, run.json, lcm.log")
    run.add_argument("--seed", type=int)
    run.set_defaults(func=_cmd_run)
