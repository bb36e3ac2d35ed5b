"""``mfi-drake certify RUN_DIR [--out FILE] [--tolerance NAME=VALUE ...]``."""

from dataclasses import fields
from pathlib import Path

from mfi_drake.errors import ConfigError
from mfi_drake.tools.certify.common import (
    EXIT_FAIL,
    EXIT_NOT_APPLICABLE,
    EXIT_OK,
    CertifyTolerances,
)
from mfi_drake.tools.certify.run import CERTIFICATES, certify_run

__all__ = ["add_subcommand"]


def _parse_tolerances(items: list[str]) -> CertifyTolerances:
    tol = CertifyTolerances()
    names = {f.name for f in fields(tol)}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise ConfigError("--tolerance", f"expected NAME=VALUE with NAME one of "
                                             f"{sorted(names)} (got {item!r})")
        try:
            setattr(tol, name, float(raw))
        except ValueError:
            raise ConfigError(f"--tolerance {name}", f"not a number: {raw!r}") from None
    tol.validate()
    return tol


def _left_out_text(result: dict) -> str:
    """The energy balance's (step, axis) pairs left out by reason, with the reaching energy
    they carry (mJ), or ''."""
    energy = result.get("reaching_energy_not_applicable")
    if not energy:
        return ""
    counts = result["counts"]["not_applicable"]
    parts = [f"{reason} {counts[reason]} steps {1e3 * value:.2f} mJ"
             for reason, value in energy.items() if counts.get(reason)]
    return f"; left out: {', '.join(parts)}" if parts else ""


def _not_applicable_text(certificate: dict) -> str:
    why = []
    if not certificate["applicable"]:
        why.append("no check applies to this run (controller "
                   f"{certificate['run']['controller']})")
    if certificate["not_applicable_by_coverage"]:
        why.append("too few tested samples: "
                   + ", ".join(certificate["not_applicable_by_coverage"]))
    if certificate["not_applicable_by_evidence"]:
        why.append("non-finite samples in the log: "
                   + ", ".join(certificate["not_applicable_by_evidence"]))
    return f"NOT APPLICABLE ({'; '.join(why)})"


def _cmd_certify(args) -> int:
    tolerances = _parse_tolerances(args.tolerance)
    certificate = certify_run(args.run_dir, args.out, tolerances, force=args.force)
    for name in CERTIFICATES:
        result = certificate["certificates"][name]
        margin = result["margin"]
        margin_text = "n/a" if margin is None else f"{margin:.4g} {result['margin_unit']}"
        worst = result["worst_time"]
        worst_text = "" if worst is None else f", worst at t = {worst:.3f} s"
        reason = f" ({result['reason']})" if result.get("reason") else ""
        print(f"{name:15s} {result['status']:15s} margin {margin_text}{worst_text}{reason}"
              f"{_left_out_text(result)}")
    out = args.out or str(Path(args.run_dir) / "certificate.json")
    verdict = certificate["verdict"]
    text = {"pass": "holds", "fail": "FAILS", "not_applicable": _not_applicable_text(certificate)}
    print(f"{text[verdict]}; wrote {out}")
    return {"pass": EXIT_OK, "fail": EXIT_FAIL, "not_applicable": EXIT_NOT_APPLICABLE}[verdict]


def add_subcommand(subparsers) -> None:
    """Registers ``mfi-drake certify RUN_DIR [--out FILE] [--tolerance NAME=VALUE ...]``."""
    parser = subparsers.add_parser(
        "certify", help="check Theorems 1-2 and Remark 6 on a logged run; exit 0 holds, 1 "
                        "fails, 2 bad input (an unreadable or incomplete run folder), 3 not "
                        "applicable (too few tested samples, non-finite samples, or no check "
                        "applies)")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="folder with run.npz and run.json")
    parser.add_argument("--out", default=None,
                        help="certificate JSON to write (default RUN_DIR/certificate.json; "
                             "the plot goes beside it as .png)")
    names = ", ".join(f.name for f in fields(CertifyTolerances))
    parser.add_argument("--tolerance", action="append", default=[], metavar="NAME=VALUE",
                        help=f"override one tolerance ({names}); repeatable")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing certificate (default: refuse, exit 2)")
    parser.set_defaults(func=_cmd_certify)
