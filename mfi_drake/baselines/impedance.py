"""The paper's comparison baselines c3 and c4 (Sec. IV) and a classic Cartesian impedance
controller as people run it on a Panda today.

- c3, impedance control: c2's machinery (19)-(30) with a fixed target model (9), the same in
  free space and in contact (``K_d = diag(300, 300, 50, .5, .5, .5)``, ``K_f = diag(0, 0,
  -0.5, 0, 0, 0)``), ``x_r = x_d`` and ``F_r`` the desired force from the detected contact.
- c4, admittance control: an outer admittance filter realises the same impedance (9) on a
  compliant reference ``x_c``; the inner loop is the model-reaching controller tracking it
  with the free-space target model of c1/c2.
- impedance_classic: Franka's ``cartesian_impedance_example_controller``.

docs/design/baselines.md gives the reading of the paper behind ``force_onset`` and the
measurements that chose it.
"""

import dataclasses
import math
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import BasicVector, Diagram, LeafSystem

from mfi_drake._jit import njit
from mfi_drake._packed import PackedLayout
from mfi_drake.control.estimator import RlsConfig
from mfi_drake.control.interface import (
    AddEstimatorObserver,
    ControllerDiagramBuilder,
    ToolPointModel,
    desired_rotation,
    initial_torque,
)
from mfi_drake.control.target_model import TargetModelConfig, damping_from_rule, smoothstep
from mfi_drake.control.task_space import apply_torque_limits, orientation_error
from mfi_drake.control.unified import (
    AddUnifiedControllerSystems,
    UnifiedControllerConfig,
)
from mfi_drake.errors import check_diagonal, check_positive, require
from mfi_drake.robot import panda

__all__ = [
    "AdmittanceConfig",
    "AdmittanceFilter",
    "CartesianImpedanceClassic",
    "ImpedanceClassicConfig",
    "FORCE_ONSETS",
    "ForceOnsetGate",
    "ADMITTANCE",
    "ImpedanceConfig",
    "MakeAdmittanceController",
    "MakeImpedanceClassicController",
    "MakeImpedanceController",
    "admittance_discretization",
    "admittance_update",
    "fixed_target_model",
    "free_space_equilibrium_offset",
    "gated_force",
]


FORCE_ONSETS = ("contact", "start")


@dataclass
class ImpedanceConfig:
    """The fixed impedance (target model (9)) of c3 and c4; Sec. IV's C3 values (diagonals,
    translation then rotation, world)."""

    Md: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01])  # kg
    Kd: list[float] = field(default_factory=lambda: [300.0, 300.0, 50.0, 0.5, 0.5, 0.5])  # N/m
    # Negative presses harder when F_ext < F_d.
    Kf: list[float] = field(default_factory=lambda: [0.0, 0.0, -0.5, 0.0, 0.0, 0.0])
    zeta: list[float] = field(default_factory=lambda: [1.0] * 6)  # D_d = 2 zeta sqrt(K_d M_d)
    # N s/m; N m s/rad: the damping floor, as target_model.Dd_min.
    Dd_min: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 0.02, 0.02, 0.02])
    # When F_d enters (9): "contact", from the detected first contact, ramped in by a
    # smoothstep over force_ramp (s, Fig. 3's T_switch); "start", from t = 0 as printed.
    force_onset: str = "contact"
    force_ramp: float = 1.0

    def validate(self, path: str = "impedance") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        require(self.force_onset in FORCE_ONSETS, f"{path}.force_onset",
                f"must be one of {list(FORCE_ONSETS)} (got {self.force_onset!r})")
        check_positive(self.force_ramp, f"{path}.force_ramp")
        check_diagonal(self.Md, f"{path}.Md", 6, sign="positive")
        kd = check_diagonal(self.Kd, f"{path}.Kd", 6, sign="nonnegative")
        check_diagonal(self.Kf, f"{path}.Kf", 6, sign="any")
        check_diagonal(self.zeta, f"{path}.zeta", 6, sign="positive")
        dd_min = check_diagonal(self.Dd_min, f"{path}.Dd_min", 6, sign="nonnegative")
        undamped = [i for i in range(6) if kd[i] == 0.0 and dd_min[i] == 0.0]
        require(not undamped, f"{path}.Dd_min",
                f"must be > 0 on axes where Kd is 0 (axes {undamped}): the axis is undamped")

    def damping(self) -> np.ndarray:
        """D_d of this impedance (6,), :func:`damping_from_rule` per axis."""
        return np.array([damping_from_rule(*axis) for axis in zip(
            np.asarray(self.Md, float), np.asarray(self.Kd, float),
            np.asarray(self.zeta, float), np.asarray(self.Dd_min, float), strict=True)])


