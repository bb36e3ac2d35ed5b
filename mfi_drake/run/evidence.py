"""Reading a run folder as evidence: every problem is one line naming the file and the key.

:func:`load_run_folder` reads and checks ``run.npz`` (every array decompressed, so a truncated
member is found here) and ``run.json``, raising :class:`mfi_drake.errors.ConfigError` (exit
status 2 in the CLI); :func:`nonfinite_counts`, :func:`finite_rows` and :func:`logged` tell a
check how much of a signal it can use.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mfi_drake.errors import ConfigError
from mfi_drake.run.logs import LOG_SIGNALS

#: Width of each array of run.npz: the contract's, and the truth series a run adds.
WIDTHS = {"t": 1, **LOG_SIGNALS, "Ke_true": 3, "De_true": 3}


def _read_npz(path: Path, required: Iterable[str]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ConfigError(str(path), "missing: not a run folder, or the run never wrote its log")
    try:
        with np.load(path, allow_pickle=False) as data:
            log = {name: np.asarray(data[name]) for name in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as error:
        raise ConfigError(str(path), f"unreadable or truncated ({type(error).__name__}: "
                                     f"{' '.join(str(error).split())[:120]})") from None
    n = None
    for name in required:
        if name not in log:
            raise ConfigError(f"{path}:{name}", "array missing from the log")
        array = log[name]
        width = WIDTHS.get(name)
        n = len(array) if n is None else n
        rows_ok = array.ndim >= 1 and len(array) == n
        width_ok = width is None or (array.ndim == 1 and width == 1) or (
            array.ndim == 2 and array.shape[1] == width)
        if not (rows_ok and width_ok):
            raise ConfigError(f"{path}:{name}", f"has shape {array.shape}; expected ({n}"
                                                f"{'' if width == 1 else f', {width}'})")
    return log


def _read_json(path: Path, required: Iterable[str]) -> dict:
    if not path.is_file():
        raise ConfigError(str(path), "missing: not a run folder, or the run never finished it")
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise ConfigError(str(path), f"unreadable or truncated ({type(error).__name__}: "
                                     f"{' '.join(str(error).split())[:120]})") from None
    if not isinstance(run, dict):
        raise ConfigError(str(path), "must hold a JSON object")
    require_keys(run, required, path)
    return run


def require_keys(run: dict, keys: Iterable[str], path: Path | str = "run.json") -> None:
    """ConfigError ``<path>:<key>: key missing`` for the first dotted key ``run`` lacks."""
    for key in keys:
        node = run
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"{path}:{key}", "key missing")
            node = node[part]


def load_run_folder(path: Path | str, required_arrays: Iterable[str] = ("t",),
                    required_keys: Iterable[str] = ("status",)) -> tuple[dict, dict]:
    """(log arrays, run.json) of a run folder, checked; ConfigError naming file and key."""
    folder = Path(path)
    if not folder.is_dir():
        raise ConfigError(str(folder), "is not a run folder (not a directory)")
    required_arrays = list(required_arrays)
    if "t" not in required_arrays:
        required_arrays.insert(0, "t")
    log = _read_npz(folder / "run.npz", required_arrays)
    run = _read_json(folder / "run.json", required_keys)
    return log, run


def nonfinite_counts(log: dict, names: Iterable[str]) -> dict[str, int]:
    """Per signal, the number of samples (rows) holding a NaN or an infinity."""
    out = {}
    for name in names:
        array = np.asarray(log[name], float)
        rows = array.reshape(len(array), -1)
        out[name] = int(np.count_nonzero(~np.isfinite(rows).all(axis=1)))
    return out


def finite_rows(log: dict, names: Iterable[str]) -> np.ndarray:
    """Boolean mask of the samples where every one of ``names`` is finite."""
    names = list(names)
    mask = np.ones(len(log["t"]), dtype=bool)
    for name in names:
        array = np.asarray(log[name], float)
        mask &= np.isfinite(array.reshape(len(array), -1)).all(axis=1)
    return mask


def logged(log: dict, name: str) -> bool:
    """Whether the controller logged ``name`` at all (the contract fills absent signals with
    NaN everywhere): a signal that is all NaN is absent, one NaN in a finite log is a defect."""
    array = np.asarray(log.get(name, np.empty(0)), float)
    return array.size > 0 and bool(np.any(np.isfinite(array)))
