"""Closed-loop study of the RLS environment estimator (10)-(14) against the truth.

c1 (the paper's method: the estimate drives the replanner and the target model) on:

- ``kv_varying``: the Kelvin-Voigt plate (exact ``K_e``, ``D_e``;
``mfi_drake.station.kelvin_voigt``)
  with the desired force stepping by +-3 N around 10 N every second (0.2 s ramps);
  judged 3 s after the first contact: ``K^_e`` within 5 %, ``D^_e`` within 25 %;
- ``kv_constant``: the plate at a constant 10 N for 10 s: ``K^_e`` within 10 % at the end and
  moving by less than 3 % (of the truth) over the last 5 s;
- ``case1``, ``case2``: the hydroelastic surfaces at 10 N for 10 s: ``K^_e`` along the normal
  within 20 % of the local stiffness at the measured force (``Ke_true``) at the end;
- ``incline``: Fig. 8's force steps, 20 s: at the end of each force plateau (the mean over
  the last 0.5 s before 15 s and before 20 s) within 20 % of the local stiffness there;

each with both forgetting laws of (13) (``estimator.forgetting``: ``exponential``, the
paper's, and ``directional``). The truth is the run's own (``run.json
environment.truth``, ``run.npz`` ``Ke_true``/``De_true``, :mod:`mfi_drake.station.truth`).

Usage::

    python analysis/estimator_closed_loop.py run --out DIR [--jobs 2] [--cases ...]
    python analysis/estimator_closed_loop.py report --out DIR [--plot FIG.png]

``run`` writes ``DIR/<case>_<law>/run.{npz,json}``; ``report`` prints the table (scenario,
truth, estimate, error per law and judged point) and draws the figure (estimates against
truth over time, one row per scenario).
"""

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

CASES = ("kv_varying", "kv_constant", "case1", "case2", "incline")
LAWS = ("exponential", "directional")


def case_config(case: str, law: str):
    """The run config of one study case with one forgetting law."""
    from mfi_drake.control.trajectories import ForceStep
    from mfi_drake.run.config import load_run_config

    scenario = {"kv_varying": "kelvin_voigt", "kv_constant": "kelvin_voigt"}.get(case, case)
    cfg = load_run_config(scenario, controller="c1")
    cfg.estimator.forgetting = law
    if case == "kv_varying":
        steps = [ForceStep(time=0.0, value=10.0)]
        for k, value in enumerate([13.0, 7.0, 13.0, 7.0, 13.0]):
            steps.append(ForceStep(time=1.5 + k, value=value, ramp=0.2))
        cfg.scenario.force.z = steps
        cfg.scenario.duration = 6.5
    elif case in ("kv_constant", "case1", "case2"):
        cfg.scenario.duration = 10.0
    return cfg


def _run_one(args) -> str:
    case, law, out = args
    from mfi_drake.run.simulation import run_simulation

    target = Path(out) / f"{case}_{law}"
    if (target / "run.json").exists():
        return f"{target} exists"
    _, run = run_simulation(case_config(case, law), target)
    return f"{target}: {run['status']} in {run['wall_time']:.0f} s wall"


def run_all(out: str, cases, jobs: int) -> None:
    work = [(case, law, out) for case in cases for law in LAWS]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for line in pool.map(_run_one, work):
            print(line, flush=True)


def _load(out: str, case: str, law: str):
    path = Path(out) / f"{case}_{law}"
    if not (path / "run.json").exists():
        return None, None
    return dict(np.load(path / "run.npz")), json.loads((path / "run.json").read_text())


def _along_normal(values, normal):
    return np.asarray(values) @ (np.asarray(normal) ** 2)


def _truth_along_normal(series):
    finite = np.where(np.isfinite(series), series, -np.inf).max(axis=1)
    finite[~np.isfinite(finite)] = np.nan
    return finite


