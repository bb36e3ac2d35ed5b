"""Closed loop on the real station: the RLS estimator, (10)-(14), as an observer of the ``pd``
baseline, with a contact force that varies (Remark 5's excitation).

The ``pd`` controller presses the tool into the surface with a desired depth moving between 3
and 9 mm beyond it (10 mm/s), for 4.5 s. The estimated stiffness along the normal (``Ke_hat``
z, mean over the last 0.5 s) must be within 20 % of the probe's
(:mod:`mfi_drake.station.probe`) loading-curve slope over the run's force range, and on case2
also of the probe's effective stiffness at the operating force. On case1 the hydroelastic
contact stiffens like ``sqrt(F)``, so the operating-point stiffness is not the stiffness of
the run's force range (the numbers: ``docs/design/estimator.md``).
"""

import numpy as np
import pytest

from mfi_drake.run.config import load_run_config
from mfi_drake.run.simulation import run_simulation
from mfi_drake.scenarios.definitions import oscillate_beyond_surface
from mfi_drake.station.probe import simulate_probe

DEPTHS = [0.007, 0.003, 0.009, 0.004, 0.008, 0.003, 0.008]  # m beyond the surface
DURATION = 4.5   # s
LAST = 0.5       # s, averaging window of the estimate
MEMORY = 3.0     # s, the window whose forces the estimate reflects (RLS memory 2.5 s)
TOLERANCE = 0.20


def _varying_force_config(case):
    """``pd`` on ``case``: approach at 0.1 m/s, then depths between 3 and 9 mm at 10 mm/s
    (as in ``analysis/estimator_closed_loop.py``)."""
    cfg = load_run_config(case, controller="pd")
    oscillate_beyond_surface(cfg.scenario, DEPTHS)
    cfg.scenario.duration = DURATION
    return cfg


def _probe_slope_over(cfg, force_low, force_high):
    """The probe's loading-curve slope dF/d(delta) (N/m) over [force_low, force_high]."""
    station = cfg.scenario.station
    penetration, force = simulate_probe(station.surface, station.tool_contact,
                                        cfg.scenario.operating_force, station.plant.time_step)
    band = (force >= force_low) & (force <= force_high)
    assert np.count_nonzero(band) > 100
    return float(np.polyfit(penetration[band], force[band], 1)[0])


@pytest.mark.slow
@pytest.mark.parametrize("case, against_operating_point", [("case1", False), ("case2", True)])
def test_normal_stiffness_matches_probe_under_varying_force(case, against_operating_point):
    cfg = _varying_force_config(case)
    log, run = run_simulation(cfg)
    assert run["status"] == "completed", run["error"]
    estimator = run["metrics"]["estimator"]
    assert estimator["contact_onsets"] == 1 and estimator["nan_events"] == 0

    # The force must really vary over the estimator's memory (else K_e is not identifiable).
    memory = (log["t"] >= DURATION - MEMORY) & (log["in_contact"] > 0.5)
    assert np.all(log["in_contact"][log["t"] >= 1.0] > 0.5)  # contact held throughout
    force = log["F_true"][memory, 2]
    f_low, f_high = float(force.min()), float(force.max())
    assert f_high - f_low > 6.0

    K_hat = float(log["Ke_hat"][-round(LAST / 1e-3):, 2].mean())
    K_range = _probe_slope_over(cfg, f_low, f_high)
    assert K_hat == pytest.approx(K_range, rel=TOLERANCE), (K_hat, K_range, f_low, f_high)
    if against_operating_point:
        K_probe = run["environment"]["effective_stiffness"]
        assert f_low < run["environment"]["operating_force"] < f_high
        assert K_hat == pytest.approx(K_probe, rel=TOLERANCE), (K_hat, K_probe)
    # A passive, dissipative contact (SAP's relaxation-time damping).
    assert log["De_hat"][-1, 2] > 0.0
