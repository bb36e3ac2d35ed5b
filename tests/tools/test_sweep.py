"""``mfi-drake sweep`` and its engine on a real Dask LocalCluster (loopback): the rows against
the run folders, a failing point, ``--resume`` after a real interruption, a worker killed by
its pid mid-sweep, and bad input refused before anything is written."""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mfi_drake.run.cli import main
from mfi_drake.run.config import load_run_config
from mfi_drake.tools.sweep.engine import (
    completed_summary,
    local_cluster,
    point_from_config,
    run_points,
)
from mfi_drake.tools.sweep.grid import parse_grid, parse_seeds, split_values
from mfi_drake.tools.sweep.report import write_tables

MODULUS = "scenario.station.surface.hydroelastic_modulus"
SHORT = "0.05"  # s simulated: a run takes about a second once the kernels are cached


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _sweep_args(out: Path, *extra: str) -> list[str]:
    return ["sweep", "--scenario", "case1", "--controller", "c1",
            "--grid", f"{MODULUS}=1.0e5,3.0e5", "--seeds", "0:2", "--duration", SHORT,
            "--out", str(out), *extra]


@pytest.fixture(scope="module")
def two_by_two(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sw"
    code = main(_sweep_args(out))
    return code, out


# ---------------------------------------------------------------------------------------------
# Parsing and bad input (no cluster)


def test_grid_values_split_outside_brackets_and_seeds_ranges():
    assert split_values("1,2.5,[0.3, 0, 0.4],'a,b'") == ["1", "2.5", "[0.3, 0, 0.4]", "'a,b'"]
    assert parse_grid(["a.b=1,2", "c=[1,2],[3,4]"]) == {"a.b": ["1", "2"],
                                                         "c": ["[1,2]", "[3,4]"]}
    assert parse_seeds("0:20") == list(range(20))
    assert parse_seeds("3") == [3] and parse_seeds("1,5,9") == [1, 5, 9]


@pytest.mark.parametrize("args, field", [
    (["--grid", f"{MODULUS}=1.0e5,-3.0"], MODULUS),              # breaks the field's rule
    (["--grid", "scenario.station.surface.stiffnes=1,2"], "scenario.station.surface.stiffnes"),
    (["--grid", "estimator.mu1=0.99,1.5"], "estimator.mu1"),      # outside (0, 1]
    (["--grid", f"{MODULUS}=1.0e5,soft"], MODULUS),              # not a number
    (["--grid", "seed=1,2"], "--grid seed"),                      # has its own option
    (["--grid", f"{MODULUS}="], f"--grid {MODULUS}"),
    (["--grid", f"{MODULUS}=1.0e5,1.0e5"], f"--grid {MODULUS}"),
    (["--seeds", "5:2"], "--seeds"),
    (["--seeds", "-1"], "--seeds"),
    (["--controller", "c9"], "controller"),
    (["--workers", "0"], "--workers"),
    (["--duration", "-1"], "--duration"),
])
def test_a_bad_value_is_refused_by_its_field_and_nothing_is_written(tmp_path, capsys, args,
                                                                    field):
    out = tmp_path / "never"
    argv = ["sweep", "--scenario", "case1", "--controller", "c1", "--out", str(out),
            "--duration", SHORT, *args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("mfi-drake: invalid input: ") and field in err, err
    assert "Traceback" not in err
    assert not out.exists()


def test_resume_refuses_a_folder_of_another_sweep(tmp_path, capsys):
    out = tmp_path / "other"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"points_fingerprint": "something else"}))
    assert main(_sweep_args(out, "--resume")) == 2
    assert "--resume" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["sweep.json"]


# ---------------------------------------------------------------------------------------------
# On a LocalCluster


