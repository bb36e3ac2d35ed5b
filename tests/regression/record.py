"""Record the regression fixture: seed 0 of c1, c3 and c4 on case1, every 10 ms.

Run from the repository root on the code whose behaviour is the reference::

    python tests/regression/record.py tests/regression/case1_seed0.npz

The fixture keeps, per controller, the tool position ``x`` (m), the measured force ``F_ext``
(N), the joint torque ``tau`` (N m) and the contact flag, at every 10th log row (10 ms) of the
scenario's full 4 s; :mod:`test_regression` replays the same runs and compares.
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

CONTROLLERS = ("c1", "c3", "c4")
SCENARIO = "case1"
SEED = 0
STRIDE = 10
SIGNALS = ("x", "F_ext", "tau", "in_contact")


def replay(controller: str, out_dir: Path) -> dict:
    """Run one controller on the fixture's scenario and seed; return the kept signals."""
    from mfi_drake.run.config import load_run_config
    from mfi_drake.run.simulation import run_simulation

    config = load_run_config(SCENARIO, controller=controller, seed=SEED)
    log, _ = run_simulation(config, out_dir / controller)
    return {name: np.asarray(log[name])[::STRIDE] for name in ("t",) + SIGNALS}


def main(path: str) -> None:
    arrays = {}
    with tempfile.TemporaryDirectory() as tmp:
        for controller in CONTROLLERS:
            for name, value in replay(controller, Path(tmp)).items():
                arrays[f"{controller}.{name}"] = value
    np.savez_compressed(path, **arrays)
    print(f"wrote {path}: {sum(a.nbytes for a in arrays.values()) / 1e3:.0f} kB uncompressed")


if __name__ == "__main__":
    main(sys.argv[1])
