"""Two-process rehearsal of the hardware path: ``mfi-drake sim-driver`` and
``mfi-drake run --hardware lcm`` as two processes on one machine, over LCM's tcpq transport
through the loopback hub (127.0.0.1 only; no multicast).

    python analysis/hardware_rehearsal.py [--duration 2.5] [--realtime-rate R | --paced]

``--paced`` (the default) runs the two processes in lock-step over the bus (each waits for
the other's message), for a machine that cannot simulate the contact in real time;
``--realtime-rate R`` runs both under ``Simulator.set_target_realtime_rate(R)``. Prints the
contact metrics of the run (on the measured F_ext) and the driver's report, and exits 1 if
the contact is not found or the force over the last 0.5 s is not within 1 N of F_d.
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.5)
    parser.add_argument("--scenario", default="case1")
    parser.add_argument("--realtime-rate", type=float, default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    paced = args.realtime_rate is None
    url = f"tcpq://127.0.0.1:{free_port()}"
    out = Path(args.out or tempfile.mkdtemp(prefix="rehearsal_")) / "run"
    mode = ["--paced"] if paced else ["--realtime-rate", str(args.realtime_rate)]
    env = dict(os.environ)
    cli = [sys.executable, "-m", "mfi_drake.run.cli"]
    driver = subprocess.Popen(cli + ["sim-driver", "--scenario", args.scenario, "--lcm-url", url,
                                     "--duration", str(args.duration + 1.0)] + mode,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=env)
    time.sleep(2.0)
    start = time.perf_counter()
    run = subprocess.run(cli + ["run", "--hardware", "lcm", "--lcm-url", url, "--scenario",
                                args.scenario, "--controller", "c1", "--out", str(out),
                                "--duration", str(args.duration),
                                "--set", "hardware.first_status_timeout=120"] + mode,
                         capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    driver_output, _ = driver.communicate(timeout=120)
    print(run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr)
    report = driver_output[driver_output.index("{"):] if "{" in driver_output else driver_output
    print("driver:", " ".join(report.split()))
    if run.returncode != 0:
        print(run.stderr)
        return 1
    log = np.load(out / "run.npz")
    metrics = json.loads((out / "run.json").read_text())["metrics"]
    last = log["t"] > log["t"][-1] - 0.5
    force = float(np.nanmean(log["F_ext"][last, 2]))
    desired = float(log["F_d"][-1, 2])
    print(json.dumps({"mode": "paced" if paced else f"realtime {args.realtime_rate}",
                      "wall_time_s": round(wall, 1),
                      "first_contact_time": metrics["first_contact_time"],
                      "peak_contact_force_measured": metrics["peak_contact_force"],
                      "contact_losses": metrics["contact_losses"],
                      "mean_Fz_last_0.5s": force, "F_d": desired,
                      "settling_time": metrics["settling_time"], "out": str(out)}, indent=2))
    ok = metrics["first_contact_time"] is not None and abs(force - desired) < 1.0
    print("rehearsal:", "contact found, force settled near F_d" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