@pytest.mark.slow
def test_two_by_two_sweep_rows_match_the_run_folders(two_by_two):
    code, out = two_by_two
    assert code == 0
    rows = _read_csv(out / "sweep.csv")
    assert len(rows) == 4
    assert {(float(r[MODULUS]), int(r["seed"])) for r in rows} == \
        {(m, s) for m in (1.0e5, 3.0e5) for s in (0, 1)}
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(r["id"] for r in rows)
    for row in rows:
        assert row["status"] == "completed" and row["error"] == ""
        run = json.loads((out / "runs" / row["id"] / "run.json").read_text())
        assert run["status"] == "completed"
        assert run["seed"] == int(row["seed"]) and run["controller"] == row["controller"]
        assert run["config"]["scenario"]["station"]["surface"]["hydroelastic_modulus"] == \
            float(row[MODULUS])
        assert run["simulated_time"] == pytest.approx(float(SHORT))
        for key in ("free_space_rms_error", "peak_contact_force", "contact_losses",
                    "replanner.solve_count"):
            top, _, sub = key.partition(".")
            expected = run["metrics"][top] if not sub else run["metrics"][top][sub]
            assert float(row[key]) == pytest.approx(expected, rel=1e-12), key
        log = np.load(out / "runs" / row["id"] / "run.npz")
        assert log["t"].size == round(float(SHORT) / 0.001) + 1
    summary = _read_csv(out / "summary.csv")
    assert len(summary) == 2
    for group in summary:
        members = [r for r in rows if r[MODULUS] == group[MODULUS]]
        values = [float(r["free_space_rms_error"]) for r in members]
        assert int(group["n"]) == int(group["completed"]) == 2
        assert float(group["free_space_rms_error_mean"]) == pytest.approx(np.mean(values))
        assert float(group["free_space_rms_error_std"]) == pytest.approx(np.std(values, ddof=1))
        assert float(group["free_space_rms_error_max"]) == pytest.approx(max(values))
    # The seeds differ only in the sensor's noise, and in free space the measured force enters
    # nothing (the law admits it once the target model's switch has begun): the free-space
    # error is the same on both seeds (its std is 0 up to the rounding of their mean).
    assert float(summary[0]["free_space_rms_error_std"]) == pytest.approx(0.0, abs=1e-15)
    for suffix in (".png", ".svg"):
        path = out / "plots" / f"free_space_rms_error_vs_{MODULUS}{suffix}"
        assert path.is_file() and path.stat().st_size > 1000


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    cluster = local_cluster(2)
    dask = Client(cluster)
    yield dask
    dask.close()
    cluster.close()


def _points(count: int, duration: float) -> list[dict]:
    return [point_from_config(f"p{i}", load_run_config("case1", controller="c1", seed=i,
                                                       duration=duration))
            for i in range(count)]


@pytest.mark.slow
def test_a_failing_point_is_a_row_with_its_error(client, tmp_path):
    good, bad = _points(2, float(SHORT))
    # A point whose config the worker refuses (as a hand-written or newer client's point
    # would be): the run fails in the worker, the sweep goes on.
    bad["config"] = bad["config"].replace("controller: c1", "controller: c9")
    summaries = run_points([good, bad], tmp_path, client=client, progress=False)
    assert [s["status"] for s in summaries] == ["completed", "failed"]
    # The client compiled (or loaded) the kernels before submitting: the worker only loads.
    assert summaries[0]["kernels"]["compiled"] == 0 and summaries[0]["kernels"]["loaded"] > 0
    assert "controller" in summaries[1]["error"] and "c9" in summaries[1]["error"]
    write_tables(tmp_path, [good, bad], summaries)
    rows = {r["id"]: r for r in _read_csv(tmp_path / "sweep.csv")}
    assert rows["p1"]["status"] == "failed" and "unknown controller" in rows["p1"]["error"]
    assert rows["p1"]["free_space_rms_error"] == ""
    assert rows["p0"]["status"] == "completed" and float(rows["p0"]["free_space_rms_error"]) > 0
    failed = json.loads((tmp_path / "runs" / "p1" / "run.json").read_text())
    assert failed["status"] == "failed"


