"""Behaviour kept across refactors: seed 0 of c1, c3 and c4 on case1, replayed against the
logs recorded on the reference tree (``case1_seed0.npz``, written by ``record.py``, every
10 ms of the 4 s run; re-recorded when the defaults changed on purpose: last when the law
began to admit the measured force with the target model's switch and to take back its push
on the motion axes in contact).

Tolerances: tool position to 1e-9 m, measured force to 1e-6 N, joint torque to 1e-6 N m.
A change of the order of floating-point operations in compiled math moves the last bits
(about 1e-16 relative); through 4 s of closed loop with a stiff contact such a difference
stays many orders below these bounds, so a failure here means a change of behaviour, not of
rounding. The contact flag must match exactly.
"""

from pathlib import Path

import numpy as np
import pytest
from record import CONTROLLERS, replay

FIXTURE = Path(__file__).with_name("case1_seed0.npz")
TOLERANCE = {"x": 1e-9, "F_ext": 1e-6, "tau": 1e-6, "in_contact": 0.0}


@pytest.mark.slow
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_replay_matches_the_recorded_log(controller, tmp_path):
    recorded = np.load(FIXTURE)
    replayed = replay(controller, tmp_path)
    np.testing.assert_array_equal(replayed["t"], recorded[f"{controller}.t"])
    for name, tolerance in TOLERANCE.items():
        difference = np.max(np.abs(replayed[name] - recorded[f"{controller}.{name}"]))
        assert difference <= tolerance, f"{controller} {name}: differs by {difference:.3g}"
