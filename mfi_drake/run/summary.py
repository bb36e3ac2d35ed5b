"""The picture of a run: ``summary.png`` next to every simulate's log, and ``mfi-drake plot``.

Five panels along the surface normal ``n`` (run.json's ``environment.surface_normal``): the
force (measured, true, desired, replanned), the tool's height above the undeformed surface
(tool, desired, reference), the errors (position ``(x_d - x) . n`` and force
``(F_d - F_true) . n``), the target model's stiffness along ``n`` (``sum n_i^2 K_d,i``) and
the estimates (``K^_e``, ``D^_e`` along ``n``, with the probe's stiffness). A safety violation
is marked at its time. :func:`plot_runs` overlays several runs on the same panels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _along(values, n: np.ndarray) -> np.ndarray:
    return np.asarray(values, float).reshape(len(values), -1)[:, :3] @ n


def _stiffness_along(diagonal, n: np.ndarray) -> np.ndarray:
    """A diagonal (world axes) along the unit vector n: ``sum_i n_i^2 d_i``."""
    return np.asarray(diagonal, float).reshape(len(diagonal), -1)[:, :3] @ (n * n)


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, axes = pyplot.subplots(5, 1, figsize=(9, 12), sharex=True)
    labels = ["force along n (N)", "height above surface (mm)", "error along n",
              "target K_d along n (N/m)", "estimates along n"]
    for axis, label in zip(axes, labels, strict=True):
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    return pyplot, figure, axes


def _draw(axes, log: dict, run: dict, label: str = "", overlay: bool = False) -> None:
    env = run.get("environment", {})
    n = np.asarray(env.get("surface_normal", [0.0, 0.0, 1.0]), float)
    n = n / np.linalg.norm(n)
    p = np.asarray(env.get("surface_point", [0.0, 0.0, 0.0]), float)
    t = np.asarray(log["t"], float)
    tag = f"{label} " if label else ""

    def line(axis, y, name, **style):
        y = np.asarray(y, float)
        if y.size and np.any(np.isfinite(y)):
            axis.plot(t, y, label=f"{tag}{name}", linewidth=1.0, **style)

    line(axes[0], _along(log["F_true"], n), "F_true")
    if not overlay:
        line(axes[0], _along(log["F_ext"], n), "F_ext (measured)", alpha=0.5)
        line(axes[0], _along(log["F_d"], n), "F_d", linestyle="--")
        line(axes[0], _along(log["F_r"], n), "F_r", linestyle=":")
    line(axes[1], 1e3 * _along(log["x"] - p, n), "x")
    if not overlay:
        line(axes[1], 1e3 * _along(log["x_d"] - p, n), "x_d", linestyle="--")
        line(axes[1], 1e3 * _along(log["x_r"] - p, n), "x_r", linestyle=":")
        axes[1].axhline(0.0, color="k", linewidth=0.6)
    line(axes[2], 1e3 * _along(log["x_d"] - log["x"], n), "(x_d - x) (mm)")
    line(axes[2], _along(log["F_d"] - log["F_true"], n), "(F_d - F_true) (N)", linestyle="--")
    line(axes[3], _stiffness_along(log["Kd"], n), "K_d")
    line(axes[4], _stiffness_along(log["Ke_hat"], n), "K^_e (N/m)")
    line(axes[4], _stiffness_along(log["De_hat"], n), "D^_e (N s/m)", linestyle="--")
    probe = env.get("effective_stiffness")
    if probe is not None and not overlay:
        axes[4].axhline(probe, color="k", linewidth=0.6, linestyle=":", label="probe K_e")
    safety = run.get("safety") or {}
    for violation in safety.get("violations", [])[:1]:
        for axis in axes:
            axis.axvline(violation["time"], color="red", linewidth=0.8)
        axes[0].annotate(f"{tag}unsafe: {violation['rule']}", (violation["time"], 0.0),
                         color="red", fontsize=8)


def _finish(pyplot, figure, axes, title: str, handle) -> None:
    for axis in axes:
        if axis.get_legend_handles_labels()[0]:
            axis.legend(fontsize=7, loc="best")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(handle, format="png", dpi=90)
    pyplot.close(figure)


def plot_summary(log: dict, run: dict, handle) -> None:
    """Writes the summary picture of one run as PNG into a binary file object."""
    pyplot, figure, axes = _figure()
    _draw(axes, log, run)
    title = (f"{run.get('scenario')} / {run.get('controller')}, seed {run.get('seed')}: "
             f"{run.get('status')}")
    _finish(pyplot, figure, axes, title, handle)


def load_run(folder: Path) -> tuple[dict, dict]:
    """(log, run.json) of a run folder, checked (``evidence.load_run_folder``)."""
    from mfi_drake.run.evidence import load_run_folder

    return load_run_folder(folder, required_arrays=("t", "x", "x_d", "F_true"),
                           required_keys=("environment.surface_normal",))


def plot_runs(folders: list[Path], handle) -> None:
    """Overlays several runs (same panels) into a PNG file object."""
    runs = [(Path(f), *load_run(Path(f))) for f in folders]
    pyplot, figure, axes = _figure()
    for folder, log, run in runs:
        _draw(axes, log, run, label=f"{folder.name} ({run.get('controller')})", overlay=True)
    _finish(pyplot, figure, axes, ", ".join(f.name for f, _, _ in runs), handle)


def summary_text(run: dict) -> str:
    """One line per violation, for the terminal."""
    safety = run.get("safety") or {}
    return "\n".join(f"unsafe at t = {v['time']:.3f} s: {v['rule']}: {v['message']}"
                     for v in safety.get("violations", []))


def add_subcommand(sub) -> None:
    """``mfi-drake plot RUN_DIR [RUN_DIR ...] --out FILE [--force]``."""
    parser = sub.add_parser("plot", help="overlay the summary panels of one or more runs")
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders to overlay")
    parser.add_argument("--out", required=True, help="the .png file to write")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.set_defaults(func=_cmd_plot)


def _cmd_plot(args) -> int:
    from mfi_drake.run.output import check_output_file, write_atomic

    out = check_output_file(args.out, ".png", args.force)
    for folder in args.runs:
        load_run(Path(folder))  # every folder checked before anything is drawn
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda handle: plot_runs([Path(f) for f in args.runs], handle),
                 exclusive=not args.force)
    print(f"wrote {out}")
    return 0

