"""Throughput of the sweep engine: runs per minute with 1 and with 2 Dask workers, side by side
in one process, and the peak memory of each worker process.

    PYTHONPATH=. python analysis/bench_sweep.py [--runs 8] [--duration 1.0] [--repeat 1]
        [--json FILE]

Each round starts a LocalCluster (``mfi_drake.tools.sweep.engine.local_cluster``) of W
workers, runs one short untimed run per worker (each worker imports pydrake and loads the
compiled kernels), then times ``--runs`` runs of case1/c1 of ``--duration`` simulated seconds
(different seeds) from submission to the last result: runs per minute = runs / that wall time.
The kernels are compiled (or loaded) once in this process before the first round. Rounds
alternate 1, 2, 1, 2, ... (``--repeat``) so that a change of the machine's load shows up as a
spread between repeats. Peak memory: each run returns its worker's ``ru_maxrss`` (the peak
resident set of that process so far); the table shows the largest per worker.

On a shared machine the ratio is bounded by the cores the other processes leave: the load
average is printed before and after each round, and the mean CPU time per run next to its
mean wall time (wall >> CPU means the worker waited for a core).
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mfi_drake.run.config import load_run_config
from mfi_drake.tools.sweep.engine import (
    local_cluster,
    point_from_config,
    run_points,
    warm_up_kernels,
    worker_peak_memory,
)


def _points(prefix: str, count: int, duration: float, first_seed: int) -> list[dict]:
    return [point_from_config(f"{prefix}{i:03d}",
                              load_run_config("case1", controller="c1", seed=first_seed + i,
                                              duration=duration))
            for i in range(count)]


def measure(workers: int, runs: int, duration: float, root: Path, label: str) -> dict:
    from distributed import Client

    load_before = os.getloadavg()[0]
    start_cluster = time.perf_counter()
    cluster = local_cluster(workers)
    client = Client(cluster)
    try:
        warm = _points(f"{label}-warm", workers, 0.01, 1000)
        run_points(warm, root / label, client=client, warm_up=False, progress=False)
        ready = time.perf_counter()
        timed = _points(f"{label}-run", runs, duration, 0)
        start = time.perf_counter()
        summaries = run_points(timed, root / label, client=client, warm_up=False,
                               progress=False)
        wall = time.perf_counter() - start
    finally:
        client.close()
        cluster.close()
    failed = [s["id"] for s in summaries if s["status"] != "completed"]
    peaks = worker_peak_memory(summaries)
    return {"workers": workers, "runs": runs, "duration": duration, "wall_s": wall,
            "runs_per_minute": 60.0 * runs / wall,
            "startup_s": ready - start_cluster,
            "mean_run_wall_s": float(np.mean([s["wall_time"] for s in summaries])),
            "mean_run_cpu_s": float(np.mean([s["cpu_time"] for s in summaries])),
            "peak_rss_mb_per_worker": sorted(peaks.values()),
            "load_before": load_before, "load_after": os.getloadavg()[0], "failed": failed}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--duration", type=float, default=1.0, help="simulated s per run")
    parser.add_argument("--repeat", type=int, default=1, help="pairs of rounds (1 then 2)")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args(argv)
    if args.runs < 2 or args.duration <= 0 or args.repeat < 1:
        print("bench_sweep: --runs >= 2, --duration > 0, --repeat >= 1", file=sys.stderr)
        return 2
    print(f"cores: {os.cpu_count()}; compiling/loading the kernels once in this process ...")
    warm_up_kernels(_points("compile", 1, min(args.duration, 1.0), 0))
    rounds = []
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        for repeat in range(args.repeat):
            for workers in (1, 2):
                result = measure(workers, args.runs, args.duration, Path(tmp),
                                 f"w{workers}-r{repeat}")
                rounds.append(result)
                peaks = ", ".join(f"{mb:.0f}" for mb in result["peak_rss_mb_per_worker"])
                print(f"{workers} worker(s): {result['runs']} runs of {args.duration:g} s in "
                      f"{result['wall_s']:.1f} s wall = {result['runs_per_minute']:.1f} runs/min"
                      f" (per run: wall {result['mean_run_wall_s']:.2f} s, CPU "
                      f"{result['mean_run_cpu_s']:.2f} s; cluster start-up "
                      f"{result['startup_s']:.1f} s; load average {result['load_before']:.2f}"
                      f" -> {result['load_after']:.2f}); peak RSS per worker: {peaks} MiB"
                      + (f"; FAILED: {result['failed']}" if result["failed"] else ""))
    ratios = [rounds[i + 1]["runs_per_minute"] / rounds[i]["runs_per_minute"]
              for i in range(0, len(rounds), 2)]
    print("throughput ratio 2 workers / 1 worker: "
          + ", ".join(f"{r:.2f}x" for r in ratios) + " (target >= 1.7x)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rounds": rounds, "ratios": ratios}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
