"""Configuration of the robust model-reaching law, (20) and (25)-(30)."""

from dataclasses import dataclass, field

import numpy as np

from mfi_drake.errors import (
    check_diagonal,
    check_finite,
    check_interval,
    check_positive,
    check_vector,
    require,
)
from mfi_drake.robot import panda

__all__ = ["EXTERNAL_FORCE_CHOICES", "FORCE_ADMISSION_CHOICES", "ModelReachingConfig"]

#: ``ModelReachingConfig.external_force``: the axes whose measured force the law cancels.
EXTERNAL_FORCE_CHOICES = ("force_axes", "all")
#: ``ModelReachingConfig.force_admission``: how much of it, over the target model's switch.
FORCE_ADMISSION_CHOICES = ("full", "target_model")


@dataclass
class ModelReachingConfig:
    """Gains and limits of the robust model-reaching law (25)-(30); paper values where given."""

    K_s: list[float] = field(default_factory=lambda: [15.0, 15.0, 15.0, 15.0, 15.0, 1.0])
    """Reaching gain K_s of (25) (N s/m; N m s/rad), positive definite for Theorem 2 (0 is
    accepted: certify's no-reaching negative control). The paper's 15 I, but 1 about world z
    (the design page says why)."""
    F1: list[float] = field(default_factory=lambda: [0.1] * 6)
    """F1 of (20) (1/s); must equal the compensator's."""
    F2: list[float] = field(default_factory=lambda: [10.0] * 6)
    """F2 of (20) (1/s), non-singular; must equal the compensator's."""
    bounds: str = "measured"
    """Source of the bounds of (27): "measured" (at build time, the controller's model against
    the plant's, :mod:`.bounds`; written to run.json) or "fixed" (the four numbers below)."""
    delta_MO: float = 0.5
    """Fixed bound of the task inertia error |M^_O - M_O| (kg) of (27) (bounds: fixed)."""
    delta_CO: float = 0.5
    """Fixed bound of the Coriolis error |C^_O - C_O| (kg/s) of (27) (bounds: fixed)."""
    delta_GO: float = 2.0
    """Fixed bound of the gravity error |G^_O - G_O| (N) of (27) (bounds: fixed)."""
    delta_F: float = 1.0
    """Fixed bound of friction error plus disturbance |F^_f - F_f| + |F~| (N) of (27)."""
    bounds_samples: int = 48
    """Measured bounds: number of sampled configurations (the first is the start q0)."""
    bounds_q_spread: float = 0.2
    """Measured bounds: configurations q0 + U(-spread, spread) per joint (rad)."""
    bounds_v_fraction: float = 0.6
    """Measured bounds: joint velocities U(-1, 1) times this fraction of V_MAX."""
    epsilon: float = 0.5
    """Margin epsilon of (27) (N)."""
    d_max: float = 0.0
    """Cap on the robust gain d of (27) (N); 0 = no cap (where a cap binds, the premise of
    Theorem 2 does not hold)."""
    robust_axis_scale: list[float] = field(
        default_factory=lambda: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01])
    """Metric ``W = S^2`` of the task coordinates of the robust term, (27) and Theorem 2 (1;
    m^2 for rotation: rotation as arc length at ``sqrt(W)`` = 0.1 m). The law is
    ``d W s / max(|s|_W, phi)``, ``|s|_W = sqrt(s^T W s)``; all 1 is the paper's law."""
    boundary_layer: float = 0.02
    """Smallest boundary-layer width phi on ``|s|_W`` (m/s); 0 with ``layer_gain_max = 0`` is
    the pure sign law. The width is ``phi = max(boundary_layer, d / layer_gain_max)``."""
    layer_gain_max: float = 50.0
    """Largest damping ``d/phi`` of the boundary layer (N s/m on ``|s|_W``; 0.5 N m s/rad on
    rotation with ``W = 0.01``); 0 = a fixed width ``boundary_layer``. Chosen for stability at
    1 kHz with a one-sample delay (the design page's measurements)."""
    external_force: str = "force_axes"
    """Which components of the measured ``[F_ext; M_ext]`` the law (25)/(30) cancels
    (``P``): ``"force_axes"`` only those along which the target model regulates the force
    (``K_f != 0``), ``"all"`` every axis (the paper's literal law). The design page says
    why the default is the first."""
    force_admission: str = "target_model"
    """How much of the measured force the law cancels along those axes while a switching
    target model moves from motion to force control: ``"target_model"``, from the switch's
    start (none in motion control: (17) has no port for a contact force there, so a force
    measured before the contact is recognised is a disturbance the reaching law resists), in
    full ``force_admission_time`` later (:func:`.equations.force_admission`); or ``"full"``
    from the first touch, as (30) prints (the tool is then rigid against the surface until
    the switch reacts). A target model that does not switch (c3, c4's inner loop) is
    cancelled in full either way. The design page has the measurements."""
    force_admission_time: float = 0.02
    """With ``force_admission = "target_model"``: the time (s) from the switch's start by which
    the force is admitted in full, ``w = min(1, h / h(force_admission_time / T))`` of the
    switch's progress ``h`` (:func:`mfi_drake.control.target_model.admitted_in_full_at`); at
    least the switch's duration ``T``: in step with the whole switch. 0.02 s: the rise time of
    an impact, a quarter period of the arm's reflected 3.2 kg on the stiff case2 surface
    (``(pi/2) sqrt(3.2 kg / 20 kN/m)``); shorter makes the arm rigid while the impact rises,
    longer leaves the normal axis soft into the stuck phase (the design page's table)."""
    contact_nulling_rate: float = 2.0
    """Rate (1/s) at which, in contact (the estimator's ``in_contact``), the law takes back
    its push on the translational axes whose measured force it does not cancel (the motion
    axes): it cancels ``F_null`` there, ``F_null' = -rate F_ext``
    (:func:`.equations.contact_nulling_step`), so a contact held by friction is left with no
    tangential force (time constant ``1 / rate``); out of contact ``F_null`` decays at the
    same rate. 0: off (the force there is a disturbance only). 2/s: slow against the
    motion loop and the stuck contact's modes (10 Hz and up), fast against a hold of
    seconds (the design page has the measurements)."""
    controller_model: str = "RL"
    """Inertial set of the controller's model: "RL" (estimated) or "G" (the exact one)."""
    mass_scale: float = 1.0
    """Factor on every link's mass and inertia of the controller's model (model error, (7))."""
    friction_compensation: bool = False
    """Add the [G] joint friction model tau^_f(q') (:func:`mfi_drake.robot.panda.joint_friction`)
    to the torque; only against a plant with friction (else it acts as negative damping)."""
    jdot_correction: bool = True
    """Use J'(q,q') q'_eq instead of the paper's J' q' in q''_eq of (30)."""
    orientation_reference: str = "tool_down"
    """"tool_down": R_d = RollPitchYaw(pi, 0, tool_down_yaw); "initial": the initial pose."""
    tool_down_yaw: float = -np.pi / 4
    """Yaw of the tool-down reference (rad); -pi/4 is the tool orientation at Q_HOME."""
    K_null: list[float] = field(default_factory=lambda: [10.0] * 7)
    """Null-space posture stiffness (N m/rad)."""
    D_null: list[float] = field(default_factory=lambda: [2.0] * 7)
    """Null-space joint damping (N m s/rad)."""
    q_null: list[float] = field(default_factory=lambda: panda.Q_HOME.tolist())
    """Null-space posture (rad)."""
    sigma_threshold: float = 0.05
    """Smallest singular value of J below which damping starts (m/rad, mixed units)."""
    lambda_damping: float = 0.05
    """Largest damping lambda of the pseudo-inverse (at sigma_min = 0)."""
    tau_max: list[float] = field(default_factory=lambda: panda.TAU_MAX.tolist())
    """Joint torque limits (N m), PANDA_FACTS section 2."""
    tau_rate_max: float = panda.TAU_RATE_MAX
    """Torque-rate limit (N m/s)."""
    joint_speed_limit: float = 0.6
    """Joint-speed guard: above this fraction of the Panda's V_MAX a joint gets extra damping
    (a safety layer beside (30): near a singularity (30) asks for more joint speed than the
    arm has). 0 disables the guard."""
    joint_speed_damping: list[float] = field(
        default_factory=lambda: [40.0, 40.0, 40.0, 40.0, 10.0, 10.0, 10.0])
    """Damping of the guard (N m s/rad) on the speed in excess of the limit."""
    period: float = 0.001
    """Control period (s)."""

    def validate(self, path: str = "model_reaching") -> None:
        """Raises ConfigError naming the dotted field for any invalid value."""
        check_diagonal(self.K_s, f"{path}.K_s", 6, sign="nonnegative")
        check_diagonal(self.F1, f"{path}.F1", 6, sign="any")
        check_diagonal(self.F2, f"{path}.F2", 6, sign="nonzero")
        require(self.bounds in ("measured", "fixed"), f"{path}.bounds",
                f"must be 'measured' or 'fixed' (got {self.bounds!r})")
        require(isinstance(self.bounds_samples, int) and 1 <= self.bounds_samples <= 10000,
                f"{path}.bounds_samples", "must be an integer in [1, 10000]")
        check_interval(self.bounds_q_spread, f"{path}.bounds_q_spread", 0.0, 1.0)
        check_interval(self.bounds_v_fraction, f"{path}.bounds_v_fraction", 0.0, 1.0)
        for name in ("delta_MO", "delta_CO", "delta_GO", "delta_F", "epsilon", "d_max",
                     "boundary_layer", "layer_gain_max", "lambda_damping"):
            check_positive(getattr(self, name), f"{path}.{name}", allow_zero=True)
        check_diagonal(self.robust_axis_scale, f"{path}.robust_axis_scale", 6,
                       sign="positive")
        require(self.external_force in EXTERNAL_FORCE_CHOICES, f"{path}.external_force",
                f"must be one of {list(EXTERNAL_FORCE_CHOICES)} (got {self.external_force!r})")
        require(self.force_admission in FORCE_ADMISSION_CHOICES, f"{path}.force_admission",
                f"must be one of {list(FORCE_ADMISSION_CHOICES)} "
                f"(got {self.force_admission!r})")
        check_positive(self.force_admission_time, f"{path}.force_admission_time")
        require(self.controller_model in panda.INERTIAL_SETS, f"{path}.controller_model",
                f"must be one of {list(panda.INERTIAL_SETS)} (got {self.controller_model!r})")
        require(0.1 <= check_positive(self.mass_scale, f"{path}.mass_scale") <= 10.0,
                f"{path}.mass_scale", f"must be in [0.1, 10] (got {self.mass_scale:g})")
        for name in ("friction_compensation", "jdot_correction"):
            require(isinstance(getattr(self, name), bool), f"{path}.{name}", "must be a bool")
        require(self.orientation_reference in ("tool_down", "initial"),
                f"{path}.orientation_reference",
                f"must be 'tool_down' or 'initial' (got {self.orientation_reference!r})")
        check_finite(self.tool_down_yaw, f"{path}.tool_down_yaw")
        check_diagonal(self.K_null, f"{path}.K_null", 7, sign="nonnegative")
        check_diagonal(self.D_null, f"{path}.D_null", 7, sign="nonnegative")
        q_null = check_vector(self.q_null, f"{path}.q_null", 7)
        require(bool(np.all(q_null >= panda.Q_MIN) and np.all(q_null <= panda.Q_MAX)),
                f"{path}.q_null", "must lie within the joint limits Q_MIN..Q_MAX")
        check_positive(self.sigma_threshold, f"{path}.sigma_threshold")
        tau_max = check_diagonal(self.tau_max, f"{path}.tau_max", 7, sign="positive")
        require(bool(np.all(tau_max <= panda.TAU_MAX)), f"{path}.tau_max",
                f"must not exceed the Panda's limits {panda.TAU_MAX.tolist()}")
        check_positive(self.tau_rate_max, f"{path}.tau_rate_max")
        check_interval(self.joint_speed_limit, f"{path}.joint_speed_limit", 0.0, 1.0)
        check_diagonal(self.joint_speed_damping, f"{path}.joint_speed_damping", 7,
                       sign="nonnegative")
        check_positive(self.period, f"{path}.period")
        require(check_positive(self.contact_nulling_rate, f"{path}.contact_nulling_rate",
                               allow_zero=True) * self.period < 1.0,
                f"{path}.contact_nulling_rate",
                f"must be below 1 / period = {1.0 / self.period:g} (got "
                f"{self.contact_nulling_rate:g})")
