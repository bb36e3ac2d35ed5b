"""Certificates of a whole logged run: :func:`certify_run` (``mfi-drake certify RUN_DIR``)."""

import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from mfi_drake.errors import ConfigError
from mfi_drake.run.evidence import load_run_folder, logged, nonfinite_counts, require_keys
from mfi_drake.tools.certify.common import CertifyTolerances, not_applicable
from mfi_drake.tools.certify.plot import plot_certificate
from mfi_drake.tools.certify.reaching import reaching_on_run
from mfi_drake.tools.certify.remark6 import remark6_on_run
from mfi_drake.tools.certify.theorem1 import estimator_on_run
from mfi_drake.tools.certify.theorem2 import operational_space_kinematics, theorem2_on_run

__all__ = ["CERTIFICATES", "NEEDS", "REQUIRED_ARRAYS", "certify_arrays", "certify_run",
           "load_run"]

CERTIFICATES = ("theorem2", "theorem1", "least_squares", "passivity", "energy_balance",
                "reaching")


#: The log arrays certify reads (the log contract); a missing one is exit 2.
REQUIRED_ARRAYS = ("t", "q", "v", "tau", "x", "x_r", "F_ext", "F_r", "Ke_hat", "De_hat",
                   "xe_hat", "in_contact", "s", "Md", "Dd", "Kd", "Kf")

#: Per check, the logged signals it reads: a NaN or infinite row in one that is logged (not
#: NaN throughout, see :func:`mfi_drake.run.evidence.logged`) is bad evidence for it. The
#: truth (``Ke_true``, ``De_true``) is NaN off contact by design: theorem1 uses its finite rows.
NEEDS = {
    "theorem2": ("t", "q", "v", "s", "tau", "in_contact"),
    "theorem1": ("t", "x", "q", "v", "F_ext", "Ke_hat", "in_contact"),
    "least_squares": ("t", "x", "q", "v", "F_ext", "Ke_hat", "in_contact"),
    "passivity": ("t", "Md", "Dd", "Kd"),
    "energy_balance": ("t", "x", "x_r", "q", "v", "s", "F_ext", "F_r", "Md", "Dd", "Kd", "Kf"),
    "reaching": ("t", "s"),
}

_MODEL_REACHING_KEYS = ("tau_max", "tau_rate_max", "period", "boundary_layer", "epsilon",
                        "robust_axis_scale", "K_s", "controller_model")


def _controller(run: dict) -> str | None:
    return run.get("controller", run.get("config", {}).get("controller"))


def _required_keys(log: dict, run: dict) -> list[str]:
    """The dotted run.json keys the checks that apply to this log read."""
    controller = _controller(run)
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5
    keys = []
    theorem2 = logged(log, "s") and controller in ("c1", "c2")
    energy = logged(log, "Md") and logged(log, "x_r")
    if theorem2:
        keys += [f"config.model_reaching.{name}" for name in _MODEL_REACHING_KEYS]
    if controller == "c1" and (theorem2 or energy):
        keys.append("config.replanner.period")
    if energy:
        keys.append("config.compensator.A")
    if logged(log, "Ke_hat") and np.any(contact):
        keys += ["config.estimator", "environment.effective_stiffness",
                 "environment.surface_point",
                 "config.scenario.station.surface.hunt_crossley_dissipation"]
    return keys


def load_run(run_dir) -> tuple[dict, dict]:
    """(log arrays, run.json) of a run folder, read by
    :func:`mfi_drake.run.evidence.load_run_folder`: a missing, unreadable or truncated file, a
    missing array of the contract or a missing run.json key a check needs is a ConfigError
    naming the file and the key (exit 2)."""
    run_dir = Path(run_dir)
    log, run = load_run_folder(run_dir, REQUIRED_ARRAYS, ("config", "environment"))
    if len(log["t"]) < 2:
        raise ConfigError(f"{run_dir / 'run.npz'}:t", "fewer than two samples")
    require_keys(run, _required_keys(log, run), run_dir / "run.json")
    return log, run


def _judge_evidence(name: str, result: dict, log: dict) -> dict:
    """Bad evidence is never a pass: with NaN or infinite rows in a logged signal the check
    needs (:data:`NEEDS`), the rows are counted per signal (``counts.non_finite_log``) and a
    pass becomes *not applicable* (``bad_evidence``); a failure stays a failure (it failed on
    the finite samples)."""
    present = [k for k in NEEDS[name] if k in log and logged(log, k)]
    bad = {k: n for k, n in nonfinite_counts(log, present).items() if n}
    if not bad:
        return result
    result.setdefault("counts", {})["non_finite_log"] = bad
    text = ", ".join(f"{k} {n}" for k, n in bad.items())
    note = f"non-finite samples in the log ({text} of {len(log['t'])} rows)"
    if result["status"] == "fail":
        result["reason"] = note + (f"; {result['reason']}" if result.get("reason") else "")
        return result
    result.update(status="not_applicable", holds=None, bad_evidence=True, reason=note)
    return result


