"""The robust model-reaching torque law, (20) and (25)-(30), Theorem 2.

``config.py`` its configuration, ``equations.py`` the equations (compiled, the file to change),
``_kernels.py`` the 1 kHz calls around them, ``bounds.py`` the measured bounds of (27),
``system.py`` the Drake system.
"""

from mfi_drake.control.model_reaching.config import ModelReachingConfig
from mfi_drake.control.model_reaching.equations import (
    force_admission,
    force_gain_at_force_control,
    joint_speed_guard,
    reaching_force,
    robust_gain,
    torque_law,
)
from mfi_drake.control.model_reaching.system import (
    AddRobustModelReachingController,
    RobustModelReachingController,
)

__all__ = [
    "AddRobustModelReachingController",
    "ModelReachingConfig",
    "RobustModelReachingController",
    "force_admission",
    "force_gain_at_force_control",
    "joint_speed_guard",
    "reaching_force",
    "robust_gain",
    "torque_law",
]