@dataclass
class AdmittanceConfig:
    """The admittance filter of c4 (its impedance is ``RunConfig.impedance``)."""

    period: float = 0.001  # s, the control period
    # m, bound on |x_c - x_d| per axis: a safety clamp of the compliant reference.
    deflection_max: float = 0.2

    def validate(self, path: str = "admittance") -> None:
        check_positive(self.period, f"{path}.period")
        check_positive(self.deflection_max, f"{path}.deflection_max")


@dataclass
class ImpedanceClassicConfig:
    """Franka's cartesian_impedance_example_controller; defaults are the example's."""

    translational_stiffness: float = 200.0  # K on x, y, z (N/m)
    rotational_stiffness: float = 10.0  # K on the rotation error (N m/rad)
    nullspace_stiffness: float = 0.5  # k_n (N m/rad); damping 2 sqrt(k_n)
    damping_ratio: float = 1.0  # D = 2 damping_ratio sqrt(K) (unit mass)
    equilibrium_filter: float = 0.005  # a of p_eq <- a x_d + (1 - a) p_eq per step (1: none)
    delta_tau_max: float = 1.0  # N m per step (1000 N m/s at 1 ms)
    controller_model: str = "RL"  # inertial set of its Coriolis and gravity
    period: float = 0.001  # s

    def validate(self, path: str = "impedance_classic") -> None:
        for name in ("translational_stiffness", "rotational_stiffness", "nullspace_stiffness",
                     "damping_ratio"):
            check_positive(getattr(self, name), f"{path}.{name}", allow_zero=True)
        a = check_positive(self.equilibrium_filter, f"{path}.equilibrium_filter")
        require(a <= 1.0, f"{path}.equilibrium_filter", f"must be in (0, 1] (got {a:g})")
        check_positive(self.delta_tau_max, f"{path}.delta_tau_max")
        require(self.delta_tau_max / self.period <= panda.TAU_RATE_MAX + 1e-9,
                f"{path}.delta_tau_max",
                f"must not exceed the Panda's torque rate {panda.TAU_RATE_MAX:g} N m/s x period")
        require(self.controller_model in panda.INERTIAL_SETS, f"{path}.controller_model",
                f"must be one of {list(panda.INERTIAL_SETS)} (got {self.controller_model!r})")
        check_positive(self.period, f"{path}.period")


def fixed_target_model(base: TargetModelConfig, Md, Kd, Kf, zeta=None,
                       Dd_min=None) -> TargetModelConfig:
    """A copy of ``base`` whose free-space and contact values are both (Md, Kd, Kf): the
    scheduler's output is then constant (no switch)."""
    return dataclasses.replace(
        base, Md=list(Md), Kd=list(Kd), Kf=list(Kf), Md_contact=list(Md),
        Kd_contact=list(Kd), Kf_contact=list(Kf),
        zeta=list(zeta if zeta is not None else base.zeta),
        Dd_min=list(Dd_min if Dd_min is not None else base.Dd_min))


def free_space_equilibrium_offset(Kd, Kf, F_d) -> np.ndarray:
    """Static solution of (9) with F_ext = 0: ``e = K_f F_d / K_d`` (m; NaN where K_d = 0)."""
    Kd, Kf, F_d = (np.asarray(v, float) for v in (Kd, Kf, F_d))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(Kd > 0.0, Kf * F_d / Kd, np.nan)


def _expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices)."""
    norm = float(np.max(np.sum(np.abs(A), axis=1)))
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = A / 2.0**squarings
    result, term = np.eye(A.shape[0]), np.eye(A.shape[0])
    for k in range(1, 20):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def admittance_discretization(Md: float, Dd: float, Kd: float,
                              h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of one axis of (9) in the deflection e:

    ``[e; e']_{k+1} = Ad [e; e']_k + Bd u_k`` with ``M_d e'' + D_d e' + K_d e = u``,
    ``u = -K_f (F_ext - F_d)`` held over the period ``h``. Stable for any positive gains."""
    A = np.array([[0.0, 1.0], [-Kd / Md, -Dd / Md]])
    augmented = np.zeros((3, 3))
    augmented[:2, :2] = A * h
    augmented[1, 2] = h / Md
    phi = _expm(augmented)
    return phi[:2, :2], phi[:2, 2]


