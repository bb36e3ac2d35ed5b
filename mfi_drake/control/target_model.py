"""Time-varying target model (17), its switch schedule and Remark 6's passivity margins.

    M_d(t) e_pr'' + D_d(t) e_pr' + K_d(t) e_pr = -K_f(t) e_fr,
    e_pr = x - x_r,  e_fr = F_ext - F_r                                                (17)

with 6x6 diagonal matrices (translation, then rotation) and ``F_ext`` the force on the tool.
:class:`TargetModelScheduler` moves them from free space to contact once the estimated
stiffness ``K^_e`` of one axis crosses a threshold: ``X(sigma) = X_free + h(sigma) (X_contact -
X_free)``, ``h`` the C1 smoothstep, ``sigma`` moving at a constant rate, and ``D_d = max(2 zeta
sqrt(K_d M_d), D_d,min)``. docs/design/target_model.md explains the schedule, the damping
floor and the rate limits.
"""

import math
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import LeafSystem

from mfi_drake._jit import jitable, njit
from mfi_drake._packed import PackedLayout
from mfi_drake.errors import check_diagonal, check_positive, require

__all__ = [
    "OUTPUTS",
    "SCHEDULE",
    "TargetModelConfig",
    "TargetModelScheduler",
    "damping_from_rule",
    "admitted_in_full_at",
    "force_admission",
    "force_controlled_axes",
    "force_gain_at_force_control",
    "switching_force_gain",
    "pure_force_axes",
    "schedule_outputs",
    "smoothstep",
    "smoothstep_slope",
]

_SMOOTHSTEP_PEAK_SLOPE = 1.5  # max of h'(sigma) = 6 sigma (1 - sigma)

#: The schedule's constants: free-space diagonals, their changes to contact, and the damping
#: rule's ratio and floor (6 each).
SCHEDULE = PackedLayout("target_model_schedule", [
    ("Md", 6), ("dMd", 6), ("Kd", 6), ("dKd", 6), ("Kf", 6), ("dKf", 6), ("zeta", 6),
    ("Dd_min", 6)])
#: The scheduler's outputs in port order: one discrete-state group each.
OUTPUTS = PackedLayout("target_model_outputs", [
    ("Md", 6), ("Dd", 6), ("Kd", 6), ("Kf", 6), ("Md_dot", 6), ("Kd_dot", 6),
    ("passivity_margin", 12), ("passive", 1), ("blend", 1)])
#: The fields' offsets by name (a global tuple: compile-time constants for numba).
_S = namedtuple("ScheduleOffsets", SCHEDULE.names)(*map(SCHEDULE.offset, SCHEDULE.names))
_O = namedtuple("OutputOffsets", OUTPUTS.names)(*map(OUTPUTS.offset, OUTPUTS.names))


