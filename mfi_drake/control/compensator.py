"""Dynamic compensator of the model-reaching controller (DIGEST section 7, eqs. 19-24).

    z' = A z + K_pz e_pr + K_dz e_pr' + K_fz e_fr                                     (19)
    s  = e_pr' + F1 e_pr + F2 z                                                        (20)
    K_dz = F2^-1 (M_d^-1 D_d - F1 + A),  K_pz = F2^-1 (M_d^-1 K_d + A F1),
    K_fz = F2^-1 M_d^-1 K_f                                                            (23)

With these gains ``M_d e_pr'' + D_d e_pr' + K_d e_pr = -K_f e_fr + M_d (s' - A s)`` (24): the
target model (17) holds on the sliding manifold ``s = 0``. All matrices are 6x6 diagonal, so
they are handled as 6-vectors and the products commute (the derivation of (24) uses
``F2 A = A F2``). The identity holds pointwise in time, so it also holds while the target
model's matrices vary (the gains are recomputed every step from the scheduler's outputs).

Discretisation: exact zero-order hold of (19) for diagonal ``A`` with the right-hand side's
input ``u = K_pz e_pr + K_dz e_pr' + K_fz e_fr`` held over one period ``h``:
``z_{k+1} = exp(A h) z_k + phi(A, h) u_k`` with ``phi = (exp(A h) - 1) / A`` (``= h`` where
``A = 0``). Since ``a - b A = 1`` exactly, the update is ``z_{k+1} = z_k + b z'_k`` with
``z'_k = A z_k + u_k`` the ``z_dot`` output (19) at the step: the update reuses that output,
which the torque law has evaluated already in the same step (one evaluation of the inputs per
step instead of two).

Cost (1 kHz): ``z_dot`` is one compiled call (:func:`_rate_kernel`, the same products as
:func:`compensator_rate` with the gains of :func:`compensator_gains`, recomputed inside the
call from the target model on the inputs: 18 divisions, cheaper in compiled code than testing
whether M_d, D_d, K_d, K_f changed), written straight into the output; the update is one more
(:func:`_zoh_kernel`) on the discrete state in place.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake._jit import njit
from mfi_drake.errors import check_diagonal, check_positive

__all__ = [
    "CompensatorConfig",
    "DynamicCompensator",
    "compensator_gains",
    "compensator_rate",
    "zoh_coefficients",
]


@dataclass
class CompensatorConfig:
    """Gains of eqs. (19)-(20) (diagonals, translation then rotation); paper values, section 9."""

    A: list[float] = field(default_factory=lambda: [-0.1] * 6)
    """Compensator matrix A of (19), diagonal, negative semi-definite (1/s)."""
    F1: list[float] = field(default_factory=lambda: [0.1] * 6)
    """F1 of (20) (1/s)."""
    F2: list[float] = field(default_factory=lambda: [10.0] * 6)
    """F2 of (20), non-singular (1/s)."""
    period: float = 0.001
    """Update period (s)."""

    def validate(self, path: str = "compensator") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        check_diagonal(self.A, f"{path}.A", 6, sign="negative_semidefinite")
        check_diagonal(self.F1, f"{path}.F1", 6, sign="any")
        check_diagonal(self.F2, f"{path}.F2", 6, sign="nonzero")
        check_positive(self.period, f"{path}.period")


def compensator_gains(Md, Dd, Kd, Kf, A, F1, F2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (23) for diagonal matrices given as 6-vectors: returns ``(K_pz, K_dz, K_fz)``."""
    Md, Dd, Kd, Kf, A, F1, F2 = (np.asarray(v, dtype=float) for v in (Md, Dd, Kd, Kf, A, F1, F2))
    K_pz = (Kd / Md + A * F1) / F2
    K_dz = (Dd / Md - F1 + A) / F2
    K_fz = (Kf / Md) / F2
    return K_pz, K_dz, K_fz


def compensator_rate(z, e_pr, e_pr_dot, e_fr, K_pz, K_dz, K_fz, A) -> np.ndarray:
    """Right-hand side of eq. (19): ``z' = A z + K_pz e_pr + K_dz e_pr' + K_fz e_fr``."""
    return A * z + K_pz * e_pr + K_dz * e_pr_dot + K_fz * e_fr


