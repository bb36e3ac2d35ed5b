"""The paper's figures (Sec. IV) drawn from logged runs: Fig. 3 (the target model's ``K_d``,
``K_f``), Figs. 4-7 (force, position and error along z for two controllers on one case),
Fig. 8 (y/z motion and force on the incline) and Fig. 9 (the estimates ``K^_e``, ``D^_e``).

Each function takes ``runs`` (``"<scenario>_<controller>" -> (log, run.json)``, from
:func:`load_runs`) and an output folder, writes ``<name>.png`` and ``.svg`` and returns the
paths (none for missing runs). ``python -m mfi_drake.tools.reproduce.figures RUNS_DIR OUT_DIR``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

CASE_FIGURES = {4: ("case1", ("c1", "c2")), 5: ("case1", ("c3", "c4")),
                6: ("case2", ("c1", "c2")), 7: ("case2", ("c3", "c4"))}
CASE_TITLES = {"case1": "Case I", "case2": "Case II"}
AXIS = {"x": 0, "y": 1, "z": 2}


def load_runs(runs_dir: Path) -> dict:
    """``{folder name: (log, run)}`` for every ``runs_dir/*/run.npz`` with its run.json."""
    runs = {}
    for folder in sorted(Path(runs_dir).iterdir()):
        npz, meta = folder / "run.npz", folder / "run.json"
        if npz.is_file() and meta.is_file():
            with np.load(npz) as data:
                log = {key: data[key] for key in data.files}
            runs[folder.name] = (log, json.loads(meta.read_text()))
    return runs


def _save(fig, out_dir: Path, name: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.png", out_dir / f"{name}.svg"]
    fig.savefig(paths[0], dpi=120)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def _finish(fig, axes, title: str, out_dir: Path, name: str) -> list[Path]:
    """A grid and a legend on every panel, the title, and the PNG and SVG files."""
    for ax in np.ravel(axes):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # an empty panel (a missing run) has none
            ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out_dir, name)


def _surface_level(run: dict, axis: int) -> float:
    """The surface's coordinate on ``axis`` at the surface point (the paper's x_e)."""
    return float(run["environment"]["surface_point"][axis])


def _free_space_error(log: dict, axis: int) -> np.ndarray:
    """x - x_d on ``axis`` until the first contact (NaN after), as the paper plots it."""
    error = log["x"][:, axis] - log["x_d"][:, axis]
    contact = np.flatnonzero(log["F_true"][:, axis] > 0.5)
    if contact.size:
        error = error.copy()
        error[contact[0]:] = np.nan
    return error


def _contact_inset(ax, t: np.ndarray, force: np.ndarray, F_d: np.ndarray) -> None:
    """A magnified view of the first contact (the paper's insets in Figs. 5, 7): the
    noise-free contact force from 50 ms before to 400 ms after the first touch."""
    touched = np.flatnonzero(force > 0.5)
    if touched.size == 0:
        return
    window = (t >= t[touched[0]] - 0.05) & (t <= t[touched[0]] + 0.4)
    inset = ax.inset_axes([0.42, 0.38, 0.36, 0.45])
    inset.plot(t[window], force[window], lw=0.8, color="tab:orange")
    inset.plot(t[window], F_d[window], "k--", lw=0.8)
    inset.set_title("first contact (F_true)", fontsize=6)
    inset.tick_params(labelsize=6)
    inset.grid(True, alpha=0.3)


def fig3_target_model(runs: dict, out_dir: Path) -> list[Path]:
    """Fig. 3: variation of the target model, (a) c1/c2 on both cases, (b) the incline run."""
    left = [(name, runs[name]) for name in ("case1_c1", "case1_c2", "case2_c1", "case2_c2")
            if name in runs]
    right = runs.get("incline_c1")
    if not left and right is None:
        return []
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex="col")
    for name, (log, _) in left:
        axes[0, 0].plot(log["t"], log["Kd"][:, 2], label=f"{name} Kd,z")
        axes[1, 0].plot(log["t"], log["Kf"][:, 2], label=f"{name} Kf,z")
    axes[0, 0].set_title("(a) Variation in C1 and C2")
    if right is not None:
        log = right[0]
        for axis, label in ((1, "y"), (2, "z")):
            axes[0, 1].plot(log["t"], log["Kd"][:, axis], label=f"Kd,{label}")
            axes[1, 1].plot(log["t"], log["Kf"][:, axis], label=f"Kf,{label}")
    axes[0, 1].set_title("(b) Variation in Fig. 8")
    axes[0, 0].set_ylabel("Kd / (N/m)")
    axes[1, 0].set_ylabel("Kf")
    for ax in axes[1]:
        ax.set_xlabel("Time / s")
    return _finish(fig, axes, "Fig. 3. Variations of target model", out_dir,
                   "fig3_target_model")


def fig_case(runs: dict, number: int, out_dir: Path) -> list[Path]:
    """Figs. 4-7: force, position, error in z for two controllers on one case."""
    case, controllers = CASE_FIGURES[number]
    present = [(c, runs[f"{case}_{c}"]) for c in controllers if f"{case}_{c}" in runs]
    if not present:
        return []
    fig, axes = plt.subplots(3, len(present), figsize=(5.5 * len(present), 8), squeeze=False,
                             sharex=True)
    z = AXIS["z"]
    for column, (controller, (log, run)) in enumerate(present):
        t = log["t"]
        x_e = _surface_level(run, z)
        ax = axes[0, column]
        ax.plot(t, log["F_d"][:, z], "k--", label="F_d")
        if np.any(np.isfinite(log["F_r"][:, z])) and controller == "c1":
            ax.plot(t, log["F_r"][:, z], label="F_r")
        ax.plot(t, log["F_ext"][:, z], label="F_ext", lw=0.8)
        ax.set_ylabel("Force Z / N")
        ax.set_title(f"{controller.upper()}: contact with environment uncertainties")
        _contact_inset(ax, t, log["F_true"][:, z], log["F_d"][:, z])
        ax = axes[1, column]
        ax.plot(t, log["x_d"][:, z], "k--", label="x_d")
        if controller in ("c1", "c4"):
            ax.plot(t, log["x_r"][:, z], label="x_r" if controller == "c1" else "x_c")
        ax.plot(t, log["x"][:, z], label="x")
        ax.axhline(x_e, color="tab:red", lw=0.8, ls=":", label="x_e")
        ax.set_ylabel("Position Z / m")
        ax = axes[2, column]
        ax.plot(t, 1e3 * _free_space_error(log, z), label="x - x_d (free space)")
        ax.axhline(1e3 * (x_e - float(log["x_d"][-1, z])), color="tab:red", ls=":",
                   label="x_e - x_d")
        ax.set_ylabel("Error Z / mm")
        ax.set_xlabel("Time / s")
    names = " and ".join(c.upper() for c, _ in present)
    return _finish(fig, axes, f"Fig. {number}. {names} under {CASE_TITLES[case]}", out_dir,
                   f"fig{number}_{case}_{'_'.join(c for c, _ in present)}")


def fig8_incline(runs: dict, out_dir: Path) -> list[Path]:
    """Fig. 8: continuous y/z motion and force tracking on the inclined surface (c1)."""
    if "incline_c1" not in runs:
        return []
    log = runs["incline_c1"][0]
    t = log["t"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for column, (label, axis) in enumerate((("Y", 1), ("Z", 2))):
        ax = axes[0, column]
        ax.plot(t, log["x_d"][:, axis], "k--", label="x_d")
        ax.plot(t, log["x_r"][:, axis], label="x_r")
        ax.plot(t, log["x"][:, axis], label="x")
        ax.set_ylabel(f"Position {label} / m")
        ax = axes[1, column]
        ax.plot(t, log["F_d"][:, axis], "k--", label="F_d")
        ax.plot(t, log["F_r"][:, axis], label="F_r")
        ax.plot(t, log["F_ext"][:, axis], label="F_ext", lw=0.8)
        ax.set_ylabel(f"Force {label} / N")
        ax.set_xlabel("Time / s")
    return _finish(fig, axes, "Fig. 8. Continuous motion and force tracking in Y and Z (C1, "
                   "incline)", out_dir, "fig8_incline_yz")


def fig9_estimates(runs: dict, out_dir: Path) -> list[Path]:
    """Fig. 9: estimated environment stiffness and damping (c1 on the incline)."""
    if "incline_c1" not in runs:
        return []
    log, run = runs["incline_c1"]
    t = log["t"]
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for label, axis in (("y", 1), ("z", 2)):
        axes[0].plot(t, log["Ke_hat"][:, axis], label=f"K^_e,{label}")
        axes[1].plot(t, log["De_hat"][:, axis], label=f"D^_e,{label}")
    stiffness = run["environment"].get("effective_stiffness")
    if stiffness:
        axes[0].axhline(float(stiffness), color="k", ls=":", lw=0.8,
                        label="probe: normal stiffness at 10 N")
    axes[0].set_ylabel("Stiffness / (N/m)")
    axes[1].set_ylabel("Damping / (N s/m)")
    axes[1].set_xlabel("Time / s")
    return _finish(fig, axes, "Fig. 9. Estimated stiffness and damping of the environment",
                   out_dir, "fig9_estimates")


def make_all_figures(runs: dict, out_dir: Path) -> list[Path]:
    """Every figure the runs allow; returns the paths written."""
    out_dir = Path(out_dir)
    paths = fig3_target_model(runs, out_dir)
    for number in CASE_FIGURES:
        paths += fig_case(runs, number, out_dir)
    paths += fig8_incline(runs, out_dir)
    paths += fig9_estimates(runs, out_dir)
    return paths


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        sys.stderr.write("usage: python analysis/figures.py RUNS_DIR OUT_DIR\n")
        return 2
    paths = make_all_figures(load_runs(Path(argv[0])), Path(argv[1]))
    print(f"wrote {len(paths)} files to {argv[1]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