@dataclass
class TargetModelConfig:
    """Target model (17) in free space and in contact, and the switch between them.

    Diagonals are 6-vectors, translation (x, y, z) then rotation, world frame. Defaults are
    the paper's C1 values (Sec. IV).
    """

    Md: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01])  # kg
    Kd: list[float] = field(default_factory=lambda: [300.0, 300.0, 300.0, 0.5, 0.5, 0.5])  # N/m
    Kf: list[float] = field(default_factory=lambda: [0.0] * 6)  # free-space force gain
    Md_contact: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01])
    Kd_contact: list[float] = field(default_factory=lambda: [300.0, 300.0, 50.0, 0.5, 0.5, 0.5])
    # Negative presses harder when F_ext < F_r.
    Kf_contact: list[float] = field(default_factory=lambda: [0.0, 0.0, -0.5, 0.0, 0.0, 0.0])
    zeta: list[float] = field(default_factory=lambda: [1.0] * 6)  # D_d = 2 zeta sqrt(K_d M_d)
    # N s/m; N m s/rad: binds only where K_d is near 0 (force axes).
    Dd_min: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 0.02, 0.02, 0.02])
    Ke_switch: float = 10.0  # N/m, threshold on the estimate K^_e
    switch_axis: int = 2  # translational axis of K^_e that triggers (0 x, 1 y, 2 z)
    require_in_contact: bool = False  # also require in_contact (> 0.5) to latch
    release_on_contact_loss: bool = False  # back to free space when in_contact drops
    T_switch: float = 1.0  # s, nominal duration of a transition (Fig. 3)
    # Largest rates of a K_d and an M_d increase (N/m/s; kg/s): stretch the transition.
    Kd_rate_max: list[float] = field(
        default_factory=lambda: [1000.0, 1000.0, 1000.0, 5.0, 5.0, 5.0])
    Md_rate_max: list[float] = field(
        default_factory=lambda: [2.0, 2.0, 2.0, 0.02, 0.02, 0.02])
    period: float = 0.001  # s

    def validate(self, path: str = "target_model") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        check_diagonal(self.Md, f"{path}.Md", 6, sign="positive")
        check_diagonal(self.Md_contact, f"{path}.Md_contact", 6, sign="positive")
        kd = check_diagonal(self.Kd, f"{path}.Kd", 6, sign="nonnegative")
        kd_c = check_diagonal(self.Kd_contact, f"{path}.Kd_contact", 6, sign="nonnegative")
        check_diagonal(self.Kf, f"{path}.Kf", 6, sign="any")
        check_diagonal(self.Kf_contact, f"{path}.Kf_contact", 6, sign="any")
        check_diagonal(self.zeta, f"{path}.zeta", 6, sign="positive")
        dd_min = check_diagonal(self.Dd_min, f"{path}.Dd_min", 6, sign="nonnegative")
        undamped = [i for i in range(6)
                    if dd_min[i] == 0.0 and (kd[i] == 0.0 or kd_c[i] == 0.0)]
        require(not undamped, f"{path}.Dd_min",
                f"must be > 0 on axes where Kd or Kd_contact is 0 (axes {undamped}): "
                "otherwise the force-controlled axis is undamped")
        check_positive(self.Ke_switch, f"{path}.Ke_switch", allow_zero=True)
        require(isinstance(self.switch_axis, int) and not isinstance(self.switch_axis, bool)
                and self.switch_axis in (0, 1, 2), f"{path}.switch_axis",
                f"must be 0, 1 or 2 (got {self.switch_axis!r})")
        for flag in ("require_in_contact", "release_on_contact_loss"):
            require(isinstance(getattr(self, flag), bool), f"{path}.{flag}", "must be a bool")
        check_positive(self.T_switch, f"{path}.T_switch")
        check_diagonal(self.Kd_rate_max, f"{path}.Kd_rate_max", 6, sign="positive")
        check_diagonal(self.Md_rate_max, f"{path}.Md_rate_max", 6, sign="positive")
        check_positive(self.period, f"{path}.period")


def force_controlled_axes(config: TargetModelConfig) -> np.ndarray:
    """The axes (6 bools) along which (17) regulates the contact force: ``K_f != 0`` in free
    space or in contact. Elsewhere (17) is a pure motion model."""
    return (np.asarray(config.Kf, float) != 0.0) | (np.asarray(config.Kf_contact, float) != 0.0)


def pure_force_axes(config: TargetModelConfig) -> np.ndarray:
    """The axes (6 bools) where (17) in contact is a pure force model: contact ``K_d = 0``
    and contact ``K_f != 0``."""
    return (np.asarray(config.Kd_contact, float) == 0.0) & \
        (np.asarray(config.Kf_contact, float) != 0.0)


def force_gain_at_force_control(Kf_free, Kf_contact) -> np.ndarray:
    """``K_f^force`` (6): per axis the contact ``K_f`` where it is non-zero, else the
    free-space one (0 on a pure motion axis)."""
    Kf_free, Kf_contact = np.asarray(Kf_free, float), np.asarray(Kf_contact, float)
    return np.where(Kf_contact != 0.0, Kf_contact, Kf_free)


