"""``mfi-drake sweep``: a grid of config fields x controllers x seeds, on Dask distributed.

    mfi-drake sweep --scenario S --controller C [--controller C2 ...]
        --grid dotted.key=v1,v2,... [--grid ...] --seeds 0:20 --out DIR
        [--duration T] [--config F] [--set k=v ...] [--metrics m1,m2]
        [--scheduler tcp://host:8786 | --workers N] [--retries R] [--resume]

Writes ``DIR/sweep.json`` (what was asked, and a fingerprint of every point's config),
``DIR/runs/<id>/run.npz|run.json`` per run, ``DIR/sweep.csv``, ``DIR/summary.csv`` and
``DIR/plots/<metric>_vs_<field>.png|svg`` (:mod:`.report`). Every point's config is built and
validated before anything is written or submitted. Exit 0 if every run completed, 1 if some
failed (their rows say why), 2 on bad input.

``--resume`` on an existing DIR of the same sweep (same points, same configs) reruns only the
runs whose folders are not complete.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

from mfi_drake.errors import ConfigError

EXIT_OK, EXIT_FAIL = 0, 1


def _check_args(args) -> None:
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", f"must be > 0 (got {args.duration:g})")
    if args.workers is not None:
        if args.scheduler is not None:
            raise ConfigError("--workers", "the cluster at --scheduler has its own workers; "
                                           "give one or the other")
        if args.workers < 1:
            raise ConfigError("--workers", f"must be >= 1 (got {args.workers})")
    if args.retries < 0:
        raise ConfigError("--retries", f"must be >= 0 (got {args.retries})")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise ConfigError("--scheduler", f"expected an address like tcp://127.0.0.1:8786, "
                                         f"got {args.scheduler!r}")


def _plot_metrics(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",")]
    if not all(names):
        raise ConfigError("--metrics", f"expected comma-separated metric names, got {text!r}")
    return names


def _check_out(out: Path, resume: bool, fingerprint: str) -> None:
    if not resume:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ConfigError("--out", f"{out} exists and is not empty; results are never "
                                       "overwritten: choose a new directory or --resume")
        return
    try:
        previous = json.loads((out / "sweep.json").read_text())
    except (OSError, ValueError):
        raise ConfigError("--resume", f"{out}/sweep.json is missing or unreadable: nothing "
                                      "to resume") from None
    if previous.get("points_fingerprint") != fingerprint:
        raise ConfigError("--resume", f"{out} holds another sweep (its points or configs "
                                      "differ from this command's)")


def cmd_sweep(args) -> int:
    from mfi_drake.tools.sweep.engine import DEFAULT_WORKERS, run_points, worker_peak_memory
    from mfi_drake.tools.sweep.grid import (
        build_points,
        parse_grid,
        parse_seeds,
        points_fingerprint,
    )
    from mfi_drake.tools.sweep.report import write_plots, write_tables

    _check_args(args)
    grid = parse_grid(args.grid, duration_given=args.duration is not None)
    seeds = parse_seeds(args.seeds)
    metrics = _plot_metrics(args.metrics)
    points = build_points(args.scenario, args.controller, grid, seeds, args.config, args.set,
                          args.duration)
    fingerprint = points_fingerprint(points)
    out = Path(args.out)
    _check_out(out, args.resume, fingerprint)
    # Everything is valid: from here on, files are written.
    out.mkdir(parents=True, exist_ok=True)
    workers = args.workers or DEFAULT_WORKERS
    command = ("mfi-drake " + shlex.join(sys.argv[1:])) if sys.argv[1:2] == ["sweep"] else None
    manifest = {"command": command,
                "scenario": args.scenario, "controllers": args.controller,
                "grid": {k: list(v) for k, v in grid.items()}, "seeds": seeds,
                "duration": args.duration, "config": args.config, "set": args.set,
                "points": [{"id": p["id"], "values": p["values"], "controller": p["controller"],
                            "seed": p["seed"]} for p in points],
                "points_fingerprint": fingerprint}
    if not args.resume:
        (out / "sweep.json").write_text(json.dumps(manifest, indent=2) + "\n")
    start = time.perf_counter()
    summaries = run_points(points, out, scheduler=args.scheduler, workers=workers,
                           resume=args.resume, retries=args.retries)
    tables = write_tables(out, points, summaries)
    plots, missing = write_plots(out, points, tables, metrics)
    completed = sum(s["status"] == "completed" for s in summaries)
    resumed = sum(bool(s.get("resumed")) for s in summaries)
    peaks = worker_peak_memory(summaries)
    where = "no cluster" if resumed == len(points) else (
        args.scheduler or f"a local cluster of {workers} worker(s)")
    print(f"{completed}/{len(points)} runs completed ({resumed} read back from complete "
          f"folders) on {where} in {time.perf_counter() - start:.0f} s; wrote {out}/sweep.csv, "
          f"{out}/summary.csv and {len(plots)} plot files")
    per_worker: dict = {}  # the counters are per process and cumulative
    for s in summaries:
        if s.get("kernels") and s.get("pid") is not None:
            per_worker[s["pid"]] = max(per_worker.get(s["pid"], 0), s["kernels"]["compiled"])
    compiled = sum(per_worker.values())
    if compiled:
        print(f"note: workers compiled {compiled} kernel signature(s) themselves (not in the "
              "cache the client's warm-up filled)", file=sys.stderr)
    if peaks:
        print("peak memory per worker process (MiB): "
              + ", ".join(f"pid {pid}: {mb:.0f}" for pid, mb in sorted(peaks.items())))
    for metric in missing:
        print(f"note: no run has a scalar metric {metric!r}; not plotted", file=sys.stderr)
    return EXIT_OK if completed == len(points) else EXIT_FAIL


def add_subcommand(subparsers) -> None:
    """Registers ``sweep`` (see the module docstring)."""
    from mfi_drake.tools.sweep.report import DEFAULT_PLOT_METRICS

    parser = subparsers.add_parser(
        "sweep", help="run a grid of config values x controllers x seeds on Dask")
    parser.add_argument("--scenario", required=True, help="case1, case2 or incline")
    parser.add_argument("--controller", action="append", required=True,
                        help="a controller to run at every point (repeatable)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="sweep one dotted config field over these values (repeatable; "
                             "the runs are the product of all grids)")
    parser.add_argument("--seeds", default="0", help="start:stop (stop excluded), N or N,M,...")
    parser.add_argument("--out", required=True, help="new folder (or, with --resume, the "
                                                     "folder of the sweep to complete)")
    parser.add_argument("--duration", type=float, help="simulated time of every run, s")
    parser.add_argument("--config", help="YAML file layered over the scenario's defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field in every run (repeatable)")
    parser.add_argument("--metrics", default=",".join(DEFAULT_PLOT_METRICS),
                        help="metrics to plot against each swept field (comma-separated)")
    parser.add_argument("--scheduler", help="address of a running Dask scheduler "
                                            "(default: start a local cluster)")
    parser.add_argument("--workers", type=int, help="local cluster size (default 2)")
    parser.add_argument("--retries", type=int, default=2,
                        help="Dask retries of a task that errors outside the run (default 2)")
    parser.add_argument("--resume", action="store_true",
                        help="complete the sweep in --out: rerun only runs not complete")
    parser.set_defaults(func=cmd_sweep)
