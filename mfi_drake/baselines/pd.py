"""A simple baseline (not one of the paper's): gravity-compensated Cartesian PD on the tool
point, the smoke-test baseline and the "any controller that holds contact" of the estimator
tests.

    tau = G^(q) + J_v^T (K_p (x_d - x) + D_p (x_d' - x')) + J_w^T (-K_r e_R - D_r w)
          + N^T (K_null (q_null - q) - D_null q')

with ``e_R`` the axis-angle vector of ``R R_d^T`` (Remark 1), J the tool-point Jacobian of the
controller's own model and ``N = I - J^+ J`` (damped pseudo-inverse). Held between 1 ms
updates, clamped to the joint torque limits and rate limited to 1000 N m/s.
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Diagram, LeafSystem

from mfi_drake.control.estimator import RlsConfig
from mfi_drake.control.interface import (
    AddEstimatorObserver,
    ControllerDiagramBuilder,
    ToolPointModel,
    desired_rotation,
    initial_torque,
)
from mfi_drake.control.task_space import (
    apply_torque_limits,
    damped_pseudo_inverse,
    orientation_error,
)
from mfi_drake.errors import check_diagonal, check_positive, check_vector, require
from mfi_drake.robot import panda


@dataclass
class CartesianPdConfig:
    """Gains of the baseline Cartesian PD."""

    K_p: list[float] = field(default_factory=lambda: [2000.0, 2000.0, 2000.0])  # N/m
    D_p: list[float] = field(default_factory=lambda: [90.0, 90.0, 90.0])        # N s/m
    K_r: list[float] = field(default_factory=lambda: [60.0, 60.0, 60.0])        # Nm/rad
    D_r: list[float] = field(default_factory=lambda: [4.0, 4.0, 4.0])           # Nm s/rad
    K_null: float = 5.0        # Nm/rad, posture stiffness in the null space
    D_null: float = 1.0        # Nm s/rad
    controller_model: str = "RL"
    period: float = 0.001      # s

    def validate(self, path: str) -> None:
        for name in ("K_p", "D_p", "K_r", "D_r"):
            check_diagonal(getattr(self, name), f"{path}.{name}", 3, sign="nonnegative")
        check_positive(self.K_null, f"{path}.K_null", allow_zero=True)
        check_positive(self.D_null, f"{path}.D_null", allow_zero=True)
        require(self.controller_model in panda.INERTIAL_SETS, f"{path}.controller_model",
                f"must be one of {list(panda.INERTIAL_SETS)}")
        check_positive(self.period, f"{path}.period")


class CartesianPdController(LeafSystem):
    """Gravity-compensated Cartesian PD (baseline ``pd``).

    .. pydrake_system::

        name: CartesianPdController
        input_ports:
        - state
        - x_d
        - xd_d
        output_ports:
        - tau

    ``tau`` (7) is discrete state: the torque of the last 1 ms update.
    """

    def __init__(self, config: CartesianPdConfig, R_WD: np.ndarray, q_null: np.ndarray,
                 tau_initial: np.ndarray):
        super().__init__()
        config.validate("pd")
        self._config = config
        self._model = ToolPointModel(config.controller_model)
        self._R_WD = np.ascontiguousarray(R_WD, dtype=float)
        self._q_null = check_vector(q_null, "pd.q_null", 7)
        self._K_p, self._D_p = np.diag(config.K_p), np.diag(config.D_p)
        self._K_r, self._D_r = np.diag(config.K_r), np.diag(config.D_r)
        self._state = self.DeclareVectorInputPort("state", 14)
        self._x_d = self.DeclareVectorInputPort("x_d", 3)
        self._xd_d = self.DeclareVectorInputPort("xd_d", 3)
        self._tau_state = self.DeclareDiscreteState(np.asarray(tau_initial, dtype=float))
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self.DeclareStateOutputPort("tau", self._tau_state)

    def compute_torque(self, q, v, x_d, xd_d) -> np.ndarray:
        X_WT, J = self._model.pose_and_jacobian(q, v)
        J_w, J_v = J[:3], J[3:]
        twist = J @ v
        e_R, J_pinv = np.empty(3), np.empty((7, 6))
        orientation_error(X_WT.rotation().matrix(), self._R_WD, e_R)
        f = self._K_p @ (x_d - X_WT.translation()) + self._D_p @ (xd_d - twist[3:])
        m = -self._K_r @ e_R - self._D_r @ twist[:3]
        damped_pseudo_inverse(J, 0.05, 0.05, J_pinv)
        N = np.eye(7) - J_pinv @ J
        tau_null = N.T @ (self._config.K_null * (self._q_null - q) - self._config.D_null * v)
        gravity = -self._model.plant.CalcGravityGeneralizedForces(self._model.context)
        return gravity + J_v.T @ f + J_w.T @ m + tau_null

    def _update(self, context, discrete_state) -> None:
        x = self._state.Eval(context)
        tau = self.compute_torque(x[:7], x[7:], self._x_d.Eval(context), self._xd_d.Eval(context))
        previous = context.get_discrete_state(self._tau_state).get_value()
        if not np.all(np.isfinite(tau)):
            tau = previous
        apply_torque_limits(tau, previous, panda.TAU_MAX, panda.TAU_RATE_MAX * self._config.period,
                            discrete_state.get_mutable_value(self._tau_state))


def MakePdController(config: CartesianPdConfig | None = None,
                     estimator_config: RlsConfig | None = None, *, q0=None, rpy_d=None,
                     name: str = "pd") -> Diagram:
    """Baseline ``pd`` as a controller Diagram (the fixed interface of
    :mod:`mfi_drake.control.interface`): the Cartesian PD following ``x_d``, ``xd_d`` from
    ``q0`` (7, rad; default ``panda.Q_HOME``) with orientation reference ``rpy_d`` (rad), and
    the RLS estimator (``estimator_config``, an RlsConfig) as a logged observer."""
    config = config if config is not None else CartesianPdConfig()
    q0 = np.asarray(q0 if q0 is not None else panda.Q_HOME, float)
    rpy_d = rpy_d if rpy_d is not None else [np.pi, 0.0, -np.pi / 4]
    cb = ControllerDiagramBuilder(name)
    pd = cb.AddNamedSystem("pd_controller", CartesianPdController(
        config, desired_rotation(rpy_d), q0, initial_torque(q0, config.controller_model)))
    for port in ("state", "x_d", "xd_d"):
        cb.ConnectInput(port, pd.GetInputPort(port))
    cb.ExportOutput(pd.GetOutputPort("tau"), "tau")
    AddEstimatorObserver(cb, estimator_config if estimator_config is not None else RlsConfig())
    return cb.Build()