def switching_force_gain(Kf_free, Kf_contact) -> np.ndarray | None:
    """:func:`force_gain_at_force_control` of a target model that switches (``K_f`` moves to
    ``K_f,contact`` on some axis), else None: a fixed model (c3, c4's inner loop) has no
    motion phase in contact, so nothing is admitted in step with it or held."""
    if np.array_equal(np.asarray(Kf_free, float), np.asarray(Kf_contact, float)):
        return None
    return force_gain_at_force_control(Kf_free, Kf_contact)


@jitable
def force_admission(Kf, Kf_force, full=1.0):
    """``w`` (6) per axis: the switch's progress ``K_f,i(t) / K_f,i^force`` over ``full``,
    clipped to [0, 1], 0 where ``K_f^force = 0``. With ``full = 1`` (the default) ``w`` is the
    progress itself; a smaller ``full`` (:func:`admitted_in_full_at`) reaches 1 early in the
    switch."""
    w = np.zeros(len(Kf))
    for i in range(len(Kf)):
        if Kf_force[i] != 0.0:
            w[i] = min(max(Kf[i] / (Kf_force[i] * full), 0.0), 1.0)
    return w


def admitted_in_full_at(admission_time: float, config: TargetModelConfig) -> float:
    """The switch's progress ``h(sigma)`` (:func:`smoothstep`) at which a force admitted over
    ``admission_time`` (s) from the switch's start is admitted in full: ``h(admission_time /
    T)``, ``T`` the duration of the engaging transition (:func:`transition_duration`); 1 (in
    step with the whole switch) for a time at or beyond ``T``."""
    require(admission_time > 0.0, "model_reaching.force_admission_time",
            f"must be > 0 (got {admission_time!r})")
    T = transition_duration(config.Kd, config.Kd_contact, config.Md, config.Md_contact, config)
    if admission_time >= T:
        return 1.0
    return float(smoothstep(admission_time / T))


