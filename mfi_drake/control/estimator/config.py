"""Configuration of the RLS environment estimator, (10)-(14), with the paper's values (Sec. IV).
The equations are in :mod:`mfi_drake.control.estimator.equations`; the choices behind the
defaults in ``docs/design/estimator.md``."""

from dataclasses import dataclass, field

import numpy as np

from mfi_drake.errors import (
    check_diagonal,
    check_finite,
    check_interval,
    check_positive,
    require,
)

__all__ = ["FORGETTING_LAWS", "RlsConfig"]

#: The forgetting laws of (13) (``RlsConfig.forgetting``).
FORGETTING_LAWS = ("exponential", "directional")


@dataclass
class RlsConfig:
    """Parameters of the RLS environment estimator (paper values, Sec. IV)."""

    Gamma0: list[float] = field(default_factory=lambda: [1000.0, 1000.0])
    """Diagonal of Gamma(0) for [K_e L, D_e L] on every axis (N^2, (N s)^2 per N^2: the
    parameters of the regressor normalised by ``length_scale``)."""
    Gamma0_offset: float = 1000.0
    """Initial variance of the force offset b = K_e (x_latch - x_e) (N^2 per N^2, the same
    weak prior as Gamma0; 0 = the paper's two-parameter law with x_e fixed at the latch)."""
    length_scale: float = 1.0e-3
    """L (m) normalising the regressor (11), phi = [(x - x_latch) / L, x' / L, 1]: the order of
    a contact deflection, so that Gamma0 is a weak prior for every parameter. 1.0 = the
    paper's law read in SI units (regressor in m and m/s)."""
    mu1: float = 0.9996
    """Forgetting factor per sample, 0 < mu1 <= 1 (memory T_s / (1 - mu1) = 2.5 s)."""
    mu2: float = 0.9996
    """Data weight per sample, 0 < mu2 <= 2."""
    rho_M: float = 1.0e4
    """Wind-up bound on lambda_max(Gamma): 10x Gamma(0), i.e. the adaptation gain may grow one
    decade under forgetting without excitation (about 5.8 s from Gamma(0)) before it freezes."""
    period: float = 0.001
    """Update period T_s (s)."""
    Ke_prior: float = 0.0
    """Stiffness output before contact (N/m), the paper's free-space prior."""
    De_prior: float = 0.001
    """Damping output before contact and D_e's initial estimate (N s/m)."""
    contact_force_on: float = 1.0
    """Force-norm threshold declaring contact (N); above the +-0.2 N noise norm (0.35 N)."""
    contact_force_off: float = 0.5
    """Force-norm threshold releasing contact (N); hysteresis, above the 0.35 N noise norm so a
    free tool is recognised deterministically."""
    contact_samples_on: int = 3
    """Consecutive samples above contact_force_on to declare contact (debounce, = latch window).
    The noise (+-0.2 N per axis) never crosses 1 N, so the count rejects one-sample spikes: at
    the fault model's 0.5 % spike rate, 3 in a row come once in 2.2 h at 1 kHz (2: once in
    40 s). Each sample is 0.1 mm of travel at 0.1 m/s before the controller knows of the
    contact (docs/design/estimator.md)."""
    contact_samples_off: int = 20
    """Consecutive samples below contact_force_off to release contact."""
    Ke_min: float = 0.0
    """Lower clamp of the K_e output (N/m); the environment is passive."""
    De_min: float = 0.0
    """Lower clamp of the D_e output (N s/m)."""
    xe_correction_max: float = 0.005
    """Bound on |x^_e - x_latch| = |b^ / K^_e| (m); beyond it the output is clipped (soft or
    barely identified surfaces)."""
    push_sign_threshold: float = 0.25
    """|latch-window mean force on the tool| (N) above which an axis gets a push sign
    (``push_sign`` output, unilateral contact); below it the sign is 0."""
    forgetting: str = "directional"
    """The forgetting of (13): ``"directional"`` (Kulhavy's directional forgetting, the
    default: information forgotten only along the regressor of the new sample, so an
    unexcited direction neither winds up nor drifts) or ``"exponential"`` (the paper's law:
    every direction of Gamma forgotten by mu1 per sample, frozen at rho_M). Why directional
    is the default: docs/design/estimator.md."""

    def validate(self, path: str) -> None:
        """Raises ConfigError naming ``{path}.<field>`` and the rule broken."""
        check_interval(self.mu1, f"{path}.mu1", 0.0, 1.0, low_open=True)
        check_interval(self.mu2, f"{path}.mu2", 0.0, 2.0, low_open=True)
        rho = check_positive(self.rho_M, f"{path}.rho_M")
        gamma0 = check_diagonal(self.Gamma0, f"{path}.Gamma0", 2, sign="positive")
        require(bool(np.all(gamma0 < rho)), f"{path}.Gamma0",
                f"must be below rho_M = {rho:g} (0 < Gamma(0) < rho_M I; got {gamma0.tolist()})")
        offset = check_positive(self.Gamma0_offset, f"{path}.Gamma0_offset", allow_zero=True)
        require(offset < rho, f"{path}.Gamma0_offset",
                f"must be below rho_M = {rho:g} (got {offset:g})")
        check_positive(self.length_scale, f"{path}.length_scale")
        check_positive(self.period, f"{path}.period")
        check_positive(self.Ke_prior, f"{path}.Ke_prior", allow_zero=True)
        check_positive(self.De_prior, f"{path}.De_prior", allow_zero=True)
        on = check_positive(self.contact_force_on, f"{path}.contact_force_on")
        off = check_positive(self.contact_force_off, f"{path}.contact_force_off")
        require(off <= on, f"{path}.contact_force_off",
                f"must not exceed contact_force_on = {on:g} (hysteresis; got {off:g})")
        for name in ("contact_samples_on", "contact_samples_off"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                    f"{path}.{name}", f"must be an integer >= 1 (got {value!r})")
        check_finite(self.Ke_min, f"{path}.Ke_min")
        check_finite(self.De_min, f"{path}.De_min")
        check_positive(self.xe_correction_max, f"{path}.xe_correction_max")
        check_positive(self.push_sign_threshold, f"{path}.push_sign_threshold")
        require(self.forgetting in FORGETTING_LAWS, f"{path}.forgetting",
                f"must be one of {list(FORGETTING_LAWS)} (got {self.forgetting!r})")
