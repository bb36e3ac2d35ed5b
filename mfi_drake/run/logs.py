"""Reading a run folder back: ``run.npz`` (the log arrays) and ``run.json`` (numpy and json
only, no pydrake), and the log's contract, :data:`LOG_SIGNALS`."""

import json
from pathlib import Path

import numpy as np

#: name -> width of every logged array of run.npz besides ``t`` (s), one row per 1 ms.
LOG_SIGNALS = {
    "q": 7, "v": 7, "tau": 7, "x": 3, "x_d": 3, "x_r": 3, "F_ext": 3, "F_true": 3,
    "F_d": 3, "F_r": 3, "Ke_hat": 3, "De_hat": 3, "xe_hat": 3, "in_contact": 1,
    "s": 6, "z": 6, "Md": 6, "Dd": 6, "Kd": 6, "Kf": 6,
}


def load_run(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """``(log, run)`` of a folder written by ``run_simulation`` / ``mfi-drake simulate``:
    the arrays of ``run.npz`` by name and the ``run.json`` dict."""
    run_dir = Path(run_dir)
    with np.load(run_dir / "run.npz") as data:
        log = {key: data[key] for key in data.files}
    return log, json.loads((run_dir / "run.json").read_text())
