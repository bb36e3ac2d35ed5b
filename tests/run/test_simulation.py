"""The run log contract and reproducibility."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import LOG_SIGNALS, run_simulation


def test_short_simulate_run_writes_every_schema_key(tmp_path):
    out = tmp_path / "first"
    result = subprocess.run([sys.executable, "-m", "mfi_drake.run.cli", "simulate", "--scenario",
                             "case1", "--controller", "pd", "--out", str(out), "--duration",
                             "0.05", "--seed", "3"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    log = np.load(out / "run.npz")
    n = len(log["t"])
    assert n == 51
    np.testing.assert_allclose(np.diff(log["t"]), 0.001, atol=1e-12)
    for name, width in LOG_SIGNALS.items():
        assert log[name].shape == ((n, width) if width > 1 else (n,)), name
    assert np.all(np.isfinite(log["q"])) and np.all(np.isfinite(log["tau"]))
    assert np.all(np.isnan(log["s"]))  # the pd baseline has no sliding variable
    assert np.all(np.isfinite(log["Ke_hat"]))  # ... but logs the estimator as an observer
    run = json.loads((out / "run.json").read_text())
    for key in ("scenario", "controller", "seed", "config", "environment", "metrics",
                "wall_time", "simulated_time", "status"):
        assert key in run
    assert run["status"] == "completed" and run["seed"] == 3
    assert run["environment"]["effective_stiffness"] > 0
    assert run["environment"]["surface_normal"] == [0.0, 0.0, 1.0]


def test_same_seed_same_log_other_seed_other_noise():
    def run(seed):
        config = load_run_config("case1", controller="pd", seed=seed, duration=0.05)
        return run_simulation(config)[0]
    a, b, c = run(1), run(1), run(2)
    for name in ("q", "tau", "F_ext"):
        np.testing.assert_array_equal(a[name], b[name])
    assert not np.array_equal(a["F_ext"], c["F_ext"])


@pytest.mark.slow
def test_pd_baseline_touches_the_unknown_surface_and_presses():
    config = load_run_config("case1", controller="pd", duration=1.5)
    log, run = run_simulation(config)
    assert run["metrics"]["first_contact_time"] is not None
    assert 0.5 < run["metrics"]["first_contact_time"] < 1.2
    # The desired end is 7 mm below the surface: the PD presses with a few newtons.
    assert 1.0 < log["F_true"][-1, 2] < 20.0
