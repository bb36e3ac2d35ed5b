"""The README and the docs run, and what they point to exists.

- Every ```python block of the README and of the user's pages (``docs/*.md``) is executed
  (its ``duration = ...`` line replaced by a short duration) in a fresh namespace inside a
  temporary folder; ```python3 blocks (what needs a cluster) are compiled.
- Every ``mfi-drake ...`` line of their ```bash blocks (and CONTRIBUTING's) is parsed by the
  real CLI parser, and the cheap ``mfi-drake config`` is run.
- The README's set-up and test commands are the ones ``.ci/run`` runs, and its version range
  is ``pyproject.toml``'s.
- Every relative link of every page resolves (file and ``#anchor``) and every repository
  path in backticks exists; every ``mfi_drake.`` name in backticks on the user's pages
  imports; and the functions of architecture.md's where-to-change table are defined in the
  files it names.

The documentation cannot rot without a test failing."""

import ast
import importlib
import re
import shlex
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
CONTRIBUTING = REPO / "CONTRIBUTING.md"
ARCHITECTURE = REPO / "docs" / "architecture.md"
#: The user's pages, whose code runs here (docs/design/ holds the components' notes and
#: docs/REPORT.md is written by ``mfi-drake reproduce``; neither has code to run).
PAGES = [README, *sorted((REPO / "docs").glob("*.md"))]
#: Every page whose links and paths must resolve.
ALL_PAGES = [README, CONTRIBUTING, *sorted((REPO / "docs").rglob("*.md"))]
README_MAX_LINES = 300

BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)
FENCE = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)
DURATION = re.compile(r"^duration = [0-9.]+(?=  #|$)", re.MULTILINE)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6}) (.+)$", re.MULTILINE)
CODE_SPAN = re.compile(r"`([^`]+)`")
#: Folders of the repository a page may name a path under, in backticks.
REPO_ROOTS = ("mfi_drake/", "tests/", "analysis/", "docs/", "models/", ".ci/")
#: Simulated time of each page's script in the tests (s): enough to build, initialise and
#: step every system a few hundred times (the physics of c1 on a contact has its own tests).
TEST_DURATION = 0.25


def _name(page: Path) -> str:
    return str(page.relative_to(REPO))


def blocks(page: Path, language: str) -> list[str]:
    return [code for lang, code in BLOCK.findall(page.read_text()) if lang == language]


def _prose(page: Path) -> str:
    """The page without its fenced blocks (a ``#`` in a script is not a heading)."""
    return FENCE.sub("", page.read_text())


PYTHON_BLOCKS = [(page, i, code) for page in PAGES
                 for i, code in enumerate(blocks(page, "python"))]
PYTHON_IDS = [f"{_name(page)}:{i}" for page, i, _ in PYTHON_BLOCKS]


def _block(page: Path, *needles: str) -> str:
    found = [code for p, _, code in PYTHON_BLOCKS
             if p == page and all(n in code for n in needles)]
    assert len(found) == 1, (page, needles)
    return found[0]


# -- the front page ---------------------------------------------------------------------------

def test_readme_is_a_front_page_with_a_contents_list():
    text = README.read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    sections = [title for level, title in HEADING.findall(_prose(README)) if level == "##"]
    assert sections[0] == "Contents"
    contents = text.split("## Contents", 1)[1].split("\n## ", 1)[0]
    listed = re.findall(r"^- \[([^\]]+)\]\(#", contents, re.MULTILINE)
    assert listed == sections[1:], "the contents list names every section, in order"


def test_readme_scripting_snippet_is_short_and_uses_the_public_api():
    import mfi_drake

    (code,) = blocks(README, "python")
    assert len(code.strip().splitlines()) <= 12, "the scripting API in about ten lines"
    tree = ast.parse(code)
    imported = [node for node in ast.walk(tree) if isinstance(node, ast.Import | ast.ImportFrom)]
    assert [alias.name for node in imported for alias in node.names] == ["mfi_drake"]
    used = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name) and node.value.id == "mfi"}
    assert used and used <= set(mfi_drake.__all__), used - set(mfi_drake.__all__)