#: The admittance filter's constants, one packed vector: per translational axis the ZOH
#: matrices of (9) (``Ad`` 2x2 row-major, ``Bd`` 2), its ``M_d, D_d, K_d, K_f`` and the clamp.
ADMITTANCE = PackedLayout("admittance", [("Ad", 12), ("Bd", 6), ("Md", 3), ("Dd", 3),
                                         ("Kd", 3), ("Kf", 3), ("limit", 1)])
_C = namedtuple("AdmittanceOffsets", ADMITTANCE.names)(*map(ADMITTANCE.offset,
                                                             ADMITTANCE.names))


@njit
def admittance_update(state, F_ext, F_d, constants):
    """One period of (9) per translational axis, exact ZOH of ``M_d e'' + D_d e' + K_d e = u``
    with ``u = -K_f (F_ext - F_d)`` held: ``state = [e; e'; e'']`` (9) in place, ``e``
    clamped to ``limit`` (``e' = 0`` where clamped). A non-finite ``u`` leaves the state
    (returns False)."""
    c = constants
    u = np.empty(3)
    for i in range(3):
        u[i] = -c[_C.Kf + i] * (F_ext[i] - F_d[i])
        if not math.isfinite(u[i]):
            return False
    for i in range(3):
        e, ed = state[i], state[3 + i]
        e_next = c[_C.Ad + 4 * i] * e + c[_C.Ad + 4 * i + 1] * ed + c[_C.Bd + 2 * i] * u[i]
        ed_next = c[_C.Ad + 4 * i + 2] * e + c[_C.Ad + 4 * i + 3] * ed + c[_C.Bd + 2 * i + 1] * u[i]
        if abs(e_next) > c[_C.limit]:
            e_next = min(max(e_next, -c[_C.limit]), c[_C.limit])
            ed_next = 0.0
        state[i], state[3 + i] = e_next, ed_next
        state[6 + i] = (u[i] - c[_C.Dd + i] * ed_next - c[_C.Kd + i] * e_next) / c[_C.Md + i]
    return True


class AdmittanceFilter(LeafSystem):
    """Outer loop of c4: the compliant reference of target model (9) on the translational axes.

    .. pydrake_system::

        name: AdmittanceFilter
        input_ports:
        - x_d
        - xd_d
        - xdd_d
        - F_d
        - F_ext
        output_ports:
        - x_c
        - xd_c
        - xdd_c

    Inputs (3 each, world): desired motion ``x_d`` (m), ``xd_d`` (m/s), ``xdd_d`` (m/s^2),
    desired force ``F_d`` and measured force on the tool ``F_ext`` (N). Discrete state (9):
    the deflection ``e = x_c - x_d``, ``e'`` and ``e''``, updated every ``period`` by
    :func:`admittance_update` (so ``x_c = x_d`` exactly when no force acts). Outputs ``x_c =
    x_d + e``, ``xd_c = xd_d + e'``, ``xdd_c = xdd_d + e''``: feedthrough from the desired
    inputs only (``F_ext`` acts through the state: no algebraic loop).
    """

    def __init__(self, impedance: ImpedanceConfig, config: AdmittanceConfig | None = None):
        super().__init__()
        config = config if config is not None else AdmittanceConfig()
        impedance.validate("impedance")
        config.validate("admittance")
        Md, Kd, Dd = (np.asarray(impedance.Md[:3], float), np.asarray(impedance.Kd[:3], float),
                      impedance.damping()[:3])
        pairs = [admittance_discretization(Md[i], Dd[i], Kd[i], config.period) for i in range(3)]
        self._constants = ADMITTANCE.pack(
            Ad=[p[0] for p in pairs], Bd=[p[1] for p in pairs], Md=Md, Dd=Dd, Kd=Kd,
            Kf=impedance.Kf[:3], limit=config.deflection_max)
        self._x_d = self.DeclareVectorInputPort("x_d", 3)
        self._xd_d = self.DeclareVectorInputPort("xd_d", 3)
        self._xdd_d = self.DeclareVectorInputPort("xdd_d", 3)
        self._F_d = self.DeclareVectorInputPort("F_d", 3)
        self._F_ext = self.DeclareVectorInputPort("F_ext", 3)
        self._state_index = self.DeclareDiscreteState(9)  # [e, e', e'']
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=config.period, offset_sec=0.0, update=self._update)
        state = {self.discrete_state_ticket(self._state_index)}
        for name, port, offset in (("x_c", self._x_d, 0), ("xd_c", self._xd_d, 3),
                                   ("xdd_c", self._xdd_d, 6)):
            self.DeclareVectorOutputPort(
                name, 3, self._make_calc(port, offset),
                prerequisites_of_calc=state | {self.input_port_ticket(port.get_index())})

    def _update(self, context, discrete_state):
        admittance_update(discrete_state.get_mutable_value(self._state_index),
                          self._F_ext.Eval(context), self._F_d.Eval(context), self._constants)

    def _make_calc(self, port, offset: int):
        def calc(context, output: BasicVector):
            state = context.get_discrete_state(self._state_index).get_value()
            output.SetFromVector(port.Eval(context) + state[offset:offset + 3])
        return calc


