"""Configuration of the MPC replanner ((15)-(16), Sec. IV's gains and bounds).

The discretisation these fields parametrise and the reasons for the choices:
``docs/design/replanner.md``.
"""

from dataclasses import dataclass, field

from mfi_drake.errors import (
    check_bounds,
    check_diagonal,
    check_positive,
    check_vector,
    require,
)

LENGTH_SCALE = 1e-3  # m: solver variables are in mm (OSQP tolerances then read in mm)

ANCHOR_VELOCITY_CHOICES = ("mismatch", "plan", "measured")
ENVIRONMENT_AXES_CHOICES = ("force_axes", "all")
FORCE_REFERENCE_CHOICES = ("desired_on_pure_force_axes", "planned")
MOTION_IN_CONTACT_CHOICES = ("from_tip", "planned")


@dataclass
class ReplannerConfig:
    """Configuration of the MPC replanner ((15)-(16) and Sec. IV's values)."""

    period: float = 0.005  # s, T_sr, also the knot spacing
    horizon: float = 0.05  # s, t_p, a positive multiple of the period (0.05 s: 10 knots)
    # Weights of (15), diagonal: Q >= 0 on position errors (per m^2), R > 0 on force errors
    # (per N^2); paper Q = I, R = I / 2000^2.
    Q: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    R: list[float] = field(default_factory=lambda: [1.0 / 2000.0**2] * 3)
    xd_min: list[float] = field(default_factory=lambda: [-0.2] * 3)  # m/s
    xd_max: list[float] = field(default_factory=lambda: [0.2] * 3)  # m/s
    xdd_min: list[float] = field(default_factory=lambda: [-3.0] * 3)  # m/s^2
    xdd_max: list[float] = field(default_factory=lambda: [3.0] * 3)  # m/s^2
    F_min: list[float] = field(default_factory=lambda: [-50.0] * 3)  # N, force on the tool
    F_max: list[float] = field(default_factory=lambda: [50.0] * 3)  # N, force on the tool
    # OSQP settings (https://osqp.org/docs/interfaces/solver_settings.html), on the
    # normalised program (variables in mm: eps_abs 1e-3 = 1 um).
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 1000  # reaching it takes the relaxed solve, then the fallback
    polish: bool = True
    check_termination: int = 5  # iterations between convergence checks
    adaptive_rho_interval: int = 25  # iterations between rho updates
    scaling: int = 0  # Ruiz equilibration iterations (0: the program is pre-normalised)
    rho: float = 1.0  # ADMM step size (initial; adapted)
    # The velocity anchor of (16): "measured" (x_r'(t0) = x'(t0)), "plan" (the held plan's
    # velocity at t0) or "mismatch" (measured on an axis where the two differ by more than
    # anchor_velocity_mismatch, m/s; plan otherwise).
    anchor_velocity: str = "mismatch"
    anchor_velocity_mismatch: float = 0.02  # m/s
    # Unilateral contact: F_r never pulls against the push direction (the push_sign input,
    # else the sign of F_d); unilateral_reach in (0, 1] is the fraction of the acceleration
    # bound the plan must use to regain that sign when anchored on the wrong side.
    unilateral: bool = True
    unilateral_reach: float = 0.5
    # A failed solve is retried once without the force bounds; false keeps the held plan.
    relax_force_bounds: bool = True
    # N/m: with the Kd input, Q_i is scaled by K_d,i / (K_d,i + Q_stiffness).
    Q_stiffness: float = 300.0
    # The axes whose plan conforms to the estimate (16): "force_axes" (where the target
    # model regulates the force; the others plan as in free space) or "all" (the paper).
    environment_axes: str = "force_axes"
    # On the pure force axes (contact K_d = 0, K_f != 0): "desired_on_pure_force_axes" gives
    # them C2's reference x_r = x_d, F_r = F_d once K_d there is 0; "planned" plans them.
    force_reference: str = "desired_on_pure_force_axes"
    # On the held motion axes (translational, K_f^force = 0, where the target model switches)
    # in contact once the switch has begun: "planned" plans them as in free space; "from_tip"
    # gives x_r = x(t0) + x_d - x_d(t0), x_r' = x_d', x_r'' = x_d'', F_r = F_d (the desired
    # motion from where the tip is, re-anchored every period).
    motion_in_contact: str = "planned"

    def validate(self, path: str) -> None:
        period = check_positive(self.period, f"{path}.period")
        horizon = check_positive(self.horizon, f"{path}.horizon")
        ratio = horizon / period
        require(ratio <= 200.0, f"{path}.horizon",  # a QP of that many knots per replan
                f"must be at most 200 periods (got {ratio:.3g})")
        require(ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) < 1e-6, f"{path}.horizon",
                f"must be a positive multiple of the period {period:g} s (got {horizon:g} s)")
        check_diagonal(self.Q, f"{path}.Q", 3, sign="nonnegative")
        check_diagonal(self.R, f"{path}.R", 3, sign="positive")
        for low_name, high_name in (("xd_min", "xd_max"), ("xdd_min", "xdd_max"),
                                    ("F_min", "F_max")):
            low = check_vector(getattr(self, low_name), f"{path}.{low_name}", 3)
            high = check_vector(getattr(self, high_name), f"{path}.{high_name}", 3)
            for i in range(3):
                check_bounds(low[i], high[i], f"{path}.{low_name}")
        require(self.anchor_velocity in ANCHOR_VELOCITY_CHOICES, f"{path}.anchor_velocity",
                f"must be one of {list(ANCHOR_VELOCITY_CHOICES)} (got {self.anchor_velocity!r})")
        check_positive(self.anchor_velocity_mismatch, f"{path}.anchor_velocity_mismatch")
        require(isinstance(self.unilateral, bool), f"{path}.unilateral", "must be true or false")
        require(isinstance(self.relax_force_bounds, bool), f"{path}.relax_force_bounds",
                "must be true or false")
        check_positive(self.Q_stiffness, f"{path}.Q_stiffness")
        require(self.environment_axes in ENVIRONMENT_AXES_CHOICES, f"{path}.environment_axes",
                f"must be one of {list(ENVIRONMENT_AXES_CHOICES)} "
                f"(got {self.environment_axes!r})")
        require(self.force_reference in FORCE_REFERENCE_CHOICES, f"{path}.force_reference",
                f"must be one of {list(FORCE_REFERENCE_CHOICES)} "
                f"(got {self.force_reference!r})")
        require(self.motion_in_contact in MOTION_IN_CONTACT_CHOICES, f"{path}.motion_in_contact",
                f"must be one of {list(MOTION_IN_CONTACT_CHOICES)} "
                f"(got {self.motion_in_contact!r})")
        reach = check_positive(self.unilateral_reach, f"{path}.unilateral_reach")
        require(reach <= 1.0, f"{path}.unilateral_reach", f"must be in (0, 1] (got {reach:g})")
        check_positive(self.eps_abs, f"{path}.eps_abs", allow_zero=True)
        check_positive(self.eps_rel, f"{path}.eps_rel", allow_zero=True)
        require(isinstance(self.max_iter, int) and self.max_iter >= 1, f"{path}.max_iter",
                f"must be an integer >= 1 (got {self.max_iter!r})")
        require(isinstance(self.polish, bool), f"{path}.polish", "must be true or false")
        for name in ("check_termination", "adaptive_rho_interval"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1, f"{path}.{name}",
                    f"must be an integer >= 1 (got {value!r})")
        require(isinstance(self.scaling, int) and self.scaling >= 0, f"{path}.scaling",
                f"must be an integer >= 0 (got {self.scaling!r})")
        check_positive(self.rho, f"{path}.rho")

    @property
    def num_intervals(self) -> int:
        """N = t_p / T_sr."""
        return int(round(self.horizon / self.period))


