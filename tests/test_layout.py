"""The package's architecture, checked: the controller is never told where the surface is,
and the shipped model files are the repository's."""

import ast
from pathlib import Path

import mfi_drake

PACKAGE = Path(mfi_drake.__file__).resolve().parent
REPO = PACKAGE.parent


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_control_imports_neither_station_nor_scenarios():
    """The paper's premise (an unknown environment): nothing in ``control/`` may import the
    simulated station, the scenarios or the run layer (which knows both)."""
    forbidden = ("mfi_drake.station", "mfi_drake.scenarios", "mfi_drake.run", "mfi_drake.tools")
    offenders = []
    for path in sorted((PACKAGE / "control").rglob("*.py")):
        for name in _imported_modules(path):
            if name.startswith(forbidden):
                offenders.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert not offenders, offenders


def test_every_subpackage_is_a_package():
    for folder in PACKAGE.rglob("*"):
        if folder.is_dir() and folder.name not in ("__pycache__", "models") and any(
                folder.glob("*.py")):
            assert (folder / "__init__.py").is_file(), folder


def test_shipped_models_equal_the_repository_models():
    """``models/`` is the home of the model files and their generator; the package ships the
    same bytes (``models/generate_panda.py`` writes both)."""
    shipped = sorted((PACKAGE / "robot" / "models").glob("*.urdf"))
    assert [p.name for p in shipped] == ["panda_G.urdf", "panda_RL.urdf"]
    source = REPO / "models"
    if not source.is_dir():  # an installed wheel: no repository beside it
        return
    for path in shipped:
        assert path.read_bytes() == (source / path.name).read_bytes(), path.name
