"""The MPC replanner of (15)-(16): Fig. 1's "trajectory replanning" box.

- :mod:`.config`: :class:`ReplannerConfig` (weights, horizon, bounds; the paper's symbols).
- :mod:`.equations`: the discretised program and the held plan, each equation once, compiled
  (the file to change to try an idea).
- :mod:`.system`: :class:`TrajectoryReplanner`, the LeafSystem (5 ms period), and its
  :class:`ReplanProgram`.

Design and measurements: ``docs/design/replanner.md``.
"""

from mfi_drake.control.replanner.config import (
    ANCHOR_VELOCITY_CHOICES,
    LENGTH_SCALE,
    ReplannerConfig,
)
from mfi_drake.control.replanner.equations import BOUNDS, PROBLEM, HeldPlan, Horizon
from mfi_drake.control.replanner.system import (
    ReplanProgram,
    SolveTimeStats,
    TrajectoryReplanner,
)

__all__ = [
    "ANCHOR_VELOCITY_CHOICES", "BOUNDS", "LENGTH_SCALE", "PROBLEM", "HeldPlan", "Horizon",
    "ReplanProgram", "ReplannerConfig", "SolveTimeStats", "TrajectoryReplanner",
]
