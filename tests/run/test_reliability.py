"""No input loses or clobbers a result, what cannot run is refused before simulating,
and a run outside what a Panda can do says so.

The hostile inputs are one table (:data:`REFUSED`), each with the exit status and the message
it must give; refusals happen before anything is simulated, so they run in-process through
``cli.main``. The signal and concurrency cases run the CLI as a subprocess.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run import cli
from mfi_drake.run.config import load_run_config
from mfi_drake.run.evidence import finite_rows, load_run_folder, logged, nonfinite_counts
from mfi_drake.run.output import RunFolder, StopRequest, check_output_path, write_atomic
from mfi_drake.run.safety import Limits, OnlineMonitor, evaluate_log
from mfi_drake.run.simulation import run_simulation

S = ["simulate", "--scenario", "case1", "--controller", "c1"]
ST = "scenario.station"
WAYPOINT_FAR = ("scenario.motion.waypoints=[[0.30689056659294117, 0, 0.4686820523028393], "
                "[3.3, 0, 0.4]]")
TAU_MAX_LOW = "model_reaching.tau_max=[0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01]"


def _files(tmp: Path) -> dict:
    """Hostile files and paths, made fresh in each test's tmp folder."""
    (tmp / "a_file").write_text("not a folder")
    os.symlink(tmp / "nowhere", tmp / "dangling")
    (tmp / "binary.yaml").write_bytes(bytes(range(256)) * 4)
    (tmp / "utf16.yaml").write_bytes("scenario: {duration: 1.0}\n".encode("utf-16"))
    (tmp / "latin1.yaml").write_bytes("# caf\xe9\nseed: 1\n".encode("latin-1"))
    (tmp / "big.yaml").write_text("scenario:\n  q0: [" + ", ".join(["0.0"] * 700_000) + "]\n")
    (tmp / "schema.yaml").write_text("scenario:\n  force:\n    z:\n      - {time: 0, bogus: 1}\n")
    (tmp / "typed.yaml").write_text("replanner:\n  max_iter: 100000000000000000000\n")
    row = "[" + ", ".join(["0.0"] * 1000) + "]"
    (tmp / "aliases.yaml").write_text(  # 10 kB that YAML expands to a million numbers
        "scenario:\n  motion:\n    waypoints: [&r " + row + ", " + ", ".join(["*r"] * 999) + "]\n")
    (tmp / "deep.yaml").write_text("scenario: " + "[" * 5000 + "]" * 5000 + "\n")
    (tmp / "exists.svg").write_text("<svg/>")
    done = tmp / "done"
    done.mkdir()
    (done / "run.json").write_text('{"status": "completed"}\n')
    cut = tmp / "cut"
    cut.mkdir()
    (cut / "run.json").write_text('{"status": "interrupted"}\n')
    (cut / "run.npz").write_bytes(b"PK\x03\x04 truncated")
    return {"FILE": tmp / "a_file", "DANGLING": tmp / "dangling", "DONE": done, "CUT": cut,
            "LONG": tmp / ("x" * 300)}


