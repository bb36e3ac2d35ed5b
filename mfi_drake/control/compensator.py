"""Dynamic compensator of the model-reaching controller, (19)-(24).

    z' = A z + K_pz e_pr + K_dz e_pr' + K_fz e_fr                                     (19)
    s  = e_pr' + F1 e_pr + F2 z                                                        (20)
    K_dz = F2^-1 (M_d^-1 D_d - F1 + A),  K_pz = F2^-1 (M_d^-1 K_d + A F1),
    K_fz = F2^-1 M_d^-1 K_f                                                            (23)

All matrices are 6x6 diagonal, handled as 6-vectors (translation, then rotation). The update
is the exact zero-order hold of (19); ``contact_hold`` holds (19) on the pure motion axes in
contact. docs/design/compensator.md derives both and gives the measurements behind the hold.
"""

import math
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake._jit import jitable, njit
from mfi_drake._packed import PackedLayout
from mfi_drake.control.target_model import force_admission
from mfi_drake.errors import check_diagonal, check_positive, check_vector, require

#: ``CompensatorConfig.contact_hold``: "motion_axes" holds (19) on the translational axes
#: with ``K_f^force = 0`` in step with the target model's switch; "none" is the paper's (19).
CONTACT_HOLD_CHOICES = ("motion_axes", "none")

__all__ = [
    "CONSTANTS",
    "CompensatorConfig",
    "DynamicCompensator",
    "compensator_constants",
    "compensator_gains",
    "compensator_rate",
    "compensator_update",
    "zoh_input_gain",
]

#: The compensator's constants, one packed vector: the diagonals of A, F1, F2; ``held``
#: (1.0 on the axes whose integration is held in contact); the target model's force gains
#: ``K_f^force``; ``b``, the input gain of the exact ZOH (:func:`zoh_input_gain`).
CONSTANTS = PackedLayout("compensator", [("A", 6), ("F1", 6), ("F2", 6), ("held", 6),
                                         ("Kf_force", 6), ("b", 6)])
_C = namedtuple("ConstantOffsets", CONSTANTS.names)(*map(CONSTANTS.offset, CONSTANTS.names))

#: The input ports: the errors (18) and the target model's diagonals (17), 6 each.
ERROR_INPUTS = ("e_pr", "e_pr_dot", "e_fr")
TARGET_INPUTS = ("Md", "Dd", "Kd", "Kf")


@dataclass
class CompensatorConfig:
    """Gains of (19)-(20), diagonals (translation then rotation); the paper's values."""

    A: list[float] = field(default_factory=lambda: [-0.1] * 6)  # 1/s, (19), <= 0
    F1: list[float] = field(default_factory=lambda: [0.1] * 6)  # 1/s, (20)
    F2: list[float] = field(default_factory=lambda: [10.0] * 6)  # 1/s, (20), non-singular
    period: float = 0.001  # s
    contact_hold: str = "motion_axes"  # CONTACT_HOLD_CHOICES

    def validate(self, path: str = "compensator") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        require(self.contact_hold in CONTACT_HOLD_CHOICES, f"{path}.contact_hold",
                f"must be one of {list(CONTACT_HOLD_CHOICES)} (got {self.contact_hold!r})")
        check_diagonal(self.A, f"{path}.A", 6, sign="negative_semidefinite")
        check_diagonal(self.F1, f"{path}.F1", 6, sign="any")
        check_diagonal(self.F2, f"{path}.F2", 6, sign="nonzero")
        check_positive(self.period, f"{path}.period")


@jitable
def compensator_gains(Md, Dd, Kd, Kf, A, F1, F2):
    """``(K_pz, K_dz, K_fz)`` of (23) for diagonal matrices, per axis (scalars or arrays)."""
    K_pz = (Kd / Md + A * F1) / F2
    K_dz = (Dd / Md - F1 + A) / F2
    K_fz = (Kf / Md) / F2
    return K_pz, K_dz, K_fz


def zoh_input_gain(A: float, h: float) -> float:
    """``b = (exp(A h) - 1) / A`` (``h`` where ``A = 0``): the exact zero-order hold of
    ``z' = A z + u`` over ``h`` is ``z+ = exp(A h) z + b u = z + b z'``."""
    if abs(A * h) < 1e-12:
        return h
    return math.expm1(A * h) / A