@pytest.mark.slow
def test_a_worker_killed_by_pid_mid_sweep_is_replaced_and_its_run_retried(client, tmp_path):
    points = _points(4, 0.4)
    killed = {}

    def kill_a_busy_worker(dask, futures):
        def target():
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                busy = {w: keys for w, keys in dask.processing().items() if keys}
                if busy:
                    address, keys = next(iter(busy.items()))
                    time.sleep(0.5)  # well inside the run (0.4 s simulated, ~1-2 s wall)
                    pid = dask.run(os.getpid, workers=[address])[address]
                    killed.update(pid=pid, keys=list(keys))
                    os.kill(pid, signal.SIGKILL)
                    return
                time.sleep(0.05)
        threading.Thread(target=target, daemon=True).start()

    summaries = run_points(points, tmp_path, client=client, progress=False,
                           on_submitted=kill_a_busy_worker)
    assert killed, "no worker was busy within 60 s"
    assert [s["status"] for s in summaries] == ["completed"] * 4
    assert killed["pid"] not in {s["pid"] for s in summaries}  # its run did not return
    assert all(s["kernels"]["compiled"] == 0 for s in summaries)  # the new worker loads too
    for s in summaries:
        run = json.loads((tmp_path / "runs" / s["id"] / "run.json").read_text())
        assert run["status"] == "completed"
        assert run["simulated_time"] == pytest.approx(0.4)
    # The nanny restarts the worker (a new process: it imports distributed again, which on
    # this shared 2-core machine took over a minute under heavy load).
    deadline, pids = time.monotonic() + 240, {}
    while len(pids) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
        try:
            pids = client.run(os.getpid)
        except OSError:  # a worker that is just leaving or joining
            pids = {}
    assert len(pids) == 2 and killed["pid"] not in pids.values(), pids


@pytest.mark.slow
def test_resume_after_a_real_interruption_reruns_only_what_is_missing(tmp_path):
    out = tmp_path / "interrupted"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    command = [sys.executable, "-m", "mfi_drake.run.cli", *_sweep_args(out, "--workers", "1")]
    process = subprocess.Popen(command, env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        # a run.json says "running" from a run's start: wait for a finished one
        while time.monotonic() < deadline and not any(
                completed_summary(p.parent) for p in out.glob("runs/*/run.json")):
            assert process.poll() is None, "the sweep ended before it could be interrupted"
            time.sleep(0.05)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the client, its scheduler and its workers
        process.wait()
    complete_before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("runs/*/run.json")
                       if completed_summary(p.parent) is not None}  # not a half-written one
    assert 1 <= len(complete_before) < 4, complete_before
    assert not (out / "sweep.csv").exists()

    assert main(_sweep_args(out, "--resume", "--workers", "1")) == 0
    rows = {r["id"]: r for r in _read_csv(out / "sweep.csv")}
    assert len(rows) == 4 and all(r["status"] == "completed" for r in rows.values())
    assert {i for i, r in rows.items() if r["resumed"] == "True"} == set(complete_before)
    for run_id, mtime in complete_before.items():  # not run again
        assert (out / "runs" / run_id / "run.json").stat().st_mtime_ns == mtime, run_id
    for run_id in set(rows) - set(complete_before):  # run now, completely
        run = json.loads((out / "runs" / run_id / "run.json").read_text())
        assert run["status"] == "completed" and (out / "runs" / run_id / "run.npz").is_file()


@pytest.mark.slow
def test_sweep_on_an_existing_cluster_by_address(client, tmp_path):
    out = tmp_path / "remote"
    argv = ["sweep", "--scenario", "case1", "--controller", "c1", "--controller", "pd",
            "--duration", SHORT, "--seeds", "4", "--out", str(out),
            "--scheduler", client.scheduler.address]
    assert main(argv) == 0
    rows = _read_csv(out / "sweep.csv")
    assert sorted((r["controller"], r["seed"]) for r in rows) == [("c1", "4"), ("pd", "4")]
    workers = set(client.run(os.getpid).values())
    for row in rows:
        run = json.loads((out / "runs" / row["id"] / "run.json").read_text())
        assert run["controller"] == row["controller"] and run["status"] == "completed"
    assert workers  # the cluster is still up: the sweep did not close what it did not start