def test_every_mfi_name_in_the_pages_code_is_public():
    import mfi_drake

    for page, i, code in PYTHON_BLOCKS:
        used = {node.attr for node in ast.walk(ast.parse(code)) if isinstance(
            node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "mfi"}
        assert used <= set(mfi_drake.__all__), (_name(page), i, used - set(mfi_drake.__all__))


def _bash_lines(page: Path) -> list[str]:
    lines = []
    for code in blocks(page, "bash"):
        lines += [line.strip() for line in code.replace("\\\n", " ").splitlines()]
    return lines


def test_readme_set_up_and_test_commands_are_what_ci_runs():
    readme = _bash_lines(README)
    ci = (REPO / ".ci" / "run").read_text()
    assert 'pip install -e ".[test]"' in readme and '-e ".[test]"' in ci
    assert any(line.startswith("python3 -m venv ") for line in readme) and " -m venv " in ci
    tests = [line for line in readme if " -m pytest" in line]
    assert tests == ["python -m pytest -q -n 2"]
    ci_full = re.findall(r'^"\$newest" -m pytest(.*)$', ci, re.MULTILINE)
    assert ci_full == [tests[0].split(" -m pytest", 1)[1]], "the newest end runs the README's"


def test_readme_version_range_is_pyproject_s():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    drake = next(d for d in project["dependencies"] if re.match(r"drake\b", d))
    text = README.read_text()
    assert f"`{drake}`" in text
    oldest = project["requires-python"].removeprefix(">=")
    assert f"Python {oldest}," in text


# -- the code runs ----------------------------------------------------------------------------

def test_pages_have_their_python_scripts():
    assert len(blocks(README, "python")) == 1
    scripting = REPO / "docs" / "scripting.md"
    assert len(blocks(scripting, "python")) >= 4, "by hand, own surface, own estimator, Meshcat"
    for page, i, code in PYTHON_BLOCKS:
        assert len(DURATION.findall(code)) == 1, (
            f"each script ({_name(page)} block {i}) sets its simulated time on one "
            f"`duration = ...` line, which the test shortens:\n{code[:300]}")


def test_unrunnable_python_blocks_compile():
    """Python the tests cannot run here (the SLURM example needs a SLURM cluster and the
    ``cluster`` extra): fenced ``python3``, and at least compiled."""
    unrunnable = [(page, code) for page in PAGES for code in blocks(page, "python3")]
    assert unrunnable, "the SLURM example"
    for page, code in unrunnable:
        compile(code, _name(page), "exec")


def _run_block(page: Path, code: str, label: str) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    code = DURATION.sub(f"duration = {TEST_DURATION}", code)
    namespace = {"__name__": "__docs__"}
    exec(compile(code, f"{_name(page)} {label}", "exec"), namespace)
    return namespace


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(PYTHON_BLOCKS)), ids=PYTHON_IDS)
def test_python_block_runs(index, tmp_path, monkeypatch, capsys):
    page, i, code = PYTHON_BLOCKS[index]
    monkeypatch.chdir(tmp_path)
    namespace = _run_block(page, code, f"python block {i}")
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


@pytest.mark.slow
def test_by_hand_diagram_is_the_run_simulation_path(tmp_path, monkeypatch):
    """The c1-by-hand script and ``run_simulation`` build the same controller through the same
    functions: with the same seed the measured force is the same, bit for bit."""
    import numpy as np

    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.simulation import run_simulation

    monkeypatch.chdir(tmp_path)
    page = REPO / "docs" / "scripting.md"
    code = _block(page, "RandomGenerator(0)", "MakeUnifiedController(")
    by_hand = _run_block(page, code, "c1 by hand")["log"].data().T
    log, run = run_simulation(load_run_config("case1", controller="c1", seed=0,
                                              duration=TEST_DURATION))
    assert by_hand.shape == log["F_ext"].shape
    assert np.array_equal(by_hand, log["F_ext"])


