"""Closed-loop study of the RLS environment estimator (DIGEST section 4) on the real station.

The ``pd`` baseline (Cartesian PD; the estimator runs as an observer, its outputs are logged
but not used) presses the tool into scenario ``case1`` / ``case2`` with a desired depth that
moves between 3 and 9 mm beyond the surface, so the contact force varies (about 1-9 N on case1,
5-17 N on case2). Prints, per case and estimator variant, the estimated stiffness along the
normal (``Ke_hat_z`` at the end and its mean over the last 0.5 s) against the probe
(:mod:`mfi_drake.probe`): the effective stiffness at the operating force (the probe's slope at
10 N +- 20 %, run.json ``environment.effective_stiffness``) and the probe's slope over the
force range the run actually covers (the contact is hydroelastic, ``F ~ delta^2``, so the local
stiffness grows like ``sqrt(F)``), plus ``De_hat_z``, ``xe_hat_z`` and the force range.

Variants (``RlsConfig``): ``default`` (the library's defaults: regressor normalised by
``length_scale = 1 mm``, offset prior ``Gamma0_offset = 1000``), ``previous`` (the former
defaults: SI regressor, ``Gamma0_offset = 1e-3``), ``paper`` (SI regressor, the paper's
two-parameter law, ``Gamma0_offset = 0``).

Usage: ``python analysis/estimator_closed_loop.py [case ...] [--variants NAME ...]
[--plot PATH]`` (defaults: case1 case2, all variants; about 12 s of wall time per run).
"""

import argparse
import dataclasses
import time

import numpy as np

from mfi_drake.config import load_run_config
from mfi_drake.control.estimator import RlsConfig
from mfi_drake.probe import simulate_probe
from mfi_drake.scenarios import oscillate_beyond_surface
from mfi_drake.simulation import run_simulation

#: Desired depths beyond the surface (m) after the approach, each reached at 10 mm/s.
DEPTHS = [0.007, 0.003, 0.009, 0.004, 0.008, 0.003, 0.008]
DURATION = 4.5      # s
LAST = 0.5          # s, averaging window of the estimate
MEMORY = 3.0        # s, the window whose forces the estimate reflects (RLS memory 2.5 s)

VARIANTS = {
    "default": RlsConfig(),
    "previous": RlsConfig(length_scale=1.0, Gamma0_offset=1e-3),
    "paper": RlsConfig(length_scale=1.0, Gamma0_offset=0.0),
}


def varying_force_config(case: str, estimator: RlsConfig | None = None):
    """The run config: ``pd`` on ``case``, approach then depths oscillating in 3-9 mm."""
    cfg = load_run_config(case, controller="pd")
    oscillate_beyond_surface(cfg.scenario, DEPTHS)
    cfg.scenario.duration = DURATION
    if estimator is not None:
        cfg.estimator = dataclasses.replace(estimator)
    return cfg


def probe_slope_over(cfg, force_low: float, force_high: float) -> float:
    """Least-squares slope dF/d(delta) (N/m) of the probe's loading curve over a force range."""
    station = cfg.scenario.station
    penetration, force = simulate_probe(station.surface, station.tool_contact,
                                        cfg.scenario.operating_force, station.plant.time_step)
    band = (force >= force_low) & (force <= force_high)
    return float(np.polyfit(penetration[band], force[band], 1)[0])


def contact_force_range(log, duration: float = DURATION) -> tuple[float, float]:
    """Min and max of the true normal force over the last MEMORY seconds (in contact)."""
    mask = (log["t"] >= duration - MEMORY) & (log["in_contact"] > 0.5)
    force = log["F_true"][mask, 2]
    return float(force.min()), float(force.max())


def study(case: str, variants: list[str], plot=None) -> None:
    slope_range = None
    logs = {}
    for name in variants:
        cfg = varying_force_config(case, VARIANTS[name])
        wall = time.perf_counter()
        log, run = run_simulation(cfg)
        wall = time.perf_counter() - wall
        z_surface = cfg.scenario.station.surface.point[2]
        probe = run["environment"]["effective_stiffness"]
        f_low, f_high = contact_force_range(log)
        if slope_range is None:
            slope_range = probe_slope_over(cfg, f_low, f_high)
            print(f"{case}: probe {probe:.0f} N/m at {cfg.scenario.operating_force:g} N, "
                  f"{slope_range:.0f} N/m over {f_low:.1f}-{f_high:.1f} N (the run's range)")
        K = log["Ke_hat"][:, 2]
        K_mean = float(K[-round(LAST / 1e-3):].mean())
        metrics = run["metrics"]["estimator"]
        print(f"  {name:9s} Ke_z end {K[-1]:8.0f}  mean last {LAST:g} s {K_mean:8.0f} N/m "
              f"({K_mean / probe - 1:+6.1%} vs probe, {K_mean / slope_range - 1:+6.1%} vs range)"
              f"  De_z {log['De_hat'][-1, 2]:7.0f} N s/m"
              f"  xe_z - surface {1e3 * (log['xe_hat'][-1, 2] - z_surface):+6.2f} mm"
              f"  Fz {f_low:.1f}-{f_high:.1f} N  onsets {metrics['contact_onsets']}"
              f"  freezes {metrics['covariance_freeze_steps'][2]}  wall {wall:.1f} s")
        logs[name] = (log, z_surface)
    if plot:
        _plot(case, logs, plot)


def _plot(case, logs, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    for name, (log, z_surface) in logs.items():
        t = log["t"]
        ax[2].plot(t, log["Ke_hat"][:, 2], label=name)
        ax[3].plot(t, log["De_hat"][:, 2], label=name)
        ax[0].plot(t, 1e3 * (log["xe_hat"][:, 2] - z_surface), label=f"xe_hat {name}")
    ax[0].plot(t, 1e3 * (log["x"][:, 2] - z_surface), "k", label="x")
    ax[0].plot(t, 1e3 * (log["x_d"][:, 2] - z_surface), "k:", label="x_d")
    ax[0].set_ylim(-12, 6)
    ax[1].plot(t, log["F_ext"][:, 2], label="F_ext z")
    ax[1].plot(t, log["F_true"][:, 2], label="F_true z")
    for a, label in zip(ax, ("z - surface (mm)", "force (N)", "Ke_hat z (N/m)",
                             "De_hat z (N s/m)"), strict=True):
        a.set_ylabel(label)
        a.legend(fontsize=7)
        a.grid(True)
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(f"{case}: pd baseline, estimator as observer")
    fig.savefig(path.replace("{case}", case) if "{case}" in path else f"{path}.{case}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("cases", nargs="*", default=["case1", "case2"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--plot", default=None,
                        help="figure path; '{case}' is replaced by the case name")
    args = parser.parse_args()
    for case in args.cases:
        study(case, args.variants, args.plot)


if __name__ == "__main__":
    main()