def gated_force(F_d: np.ndarray, t: float, onset: float, ramp: float) -> np.ndarray:
    """``F_d`` as target model (9) of c3/c4 sees it with ``force_onset = "contact"``: zero
    before the detected first contact (``onset < 0``: not yet), then ``h((t - onset) / ramp)
    F_d`` with the C1 smoothstep ``h`` of the target model's switch (Fig. 3)."""
    if onset < 0.0:
        return np.zeros_like(np.asarray(F_d, float))
    return smoothstep((t - onset) / ramp) * np.asarray(F_d, float)


class ForceOnsetGate(LeafSystem):
    """The desired force of c3/c4 from the detected first contact on (:func:`gated_force`).

    .. pydrake_system::

        name: ForceOnsetGate
        input_ports:
        - F_d
        - in_contact
        output_ports:
        - F_gated

    Inputs: ``F_d`` (3, N), ``in_contact`` (1, the RLS estimator's latch: the force norm
    above its ``contact_force_on`` for ``samples_on`` samples). Discrete state (1): the time of
    the first sample seen in contact (-1 until then; latched for the rest of the run, a later
    release does not take the force back). Output ``F_gated`` (3, N), feedthrough from ``F_d``.
    """

    def __init__(self, ramp: float, period: float = 0.001):
        super().__init__()
        check_positive(ramp, "impedance.force_ramp")
        self._ramp = float(ramp)
        self._F_d = self.DeclareVectorInputPort("F_d", 3)
        self._in_contact = self.DeclareVectorInputPort("in_contact", 1)
        self._onset_index = self.DeclareDiscreteState(np.array([-1.0]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "F_gated", 3, self._calc,
            prerequisites_of_calc={self.time_ticket(), self.all_state_ticket(),
                                   self.input_port_ticket(self._F_d.get_index())})

    def _update(self, context, discrete_state):
        onset = context.get_discrete_state(self._onset_index).get_value()[0]
        if onset < 0.0 and self._in_contact.Eval(context)[0] > 0.5:
            discrete_state.get_mutable_vector(self._onset_index).SetFromVector(
                [context.get_time()])

    def _calc(self, context, output: BasicVector):
        onset = context.get_discrete_state(self._onset_index).get_value()[0]
        output.SetFromVector(gated_force(self._F_d.Eval(context), context.get_time(), onset,
                                         self._ramp))


class CartesianImpedanceClassic(LeafSystem):
    """Franka's Cartesian impedance example law (module docstring), baseline
    ``impedance_classic``.

    .. pydrake_system::

        name: CartesianImpedanceClassic
        input_ports:
        - state
        - x_d
        output_ports:
        - tau
        - x_eq

    Inputs: ``state`` (14), ``x_d`` (3, the equilibrium target, m). Discrete state: ``tau`` (7,
    the torque of the last 1 ms update, zero-order hold) and ``x_eq`` (3, the filtered
    equilibrium, starting at x_d(0) = the initial tool point). Outputs: ``tau``, ``x_eq``.
    """

    def __init__(self, config: ImpedanceClassicConfig, R_WD: np.ndarray, q_null: np.ndarray,
                 x_eq0: np.ndarray, tau_initial: np.ndarray):
        super().__init__()
        config.validate("impedance_classic")
        self._config = c = config
        self._model = ToolPointModel(c.controller_model)
        self._R_WD = np.ascontiguousarray(R_WD, dtype=float)
        self._q_null = np.asarray(q_null, float)
        self._K = np.array([c.translational_stiffness] * 3 + [c.rotational_stiffness] * 3)
        self._D = 2.0 * c.damping_ratio * np.sqrt(self._K)
        self._k_n = c.nullspace_stiffness
        self._d_n = 2.0 * math.sqrt(c.nullspace_stiffness)
        self._state = self.DeclareVectorInputPort("state", 14)
        self._x_d = self.DeclareVectorInputPort("x_d", 3)
        self._tau_index = self.DeclareDiscreteState(
            np.clip(np.asarray(tau_initial, float), -panda.TAU_MAX, panda.TAU_MAX))
        self._x_eq_index = self.DeclareDiscreteState(np.asarray(x_eq0, float))
        self.DeclarePeriodicDiscreteUpdateEvent(c.period, 0.0, self._update)
        self.DeclareStateOutputPort("tau", self._tau_index)
        self.DeclareStateOutputPort("x_eq", self._x_eq_index)

    def compute_torque(self, q: np.ndarray, v: np.ndarray, x_eq: np.ndarray) -> np.ndarray:
        """The example's torque (before rate and torque limits)."""
        X_WT, J_wv = self._model.pose_and_jacobian(q, v)
        J = np.vstack([J_wv[3:], J_wv[:3]])  # [J_v; J_w]
        error = np.empty(6)
        error[:3] = X_WT.translation() - x_eq
        orientation_error(X_WT.rotation().matrix(), self._R_WD, error[3:])
        tau_task = J.T @ (-self._K * error - self._D * (J @ v))
        J_T_pinv = np.linalg.solve(J @ J.T + 1e-12 * np.eye(6), J)  # pinv(J^T), 6x7
        N = np.eye(7) - J.T @ J_T_pinv
        tau_null = N @ (self._k_n * (self._q_null - q) - self._d_n * v)
        plant, ctx = self._model.plant, self._model.context
        coriolis = plant.CalcBiasTerm(ctx)
        gravity = -plant.CalcGravityGeneralizedForces(ctx)
        return tau_task + tau_null + coriolis + gravity

    def _update(self, context, discrete_state):
        x = self._state.Eval(context)
        a = self._config.equilibrium_filter
        x_eq = context.get_discrete_state(self._x_eq_index).get_value()
        previous = context.get_discrete_state(self._tau_index).get_value()
        tau = self.compute_torque(x[:7], x[7:], x_eq)
        if np.all(np.isfinite(tau)):
            apply_torque_limits(tau, previous, panda.TAU_MAX, self._config.delta_tau_max,
                                discrete_state.get_mutable_value(self._tau_index))
        discrete_state.get_mutable_vector(self._x_eq_index).SetFromVector(
            a * self._x_d.Eval(context) + (1.0 - a) * x_eq)


def _desired_force(cb: ControllerDiagramBuilder, impedance: ImpedanceConfig, period: float):
    """The desired force the impedance sees: the controller input ``F_d`` itself with
    ``force_onset = "start"``, else the output of a :class:`ForceOnsetGate` named
    ``force_onset`` (its ``in_contact`` is connected by :func:`_connect_gate` once the
    estimator is in ``cb``)."""
    if impedance.force_onset == "start":
        return "F_d"
    gate = cb.AddNamedSystem("force_onset", ForceOnsetGate(impedance.force_ramp, period))
    cb.ConnectInput("F_d", gate.GetInputPort("F_d"))
    return gate.GetOutputPort("F_gated")


def _connect_gate(cb: ControllerDiagramBuilder) -> None:
    builder = cb.builder
    if builder.HasSubsystemNamed("force_onset"):
        builder.Connect(builder.GetSubsystemByName("estimator").GetOutputPort("in_contact"),
                        builder.GetSubsystemByName("force_onset").GetInputPort("in_contact"))


def MakeImpedanceController(impedance: ImpedanceConfig | None = None,
                            config: UnifiedControllerConfig | None = None, *, q0=None,
                            rpy_d=None, estimator=None, name: str = "c3") -> Diagram:
    """c3: c2's machinery (``config``: its components) with the fixed impedance
    ``impedance`` as the target model (no switch)."""
    impedance = impedance if impedance is not None else ImpedanceConfig()
    impedance.validate("impedance")
    config = config if config is not None else UnifiedControllerConfig()
    fixed = dataclasses.replace(config, target_model=fixed_target_model(
        config.target_model, impedance.Md, impedance.Kd, impedance.Kf, impedance.zeta,
        impedance.Dd_min))
    cb = ControllerDiagramBuilder(name)
    reference = {"x_r": "x_d", "xd_r": "xd_d", "xdd_r": "xdd_d",
                 "F_r": _desired_force(cb, impedance, period=config.compensator.period)}
    AddUnifiedControllerSystems(cb, fixed, q0=q0, rpy_d=rpy_d, replan=False,
                                estimator=estimator, reference=reference)
    _connect_gate(cb)
    return cb.Build()


def MakeAdmittanceController(impedance: ImpedanceConfig | None = None,
                             admittance: AdmittanceConfig | None = None,
                             config: UnifiedControllerConfig | None = None, *, q0=None,
                             rpy_d=None, estimator=None, name: str = "c4") -> Diagram:
    """c4: admittance filter (``impedance``, ``admittance``) + the model-reaching inner loop
    (``config``) held on the free-space target model of c1/c2. Logs ``x_r = x_c``."""
    impedance = impedance if impedance is not None else ImpedanceConfig()
    config = config if config is not None else UnifiedControllerConfig()
    tm = config.target_model
    inner = dataclasses.replace(config, target_model=fixed_target_model(tm, tm.Md, tm.Kd, tm.Kf))
    inner.validate()
    cb = ControllerDiagramBuilder(name)
    filter_ = cb.AddNamedSystem("admittance", AdmittanceFilter(impedance, admittance))
    for port in ("x_d", "xd_d", "xdd_d", "F_ext"):
        cb.ConnectInput(port, filter_.GetInputPort(port))
    F_d = _desired_force(cb, impedance,
                         period=(admittance or AdmittanceConfig()).period)
    if isinstance(F_d, str):
        cb.ConnectInput(F_d, filter_.GetInputPort("F_d"))
    else:
        cb.builder.Connect(F_d, filter_.GetInputPort("F_d"))
    reference = {"x_r": filter_.GetOutputPort("x_c"), "xd_r": filter_.GetOutputPort("xd_c"),
                 "xdd_r": filter_.GetOutputPort("xdd_c"), "F_r": F_d}
    # The force loop is the admittance filter's: the inner law cancels the measured force
    # along its force-controlled axes (K_f != 0), not along the inner model's (none).
    AddUnifiedControllerSystems(cb, inner, q0=q0, rpy_d=rpy_d, replan=False,
                                estimator=estimator, reference=reference,
                                force_axes=[k != 0.0 for k in impedance.Kf])
    _connect_gate(cb)
    return cb.Build()


def MakeImpedanceClassicController(config: ImpedanceClassicConfig | None = None,
                                   estimator_config: RlsConfig | None = None, *, q0=None,
                                   rpy_d=None, x_eq0=None,
                                   name: str = "impedance_classic") -> Diagram:
    """impedance_classic: Franka's example law with equilibrium x_d (filtered), starting at
    ``x_eq0`` (m; default the tool point at ``q0``). Logs the filtered equilibrium as ``x_r``
    and the RLS estimator (``estimator_config``) as an observer."""
    c = config if config is not None else ImpedanceClassicConfig()
    q0 = np.asarray(q0 if q0 is not None else panda.Q_HOME, float)
    rpy_d = rpy_d if rpy_d is not None else [math.pi, 0.0, -math.pi / 4]
    if x_eq0 is None:  # the tool point at q0 by the plant's kinematics
        x_eq0 = ToolPointModel("G").pose_and_jacobian(q0, np.zeros(7))[0].translation()
    cb = ControllerDiagramBuilder(name)
    system = cb.AddNamedSystem("controller", CartesianImpedanceClassic(
        c, desired_rotation(rpy_d), q0, x_eq0, initial_torque(q0, c.controller_model)))
    cb.ConnectInput("state", system.GetInputPort("state"))
    cb.ConnectInput("x_d", system.GetInputPort("x_d"))
    cb.ExportOutput(system.GetOutputPort("tau"), "tau")
    cb.ExportOutput(system.GetOutputPort("x_eq"), "x_r")
    AddEstimatorObserver(cb, estimator_config if estimator_config is not None else RlsConfig())
    return cb.Build()
