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
from mfi_drake.control.replanner.equations import (
    BOUNDS,
    PROBLEM,
    Coefficients,
    HeldPlan,
    Horizon,
    anchor_velocity,
    environment_force,
    evaluate_plan,
    force_bound,
    held_plan,
    horizon_matrices,
    integrate_plan,
    pack_problem,
    position_weights,
    program_coefficients,
    unilateral_push_sign,
    warm_start,
)
from mfi_drake.control.replanner.system import (
    ReplanProgram,
    SolveTimeStats,
    TrajectoryReplanner,
)

__all__ = [
    "ANCHOR_VELOCITY_CHOICES", "BOUNDS", "LENGTH_SCALE", "PROBLEM", "Coefficients", "HeldPlan",
    "Horizon", "ReplanProgram", "ReplannerConfig", "SolveTimeStats", "TrajectoryReplanner",
    "anchor_velocity", "environment_force", "evaluate_plan", "force_bound", "held_plan",
    "horizon_matrices", "integrate_plan", "pack_problem", "position_weights",
    "program_coefficients", "unilateral_push_sign", "warm_start",
]