#: (defect class of the issue, CLI arguments, exit status, message fragment). ``OUT`` is a
#: fresh folder (it must not exist afterwards); ``T/name`` a file of :func:`_files`.
REFUSED = [
    ("3 /dev/zero", [*S, "--config", "/dev/zero"], 2, "--config: /dev/zero is larger than 64 KiB"),
    ("3 2.8 MB YAML", [*S, "--config", "T/big.yaml"], 2, "is larger than 64 KiB"),
    ("3 YAML aliases", [*S, "--config", "T/aliases.yaml"], 2, "holds more than 20000 values"),
    ("3 5000-deep YAML", [*S, "--config", "T/deep.yaml"], 2,
     "deep.yaml: is nested deeper than 32 levels; a config has 6"),
    ("3 5000-deep --set", [*S, "--set", "scenario.q0=" + "[" * 5000 + "]" * 5000], 2,
     "--set scenario.q0: is nested deeper than 32 levels"),
    ("8 binary config", [*S, "--config", "T/binary.yaml"], 2, "is a binary file"),
    ("8 UTF-16 config", [*S, "--config", "T/utf16.yaml"], 2, "is UTF-16 text"),
    ("8 latin-1 config", [*S, "--config", "T/latin1.yaml"], 2, "is not UTF-8 text"),
    ("8 folder as config", [*S, "--config", "T"], 2, "is a folder, not a YAML file"),
    ("4 tip_resolution_hint", [*S, "--set", f"{ST}.tool_contact.tip_resolution_hint=1e-9"], 2,
     f"{ST}.tool_contact.tip_resolution_hint: must be in [0.002, 0.02] m"),
    ("4 sensor.period", [*S, "--set", f"{ST}.sensor.period=1e-7"], 2,
     f"{ST}.sensor.period: must be >= 0.0001 s"),
    ("4 plant.time_step", [*S, "--set", f"{ST}.plant.time_step=1e-6"], 2,
     f"{ST}.plant.time_step: must be >= 0.0001 s"),
    ("5 probe: too soft", [*S, "--set", f"{ST}.surface.hydroelastic_modulus=1e2"], 2,
     f"{ST}.surface.hydroelastic_modulus: too soft for scenario.operating_force 10 N"),
    ("5 modulus 1e308", [*S, "--set", f"{ST}.surface.hydroelastic_modulus=1e308"], 2,
     f"{ST}.surface.hydroelastic_modulus: must be <= 1e+12 Pa"),
    ("5 operating_force", [*S, "--set", "scenario.operating_force=1e308"], 2,
     "scenario.operating_force: must be <= 1000 N"),
    ("5 slab_thickness", [*S, "--set", f"{ST}.surface.slab_thickness=1e-9"], 2,
     f"{ST}.surface.slab_thickness: must be in [0.0001, 1] (got 1e-09)"),
    ("5 --out /proc", [*S[:-1], "c1", "--out", "/proc/x"], 2, "is under /proc, a kernel"),
    ("5 dangling symlink", [*S, "--out", "DANGLING"], 2, "is a dangling symbolic link"),
    ("5 under a file", [*S, "--out", "FILE/run"], 2, "which is a file, not a folder"),
    ("5 --out is a file", [*S, "--out", "FILE"], 2, "exists and is a file, not a folder"),
    ("8 300-char name", [*S, "--out", "LONG"], 2, "a name in the path is too long (300 bytes"),
    ("8 horizon 1e308", [*S, "--set", "replanner.horizon=1e308"], 2,
     "replanner.horizon: must be at most 200 periods"),
    ("8 huge --seed", [*S, "--seed", "99999999999999999999"], 2, "--seed: must be <= 4294967295"),
    ("9 seed 2^32", [*S, "--seed", "4294967296"], 2, "--seed: must be <= 4294967295"),
    ("9 --set seed 2^32", [*S, "--set", "seed=4294967296"], 2,
     "seed: must be an integer in [0, 4294967295]"),
    ("8 max_iter 1e20", [*S, "--set", "replanner.max_iter=1e20"], 2,
     "replanner.max_iter: must be an integer (got '1e20')"),
    ("8 max_iter 10^20", [*S, "--config", "T/typed.yaml"], 2,
     "replanner.max_iter: must be <= 1000000"),
    ("8 --duration 1e308", [*S, "--duration", "1e308"], 2, "--duration: must be <= 3600 s"),
    ("10 F_d beyond F_max", [*S, "--set", "scenario.force.z=[{time: 0, value: 200}]"], 2,
     "scenario.force.z[0].value: 200 N is outside the replanner's [F_min, F_max]"),
    ("10 F_d beyond safety", ["simulate", "--scenario", "case1", "--controller", "c3", "--set",
                              "scenario.force.z=[{time: 0, value: 400}]"], 2,
     "scenario.force.z[0].value: 400 N is beyond safety.max_contact_force"),
    ("10 waypoint 3 m out", [*S, "--set", WAYPOINT_FAR], 2,
     "scenario.motion.waypoints[1]: must be within the Panda's reach"),
    ("11 --out ''", [*S, "--out", ""], 2, "--out: must name a path (got an empty string)"),
    ("11 schema error path", [*S, "--config", "T/schema.yaml"], 2,
     "scenario.force.z[0].bogus: unknown config key"),
    ("11 schema type path", [*S, "--set", "estimator.Gamma0=[1, x]"], 2,
     "estimator.Gamma0[1]: must be a number (got 'x')"),
    ("11 value as given", [*S, "--set", "estimator.mu1=1.0000001"], 2,
     "estimator.mu1: must be in (0, 1] (got 1.0000001)"),
    ("11 --set seed vs --seed", [*S, "--set", "seed=3", "--seed", "5"], 2,
     "--set seed: 3 conflicts with --seed 5"),
    ("11 --set controller vs flag", [*S, "--set", "controller=c2"], 2,
     "--set controller: 'c2' conflicts with --controller 'c1'"),
    ("11 --set duration vs flag", [*S, "--set", "scenario.duration=1", "--duration", "2"], 2,
     "--set scenario.duration: 1 conflicts with --duration 2.0"),
    ("1 finished run kept", [*S, "--out", "DONE"], 2, "exists and is not empty; results are"),
    ("2 retry needs --force", [*S, "--out", "CUT"], 2, "did not finish (status interrupted): "
                                                       "retry it with --force"),
    ("2 --force never clobbers", [*S, "--out", "DONE", "--force"], 2,
     "--force only retries a run that did not finish"),
    ("8 diagram /proc", ["diagram", "--scenario", "case1", "--controller", "c1", "--out",
                         "/proc/x.svg"], 2, "is under /proc"),
    ("11 diagram overwrite", ["diagram", "--scenario", "case1", "--controller", "c1", "--out",
                              "T/exists.svg"], 2, "exists; it is never overwritten"),
    ("11 diagram --out ''", ["diagram", "--scenario", "case1", "--controller", "c1", "--out",
                             ""], 2, "--out: must name a path"),
    ("11 plot overwrite", ["plot", "DONE", "--out", "T/exists.svg"], 2,
     "must name a .png file"),
    ("7 plot of a broken run", ["plot", "CUT", "--out", "T/p.png"], 2,
     "run.npz: unreadable or truncated"),
    ("7 plot of no run", ["plot", "T/none", "--out", "T/p.png"], 2, "is not a run folder"),
    ("8 plot into /proc", ["plot", "DONE", "--out", "/proc/p.png"], 2, "is under /proc"),
]