def _verdict(results: dict) -> dict:
    """The run's verdict from its certificates: ``fail`` if one fails, else
    ``not_applicable`` if a theorem lacked coverage, a check had bad evidence or none applies,
    else ``pass``."""
    failed = [name for name in CERTIFICATES if results[name]["status"] == "fail"]
    uncovered = [name for name in CERTIFICATES
                 if results[name].get("insufficient_coverage") and name not in failed]
    bad_evidence = [name for name in CERTIFICATES if results[name].get("bad_evidence")]
    applicable = [name for name in CERTIFICATES
                  if results[name]["status"] != "not_applicable"]
    verdict = "fail" if failed else (
        "not_applicable" if uncovered or bad_evidence or not applicable else "pass")
    return {"verdict": verdict,
            "holds": True if verdict == "pass" else (False if failed else None),
            "failed": failed, "not_applicable_by_coverage": uncovered,
            "not_applicable_by_evidence": bad_evidence, "applicable": applicable}


def certify_arrays(log: dict, run: dict, tolerances: CertifyTolerances | None = None,
                   kinematics=None) -> dict:
    """All certificates of one run (log arrays + run.json dict) and the run's verdict."""
    tol = tolerances if tolerances is not None else CertifyTolerances()
    tol.validate()
    cfg = run["config"]
    t = np.asarray(log["t"], float)
    s = np.asarray(log["s"], float)
    if kinematics is None:
        kinematics = operational_space_kinematics(np.asarray(log["q"], float),
                                                  np.asarray(log["v"], float))
    x_dot = kinematics[1]
    controller = _controller(run)
    contact = np.nan_to_num(np.asarray(log["in_contact"], float)) > 0.5
    results, series = {}, {}
    if logged(log, "s") and controller in ("c1", "c2"):
        results["theorem2"], series["theorem2"] = theorem2_on_run(t, log, run, kinematics,
                                                                  controller, tol)
    else:
        results["theorem2"] = not_applicable("theorem2", "no switching function s")
    results.update(estimator_on_run(log, run, x_dot, contact, tol.theorem1))
    results["passivity"], results["energy_balance"] = remark6_on_run(
        t, log, cfg, x_dot, controller, tol, series.get("theorem2", {}).get("reasons"))
    results["reaching"] = reaching_on_run(t, s, cfg, series.get("theorem2", {}).get("phi"),
                                          tol)
    for name in CERTIFICATES:
        results[name] = _judge_evidence(name, results[name], log)
    return {"run": {"scenario": run.get("scenario"), "controller": controller,
                    "status": run.get("status"), "duration": float(t[-1] - t[0])},
            **_verdict(results),
            "non_finite_log": nonfinite_counts(
                log, [k for k in REQUIRED_ARRAYS if logged(log, k)]),
            "tolerances": {f.name: getattr(tol, f.name) for f in fields(tol)},
            "certificates": results, "_series": series}


def certify_run(run_dir, out: Path | None = None, tolerances: CertifyTolerances | None = None,
                plot: bool = True, force: bool = False) -> dict:
    """Certifies ``run_dir``; writes ``certificate.json`` (or ``out``) and ``certificate.png``
    beside it, refusing to replace an existing certificate unless ``force``. Returns the
    certificate dict."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "certificate.json"
    if not force and (out.exists() or (plot and out.with_suffix(".png").exists())):
        raise ConfigError("--out", f"{out} (or its .png) exists: not overwritten without "
                                   "--force")
    log, run = load_run(run_dir)
    t = np.asarray(log["t"], float)
    kinematics = operational_space_kinematics(np.asarray(log["q"], float),
                                              np.asarray(log["v"], float))
    try:
        certificate = certify_arrays(log, run, tolerances, kinematics)
    except KeyError as error:  # a key the pre-check does not know of (a run of another version)
        raise ConfigError(f"{run_dir / 'run.json'}:{error.args[0]}", "key missing") from None
    series = certificate.pop("_series")
    out.parent.mkdir(parents=True, exist_ok=True)
    if plot:
        png = out.with_suffix(".png")
        plot_certificate(png, t, log, certificate, series)
        certificate["plot"] = png.name
    certificate["run_dir"] = str(run_dir)
    out.write_text(json.dumps(certificate, indent=2, default=_json_default) + "\n")
    return certificate


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")
