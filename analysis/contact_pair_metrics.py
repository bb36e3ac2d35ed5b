"""The comparison's metrics on another contact representation, side by side with a reproduce.

Run: ``python analysis/contact_pair_metrics.py REPRODUCE_DIR [--seed 0] [--set KEY=VALUE ...]
[--runs case1_c1,...] [--out DIR] [--json FILE]``.

Each run of ``REPRODUCE_DIR/runs/seed<S>/<run>`` (a ``mfi-drake reproduce --out`` folder) is
simulated again from its own ``run.json`` config with the ``--set`` overrides layered on top
(default ``scenario.station.surface.geometry=box``: the compliant box that version 0.2 replaced
by the half space of the same modulus and layer), and the comparison's metrics
(peak contact force, free-space RMS error, steady force error, contact losses, first contact)
are printed for both, with the CPU time of each simulation. The runs go into ``--out``
(default a new temporary folder).
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import yaml

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation

RUNS = ("case1_c1", "case1_c2", "case1_c3", "case1_c4", "case2_c1", "case2_c2", "case2_c3",
        "case2_c4", "incline_c1", "incline_c2")
#: metric key, column title, scale, format
METRICS = (("peak_contact_force", "peak force (N)", 1.0, "%.2f"),
           ("free_space_rms_error", "free-space RMS (mm)", 1e3, "%.4f"),
           ("steady_state_force_error", "steady force error (N)", 1.0, "%.3f"),
           ("contact_losses", "contact losses", 1, "%d"),
           ("first_contact_time", "first contact (s)", 1.0, "%.3f"))


def rerun(source: Path, overrides: list[str], out: Path) -> tuple[dict, float]:
    """Simulates the run of ``source`` (its run.json config) with ``overrides``; returns its
    run.json and the CPU time of the simulation (s)."""
    reference = json.loads((source / "run.json").read_text())
    config_file = out.with_suffix(".yaml")
    config_file.write_text(yaml.safe_dump(reference["config"]))
    config = load_run_config(reference["scenario"], config_file, overrides)
    start = time.process_time()
    _, report = run_simulation(config, out)
    return report, time.process_time() - start


def _cell(value, scale, fmt) -> str:
    return "-" if value is None else fmt % (value * scale)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reproduce", type=Path, help="a mfi-drake reproduce --out folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append",
                        help="override of the other representation (repeatable; default "
                             "scenario.station.surface.geometry=box)")
    parser.add_argument("--runs", default=",".join(RUNS))
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    overrides = args.overrides or ["scenario.station.surface.geometry=box"]
    runs_dir = args.reproduce / "runs" / f"seed{args.seed}"
    if not runs_dir.is_dir():
        print(f"contact_pair_metrics: {runs_dir} is not a reproduce run folder", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="contact_pair_"))
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    print(f"other representation: {' '.join(overrides)}; runs in {out}")
    print("| run | " + " | ".join(f"{title}: other -> reproduce" for _, title, _, _ in METRICS)
          + " | CPU s of the other |")
    print("|---" * (len(METRICS) + 2) + "|")
    for name in args.runs.split(","):
        reference = json.loads((runs_dir / name / "run.json").read_text())
        other, cpu = rerun(runs_dir / name, overrides, out / name)
        rows[name] = {"other": other["metrics"], "reproduce": reference["metrics"],
                      "other_cpu_s": cpu}
        cells = [f"{_cell(other['metrics'][key], scale, fmt)} -> "
                 f"{_cell(reference['metrics'][key], scale, fmt)}"
                 for key, _, scale, fmt in METRICS]
        print(f"| {name} | " + " | ".join(cells) + f" | {cpu:.1f} |", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"overrides": overrides, "runs": rows}, indent=1,
                                        default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
