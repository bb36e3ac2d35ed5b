"""The package's architecture, checked: imports point one way between the subpackages (the
controller is never told where the surface is), no private name crosses a subpackage, and the
shipped model files are the repository's."""

import ast
from pathlib import Path

import mfi_drake

PACKAGE = Path(mfi_drake.__file__).resolve().parent
REPO = PACKAGE.parent

#: The layer of each subpackage: tools -> run -> (baselines, scenarios) -> (control, station)
#: -> robot, with hardware beside tools. A module imports from its own subpackage, from lower
#: layers and from the package's root modules (errors, _jit, _packed), never from its layer
#: or above: in particular control/ knows neither the station nor the scenarios (the paper's
#: premise, an unknown environment).
LAYERS = {"tools": 4, "hardware": 4, "run": 3, "baselines": 2, "scenarios": 2, "control": 1,
          "station": 1, "robot": 0}


def _imports(path: Path):
    """(imported module, imported names) of every import of mfi_drake in a source file,
    relative imports resolved."""
    package = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else ()
            module = ".".join([*base, *([node.module] if node.module else [])])
            yield module, tuple(alias.name for alias in node.names)


def _subpackage(module: str) -> str | None:
    """The subpackage of a dotted module of mfi_drake (None for a root module)."""
    parts = module.split(".")
    if parts[0] != "mfi_drake" or len(parts) < 2 or parts[1] not in LAYERS:
        return None
    return parts[1]


def _sources():
    for path in sorted(PACKAGE.rglob("*.py")):
        owner = _subpackage(".".join(path.relative_to(PACKAGE.parent).parts))
        if owner is not None:
            yield path, owner


def test_every_subpackage_has_a_layer():
    folders = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert folders == set(LAYERS)


def test_imports_point_down_the_layers():
    offenders = []
    for path, owner in _sources():
        for module, _ in _imports(path):
            target = _subpackage(module)
            if target is not None and target != owner and LAYERS[target] >= LAYERS[owner]:
                offenders.append(f"{path.relative_to(PACKAGE)} ({owner}) imports {module}")
    assert not offenders, offenders


def test_no_private_name_crosses_a_subpackage():
    """``from mfi_drake.run.cli import _progress_bar`` in hardware/ is an offence, and so is a
    private module of another subpackage; the root's ``_jit`` and ``_packed`` serve all."""
    offenders = []
    for path, owner in _sources():
        for module, names in _imports(path):
            target = _subpackage(module)
            if target is None or target == owner:
                continue
            private = [part for part in module.split(".")[2:] if part.startswith("_")]
            private += [name for name in names if name.startswith("_")]
            if private:
                offenders.append(f"{path.relative_to(PACKAGE)} imports {private} of {module}")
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