def _resolve(args: list[str], tmp: Path, paths: dict) -> list[str]:
    out = []
    for arg in args:
        if arg in paths:
            arg = str(paths[arg])
        elif arg.startswith("T/") or arg == "T":
            arg = str(tmp / arg[2:]) if arg != "T" else str(tmp)
        elif arg.startswith("FILE/"):
            arg = str(paths["FILE"] / arg[5:])
        out.append(arg)
    if out[0] == "simulate" and "--out" not in out:
        out += ["--out", str(tmp / "OUT")]
    return out


def test_the_table_covers_the_issue():
    classes = {int(case[0].split()[0]) for case in REFUSED}
    # 1-5 and 8-11 are refusals; 6 (unsafe) and 7 (certify's reader) have their own tests.
    assert classes >= {1, 2, 3, 4, 5, 8, 9, 10, 11}
    assert len(REFUSED) >= 40


@pytest.mark.parametrize("name, args, code, message", REFUSED, ids=[c[0] for c in REFUSED])
def test_hostile_input_is_refused_before_simulating(tmp_path, capsys, name, args, code, message):
    paths = _files(tmp_path)
    before = {p: p.read_bytes() for d in (paths["DONE"], paths["CUT"]) for p in d.iterdir()}
    argv = _resolve(args, tmp_path, paths)
    started = time.perf_counter()
    status = cli.main(argv)
    elapsed = time.perf_counter() - started
    err = capsys.readouterr().err
    assert status == code, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "OUT").exists()  # nothing was claimed, nothing simulated
    assert {p: p.read_bytes() for p in before} == before
    assert elapsed < 20.0, f"a refusal took {elapsed:.1f} s: it must come before simulating"