def _cli_lines() -> list[tuple[str, list[str]]]:
    lines = []
    for page in [*PAGES, CONTRIBUTING]:
        for line in _bash_lines(page):
            if line.startswith("mfi-drake "):
                argv = shlex.split(line, comments=True)[1:]
                argv = argv[:-1] if argv and argv[-1] == "&" else argv  # in the background
                lines.append((_name(page), argv))
    return lines


def test_cli_lines_parse():
    from mfi_drake.run.cli import build_parser

    lines = _cli_lines()
    assert {page for page, _ in lines} >= {"README.md", "docs/usage.md", "docs/hardware.md"}
    parser = build_parser()
    for _, argv in lines:
        args = parser.parse_args(argv)  # exits with status 2 on an unknown option
        assert callable(args.func)


def test_config_command_runs(capsys):
    from mfi_drake.run.cli import main

    assert main(["config", "--scenario", "case1"]) == 0
    assert "controller: c1" in capsys.readouterr().out


# -- what the pages point to exists -----------------------------------------------------------

def _slug(title: str) -> str:
    """GitHub's anchor of a heading."""
    title = re.sub(r"[^\w\- ]", "", title.strip().lower())
    return title.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    for _, title in HEADING.findall(_prose(page)):
        slug = _slug(title)
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


@pytest.mark.parametrize("page", ALL_PAGES, ids=_name)
def test_relative_links_resolve(page):
    broken = []
    for target in LINK.findall(_prose(page)):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(target)
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            broken.append(target)
    assert not broken, broken


def _spans(page: Path) -> list[str]:
    return [" ".join(span.split()) for span in CODE_SPAN.findall(_prose(page))]


@pytest.mark.parametrize("page", ALL_PAGES, ids=_name)
def test_named_repository_paths_exist(page):
    missing = []
    for span in _spans(page):
        for token in span.split():
            token = token.strip("(),;:'\"").split("::")[0]
            if token.startswith(REPO_ROOTS) and not any(c in token for c in "<*{|$"):
                if not (REPO / token).exists():
                    missing.append(token)
    assert not missing, missing


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for split in range(len(parts), 0, -1):
        try:
            value = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        for name in parts[split:]:
            if not hasattr(value, name):
                return False
            value = getattr(value, name)
        return True
    return False


@pytest.mark.parametrize("page", [*PAGES, CONTRIBUTING], ids=_name)
def test_named_modules_and_functions_exist(page):
    names = {token for span in _spans(page) for token in span.split()
             if re.fullmatch(r"mfi_drake(\.\w+)+", token)}
    missing = sorted(name for name in names if not _resolves(name))
    assert not missing, missing


def test_where_to_change_table_names_functions_of_the_files_it_names():
    """Each row's last cell is ``file.py``: ``name``, ``name``; ``file.py``: ... Every name
    must be a function, class or assignment at the top level of the file before it."""
    text = ARCHITECTURE.read_text()
    table = text.split("## Where to change what", 1)[1]
    rows = [line for line in table.splitlines() if line.startswith("| (") or
            line.startswith("| Theorem") or line.startswith("| Remark")]
    for equation in ("(10)-(13)", "(14)", "(15)", "(16)", "(17)", "(19)", "(20)", "(23)", "(25)",
                     "(26)", "(27)", "(30)", "Theorem 1", "Theorem 2", "Remark 6"):
        assert any(equation in row.split("|")[1] for row in rows), equation
    missing = []
    for row in rows:
        current = None
        for span in CODE_SPAN.findall(row.split("|")[3]):
            if span.endswith(".py"):
                current = REPO / span
                assert current.is_file(), span
                source = current.read_text()
            elif current is not None and re.fullmatch(r"\w+", span):
                if not re.search(rf"^(def |class ){span}\b|^{span} = ", source, re.MULTILINE):
                    missing.append(f"{current.relative_to(REPO)}: {span}")
    assert not missing, missing