def compensator_constants(config: CompensatorConfig, Kf_force=None) -> np.ndarray:
    """The :data:`CONSTANTS` vector of ``config``; ``Kf_force`` (6, the target model's force
    gains) with ``contact_hold = "motion_axes"`` holds the translational axes where it is 0."""
    held, Kf = np.zeros(6), np.zeros(6)
    if Kf_force is not None and config.contact_hold == "motion_axes":
        Kf = check_vector(Kf_force, "compensator.Kf_force", 6)
        held[:3] = Kf[:3] == 0.0
    return CONSTANTS.pack(A=config.A, F1=config.F1, F2=config.F2, held=held, Kf_force=Kf,
                          b=[zoh_input_gain(a, config.period) for a in config.A])


@njit
def compensator_rate(z, errors, target, constants, z_dot):
    """``z'`` of (19) into ``z_dot`` (6), the gains by (23) from the target model.

    ``errors = (e_pr, e_pr', e_fr)`` (m, m/s, N; rad, rad/s, N m), ``target = (M_d, D_d, K_d,
    K_f)`` diagonals, ``constants`` the :data:`CONSTANTS` vector. On the ``held`` axes ``z'``
    is scaled by ``1 - w``, ``w = max_i`` :func:`force_admission` (0 in free space, 1 once
    switched).
    """
    e_pr, e_pr_dot, e_fr = errors
    Md, Dd, Kd, Kf = target
    c = constants
    for i in range(6):
        A = c[_C.A + i]
        K_pz, K_dz, K_fz = compensator_gains(Md[i], Dd[i], Kd[i], Kf[i], A, c[_C.F1 + i],
                                             c[_C.F2 + i])
        z_dot[i] = A * z[i] + K_pz * e_pr[i] + K_dz * e_pr_dot[i] + K_fz * e_fr[i]
    w = np.max(force_admission(Kf, c[_C.Kf_force:_C.Kf_force + 6]))
    if w > 0.0:
        for i in range(6):
            if c[_C.held + i] > 0.5:
                z_dot[i] *= 1.0 - w


@njit
def compensator_update(z, z_dot, constants):
    """One period of the exact ZOH of (19) in place, ``z <- z + b z'``; a non-finite ``z'``
    leaves ``z`` as it is (returns False)."""
    total = 0.0
    for i in range(6):
        total += z_dot[i]
    if not math.isfinite(total):
        return False
    for i in range(6):
        z[i] = z[i] + constants[_C.b + i] * z_dot[i]
    return True


class DynamicCompensator(LeafSystem):
    """The dynamic compensator (19), its gains by (23) from the current target model.

    .. pydrake_system::

        name: DynamicCompensator
        input_ports:
        - e_pr
        - e_pr_dot
        - e_fr
        - Md
        - Dd
        - Kd
        - Kf
        output_ports:
        - z
        - z_dot

    Inputs (6 each): ``e_pr = x - x_r`` (m; rad, axis-angle), ``e_pr_dot`` (m/s; rad/s),
    ``e_fr = F_ext - F_r`` (N; N m) and the target model's diagonals. Discrete state ``z`` (6),
    updated every ``period`` by :func:`compensator_update`. Outputs: ``z`` (the state) and
    ``z_dot`` (:func:`compensator_rate` at the current state and inputs, for ``x''_eq`` (26)).
    ``Kf_force`` (6, :func:`~mfi_drake.control.target_model.force_gain_at_force_control`)
    enables the hold of ``contact_hold``; None: never held.
    """

    def __init__(self, config: CompensatorConfig | None = None, Kf_force=None):
        super().__init__()
        config = config if config is not None else CompensatorConfig()
        config.validate("compensator")
        self._constants = compensator_constants(config, Kf_force)
        self._errors = [self.DeclareVectorInputPort(name, 6) for name in ERROR_INPUTS]
        self._target = [self.DeclareVectorInputPort(name, 6) for name in TARGET_INPUTS]
        z = self.DeclareDiscreteState(6)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self._z = self.DeclareStateOutputPort("z", z)
        self._z_dot = self.DeclareVectorOutputPort("z_dot", 6, self._calc_z_dot)
        self._z_index = z

    def _calc_z_dot(self, context, output: BasicVector) -> None:
        e_pr, e_pr_dot, e_fr = self._errors
        Md, Dd, Kd, Kf = self._target
        compensator_rate(self._z.Eval(context),
                         (e_pr.Eval(context), e_pr_dot.Eval(context), e_fr.Eval(context)),
                         (Md.Eval(context), Dd.Eval(context), Kd.Eval(context),
                          Kf.Eval(context)), self._constants, output.get_mutable_value())

    def _update(self, context, discrete_state) -> None:
        compensator_update(discrete_state.get_mutable_value(self._z_index),
                           self._z_dot.Eval(context), self._constants)
