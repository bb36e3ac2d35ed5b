"""Reading a run folder back: ``run.npz`` (the log arrays) and ``run.json`` (numpy and json
only, no pydrake)."""

import json
from pathlib import Path

import numpy as np


def load_run(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """``(log, run)`` of a folder written by ``run_simulation`` / ``mfi-drake simulate``:
    the arrays of ``run.npz`` by name and the ``run.json`` dict."""
    run_dir = Path(run_dir)
    with np.load(run_dir / "run.npz") as data:
        log = {key: data[key] for key in data.files}
    return log, json.loads((run_dir / "run.json").read_text())