def test_a_huge_sweep_grid_is_refused_from_its_axes_at_once(capsys):
    """200 million runs (8 axes of 10 values x 2 seeds) are counted from the axes' lengths,
    not by building the grid (which took 29 s)."""
    grid = [f"--grid=estimator.axis{k}=" + ",".join(map(str, range(10))) for k in range(8)]
    started = time.perf_counter()
    status = cli.main(["sweep", "--scenario", "case1", "--controller", "c1", *grid,
                       "--seeds", "0:2", "--out", "unused"])
    elapsed = time.perf_counter() - started
    err = capsys.readouterr().err
    assert status == 2 and "200000000 runs; at most 100000 in one sweep" in err, err
    assert elapsed < 3.0, f"the refusal took {elapsed:.1f} s"


# -- atomic, exclusive output ------------------------------------------------------------------

def test_a_claimed_folder_is_refused_to_a_second_run(tmp_path):
    out = tmp_path / "r"
    first = RunFolder.claim(out)
    with pytest.raises(ConfigError, match="being written by another run"):
        RunFolder.claim(out)
    with pytest.raises(ConfigError, match="being written by another run"):
        RunFolder.claim(out, force=True)
    first.release()
    assert not any(out.iterdir())           # the lock is gone with the run
    RunFolder.claim(out).release()          # an empty folder may be used again


def test_a_killed_run_leaves_a_folder_that_force_retries(tmp_path):
    out = tmp_path / "r"
    folder = RunFolder.claim(out)
    folder.write_json("run.json", {"status": "running"})
    folder.write("run.npz", lambda handle: handle.write(b"partial"))
    os.close(folder._lock_fd)               # what the kernel does when the process is killed
    folder._lock_fd = None
    with pytest.raises(ConfigError, match=r"status running\): retry it with --force"):
        RunFolder.claim(out)
    again = RunFolder.claim(out, force=True)
    assert again.replaced == "running"
    assert sorted(p.name for p in out.iterdir()) == [".mfi-drake.lock"]
    again.release()


def test_write_atomic_never_leaves_a_partial_file(tmp_path):
    target = tmp_path / "run.npz"

    def fail(handle):
        handle.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, fail)
    assert list(tmp_path.iterdir()) == []
    write_atomic(target, lambda handle: handle.write(b"whole"))
    with pytest.raises(ConfigError, match="never overwritten"):
        write_atomic(target, lambda handle: handle.write(b"other"), exclusive=True)
    assert target.read_bytes() == b"whole" and len(list(tmp_path.iterdir())) == 1


def test_check_output_path_accepts_a_new_nested_folder(tmp_path):
    assert check_output_path(str(tmp_path / "a" / "b")) == tmp_path / "a" / "b"