def judged_points(case: str, log: dict, run: dict) -> list[dict]:
    """The points the issue judges, with truth, estimate and error (relative)."""
    truth = run["environment"].get("truth")
    if not truth:
        return []
    n = np.asarray(truth["normal"])
    t = log["t"]
    K_hat, D_hat = _along_normal(log["Ke_hat"], n), _along_normal(log["De_hat"], n)
    K_true, D_true = _truth_along_normal(log["Ke_true"]), _truth_along_normal(log["De_true"])
    first = run["metrics"]["first_contact_time"]

    def point(label, window_end, window=0.5, with_D=False, variation=None):
        sel = (t > window_end - window) & (t <= window_end) & np.isfinite(K_true)
        rows = [("K_e", K_true, K_hat, None)]
        if with_D:
            rows.append(("D_e", D_true, D_hat, None))
        out = []
        for name, tr, est, _ in rows:
            a, b = float(np.mean(tr[sel])), float(np.mean(est[sel]))
            out.append({"point": label, "param": name, "truth": a, "estimate": b,
                        "error": b / a - 1.0})
        if variation is not None:
            sel_v = (t > t[-1] - variation) & np.isfinite(K_true)
            out[0]["variation"] = float((K_hat[sel_v].max() - K_hat[sel_v].min())
                                        / np.mean(K_true[sel_v]))
        return out

    if first is None:
        return []
    if case == "kv_varying":
        return point(f"contact + 3 s ({first + 3:.2f} s)", first + 3.0, with_D=True)
    if case == "kv_constant":
        return point("end (10 s)", t[-1], with_D=True, variation=5.0)
    if case in ("case1", "case2"):
        return point("end (10 s)", t[-1], with_D=True)
    if case == "incline":
        return point("end of plateau 1 (15 s)", 15.0 - 1e-3) + point("end (20 s)", t[-1])
    return []


TARGETS = {"kv_varying": {"K_e": 0.05, "D_e": 0.25}, "kv_constant": {"K_e": 0.10},
           "case1": {"K_e": 0.20}, "case2": {"K_e": 0.20}, "incline": {"K_e": 0.20}}


def report(out: str, plot: str | None) -> None:
    print("| scenario | point | param | truth | law | estimate | error | target | met |")
    print("|---|---|---|---|---|---|---|---|---|")
    for case in CASES:
        for law in LAWS:
            log, run = _load(out, case, law)
            if log is None:
                print(f"| {case} | (not run) | | | {law} | | | | |")
                continue
            for p in judged_points(case, log, run):
                target = TARGETS[case].get(p["param"])
                met = "" if target is None else ("yes" if abs(p["error"]) <= target else "no")
                extra = ""
                if "variation" in p:
                    ok = "yes" if p["variation"] < 0.03 else "no"
                    extra = f" (moves {p['variation']:.1%} over the last 5 s: {ok})"
                print(f"| {case} | {p['point']} | {p['param']} | {p['truth']:.0f} | {law} | "
                      f"{p['estimate']:.0f} | {p['error']:+.1%}{extra} | "
                      f"{'' if target is None else f'{target:.0%}'} | {met} |")
    if plot:
        _plot(out, plot)


def _plot(out: str, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(CASES), 2, figsize=(12, 2.6 * len(CASES)), squeeze=False)
    for row, case in enumerate(CASES):
        for law, style in zip(LAWS, ("-", "--"), strict=True):
            log, run = _load(out, case, law)
            if log is None:
                continue
            n = np.asarray(run["environment"]["truth"]["normal"])
            t = log["t"]
            axes[row, 0].plot(t, _along_normal(log["Ke_hat"], n), style, label=f"K^_e {law}")
            axes[row, 1].plot(t, _along_normal(log["De_hat"], n), style, label=f"D^_e {law}")
        if log is not None:
            axes[row, 0].plot(t, _truth_along_normal(log["Ke_true"]), "k", lw=1, label="truth")
            axes[row, 1].plot(t, _truth_along_normal(log["De_true"]), "k", lw=1, label="truth")
            top = np.nanmax(_truth_along_normal(log["Ke_true"]))
            if math.isfinite(top):
                axes[row, 0].set_ylim(0, 2.0 * top)
                axes[row, 1].set_ylim(0, 2.5 * np.nanmax(_truth_along_normal(log["De_true"])))
        axes[row, 0].set_ylabel(f"{case}\nK_e along n (N/m)")
        axes[row, 1].set_ylabel("D_e along n (N s/m)")
        for ax in axes[row]:
            ax.grid(True)
            ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("c1: RLS estimates against the truth, exponential vs directional forgetting")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("command", choices=("run", "report"))
    parser.add_argument("--out", required=True)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--plot", default=None)
    args = parser.parse_args()
    if args.command == "run":
        run_all(args.out, args.cases, args.jobs)
    else:
        report(args.out, args.plot)


if __name__ == "__main__":
    main()
