"""What deriving ``F_true`` after the run saves per step: two c1 runs, advanced in turns.

Run: ``python analysis/truth_log_ab.py [--scenario case1] [--duration 6] [--slice 0.1]``.

Run A is the default build (the log holds ``tau_contact``; ``F_true`` is computed after the
run, :func:`mfi_drake.station.station.contact_force_series`). Run B logs the Python
``contact_truth`` output at every step (``extra_logs=("F_true",)``, as version 0.2 did). The two
are advanced slice by slice in turns, alternating which goes first, so both see the same load.
Printed: the thread CPU time per step of each, the median and quartiles of the per-slice
saving (B - A), and the largest difference of the two logs' ``F_true`` (every other array is
compared for equality).
"""

import argparse
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import build_run_diagram, collect_log, initialize_context


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="case1")
    parser.add_argument("--duration", type=float, default=6.0)
    parser.add_argument("--slice", type=float, default=0.1)
    args = parser.parse_args(argv)
    runs = []
    for extra in ((), ("F_true",)):
        config = load_run_config(args.scenario, controller="c1", duration=args.duration)
        handles = build_run_diagram(config, extra_logs=extra)
        context = initialize_context(handles, config)
        simulator = Simulator(handles.diagram, context)
        simulator.Initialize()
        runs.append((handles, context, simulator))
    slices = int(round(args.duration / args.slice))
    cpu = np.zeros((2, slices))
    for k in range(slices):
        for i in ((0, 1) if k % 2 else (1, 0)):
            start = time.thread_time()
            runs[i][2].AdvanceTo((k + 1) * args.slice)
            cpu[i, k] = time.thread_time() - start
    steps = args.slice / 0.001
    per_step = cpu / steps * 1e6  # us per step, per slice
    saving = per_step[1] - per_step[0]
    logs = [collect_log(handles, context) for handles, context, _ in runs]
    same = all(np.array_equal(logs[0][k], logs[1][k], equal_nan=True)
               for k in logs[0] if k != "F_true")
    print(f"{args.scenario}/c1, {args.duration:g} s in {slices} slices of {args.slice:g} s")
    print(f"  A (F_true derived after the run): {per_step[0].mean():8.1f} us per step")
    print(f"  B (contact_truth logged):         {per_step[1].mean():8.1f} us per step")
    print(f"  saving B - A per slice: median {np.median(saving):.1f} us per step, quartiles "
          f"{np.percentile(saving, 25):.1f} / {np.percentile(saving, 75):.1f}")
    worst = np.abs(logs[0]["F_true"] - logs[1]["F_true"]).max()
    print(f"  logs: F_true differs by at most {worst:.2e} N; every other array "
          f"{'identical' if same else 'DIFFERENT'}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
