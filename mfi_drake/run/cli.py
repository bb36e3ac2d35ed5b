"""The ``mfi-drake`` command line.

Every invalid argument or config is rejected before anything runs: one line on stderr naming
the field and the rule, exit status 2, no traceback, and an existing output folder is left
untouched.

Exit status of ``simulate``: 0 completed, 1 failed, 2 invalid input (nothing simulated),
3 unsafe (the safety monitor found the run outside what a Panda can do; the reasons are in
run.json's ``safety``), 130 / 143 interrupted by SIGINT / SIGTERM (the partial log is written,
status ``interrupted``; retry into the same folder with ``--force``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mfi_drake.errors import EXIT_FAIL, EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, ConfigError

#: Modules that each add one subcommand: ``add_subcommand(subparsers)`` registers a parser
#: whose ``func(args) -> int`` raises ConfigError on bad input (turned into exit status 2).
SUBCOMMAND_MODULES: list[str] = [
    "mfi_drake.tools.reproduce.report", "mfi_drake.tools.bench.closed_loop",
    "mfi_drake.tools.certify", "mfi_drake.hardware.cli", "mfi_drake.run.summary",
    "mfi_drake.tools.sweep.cli"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, no usage dump
        sys.stderr.write(f"mfi-drake: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="case1, case2, incline or kelvin_voigt")
    parser.add_argument("--config", help="YAML file layered over the scenario's defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field, e.g. --set estimator.mu1=0.999 (repeatable)")


def progress_bar(prefix: str):
    """``report(t, duration)``: a progress bar on stderr (redrawn on a terminal, else written
    once at the end)."""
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
    from mfi_drake.run.config import dump_run_config, load_run_config

    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller)
    sys.stdout.write(dump_run_config(config))
    return EXIT_OK


def _cmd_simulate(args) -> int:
    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.output import RunFolder, StopRequest, check_output_path
    from mfi_drake.run.preflight import probe_environment

    out = check_output_path(args.out, "--out")
    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller,
                             seed=args.seed, duration=args.duration)
    probe_environment(config)  # a probe that cannot measure is refused before any folder
    from mfi_drake.run.simulation import run_simulation
    from mfi_drake.run.summary import summary_text

    with StopRequest() as stop, RunFolder.claim(out, "--out", force=args.force) as folder:
        if folder.replaced:
            print(f"--force: replacing the {folder.replaced} run in {out}", file=sys.stderr)
        meshcat = None
        if args.meshcat_html:
            from pydrake.geometry import Meshcat
            meshcat = Meshcat()
        progress = progress_bar(f"{args.scenario}/{args.controller}")
        _, run = run_simulation(config, folder, progress=progress, meshcat=meshcat, stop=stop,
                                stop_on_unsafe=args.stop_on_unsafe)
    print(f"{run['status']}: {run['simulated_time']:.3f} s simulated in "
          f"{run['wall_time']:.1f} s wall; wrote {out}/run.npz, {out}/run.json"
          + (f" and {out}/summary.png" if run.get("summary") else ""))
    if run["status"] == "interrupted":
        print(f"interrupted: {run['error']}; retry with --force --out {out}", file=sys.stderr)
        return stop.exit_code
    if run["status"] == "failed":
        print(f"error: {run['error']}", file=sys.stderr)
        return EXIT_FAIL
    if run["status"] == "unsafe":
        print(summary_text(run), file=sys.stderr)
        return EXIT_UNSAFE
    return EXIT_OK


def _cmd_diagram(args) -> int:
    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.output import check_output_file, write_text_atomic

    if args.depth is not None and args.depth < 1:
        raise ConfigError("--depth", f"must be >= 1 (got {args.depth})")
    out = check_output_file(args.out, ".svg", args.force)
    config = load_run_config(args.scenario, args.config, args.set, controller=args.controller)
    from mfi_drake.run.simulation import build_run_diagram
    from mfi_drake.run.visualize import RenderError, diagram_dot, svg_text

    handles = build_run_diagram(config)
    try:
        svg = svg_text(diagram_dot(handles.diagram, args.depth))
    except RenderError as error:
        sys.stderr.write(f"mfi-drake: cannot render the diagram: {error}\n")
        return EXIT_FAIL
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, svg, exclusive=not args.force)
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
    simulate.add_argument("--force", action="store_true",
                          help="retry into a folder left by a run that did not finish "
                               "(interrupted, failed or killed); a finished one is never "
                               "replaced")
    simulate.add_argument("--stop-on-unsafe", action="store_true",
                          help="end the run at the first safety violation (exit status 3)")
    simulate.set_defaults(func=_cmd_simulate)

    diagram = sub.add_parser("diagram", help="render the whole control diagram as SVG")
    _add_run_arguments(diagram)
    diagram.add_argument("--controller", required=True)
    diagram.add_argument("--out", required=True, help="the .svg file to write")
    diagram.add_argument("--force", action="store_true", help="replace an existing --out")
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
