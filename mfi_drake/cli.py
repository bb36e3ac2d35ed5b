"""The ``mfi-drake`` command line.

Every invalid argument or config is rejected before anything runs: one line on stderr naming
the field and the rule, exit status 2, no traceback, and an existing output folder is left
untouched.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from mfi_drake.errors import ConfigError

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2

#: Modules that each add one subcommand: ``add_subcommand(subparsers)`` registers a parser
#: whose ``func(args) -> int`` raises ConfigError on bad input (turned into exit status 2).
SUBCOMMAND_MODULES: list[str] = ["mfi_drake.reproduce", "mfi_drake.bench", "mfi_drake.certify",
                                   "mfi_drake.tools.sweep.cli"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, no usage dump
        sys.stderr.write(f"mfi-drake: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="case1, case2 or incline")
    parser.add_argument("--config", help="YAML file layered over the scenario's defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field, e.g. --set estimator.mu1=0.999 (repeatable)")


def _require_new_dir(path: Path, option: str = "--out") -> None:
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ConfigError(option, f"{path} exists and is not empty; results are never "
                                  "overwritten: choose a new directory")


def _progress_bar(prefix: str):
    interactive = sys.stderr.isatty()

    def report(t: float, duration: float) -> None:
        width = 30
        done = int(width * min(t / duration, 1.0)) if duration > 0 else width
        line = f"\r{prefix} [{'#' * done}{'.' * (width - done)}] {t:6.2f}/{duration:.2f} s"
        if interactive or t >= duration:
            sys.stderr.write(line + ("\n" if t >= duration else ""))
            sys.stderr.flush()
    return report


def _cmd_config(args) -> int:
    from mfi_drake.config import dump_run_config, load_run_config

    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller)
    sys.stdout.write(dump_run_config(config))
    return EXIT_OK


def _cmd_simulate(args) -> int:
    from mfi_drake.config import load_run_config

    out = Path(args.out)
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration", f"must be > 0 (got {args.duration:g})")
    if args.seed is not None and args.seed < 0:
        raise ConfigError("--seed", f"must be >= 0 (got {args.seed})")
    _require_new_dir(out)
    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller,
                             seed=args.seed, duration=args.duration)
    from mfi_drake.simulation import run_simulation

    meshcat = None
    if args.meshcat_html:
        from pydrake.geometry import Meshcat
        meshcat = Meshcat()
    progress = _progress_bar(f"{args.scenario}/{args.controller}")
    _, run = run_simulation(config, out, progress=progress,
                            meshcat=meshcat)
    print(f"{run['status']}: {run['simulated_time']:.3f} s simulated in "
          f"{run['wall_time']:.1f} s wall; wrote {out}/run.npz and {out}/run.json")
    if run["status"] != "completed":
        print(f"error: {run['error']}", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


def _cmd_diagram(args) -> int:
    from mfi_drake.config import load_run_config

    if args.depth is not None and args.depth < 1:
        raise ConfigError("--depth", f"must be >= 1 (got {args.depth})")
    out = Path(args.out)
    if out.suffix.lower() != ".svg":
        raise ConfigError("--out", f"must name an .svg file (got {out})")
    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller)
    from mfi_drake.simulation import build_run_diagram
    from mfi_drake.visualize import RenderError, diagram_dot, render_svg

    handles = build_run_diagram(config)
    try:
        render_svg(diagram_dot(handles.diagram, args.depth), out)
    except RenderError as error:
        sys.stderr.write(f"mfi-drake: cannot render the diagram: {error}\n")
        return EXIT_FAIL
    print(f"wrote {out}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mfi-drake", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    simulate = sub.add_parser("simulate", help="run one scenario with one controller")
    _add_run_arguments(simulate)
    simulate.add_argument("--controller", required=True, help="pd, c1, c2, ...")
    simulate.add_argument("--out", required=True, help="new folder for run.npz and run.json")
    simulate.add_argument("--duration", type=float, help="simulated time, s")
    simulate.add_argument("--seed", type=int, help="seed of every random draw")
    simulate.add_argument("--meshcat-html", action="store_true",
                          help="also save a self-contained Meshcat HTML replay in --out")
    simulate.set_defaults(func=_cmd_simulate)

    diagram = sub.add_parser("diagram", help="render the whole control diagram as SVG")
    _add_run_arguments(diagram)
    diagram.add_argument("--controller", required=True)
    diagram.add_argument("--out", required=True, help="the .svg file to write")
    diagram.add_argument("--depth", type=int, default=None,
                         help="how many levels of subdiagrams to expand (default: all)")
    diagram.set_defaults(func=_cmd_diagram)

    config = sub.add_parser("config", help="print the full effective config as YAML")
    _add_run_arguments(config)
    config.add_argument("--controller", default=None)
    config.set_defaults(func=_cmd_config)
    for module_name in SUBCOMMAND_MODULES:
        importlib.import_module(module_name).add_subcommand(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as error:
        sys.stderr.write(f"mfi-drake: invalid input: {error}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
