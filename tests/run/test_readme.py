"""The README's code runs: every ```python block is executed (its ``duration = ...`` line
replaced by a short duration) in a fresh namespace inside a temporary folder, and every
``mfi-drake ...`` line of its ```bash blocks is parsed by the real CLI parser (the cheap
``mfi-drake config`` is also run). The documentation cannot rot without a test failing."""

import re
import shlex
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)
DURATION = re.compile(r"^duration = [0-9.]+(?=  #|$)", re.MULTILINE)
#: Simulated time of each README script in the tests (s): enough to build, initialise and
#: step every system a few hundred times (the physics of c1 on a contact has its own tests).
TEST_DURATION = 0.25


def blocks(language: str) -> list[str]:
    return [code for lang, code in BLOCK.findall(README.read_text()) if lang == language]


PYTHON_BLOCKS = blocks("python")
#: Python the tests cannot run here (the SLURM example needs a SLURM cluster and the
#: ``cluster`` extra): fenced ``python3`` in the README, and at least compiled.
UNRUNNABLE_BLOCKS = blocks("python3")


def test_readme_unrunnable_python_blocks_compile():
    assert UNRUNNABLE_BLOCKS, "the SLURM example"
    for code in UNRUNNABLE_BLOCKS:
        compile(code, "README.md", "exec")


def test_readme_has_the_python_scripts():
    text = README.read_text()
    assert "## Use it from Python" in text
    assert len(PYTHON_BLOCKS) >= 4, "c1 by hand, own surface, own estimator, Meshcat"
    for code in PYTHON_BLOCKS:
        assert len(DURATION.findall(code)) == 1, (
            "each README script sets its simulated time on one `duration = ...` line, which "
            f"the test shortens:\n{code[:300]}")


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(PYTHON_BLOCKS)))
def test_readme_python_block_runs(index, tmp_path, monkeypatch, capsys):
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    code = DURATION.sub(f"duration = {TEST_DURATION}", PYTHON_BLOCKS[index])
    namespace = {"__name__": "__readme__"}
    exec(compile(code, f"README.md python block {index}", "exec"), namespace)
    printed = capsys.readouterr().out
    if "run_simulation(" in code:  # the run finished and wrote its folder
        run = namespace["run"]
        assert run["status"] == "completed", run["error"]
        assert run["simulated_time"] == pytest.approx(TEST_DURATION, abs=1e-9)
        assert any(tmp_path.glob("runs/*/run.npz"))
        assert "completed" in printed
    if "savefig(" in code:
        assert list(tmp_path.glob("*.png"))
    if "Simulator(diagram)" in code:
        assert namespace["context"].get_time() == pytest.approx(TEST_DURATION)


def _cli_lines() -> list[list[str]]:
    lines = []
    for code in blocks("bash"):
        code = code.replace("\\\n", " ")  # a command continued over lines is one command
        for line in code.splitlines():
            line = line.strip()
            if line.startswith("mfi-drake "):
                argv = shlex.split(line, comments=True)[1:]
                lines.append(argv[:-1] if argv and argv[-1] == "&" else argv)  # background
    return lines


def test_readme_cli_lines_parse():
    from mfi_drake.run.cli import build_parser

    lines = _cli_lines()
    assert lines, "the README shows mfi-drake commands"
    parser = build_parser()
    for argv in lines:
        args = parser.parse_args(argv)  # exits with status 2 on an unknown option
        assert callable(args.func)


def test_readme_config_command_runs(capsys):
    from mfi_drake.run.cli import main

    assert main(["config", "--scenario", "case1"]) == 0
    assert "controller: c1" in capsys.readouterr().out


@pytest.mark.slow
def test_readme_by_hand_diagram_is_the_run_simulation_path(tmp_path, monkeypatch):
    """The README's c1-by-hand script and ``run_simulation`` build the same controller through
    the same functions: with the same seed the measured force is the same, bit for bit."""
    import matplotlib
    import numpy as np

    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.simulation import run_simulation

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    code = DURATION.sub(f"duration = {TEST_DURATION}", PYTHON_BLOCKS[0])
    assert "RandomGenerator(0)" in code and "MakeUnifiedController(" in code
    namespace = {"__name__": "__readme__"}
    exec(compile(code, "README.md python block 0", "exec"), namespace)
    by_hand = namespace["log"].data().T
    log, run = run_simulation(load_run_config("case1", controller="c1", seed=0,
                                              duration=TEST_DURATION))
    assert by_hand.shape == log["F_ext"].shape
    assert np.array_equal(by_hand, log["F_ext"])
