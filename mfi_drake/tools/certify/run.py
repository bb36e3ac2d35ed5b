"""Certificates of a whole logged run: :func:`certify_run` (``mfi-drake certify RUN_DIR``)."""

import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from mfi_drake.errors import ConfigError
from mfi_drake.tools.certify.common import CertifyTolerances, _get, _not_applicable
from mfi_drake.tools.certify.reaching import reaching_certificate
from mfi_drake.tools.certify.remark6 import (
    energy_balance_certificate,
    passivity_certificate,
    piecewise_derivative,
    reference_resets,
)
from mfi_drake.tools.certify.theorem1 import theorem1_on_run
from mfi_drake.tools.certify.theorem2 import (
    lyapunov_v,
    operational_space_kinematics,
    theorem2_certificate,
)

__all__ = ["CERTIFICATES", "certify_arrays", "certify_run", "load_run"]

CERTIFICATES = ("theorem2", "theorem1", "passivity", "energy_balance", "reaching")


def load_run(run_dir) -> tuple[dict, dict]:
    """(log arrays, run.json) of a run folder; ConfigError on a missing/malformed one."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError("RUN_DIR", f"{run_dir} is not a directory")
    try:
        with np.load(run_dir / "run.npz") as data:
            log = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, KeyError) as error:
        raise ConfigError("RUN_DIR", f"cannot read {run_dir / 'run.npz'} ({error})") from None
    try:
        run = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError) as error:
        raise ConfigError("RUN_DIR", f"cannot read {run_dir / 'run.json'} ({error})") from None
    required = {"t": None, "q": 7, "v": 7, "tau": 7, "x": 3, "x_r": 3, "F_ext": 3, "F_r": 3,
                "Ke_hat": 3, "De_hat": 3, "xe_hat": 3, "in_contact": None, "s": 6, "Md": 6,
                "Dd": 6, "Kd": 6, "Kf": 6}
    n = None
    for name, width in required.items():
        if name not in log:
            raise ConfigError("RUN_DIR", f"run.npz has no array {name!r} (log contract)")
        array = log[name]
        n = len(log["t"]) if n is None else n
        shape_ok = array.shape[0] == n and (array.ndim == 1 if width is None
                                            else array.shape[1:] == (width,))
        if not shape_ok:
            raise ConfigError("RUN_DIR", f"run.npz array {name!r} has shape {array.shape}")
    if n < 2:
        raise ConfigError("RUN_DIR", "run.npz holds fewer than two samples")
    if not isinstance(run, dict) or "config" not in run or "environment" not in run:
        raise ConfigError("RUN_DIR", "run.json has no 'config' or 'environment'")
    return log, run


def certify_arrays(log: dict, run: dict, tolerances: CertifyTolerances | None = None,
                   kinematics=None) -> dict:
    """All certificates of one run (log arrays + run.json dict); see the module docstring."""
    tol = tolerances if tolerances is not None else CertifyTolerances()
    tol.validate()
    cfg = run["config"]
    t = np.asarray(log["t"], float)
    q, v, tau, s = (np.asarray(log[k], float) for k in ("q", "v", "tau", "s"))
    M_O, x_dot = kinematics if kinematics is not None else operational_space_kinematics(q, v)
    results = {}
    controller = run.get("controller", cfg.get("controller"))
    has_s = bool(np.any(np.isfinite(s)))
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5

    # Theorem 2
    if has_s and controller in ("c1", "c2"):
        mr = _get(cfg, "model_reaching")
        s_norm = np.linalg.norm(s, axis=1)
        V = lyapunov_v(s, M_O)
        eig_max = np.linalg.eigvalsh(M_O[np.all(np.isfinite(M_O), axis=(1, 2))])[:, -1]
        k_r2 = float(np.max(eig_max))
        tau_max = np.asarray(mr["tau_max"], float)
        step = float(mr["tau_rate_max"]) * float(mr["period"])
        tau_sat = np.any(np.abs(tau) >= tau_max - 1e-9, axis=1)
        dtau = np.abs(np.diff(tau, axis=0, prepend=tau[:1]))
        rate_sat = np.any(dtau >= step - 1e-9, axis=1)
        change = np.flatnonzero(np.diff(contact.astype(int)) != 0) + 1
        transient = np.zeros(len(t), bool)
        for k in change:
            transient |= (t >= t[k]) & (t < t[k] + tol.contact_transient)
        reasons = {"torque_saturation": tau_sat, "rate_saturation": rate_sat,
                   "contact_transient": transient,
                   "boundary_layer": s_norm < float(mr["boundary_layer"])}
        eps = float(mr["epsilon"]) * float(np.min(mr["robust_axis_scale"]))
        resets = reference_resets(t, float(_get(cfg, "replanner.period"))
                                  if controller == "c1" else None)
        results["theorem2"] = theorem2_certificate(
            t, V, float(np.min(mr["K_s"])), k_r2, eps, reasons, tol.theorem2,
            {"reference_reset": resets})
        results["theorem2"]["controller_model"] = mr["controller_model"]
        results["theorem2"]["V_max"] = float(np.nanmax(V))
    else:
        results["theorem2"] = _not_applicable("theorem2", "no switching function s")

    # Theorem 1
    env = run["environment"]
    normal = np.asarray(env.get("surface_normal", [0, 0, 1]), float)
    axis = int(np.argmax(np.abs(normal)))
    logged_Ke = np.asarray(log["Ke_hat"], float)
    if np.any(np.isfinite(logged_Ke)) and np.any(contact):
        try:
            results["theorem1"] = theorem1_on_run(log, run, x_dot, axis, normal,
                                                   tol.theorem1)
        except ConfigError as error:  # e.g. a run of an older estimator: Gamma is unknown
            results["theorem1"] = _not_applicable("theorem1", f"cannot replay the estimator "
                                                              f"({error})")
    else:
        results["theorem1"] = _not_applicable("theorem1", "no estimator or no contact in the log")

    # Remark 6
    Md, Dd, Kd, Kf = (np.asarray(log[k], float) for k in ("Md", "Dd", "Kd", "Kf"))
    results["passivity"] = passivity_certificate(t, Md, Dd, Kd, tol.passivity)
    x = np.asarray(log["x"], float)
    x_r = np.asarray(log["x_r"], float)
    if np.all(np.isfinite(Md)) and np.all(np.isfinite(x_r)):
        resets = reference_resets(t, float(_get(cfg, "replanner.period"))
                                  if controller == "c1" else None)
        xd_r = piecewise_derivative(t, x_r, resets)
        e, e_dot = x - x_r, x_dot - xd_r
        e_f = np.asarray(log["F_ext"], float) - np.asarray(log["F_r"], float)
        A = np.asarray(_get(cfg, "compensator.A"), float)[:3]
        s3 = s[:, :3]
        reaching_power = np.sum(
            e_dot * Md[:, :3] * (piecewise_derivative(t, s3, resets) - A * s3), 1)
        results["energy_balance"] = energy_balance_certificate(
            t, e, e_dot, Md[:, :3], Kd[:, :3], Kf[:, :3], e_f, reaching_power, resets,
            tol.energy)
    else:
        results["energy_balance"] = _not_applicable("energy_balance", "no target model")

    s_reach = tol.s_reach
    if s_reach == 0.0:
        phi = float(cfg.get("model_reaching", {}).get("boundary_layer", 0.0) or 0.0)
        s_reach = phi if phi > 0.0 else 0.02
    results["reaching"] = reaching_certificate(t, np.linalg.norm(s, axis=1), s_reach,
                                               tol.reach_dwell)
    failed = [name for name in CERTIFICATES if results[name]["status"] == "fail"]
    return {"run": {"scenario": run.get("scenario"), "controller": controller,
                    "status": run.get("status"), "duration": float(t[-1] - t[0])},
            "holds": not failed, "failed": failed,
            "tolerances": {f.name: getattr(tol, f.name) for f in fields(tol)},
            "certificates": results}


def certify_run(run_dir, out: Path | None = None, tolerances: CertifyTolerances | None = None,
                plot: bool = True) -> dict:
    """Certifies ``run_dir``; writes ``certificate.json`` (or ``out``) and ``certificate.png``
    beside it. Returns the certificate dict."""
    run_dir = Path(run_dir)
    log, run = load_run(run_dir)
    t = np.asarray(log["t"], float)
    kinematics = operational_space_kinematics(np.asarray(log["q"], float),
                                              np.asarray(log["v"], float))
    certificate = certify_arrays(log, run, tolerances, kinematics)
    out = Path(out) if out is not None else run_dir / "certificate.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    if plot:
        png = out.with_suffix(".png")
        _plot(png, t, log, run, kinematics, certificate)
        certificate["plot"] = png.name
    certificate["run_dir"] = str(run_dir)
    out.write_text(json.dumps(certificate, indent=2, default=_json_default) + "\n")
    return certificate


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _plot(path: Path, t, log, run, kinematics, certificate) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = certificate["certificates"]
    s = np.asarray(log["s"], float)
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    V = lyapunov_v(s, kinematics[0]) if np.any(np.isfinite(s)) else np.full(len(t), np.nan)
    axes[0].semilogy(t, np.maximum(V, 1e-16), label="V = 1/2 s^T M_O s")
    axes[0].set_title(f"Theorem 2: {results['theorem2']['status']}")
    axes[1].plot(t, np.linalg.norm(s, axis=1), label="||s||")
    s_reach = results["reaching"].get("tolerance")
    if s_reach is not None:
        axes[1].axhline(s_reach, color="k", ls="--", label="s_reach")
    axes[1].set_title(f"reaching: {results['reaching']['status']}")
    Kd = np.asarray(log["Kd"], float)
    axes[2].plot(t, Kd[:, :3], label=["Kd x", "Kd y", "Kd z"])
    axes[2].set_title(f"Remark 6 passivity: {results['passivity']['status']}, "
                      f"energy balance: {results['energy_balance']['status']}")
    axes[3].plot(t, np.asarray(log["Ke_hat"], float), label=["Ke x", "Ke y", "Ke z"])
    K_true = results["theorem1"].get("K_true")
    if K_true is not None:
        axes[3].axhline(K_true, color="k", ls="--", label="K_e (probe)")
    axes[3].set_title(f"Theorem 1 (estimator): {results['theorem1']['status']}")
    axes[3].set_xlabel("t (s)")
    for name, ax in zip(("theorem2", "reaching", "passivity", "theorem1"), axes, strict=True):
        worst = results[name].get("worst_time")
        if worst is not None and results[name]["status"] == "fail":
            ax.axvline(worst, color="r", ls=":", label="worst sample")
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