@jitable
def smoothstep(sigma):
    """The C1 smoothstep ``h(sigma) = 3 sigma^2 - 2 sigma^3`` on [0, 1], clamped outside."""
    s = min(max(sigma, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


@jitable
def smoothstep_slope(sigma):
    """``h'(sigma) = 6 sigma (1 - sigma)`` on (0, 1), 0 outside."""
    if sigma <= 0.0 or sigma >= 1.0:
        return 0.0
    return 6.0 * sigma * (1.0 - sigma)


@jitable
def damping_from_rule(Md, Kd, zeta, Dd_min):
    """``D_d = max(2 zeta sqrt(K_d M_d), D_d,min)`` of one axis (Sec. IV's rule, floored)."""
    Dd = 2.0 * zeta * math.sqrt(max(Kd, 0.0) * Md)
    return Dd_min if Dd < Dd_min else Dd


@njit
def schedule_outputs(sigma, sigma_rate, schedule, out):
    """Every output of the scheduler at blend ``sigma`` moving at ``sigma_rate`` (1/s), into
    ``out`` (:data:`OUTPUTS`): the diagonals of (17) ``X = X_free + h(sigma) dX`` and
    ``D_d`` by :func:`damping_from_rule`; their rates ``h'(sigma) sigma' dX``; Remark 6's
    margins ``[2 D_d - M_d'; -K_d']``, ``passive`` = 1 while all are >= 0; ``h(sigma)``.
    ``schedule`` is the :data:`SCHEDULE` vector."""
    h = smoothstep(sigma)
    rate = smoothstep_slope(sigma) * sigma_rate
    passive = True
    for i in range(6):
        Md = schedule[_S.Md + i] + h * schedule[_S.dMd + i]
        Kd = schedule[_S.Kd + i] + h * schedule[_S.dKd + i]
        Dd = damping_from_rule(Md, Kd, schedule[_S.zeta + i], schedule[_S.Dd_min + i])
        Md_dot = rate * schedule[_S.dMd + i]
        Kd_dot = rate * schedule[_S.dKd + i]
        out[_O.Md + i], out[_O.Dd + i], out[_O.Kd + i] = Md, Dd, Kd
        out[_O.Kf + i] = schedule[_S.Kf + i] + h * schedule[_S.dKf + i]
        out[_O.Md_dot + i], out[_O.Kd_dot + i] = Md_dot, Kd_dot
        damping_margin, stiffness_margin = 2.0 * Dd - Md_dot, -Kd_dot
        out[_O.passivity_margin + i] = damping_margin
        out[_O.passivity_margin + 6 + i] = stiffness_margin
        passive = passive and damping_margin >= 0.0 and stiffness_margin >= 0.0
    out[_O.passive] = 1.0 if passive else 0.0
    out[_O.blend] = h


@njit
def _update_groups(sigma, latched, sigma_rate, schedule, out, groups):
    """The scheduler's discrete state at ``(sigma, latched)`` into ``groups`` (10 arrays):
    ``[sigma, latched]``, then the outputs of :func:`schedule_outputs` (via ``out``)."""
    groups[0][0], groups[0][1] = sigma, 1.0 if latched else 0.0
    schedule_outputs(sigma, sigma_rate, schedule, out)
    k = 0
    for g in range(1, len(groups)):
        for i in range(groups[g].shape[0]):
            groups[g][i] = out[k]
            k += 1


def transition_duration(K_from, K_to, M_from, M_to, config: TargetModelConfig) -> float:
    """Duration (s) of one transition: ``T_switch``, stretched so that the peak slope of an
    increase, ``1.5 dX / T``, stays below ``Kd_rate_max`` (``Md_rate_max`` for M_d)."""
    up_K = np.maximum(np.asarray(K_to, float) - np.asarray(K_from, float), 0.0)
    up_M = np.maximum(np.asarray(M_to, float) - np.asarray(M_from, float), 0.0)
    return float(max(config.T_switch,
                     _SMOOTHSTEP_PEAK_SLOPE * float(np.max(up_K / np.asarray(config.Kd_rate_max))),
                     _SMOOTHSTEP_PEAK_SLOPE * float(np.max(up_M / np.asarray(config.Md_rate_max)))))


class TargetModelScheduler(LeafSystem):
    """Switches the target model (17) from free-space to contact values (Remark 6, Fig. 3).

    .. pydrake_system::

        name: TargetModelScheduler
        input_ports:
        - Ke_hat
        - in_contact
        output_ports:
        - Md
        - Dd
        - Kd
        - Kf
        - Md_dot
        - Kd_dot
        - passivity_margin
        - passive
        - blend

    Inputs: ``Ke_hat`` (3, N/m), ``in_contact`` (1, > 0.5 = contact). Discrete state, updated
    every ``period``: group 0 ``[sigma, latched]``, then one group per output (port order,
    :data:`OUTPUTS`, computed by :func:`schedule_outputs` when group 0 changes), declared as
    state output ports (no direct feedthrough; a context set from outside must set all
    groups). ``Ke_hat[switch_axis] >= Ke_switch`` (and ``in_contact`` if
    ``require_in_contact``) latches; with ``release_on_contact_loss`` a dropped ``in_contact``
    unlatches. ``sigma`` moves by ``period / T`` per update, ``T`` the rate-limited duration of
    that direction.
    """

    def __init__(self, config: TargetModelConfig | None = None):
        super().__init__()
        self._config = config = config if config is not None else TargetModelConfig()
        config.validate("target_model")
        free = {name: np.asarray(getattr(config, name), float) for name in ("Md", "Kd", "Kf")}
        self._schedule = SCHEDULE.pack(
            **free, dMd=np.subtract(config.Md_contact, free["Md"]),
            dKd=np.subtract(config.Kd_contact, free["Kd"]),
            dKf=np.subtract(config.Kf_contact, free["Kf"]), zeta=config.zeta,
            Dd_min=config.Dd_min)
        #: Durations (s) of the free-space -> contact and contact -> free-space transitions
        #: after rate limiting, and whether each keeps Remark 6's conditions.
        self.engage_duration = self._T_engage = transition_duration(
            config.Kd, config.Kd_contact, config.Md, config.Md_contact, config)
        self.release_duration = self._T_release = transition_duration(
            config.Kd_contact, config.Kd, config.Md_contact, config.Md, config)
        self.engage_is_passive = self._direction_is_passive(1.0 / self._T_engage)
        self.release_is_passive = self._direction_is_passive(-1.0 / self._T_release)
        self._Ke_port = self.DeclareVectorInputPort("Ke_hat", 3)
        self._contact_port = self.DeclareVectorInputPort("in_contact", 1)
        self._state_index = self.DeclareDiscreteState(2)  # [sigma, latched]
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        self._outputs = {}
        for name, value in self.outputs_at(0.0, False).items():
            self._outputs[name] = self.DeclareStateOutputPort(name,
                                                              self.DeclareDiscreteState(value))
        # Scratch of the update (carries nothing: rewritten whole before each copy into the
        # update's result): the packed outputs and every group of the discrete state.
        self._out = OUTPUTS.zeros()
        self._scratch = self.AllocateDiscreteVariables()
        self._scratch_groups = tuple(self._scratch.get_mutable_value(i)
                                     for i in range(self._scratch.num_groups()))

    def _direction_is_passive(self, sigma_rate: float) -> bool:
        out = OUTPUTS.zeros()
        for sigma in np.linspace(0.0, 1.0, 101)[1:-1]:
            schedule_outputs(sigma, sigma_rate, self._schedule, out)
            if out[_O.passive] < 0.5:
                return False
        return True

    def _sigma_rate(self, sigma: float, latched: bool) -> float:
        if latched and sigma < 1.0:
            return 1.0 / self._T_engage
        if not latched and sigma > 0.0:
            return -1.0 / self._T_release
        return 0.0

    def outputs_at(self, sigma: float, latched: bool) -> dict:
        """Every output at state ``(sigma, latched)``: ``{name: array}``."""
        out = OUTPUTS.zeros()
        schedule_outputs(sigma, self._sigma_rate(sigma, latched), self._schedule, out)
        return {name: out[OUTPUTS.slice(name)] for name in OUTPUTS.names}

    def matrices(self, sigma: float) -> tuple[np.ndarray, ...]:
        """``(M_d, D_d, K_d, K_f)`` diagonals at blend ``sigma``."""
        out = self.outputs_at(sigma, True)
        return out["Md"], out["Dd"], out["Kd"], out["Kf"]

    def _latched(self, context, sigma: float, was_latched: bool) -> bool | None:
        """The latch after this update, or None when the state cannot change (settled)."""
        config = self._config
        if not was_latched:
            # NaN compares False: an invalid estimate never latches.
            latched = float(self._Ke_port.Eval(context)[config.switch_axis]) >= \
                config.Ke_switch and (not config.require_in_contact
                                      or float(self._contact_port.Eval(context)[0]) > 0.5)
            return None if not latched and sigma == 0.0 else latched
        if not config.release_on_contact_loss:
            return None if sigma == 1.0 else True
        return float(self._contact_port.Eval(context)[0]) > 0.5

    def _update(self, context, discrete_state) -> None:
        """Latch rule and sigma step; nothing is written when the state does not change
        (``discrete_state`` starts as a copy of the current state)."""
        sigma, latched_value = discrete_state.value(self._state_index).tolist()
        was_latched = latched_value > 0.5
        latched = self._latched(context, sigma, was_latched)
        if latched is None:
            return
        new_sigma = min(max(sigma + self._sigma_rate(sigma, latched) * self._config.period,
                            0.0), 1.0)
        if new_sigma == sigma and latched == was_latched:
            return
        _update_groups(new_sigma, latched, self._sigma_rate(new_sigma, latched),
                       self._schedule, self._out, self._scratch_groups)
        discrete_state.SetFrom(self._scratch)
