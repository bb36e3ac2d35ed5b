"""Run many simulations on Dask distributed, each into its own folder; return their metrics.

A *point* is a plain dict: ``id`` (its folder under ``OUT/runs/``), ``config`` (the run config
as YAML) and the labels the tables use (``scenario``, ``controller``, ``seed``, ``values``, the
swept fields). Every pydrake object is built in the worker (:func:`run_point`), which writes
``run.npz``/``run.json`` and returns a small summary. :func:`run_points` is the one entry point
(``sweep`` and ``reproduce``): it compiles the kernels once in the client
(:func:`warm_up_kernels`) before a local or given cluster runs the points; a run that raises,
or a task Dask gives up on, is a failed summary, never the end of the sweep; with ``resume``, a
complete folder is read back instead of run again.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import time
import uuid
from pathlib import Path

COMPLETED = "completed"
FAILED = "failed"
#: Statuses of a run whose log is whole: ``unsafe`` (the safety monitor) is a result too.
FINISHED = (COMPLETED, "unsafe")
#: Simulated seconds of the client's warm-up run per scenario/controller (capped by the
#: points' own duration): long enough for case1's first contact (about 0.85 s), so the
#: kernels of the contact switch are compiled too.
WARM_UP_DURATION = 1.0
DEFAULT_WORKERS = 2
DEFAULT_RETRIES = 2
LOST_WORKER_TIMEOUT = "300s"

Point = dict  # {"id", "config" (YAML), "scenario", "controller", "seed", "values"}


def point_from_config(point_id: str, config, values: dict | None = None) -> Point:
    """A point of ``config`` (a validated :class:`mfi_drake.run.config.RunConfig`)."""
    from mfi_drake.run.config import dump_run_config

    # A relative folder under DIR/runs/: one name or nested names (reproduce's seed<S>/<run>),
    # none empty or starting with a dot (no "..", no hidden or absolute paths).
    if not point_id or any(not part or part.startswith(".") for part in point_id.split("/")):
        raise ValueError(f"bad point id {point_id!r}")
    return {"id": point_id, "config": dump_run_config(config), "scenario": config.scenario.name,
            "controller": config.controller, "seed": config.seed,
            "duration": config.scenario.duration, "values": dict(values or {})}


def config_from_point(point: Point):
    """The RunConfig a point carries (validated)."""
    from pydrake.common.yaml import yaml_load_typed

    from mfi_drake.run.config import RunConfig

    config = yaml_load_typed(schema=RunConfig, data=point["config"])
    config.validate()
    return config


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def kernel_cache_stats() -> dict:
    """This process's numba cache counters over the package's kernels so far: ``loaded`` (read
    from the on-disk cache) and ``compiled`` (cache misses, compiled here)."""
    from numba.core.registry import CPUDispatcher

    loaded = compiled = 0
    seen = set()
    for name, module in list(sys.modules.items()):
        if not name.startswith("mfi_drake") or module is None:
            continue
        for value in list(vars(module).values()):
            if isinstance(value, CPUDispatcher) and id(value) not in seen:
                seen.add(id(value))
                loaded += sum(value.stats.cache_hits.values())
                compiled += sum(value.stats.cache_misses.values())
    return {"loaded": loaded, "compiled": compiled}


def run_point(point: Point, out_root: str) -> dict:
    """Runs one point into ``out_root/runs/<id>`` (in a worker); returns its summary. An error
    of the run is a failed summary, and a run.json saying so."""
    from mfi_drake.errors import json_safe
    from mfi_drake.run.output import RunFolder
    from mfi_drake.run.simulation import run_simulation

    folder = Path(out_root) / "runs" / point["id"]
    cpu_start, wall_start = time.process_time(), time.perf_counter()
    summary = {"id": point["id"], "pid": os.getpid()}
    try:
        config = config_from_point(point)
        # Claimed with force: a point retried after its worker died finds its folder as the
        # killed run left it (status running); a finished result is never replaced.
        claimed = RunFolder.claim(folder, force=True)
        try:
            _, run = run_simulation(config, claimed)
        finally:
            claimed.release()
        summary.update(status=run["status"], error=run["error"],
                       unsafe_reason=run.get("unsafe_reason"),
                       simulated_time=run["simulated_time"], metrics=json_safe(run["metrics"]))
    except Exception as error:  # reported, never the end of the sweep
        message = f"{type(error).__name__}: {error}"
        summary.update(status=FAILED, error=message, simulated_time=0.0, metrics={})
        with contextlib.suppress(OSError):
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "run.json").write_text(json.dumps(
                {"status": FAILED, "error": message, "point": point["id"]}, indent=2) + "\n")
    summary.update(wall_time=time.perf_counter() - wall_start,
                   cpu_time=time.process_time() - cpu_start, peak_rss_mb=_peak_rss_mb(),
                   kernels=kernel_cache_stats())
    return summary


def completed_summary(folder: Path, point_id: str | None = None) -> dict | None:
    """The summary of a complete run folder (run.json with status completed or unsafe, and
    run.npz), else None (missing, partly written, failed)."""
    try:
        run = json.loads((Path(folder) / "run.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(run, dict) or run.get("status") not in FINISHED \
            or not (Path(folder) / "run.npz").is_file():
        return None
    return {"id": point_id or Path(folder).name, "status": run["status"], "error": None,
            "unsafe_reason": run.get("unsafe_reason"),
            "simulated_time": run.get("simulated_time"), "wall_time": run.get("wall_time"),
            "cpu_time": None, "metrics": run.get("metrics") or {}, "pid": None,
            "peak_rss_mb": None}


def warm_up_kernels(points: list[Point], duration: float = WARM_UP_DURATION) -> int:
    """Runs the first point of each controller here for at most ``duration`` simulated
    seconds, writing nothing, so that its kernels are in the on-disk cache before any worker
    starts. Returns how many warm-up runs it made."""
    from mfi_drake.run.simulation import run_simulation

    seen = set()
    for point in points:
        key = point["controller"]
        if key in seen:
            continue
        seen.add(key)
        try:
            config = config_from_point(point)
        except Exception:  # the worker reports it as the point's error
            continue
        config.scenario.duration = min(config.scenario.duration, duration)
        run_simulation(config, None)
    return len(seen)


@contextlib.contextmanager
def _silenced_dask_logs():
    names = ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker",
             "distributed.core", "distributed.http.proxy", "tornado", "asyncio")
    previous = {name: logging.getLogger(name).level for name in names}
    for name in names:
        logging.getLogger(name).setLevel(logging.ERROR)
    try:
        yield
    finally:
        for name, level in previous.items():
            logging.getLogger(name).setLevel(level)


def local_cluster(workers: int = DEFAULT_WORKERS):
    """A LocalCluster of ``workers`` single-threaded process workers behind nannies, on
    127.0.0.1, without dashboard (the scheduler's HTTP server on a free port). The lost-worker
    timeout is 5 minutes, not 15 s: a restart takes longer on a loaded 2-core machine."""
    import dask
    from distributed import LocalCluster

    dask.config.set({"distributed.deploy.lost-worker-timeout": LOST_WORKER_TIMEOUT})
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                        host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR,
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})


@contextlib.contextmanager
def dask_client(client=None, scheduler: str | None = None, workers: int = DEFAULT_WORKERS):
    """``client`` as is; else a Client of the cluster at ``scheduler``; else a LocalCluster of
    ``workers`` single-threaded process workers on 127.0.0.1 (closed on exit)."""
    if client is not None:
        yield client
        return
    from distributed import Client

    with _silenced_dask_logs():
        if scheduler is not None:
            remote = Client(scheduler, timeout="30s")
            try:
                yield remote
            finally:
                remote.close()
            return
        cluster = local_cluster(workers)
        local = Client(cluster)
        try:
            yield local
        finally:
            local.close()
            cluster.close()


class ProgressBar:
    """One line per finished run on stderr (redrawn in place on a terminal)."""

    def __init__(self, total: int, done: int = 0, prefix: str = "sweep", stream=None):
        self.total, self.done, self.failed, self.prefix = total, done, 0, prefix
        self.stream = stream if stream is not None else sys.stderr
        self.start = time.perf_counter()
        self.interactive = self.stream.isatty()
        if done:
            self._draw(f"{done} already complete (resumed)")

    def finished(self, summary: dict) -> None:
        self.done += 1
        self.failed += summary["status"] not in FINISHED
        note = f"{summary['id']}: {summary['status']}"
        if summary.get("error"):
            note += f" ({summary['error'].splitlines()[0][:120]})"
        self._draw(note)

    def _draw(self, note: str) -> None:
        width = 30
        fill = int(width * self.done / self.total) if self.total else width
        elapsed = time.perf_counter() - self.start
        line = (f"{self.prefix} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                f"runs, {self.failed} failed, {elapsed:5.0f} s  {note}")
        if self.interactive:
            end = "\n" if self.done >= self.total else ""
            self.stream.write("\r\x1b[K" + line + end)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _lost_summary(point: Point, error: BaseException) -> dict:
    return {"id": point["id"], "status": FAILED, "error": f"{type(error).__name__}: {error}",
            "simulated_time": 0.0, "wall_time": None, "cpu_time": None, "metrics": {},
            "pid": None, "peak_rss_mb": None}


def run_points(points: list[Point], out_root: str | Path, *, client=None,
               scheduler: str | None = None, workers: int = DEFAULT_WORKERS,
               resume: bool = False, retries: int = DEFAULT_RETRIES, warm_up: bool = True,
               progress: ProgressBar | bool = True, on_submitted=None) -> list[dict]:
    """Runs ``points`` (see the module docstring); returns their summaries in points order,
    each with ``resumed`` (read back from a complete folder). ``on_submitted(client,
    futures)`` is called once every task is submitted."""
    out_root = Path(out_root)
    ids = [p["id"] for p in points]
    if len(set(ids)) != len(ids):
        raise ValueError("point ids must be unique")
    results: dict[str, dict] = {}
    todo = []
    for point in points:
        done = completed_summary(out_root / "runs" / point["id"], point["id"]) if resume else None
        if done is not None:
            results[point["id"]] = {**done, "resumed": True}
        else:
            todo.append(point)
    bar = progress if isinstance(progress, ProgressBar) else (
        ProgressBar(len(points), done=len(results)) if progress else None)
    if not todo:
        return [results[i] for i in ids]
    (out_root / "runs").mkdir(parents=True, exist_ok=True)
    if warm_up:
        warm_up_kernels(todo, min(WARM_UP_DURATION, max(p["duration"] for p in todo)))
    token = uuid.uuid4().hex[:8]
    with dask_client(client, scheduler, workers) as dask:
        from distributed import as_completed

        futures = {}
        for rank, point in enumerate(todo):
            future = dask.submit(run_point, point, str(out_root), retries=retries, pure=False,
                                 key=f"mfi-drake-run-{point['id']}-{token}",
                                 priority=len(todo) - rank)
            futures[future] = point
        if on_submitted is not None:
            on_submitted(dask, list(futures))
        for future in as_completed(futures):
            point = futures[future]
            try:
                summary = future.result()
            except Exception as error:  # e.g. KilledWorker: a row, not the end
                summary = _lost_summary(point, error)
            summary["resumed"] = False
            results[point["id"]] = summary
            if bar is not None:
                bar.finished(summary)
            future.release()
    return [results[i] for i in ids]


def worker_peak_memory(summaries: list[dict]) -> dict[int, float]:
    """pid -> the largest peak RSS (MiB) its runs reported (runs read back have none)."""
    peaks: dict[int, float] = {}
    for s in summaries:
        if s.get("pid") is not None and s.get("peak_rss_mb") is not None \
                and math.isfinite(s["peak_rss_mb"]):
            peaks[s["pid"]] = max(peaks.get(s["pid"], 0.0), s["peak_rss_mb"])
    return peaks
