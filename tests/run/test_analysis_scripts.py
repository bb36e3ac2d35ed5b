"""Smoke tests of the study scripts in ``analysis/``: each one imports what it uses from the
package and parses its command line (``--help``), in this process (pydrake is imported once);
the scripts without an argument parser run a tiny case. A script that stops matching the
package fails here, not the next time someone runs the study."""

import runpy
import sys
from pathlib import Path

import pytest

ANALYSIS = Path(__file__).resolve().parents[2] / "analysis"
SCRIPTS = sorted(p.name for p in ANALYSIS.glob("*.py"))
#: Scripts without --help: the arguments of a tiny run (expected exit status).
TINY_RUNS = {
    "bench_estimation.py": (["25"], 0),  # 25 calls, 5 simulated steps per phase
    "figures.py": ([], 2),               # no folders given: prints its usage, status 2
}


def _run(monkeypatch, name: str, argv: list[str]) -> int:
    monkeypatch.setattr(sys, "argv", [str(ANALYSIS / name), *argv])
    try:
        runpy.run_path(str(ANALYSIS / name), run_name="__main__")
    except SystemExit as exit_:
        return 0 if exit_.code is None else exit_.code
    return 0


def test_every_script_is_covered():
    assert SCRIPTS, "analysis/ has scripts"
    for name in SCRIPTS:
        text = (ANALYSIS / name).read_text()
        assert name in TINY_RUNS or "argparse" in text, f"{name}: add it to TINY_RUNS"


@pytest.mark.parametrize("name", [n for n in SCRIPTS if n not in TINY_RUNS])
def test_script_help(name, monkeypatch, capsys):
    assert _run(monkeypatch, name, ["--help"]) == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(TINY_RUNS))
def test_script_tiny_run(name, monkeypatch, capsys):
    argv, status = TINY_RUNS[name]
    assert _run(monkeypatch, name, argv) == status
    captured = capsys.readouterr()
    assert captured.out or captured.err