def _cli(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "mfi_drake.run.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _wait_for(predicate, timeout=120.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _status(folder: Path):
    try:
        return json.loads((folder / "run.json").read_text()).get("status")
    except (OSError, ValueError):
        return None


@pytest.mark.slow
def test_concurrent_run_on_the_same_folder_is_refused(tmp_path):
    """Issue case 1: ``S --out r --duration 2 --seed 1 & sleep; S --out r ... --seed 2``."""
    out = tmp_path / "r"
    first = _cli(*S, "--out", str(out), "--duration", "2", "--seed", "1")
    _wait_for(lambda: _status(out) == "running", what="the first run to claim")
    second = subprocess.run([sys.executable, "-m", "mfi_drake.run.cli", *S, "--out", str(out),
                             "--duration", "0.1", "--seed", "2"], capture_output=True, text=True,
                            timeout=300)
    assert first.poll() is None, "the first run ended before the second was tried"
    assert second.returncode == 2 and "being written by another run" in second.stderr
    assert first.wait(timeout=300) == 0, first.stderr.read()
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["seed"] == 1
    assert run["simulated_time"] == pytest.approx(2.0)


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_the_run_writes_the_partial_log_and_force_retries(tmp_path, capsys,
                                                                          signum, code):
    out = tmp_path / "r"
    run = _cli(*S, "--out", str(out), "--duration", "10")
    _wait_for(lambda: _status(out) == "running", what="the run to start")
    time.sleep(3.0)
    run.send_signal(signum)
    assert run.wait(timeout=120) == code, run.stderr.read()
    result = json.loads((out / "run.json").read_text())
    assert result["status"] == "interrupted"
    assert signal.Signals(signum).name in result["error"]
    log, _ = load_run_folder(out, required_arrays=("q", "tau"))
    assert 0.0 <= result["simulated_time"] < 10.0
    assert log["t"][-1] == pytest.approx(result["simulated_time"], abs=2e-3)
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    if signum != signal.SIGINT:
        return  # the retry is the same after either signal
    assert cli.main([*S, "--out", str(out), "--duration", "0.05"]) == 2
    assert "retry it with --force" in capsys.readouterr().err
    assert cli.main([*S, "--out", str(out), "--duration", "0.05", "--force"]) == 0
    assert "replacing the interrupted run" in capsys.readouterr().err
    assert _status(out) == "completed"


#: Runs the CLI with the log's write held open for 2 s after its bytes are written, so that the
#: test can signal the process while ``run.npz`` exists only under its temporary name.
SLOW_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    real = np.savez_compressed
    def slow(handle, **arrays):
        real(handle, **arrays)
        handle.flush()
        open(sys.argv[1], "w").write("writing")
        time.sleep(2.0)
    np.savez_compressed = slow
    from mfi_drake.run.cli import main
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.slow
@pytest.mark.parametrize("signals", [1, 2], ids=["one SIGINT", "two SIGINTs"])
def test_sigint_while_the_log_is_written_leaves_no_truncated_file(tmp_path, signals):
    out, marker = tmp_path / "r", tmp_path / "marker"
    script = tmp_path / "slow_writer.py"
    script.write_text(SLOW_WRITER)
    run = subprocess.Popen([sys.executable, str(script), str(marker), *S, "--out", str(out),
                            "--duration", "0.05"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    _wait_for(marker.exists, what="the log's write")
    assert not (out / "run.npz").exists()     # only the temporary name so far
    for _ in range(signals):
        run.send_signal(signal.SIGINT)
        time.sleep(0.2)
    assert run.wait(timeout=120) == 130, run.stderr.read()
    result = json.loads((out / "run.json").read_text())
    assert result["status"] == "interrupted"
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    if signals == 1:   # the write finishes: the log is whole
        assert "while the results were written" in result["error"]
        log, _ = load_run_folder(out, required_arrays=("q", "tau"))
        assert log["t"][-1] == pytest.approx(0.05, abs=2e-3)
    else:              # interrupted at once: no run.npz rather than a truncated one
        assert not (out / "run.npz").exists()


# -- the safety monitor ------------------------------------------------------------------------

UNSAFE = [
    # the arm, too weak to hold itself, falls to joint 4's limit (on the stated materials,
    # with the one-step delay, it no longer strikes the surface beyond the force limit first)
    (TAU_MAX_LOW, ("joint_speed", "torque_saturation", "joint_limit")),
    ("model_reaching.tau_rate_max=1e-6", ("joint_speed",)),
    (f"{ST}.plant.time_step=0.1", ("joint_speed",)),
]


@pytest.mark.slow
@pytest.mark.parametrize("override, rules", UNSAFE, ids=[u[0].split("=")[0] for u in UNSAFE])
def test_unsafe_runs_say_so(override, rules):
    config = load_run_config("case1", overrides=[override], controller="c1", duration=0.7)
    log, run = run_simulation(config)
    assert run["status"] == "unsafe"
    found = {v["rule"] for v in run["safety"]["violations"]}
    assert set(rules) <= found, run["safety"]["violations"]
    assert run["unsafe_time"] == run["safety"]["violations"][0]["time"] < 0.7
    speed = float(np.max(np.abs(log["v"]) / Limits.from_config(config).v_max))
    assert speed > 1.0  # every one of these drives a joint beyond the Panda's speed limit


def test_stop_on_unsafe_ends_the_run_at_the_violation(tmp_path, capsys):
    out = tmp_path / "r"
    status = cli.main([*S, "--out", str(out), "--duration", "2", "--set", TAU_MAX_LOW,
                       "--stop-on-unsafe"])
    err = capsys.readouterr().err
    assert status == cli.EXIT_UNSAFE == 3, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "unsafe" and run["stopped_on_unsafe"]
    assert run["simulated_time"] < 0.2 and run["unsafe_time"] <= run["simulated_time"] + 1e-3
    assert "unsafe at t =" in err
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_online_monitor_and_the_log_agree(tmp_path):
    config = load_run_config("case1", overrides=[TAU_MAX_LOW], controller="c1", duration=0.3)
    log, run = run_simulation(config)
    limits = Limits.from_config(config)
    monitor = OnlineMonitor(limits)
    first = {}
    for i, t in enumerate(log["t"]):
        found = monitor.check(t, log["q"][i], log["v"][i], log["tau"][i], log["F_true"][i],
                              log["F_d"][i], log["x_d"][i])
        if found is not None:
            first = found
            break
    offline = evaluate_log(log, limits)[0]
    assert first["rule"] == offline["rule"] and first["time"] == offline["time"]


def test_a_nominal_run_is_completed_and_shows_a_picture(tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main([*S, "--out", str(out), "--duration", "0.05", "--seed", "4294967295"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["safety"]["unsafe"] is False
    assert run["seed"] == 4294967295 and run["config"]["seed"] == 4294967295
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "run.npz", "summary.png"]
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    second = tmp_path / "s"
    assert cli.main([*S, "--out", str(second), "--duration", "0.05", "--seed", "3"]) == 0
    overlay = tmp_path / "both.png"
    assert cli.main(["plot", str(out), str(second), "--out", str(overlay)]) == 0
    assert overlay.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["plot", str(out), "--out", str(overlay)]) == 2   # never overwritten
    assert cli.main(["plot", str(out), "--out", str(overlay), "--force"]) == 0
    capsys.readouterr()


# -- evidence for certify ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("evidence") / "run"
    config = load_run_config("case1", controller="c1", duration=0.05)
    run_simulation(config, out, summary=False)
    return out


def _copy(source: Path, target: Path) -> Path:
    target.mkdir()
    for name in ("run.npz", "run.json"):
        (target / name).write_bytes((source / name).read_bytes())
    return target


def test_evidence_reader_names_the_file_and_the_key(finished_run, tmp_path):
    log, run = load_run_folder(finished_run, required_arrays=("q", "tau", "s"),
                               required_keys=("config.model_reaching.boundary_layer",))
    assert log["q"].shape == (len(log["t"]), 7) and run["status"] == "completed"
    cut = _copy(finished_run, tmp_path / "cut")
    data = (cut / "run.npz").read_bytes()
    (cut / "run.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ConfigError, match=r"run\.npz: unreadable or truncated"):
        load_run_folder(cut)
    keyless = _copy(finished_run, tmp_path / "keyless")
    run = json.loads((keyless / "run.json").read_text())
    del run["environment"]["surface_normal"]
    (keyless / "run.json").write_text(json.dumps(run))
    with pytest.raises(ConfigError) as info:
        load_run_folder(keyless, required_keys=("environment.surface_normal",))
    assert str(info.value).endswith("run.json:environment.surface_normal: key missing")
    with pytest.raises(ConfigError, match=r"run\.npz:no_such_signal: array missing"):
        load_run_folder(finished_run, required_arrays=("no_such_signal",))
    half = _copy(finished_run, tmp_path / "half")
    (half / "run.json").write_text('{"status": "compl')
    with pytest.raises(ConfigError, match=r"run\.json: unreadable or truncated"):
        load_run_folder(half)


def test_nonfinite_samples_are_counted_per_signal(finished_run):
    log, _ = load_run_folder(finished_run, required_arrays=("q", "tau", "F_ext"))
    assert nonfinite_counts(log, ["q", "tau", "F_ext"]) == {"q": 0, "tau": 0, "F_ext": 0}
    log["tau"][5:15, 2] = np.nan
    log["q"][:3] = np.inf
    assert nonfinite_counts(log, ["q", "tau"]) == {"q": 3, "tau": 10}
    mask = finite_rows(log, ["q", "tau"])
    assert np.count_nonzero(~mask) == 13
    assert logged(log, "tau") and not logged({"t": log["t"], "z": np.full((5, 6), np.nan)}, "z")


def test_stop_request_turns_the_first_signal_into_a_request(tmp_path):
    """The first SIGTERM or SIGINT becomes a request, the second interrupts, and on exit the
    handlers the process had are back (SIG_IGN where the shell started it in the background,
    as `nohup ... &` does, else Python's default_int_handler)."""
    before = signal.getsignal(signal.SIGINT)
    with StopRequest() as stop:
        assert stop() is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop() == "interrupted by SIGTERM" and stop.exit_code == 143
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
    assert signal.getsignal(signal.SIGINT) is before


# -- the Meshcat replay frames the tool and draws the contact force ---------------------------

@pytest.mark.slow
def test_replay_frames_the_tool_and_draws_the_contact_force(tmp_path):
    from test_visualize import _replay_commands

    from mfi_drake.run.visualize import ARROW_METRES_PER_NEWTON

    out = tmp_path / "r"
    assert cli.main([*S, "--out", str(out), "--duration", "1.0", "--meshcat-html"]) == 0
    commands = _replay_commands((out / "replay.html").read_text())
    log, run = load_run_folder(out, required_arrays=("F_true", "x_d"))
    camera = [c["value"] for c in commands if c.get("path", "").startswith("/Cameras/default/")
              and c.get("property") == "position"]
    x, y, z = camera[-1]                         # three.js (y up) -> Drake world (z up)
    middle = 0.5 * (log["x_d"].min(axis=0) + log["x_d"].max(axis=0))
    assert np.linalg.norm(np.array([x, -z, y]) - middle) < 1.0
    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    clips = {a["path"]: a["clip"] for a in animation["animations"]}
    (arrow,) = [clip for path, clip in clips.items() if path.endswith("force_C_W/cylinder")]
    (scale,) = [track for track in arrow["tracks"] if track["name"] == ".scale"]
    times = np.array([key["time"] / arrow["fps"] for key in scale["keys"]])
    lengths = np.array([key["value"][2] for key in scale["keys"]])
    force = np.interp(times, log["t"], np.linalg.norm(log["F_true"], axis=1))
    first = run["metrics"]["first_contact_time"]
    assert first is not None and abs(times[0] - first) <= 1.0 / arrow["fps"] + 0.01
    assert np.median(np.abs(lengths / ARROW_METRES_PER_NEWTON - force) / force) < 0.05


@pytest.mark.slow
def test_a_probe_that_cannot_measure_is_refused_before_simulating(tmp_path, capsys,
                                                                   monkeypatch):
    """Without the depth model's check, the real probe runs and fails: still exit 2, naming
    the surface, and no run folder (it used to fail after the whole simulation)."""
    from mfi_drake.run import preflight

    monkeypatch.setattr(preflight, "check_environment", lambda config: None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    out = tmp_path / "r"
    status = cli.main([*S, "--out", str(out), "--duration", "0.05", "--set",
                       f"{ST}.surface.hydroelastic_modulus=1e2"])
    err = capsys.readouterr().err
    assert status == 2, err
    assert "scenario.station.surface: the stiffness probe cannot measure" in err
    assert "too few samples" in err and not out.exists()