def zoh_coefficients(A, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of ``z' = A z + u`` for diagonal A: ``z+ = a z + b u``, ``a = exp(A h)``,
    ``b = (exp(A h) - 1) / A`` (``h`` where ``A = 0``)."""
    A = np.asarray(A, dtype=float)
    a = np.exp(A * h)
    small = np.abs(A * h) < 1e-12
    b = np.where(small, h, np.expm1(A * h) / np.where(small, 1.0, A))
    return a, b


@njit
def _rate_kernel(z, e_pr, e_pr_dot, e_fr, Md, Dd, Kd, Kf, A, F1, F2, z_dot):
    """:func:`compensator_rate` with :func:`compensator_gains` (eq. 23), same operations and
    order, into ``z_dot``."""
    for i in range(6):
        K_pz = (Kd[i] / Md[i] + A[i] * F1[i]) / F2[i]
        K_dz = (Dd[i] / Md[i] - F1[i] + A[i]) / F2[i]
        K_fz = (Kf[i] / Md[i]) / F2[i]
        z_dot[i] = A[i] * z[i] + K_pz * e_pr[i] + K_dz * e_pr_dot[i] + K_fz * e_fr[i]


@njit
def _zoh_kernel(z, b, z_dot):
    """``z <- z + b z'`` in place (the exact ZOH, module docstring) when ``z'`` is finite;
    returns False (``z`` untouched) otherwise."""
    total = 0.0
    for i in range(z_dot.shape[0]):
        total += z_dot[i]
    if not math.isfinite(total):
        return False
    for i in range(z.shape[0]):
        z[i] = z[i] + b[i] * z_dot[i]
    return True


class DynamicCompensator(LeafSystem):
    """The dynamic compensator of eq. (19), gains by eq. (23) from the current target model.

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
    ``e_fr = F_ext - F_r`` (N; N m), and the target-model diagonals ``Md, Dd, Kd, Kf``.
    Discrete state ``z`` (6), updated every ``period`` by the exact ZOH of (19) (module
    docstring); a non-finite input holds ``z`` for that step. Outputs: ``z`` (6, the state
    only, no feedthrough) and ``z_dot`` (6, eq. (19)
    evaluated at the current state and inputs, which the torque law's ``x''_eq`` (26) needs).
    """

    def __init__(self, config: CompensatorConfig | None = None):
        super().__init__()
        self._config = config = config if config is not None else CompensatorConfig()
        config.validate("compensator")
        self._A = np.asarray(config.A, float)
        self._F1 = np.asarray(config.F1, float)
        self._F2 = np.asarray(config.F2, float)
        self._b = zoh_coefficients(self._A, config.period)[1]  # z+ = z + b z_dot (docstring)

        self._e_pr = self.DeclareVectorInputPort("e_pr", 6)
        self._e_pr_dot = self.DeclareVectorInputPort("e_pr_dot", 6)
        self._e_fr = self.DeclareVectorInputPort("e_fr", 6)
        self._Md = self.DeclareVectorInputPort("Md", 6)
        self._Dd = self.DeclareVectorInputPort("Dd", 6)
        self._Kd = self.DeclareVectorInputPort("Kd", 6)
        self._Kf = self.DeclareVectorInputPort("Kf", 6)
        self._z_index = self.DeclareDiscreteState(6)
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=config.period, offset_sec=0.0, update=self._update)
        self._z_port = self.DeclareStateOutputPort("z", self._z_index)
        self._z_dot_port = self.DeclareVectorOutputPort("z_dot", 6, self._calc_z_dot)

    def gains(self, context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. (23) at the target model currently on the inputs."""
        return compensator_gains(self._Md.Eval(context), self._Dd.Eval(context),
                                 self._Kd.Eval(context), self._Kf.Eval(context),
                                 self._A, self._F1, self._F2)

    def _update(self, context, discrete_state):
        # z_dot = A z + u, eq. (19); a non-finite one holds z (one invalid sample must not
        # poison the state forever). discrete_state holds the current z on entry.
        _zoh_kernel(discrete_state.get_mutable_value(self._z_index), self._b,
                    self._z_dot_port.Eval(context))

    def _calc_z_dot(self, context, output: BasicVector):
        _rate_kernel(self._z_port.Eval(context),
                     self._e_pr.Eval(context), self._e_pr_dot.Eval(context),
                     self._e_fr.Eval(context), self._Md.Eval(context), self._Dd.Eval(context),
                     self._Kd.Eval(context), self._Kf.Eval(context), self._A, self._F1,
                     self._F2, output.get_mutable_value())
