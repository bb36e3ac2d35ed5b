"""Online estimation of the unknown Kelvin-Voigt environment, DIGEST section 4 (eqs. 10-14).

Per translational axis i the environment (8) is ``K_e (x - x_e) + D_e x' = F_e`` with
``F_e = -F_ext`` (CONTRIBUTING sign convention). Written in regressor form (10)-(11),
``F_e,i = phi_i^T theta_i``, ``phi_i = [x_i - x^_e,i, x'_i]``, ``theta_i = [K_e,i, D_e,i]``, the
parameters are identified with the recursive least-squares law (13) with the wind-up guard
``lambda_max(Gamma_i) < rho_M`` and the contact latch of Remark 4.

Discrete reading of the law (13) at the 1 kHz period
-----------------------------------------------------
The paper prints (13) in continuous time, ``theta^' = Gamma phi eps``,
``Gamma' = mu1 Gamma - mu2 Gamma phi phi^T Gamma``, but the values it uses
(``mu1 = mu2 = 0.9996`` at ``T_s = 1 ms``) and the admissible ranges it states
(``0 < mu1 <= 1``, ``0 < mu2 <= 2``) are those of the discrete-time "integral adaptation
algorithm with time-varying gain" (Landau et al., Adaptive Control), whose information form is the
exact discrete analogue of the printed law
(``d/dt Gamma^-1 = -mu1 Gamma^-1 + mu2 phi phi^T``)::

    Gamma_k^-1 = mu1 Gamma_{k-1}^-1 + mu2 phi_k phi_k^T            (mu1: forgetting factor,
                                                                       mu2: data weight)

which, by the matrix-inversion lemma, is::

    eps_k   = F_e,k - phi_k^T theta_{k-1}                             (a-priori error, (13))
    s_k     = mu1 / mu2 + phi_k^T Gamma_{k-1} phi_k
    theta_k = theta_{k-1} + Gamma_{k-1} phi_k eps_k / s_k      (= theta + mu2 Gamma_k phi eps)
    Gamma_k = (Gamma_{k-1} - Gamma_{k-1} phi_k phi_k^T Gamma_{k-1} / s_k) / mu1

``theta_k`` is then the exact minimiser of the performance index (12) with the weighting
``W(t, tau)^2 = mu2 mu1^((t - tau)/T_s)`` plus the prior ``Gamma(0)``: an exponential memory of
``T_s / (1 - mu1) = 2.5 s``. The continuous reading (mu1 = 0.9996 per second) does not converge
on this problem: with ``Gamma(0) = 1000`` and mm-scale deflections the adaptation rate
``Gamma |phi|^2`` is about 0.004 1/s (a time constant of minutes). While
``lambda_max(Gamma_{k-1}) >= rho_M`` the covariance is frozen (``Gamma' = 0`` of (13)) and the
parameter update uses the frozen gain in its a-posteriori (implicit) form
``theta_k = theta + Gamma phi eps / (1/mu2 + phi^T Gamma phi)``, which is contractive for any
gain. Without excitation (``phi ~ 0``) forgetting inflates ``Gamma`` by ``1/mu1`` per step until
``rho_M`` and then freezes it, so ``lambda_max(Gamma) < rho_M / mu1`` always (Theorem 1's
condition, with ``V_theta`` of (14) non-increasing in that phase). Only the upper triangle is
computed, so ``Gamma`` stays exactly symmetric.

Latching ``x_e`` and the force offset (Remark 4)
------------------------------------------------
Contact is declared when the force norm exceeds ``contact_force_on`` for
``contact_samples_on`` consecutive samples; ``x^_e`` is latched to the tool position at the first
of them. By then the surface is already penetrated (up to ``contact_force_on / K_e``, 0.33 mm
for 1 N on 3000 N/m, less when the approach is fast), and with the paper's two parameters this
latch error is a constant force offset that the least-squares fit folds into ``K^_e``: on the
synthetic test signal (latch 0.1 mm inside, 2 +- 1 mm deflection) ``K^_e`` settles 4.5 % high;
held at a constant force ``F`` the bias is about ``contact_force_on / F``. On a nonlinear
contact the offset is larger still: the Kelvin-Voigt line (8) that fits the force over a range
is the *tangent* of the force law there, whose rest position is not the surface (the station's
hydroelastic tip, ``F ~ delta^2``, has its tangent at ``delta_0`` crossing zero at
``delta_0 / 2``: 2 mm inside the surface on case1 at 1-9 N, 0.75 mm on case2 at 5-17 N). The
physically consistent fix is to let the RLS identify ``x_e`` itself: eq. (8) is linear in
``[K_e, D_e, b]`` with ``b = K_e (x_latch - x_e)``, so each axis carries a third parameter ``b``
(N) with regressor 1::

    F_e = K_e (x - x_latch) + D_e x' + b,   phi = [(x - x_latch) / L, x' / L, 1],
    theta = [K_e L, D_e L, b]                                            (10)-(11), normalised

and ``x^_e = x_latch - b^ / K^_e`` is output, so ``K^_e (x - x^_e) + D^_e x' = phi^T theta^``
exactly (the MPC's constraint (15) sees the fitted model). At the latch ``b`` starts from the
latch-window means, ``b0 = F_e - D^_e x' - K^_e (x - x_latch)``, with variance
``Gamma0_offset``. ``Gamma0_offset = 0`` gives back the paper's two-parameter law exactly (the
third row and column of ``Gamma`` stay 0, ``b = 0``, ``x^_e = x_latch``).

Scaling of the regressor and the priors (eqs. 11-13)
----------------------------------------------------
The minimiser of (12) weighs the data ``sum mu1^j phi phi^T`` against the prior information
``Gamma(0)^-1``; in units of the force noise variance, ``Gamma`` is the covariance of ``theta``.
Read in SI (regressor in m and m/s, ``length_scale = 1``) the paper's ``Gamma(0) = 1000`` is a prior
information of 1e-3 m^2 on ``K_e`` around ``Ke_prior = 0``: the information of 1000 samples at a 1
mm deflection, i.e. a prior standard deviation of ``sqrt(1000) * 0.115 N / m = 3.6 N/m`` on a
stiffness of thousands of N/m. Once ``b`` is estimated, only the *variation* of the deflection
informs ``K_e`` (the mean deflection is shared with ``b``): on case2 (18 kN/m) the deflection has a
standard deviation of 0.11 mm, a data information of about 3e-5 m^2 over the 2.5 s memory against
the 2.4e-4 m^2 left of the prior after 3.6 s, so ``K^_e`` is pulled to 0 (replayed on the
closed-loop log: 1.9 kN/m with ``b`` free). The regressor is therefore normalised by a length ``L``
(``length_scale``, default 1 mm, the order of a contact deflection), so that the three parameters of
``theta`` are forces (N, N s, N), each with regressor O(1), and ``Gamma(0) = 1000`` is the same weak
prior for all of them (1e-3 against about 1 per sample of data; standard deviation 3.6 kN/m on
``K_e``). ``rho_M`` bounds ``lambda_max`` in these coordinates
(:meth:`RlsEnvironmentEstimator.get_normalised_theta`,
:meth:`~RlsEnvironmentEstimator.get_covariances`). The law itself is unchanged: (13) is equivariant
under the reparametrisation (``Gamma -> S Gamma S``, ``phi -> S^-1 phi``) except for the wind-up
bound, so ``length_scale = 1`` with ``Gamma0_offset = 0`` is the paper's law read in SI.
``Gamma0_offset`` defaults to the same 1000: the former 1e-3 (prior information 1000, against 2500
for the whole memory's data) pinned ``b`` at its latch-window start value, which at first contact
(``K^_e = Ke_prior = 0``) is the whole window force, impact included (-36 N on case2, where the
fitted tangent's offset is +12 N), and ``K^_e`` absorbed the error (negative on case2, clamped to 0
at the output; 0.45 kN/m on case1 with ``x^_e`` clipped 5 mm outside).

Closed loop with the ``pd`` baseline (``analysis/estimator_closed_loop.py``, desired depth
between 3 and 9 mm, 4.5 s), mean ``K^_e,z`` over the last 0.5 s against the probe
(:mod:`mfi_drake.station.probe`): case1 2.09 kN/m (forces 1.1-9.4 N; probe slope over that range
1.91 kN/m, +9 %; the 10 N slope 3.03 kN/m is not the stiffness of that range, ``dF/ddelta``
growing like ``sqrt(F)``), case2 20.3 kN/m (forces 4.6-17.6 N; probe 18.3 kN/m at 10 N, +11 %;
over that range 18.6 kN/m, +9 %). With the former defaults: 0.3-0.4 kN/m and 0; with the paper's
SI law: 1.28 and 9.66 kN/m. The contact's damping is real: SAP models the
hydroelastic dissipation with a relaxation time (none is set, Drake's default is 0.1 s;
``hunt_crossley_dissipation`` is ignored by SAP), ``D^_e,z`` = 0.31 kN s/m on case1 and
3.8 kN s/m on case2, about 0.15-0.2 s times ``K^_e``; with it the force-deflection loop is wide
(5 N at one depth on case2), which is Kelvin-Voigt behaviour, not an estimator fault.

The price of ``b`` is excitation: ``b`` separates from ``K_e`` only through *variations* of the
deflection (Remark 5's argument, which the paper makes for ``D_e``, applies to ``x_e`` too), or
through the approach itself. On the synthetic test signal (16 mm/s approach, then a 1 mm,
1.5 Hz variation) ``K^_e`` is within 1.5 % from 0.5 s on and ``x^_e`` within 0.01 mm from 1 s;
``D^_e`` within 10 % from 2-3 s (the paper's SI law: ``K^_e`` -18 % at 1 s, then 4.4 % high).
Held at a constant 2 mm deflection after a 0.2 s approach ``K^_e`` stays 1.4 % low (formerly two
thirds of the true stiffness): the approach's deflection ramp already separates ``K_e`` from
``b``.

Contact, release and re-contact
-------------------------------
Before the first contact the outputs are the prior (``Ke_prior``, ``De_prior``), ``xe_hat`` is
the current tool position (``K = 0`` makes it irrelevant to (8)) and the RLS is not run.
Contact breaks after ``contact_samples_off`` consecutive samples with the force norm below
``contact_force_off``; samples below ``contact_force_off`` are never fed to the RLS (a tool
leaving the surface gives ``F = 0`` at negative deflection, which is not Kelvin-Voigt data).
Out of contact the outputs return to the prior (the scheduler of eq. 17 goes back to the
free-space model), ``theta`` and ``Gamma`` are kept in the state, and ``xe_hat`` holds the last
contact's estimate. At re-contact ``x_latch`` is re-latched (the surface may be elsewhere after a
break: another object, a moved part), ``K^_e`` and ``D^_e`` warm-start from the last contact (same
material is the likely case, and the switch of the target model fires at once), ``b`` is
re-initialised from the new latch window and ``Gamma`` is reset to ``Gamma(0)`` so that a
different surface is re-learned at the initial rate.

Unilateral contact: what the replanner needs after a release
-------------------------------------------------------------
The outputs ``Ke_hat``, ``De_hat`` (above) drive the target-model switch (17) and return to the
prior on release. The MPC (15-16), though, must not read a release as "the environment has
vanished": a contact lost while the task still asks for contact (the paper's Fig. 8 keeps it
throughout) is exactly when the plan has to bring the tool back, and with ``K^_e = 0`` the
environment equality (16) gives ``F_r = 0`` and no reason to return. The estimator keeps its
estimates in the state (above), so it also outputs ``Ke_last``, ``De_last``: the same values as
``Ke_hat``, ``De_hat`` in contact and, after a release, the last contact's estimate (with
``xe_hat``, which holds the last contact's ``x^_e``: the surface is taken to be where it was);
the prior before the first contact. The held estimate is a prediction that can be checked:
while the tool is where it predicts a push (norm over the axes of ``push_sign``, above
``contact_force_on``) and no force is measured, the surface is not where it was (it moved
away, or it was another object) and ``Ke_last``, ``De_last`` return to the prior, as after the
release of a vanished environment. And a Kelvin-Voigt line (8) is bilateral, a contact is
not: the environment can only push. ``push_sign`` (per axis, -1, 0 or +1) is the sign of the
latch-window mean force on the tool at the latest contact onset, where its magnitude exceeds
``push_sign_threshold`` (0 otherwise, and before the first contact): the direction in which
this environment pushes, learned from the measurement, not told.

Guards: a sample with any non-finite input is skipped (state held, counter
``nan_events`` incremented). Outputs clamp ``K^_e >= Ke_min`` and ``D^_e >= De_min`` (a passive
environment); the state is not clamped, so the least-squares estimate itself is not distorted.
"""


import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Context, LeafSystem

from mfi_drake._jit import njit
from mfi_drake.errors import (
    check_diagonal,
    check_finite,
    check_interval,
    check_positive,
    require,
)

__all__ = [
    "RlsConfig",
    "RlsEnvironmentEstimator",
    "contact_detector_step",
    "estimator_outputs_reference",
    "estimator_update_reference",
    "lambda_max_sym3",
    "lyapunov_v_theta",
    "rls_step",
    "xe_from_offset",
    "AddRlsEnvironmentEstimator",
]


@dataclass
class RlsConfig:
    """Parameters of the RLS environment estimator (DIGEST section 4, paper values, sec. 9)."""

    Gamma0: list[float] = field(default_factory=lambda: [1000.0, 1000.0])
    """Diagonal of Gamma(0) for [K_e L, D_e L] on every axis (N^2, (N s)^2 per N^2: the
    parameters of the regressor normalised by ``length_scale``; module docstring)."""
    Gamma0_offset: float = 1000.0
    """Initial variance of the force offset b = K_e (x_latch - x_e) (N^2 per N^2, the same
    weak prior as Gamma0; 0 = the paper's two-parameter law with x_e fixed at the latch)."""
    length_scale: float = 1.0e-3
    """L (m) normalising the regressor, phi = [(x - x_latch) / L, x' / L, 1]: the order of a
    contact deflection, so that Gamma0 is a weak prior for every parameter (module docstring).
    1.0 = the paper's law read in SI units (regressor in m and m/s)."""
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
    contact_samples_on: int = 10
    """Consecutive samples above contact_force_on to declare contact (debounce, = latch window)."""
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
    (``push_sign`` output, unilateral contact; module docstring); below it the sign is 0."""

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


# ---------------------------------------------------------------------------------------------
# Pure math.


def rls_step(theta: np.ndarray, Gamma: np.ndarray, phi: np.ndarray, F_e: float,
             mu1: float, mu2: float, rho_M: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One step of the discrete RLS law (13) for one axis (see the module docstring).

    Args:
        theta: estimate before the step, shape (p,) (``[K_e, D_e]`` or ``[K_e, D_e, b]``).
        Gamma: covariance before the step, (p, p), symmetric positive semi-definite.
        phi: regressor (11), (p,).
        F_e: measured force on the environment (N), ``-F_ext``.
        mu1, mu2: forgetting factor and data weight; rho_M: wind-up bound.

    Returns:
        ``(theta, Gamma, eps)`` after the step, with ``eps = F_e - phi^T theta_before`` the
        a-priori prediction error. ``Gamma`` is returned unchanged while
        ``lambda_max(Gamma) >= rho_M``.
    """
    theta = np.asarray(theta, dtype=float)
    Gamma = np.asarray(Gamma, dtype=float)
    phi = np.asarray(phi, dtype=float)
    eps = float(F_e - phi @ theta)
    Gamma_phi = Gamma @ phi
    frozen = float(np.linalg.eigvalsh(Gamma)[-1]) >= rho_M
    if frozen:
        s = 1.0 / mu2 + phi @ Gamma_phi
        return theta + Gamma_phi * (eps / s), Gamma.copy(), eps
    s = mu1 / mu2 + phi @ Gamma_phi
    Gamma_new = (Gamma - np.outer(Gamma_phi, Gamma_phi) / s) / mu1
    return theta + Gamma_phi * (eps / s), 0.5 * (Gamma_new + Gamma_new.T), eps


def lyapunov_v_theta(theta_hat: np.ndarray, Gamma: np.ndarray, theta_true: np.ndarray) -> float:
    """Eq. (14): ``V_theta = theta~^T Gamma^-1 theta~``, ``theta~ = theta_hat - theta_true``.

    Parameters whose row of ``Gamma`` is zero (the offset with ``Gamma0_offset = 0``) are not
    estimated and are left out (the inverse is taken on the estimated block).
    """
    theta_err = np.asarray(theta_hat, dtype=float) - np.asarray(theta_true, dtype=float)
    Gamma = np.asarray(Gamma, dtype=float)
    active = np.diag(Gamma) > 0.0
    block = Gamma[np.ix_(active, active)]
    err = theta_err[active]
    return float(err @ np.linalg.solve(block, err))


def lambda_max_sym3(a: float, b: float, c: float, d: float, e: float, f: float) -> float:
    """Largest eigenvalue of the symmetric ``[[a, d, e], [d, b, f], [e, f, c]]`` in closed form
    (trigonometric solution of the characteristic cubic; a few floating point operations)."""
    off = d * d + e * e + f * f
    if off == 0.0:
        return max(a, b, c)
    q = (a + b + c) / 3.0
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * off
    p = math.sqrt(p2 / 6.0)
    ia, ib, ic = (a - q) / p, (b - q) / p, (c - q) / p
    idd, ie, iff = d / p, e / p, f / p
    r = 0.5 * (ia * (ib * ic - iff * iff) - idd * (idd * ic - iff * ie)
               + ie * (idd * iff - ib * ie))
    r = min(1.0, max(-1.0, r))
    return q + 2.0 * p * math.cos(math.acos(r) / 3.0)


_lambda_max_sym3_nb = njit(lambda_max_sym3)  # what _rls_step_packed calls: it compiles too


def _rls_step_packed(t0, t1, t2, a, b, c, d, e, f, p0, p1, p2, y, mu1, mu2, rho_M):
    """``rls_step`` on scalars for p = 3, Gamma packed as (a, b, c, d, e, f) =
    (G00, G11, G22, G01, G02, G12): the per-axis step of :func:`estimator_update_reference`
    and, compiled as is (``_rls_step_packed_nb``), of the system's update.

    Returns ``(t0, t1, t2, a, b, c, d, e, f, eps, frozen)``, or None on a numerical breakdown
    (a non-finite value or a negative variance; never seen, the caller then holds the axis).
    """
    eps = y - (p0 * t0 + p1 * t1 + p2 * t2)
    g0 = a * p0 + d * p1 + e * p2
    g1 = d * p0 + b * p1 + f * p2
    g2 = e * p0 + f * p1 + c * p2
    quad = p0 * g0 + p1 * g1 + p2 * g2
    # max(diag) <= lambda_max <= trace for a PSD matrix: the closed form only near the bound.
    if a + b + c < rho_M:
        frozen = False
    elif a >= rho_M or b >= rho_M or c >= rho_M:
        frozen = True
    else:
        frozen = _lambda_max_sym3_nb(a, b, c, d, e, f) >= rho_M
    if frozen:
        k = eps / (1.0 / mu2 + quad)
        t0, t1, t2 = t0 + g0 * k, t1 + g1 * k, t2 + g2 * k
    else:
        inv_s = 1.0 / (mu1 / mu2 + quad)
        k = eps * inv_s
        t0, t1, t2 = t0 + g0 * k, t1 + g1 * k, t2 + g2 * k
        inv_mu1 = 1.0 / mu1
        a, b, c = ((a - g0 * g0 * inv_s) * inv_mu1, (b - g1 * g1 * inv_s) * inv_mu1,
                   (c - g2 * g2 * inv_s) * inv_mu1)
        d, e, f = ((d - g0 * g1 * inv_s) * inv_mu1, (e - g0 * g2 * inv_s) * inv_mu1,
                   (f - g1 * g2 * inv_s) * inv_mu1)
    if not (a >= 0.0 and b >= 0.0 and c >= 0.0
            and math.isfinite(t0 + t1 + t2 + a + b + c + d + e + f)):
        return None
    return t0, t1, t2, a, b, c, d, e, f, eps, frozen


def contact_detector_step(in_contact: bool, count_on: int, count_off: int, force_norm: float,
                          force_on: float, force_off: float, samples_on: int,
                          samples_off: int) -> tuple[bool, int, int]:
    """Remark 4's contact detector: force-norm threshold with hysteresis and debounce.

    Out of contact, ``count_on`` counts consecutive samples with ``force_norm > force_on`` and
    contact is declared when it reaches ``samples_on``; in contact, ``count_off`` counts
    consecutive samples with ``force_norm < force_off`` and contact is released at
    ``samples_off``. Returns ``(in_contact, count_on, count_off)`` after the sample (both
    counters are 0 after a transition).
    """
    if not in_contact:
        count_on = count_on + 1 if force_norm > force_on else 0
        if count_on >= samples_on:
            return True, 0, 0
        return False, count_on, 0
    count_off = count_off + 1 if force_norm < force_off else 0
    if count_off >= samples_off:
        return False, 0, 0
    return True, 0, count_off


def xe_from_offset(x_latch: float, Ke: float, b: float, correction_max: float) -> float:
    """``x^_e = x_latch - b / K^_e`` (the rest position making (8) equal the 3-parameter fit),
    with ``|b / K^_e|`` clipped to ``correction_max``; ``x_latch`` when ``K^_e <= 0``."""
    if Ke <= 0.0:
        return x_latch
    return x_latch - min(correction_max, max(-correction_max, b / Ke))


# ---------------------------------------------------------------------------------------------
# State layout: one discrete-state vector; axis-major per-axis blocks of _NUM_AXIS_FIELDS
# (axis * _NUM_AXIS_FIELDS + field), then the global fields.

_TH_K, _TH_D, _TH_B = 0, 1, 2                       # theta = [K_e L, D_e L, b]
_G_KK, _G_DD, _G_BB, _G_KD, _G_KB, _G_DB = 3, 4, 5, 6, 7, 8  # packed symmetric Gamma
_X_LATCH = 9                                         # x_latch (m)
_SUM_X, _SUM_V, _SUM_F = 10, 11, 12                  # latch-window sums of x, x', F_e
_LAST_X = 13                                         # tool position at the last valid sample
_FREEZE = 14                                         # covariance-freeze steps (count)
_PUSH = 15                                           # push sign at the latest latch (-1, 0, 1)
_NUM_AXIS_FIELDS = 16
_IN_CONTACT, _COUNT_ON, _COUNT_OFF, _NAN_EVENTS, _ONSETS, _RLS_STEPS = range(6)
_NUM_GLOBAL_FIELDS = 6

#: The outputs, in port order: discrete-state groups 1-7 (after the main state, group 0);
#: ``num_axes`` values each, ``in_contact`` 1.
_OUTPUT_NAMES = ("Ke_hat", "De_hat", "xe_hat", "in_contact", "Ke_last", "De_last", "push_sign")


# ---------------------------------------------------------------------------------------------
# Reference implementation of one update and of the outputs (plain Python and numpy): the
# documented behaviour, which the compiled step below reproduces (tests compare them).


def _axis_field(state: np.ndarray, field_id: int, num_axes: int) -> np.ndarray:
    return np.asarray(state)[field_id:_NUM_AXIS_FIELDS * num_axes:_NUM_AXIS_FIELDS]


def estimator_update_reference(state, position, velocity, F_ext, config: RlsConfig,
                               num_axes: int = 3) -> np.ndarray:
    """One periodic update of :class:`RlsEnvironmentEstimator` (the main state, group 0):
    the reference implementation of the NaN guard, the contact detector (Remark 4), the latch
    window and latch, and one step of (13) per axis in contact (module docstring).

    Args:
        state: the main state before the update (layout of the module's ``_`` constants).
        position, velocity, F_ext: the inputs (``num_axes`` each).

    Returns:
        the main state after the update (a new array).
    """
    s = np.asarray(state, dtype=float).tolist()
    x = np.asarray(position, dtype=float).tolist()
    v = np.asarray(velocity, dtype=float).tolist()
    F_e = [-f for f in np.asarray(F_ext, dtype=float).tolist()]
    offsets = [_NUM_AXIS_FIELDS * i for i in range(num_axes)]
    g = _NUM_AXIS_FIELDS * num_axes
    # One sum catches any NaN or inf (and absurd values overflowing to inf).
    if not math.isfinite(sum(x) + sum(v) + sum(F_e)):
        s[g + _NAN_EVENTS] += 1.0
        return np.array(s, dtype=float)
    cfg = config
    force_norm = math.hypot(*F_e)
    was_in_contact = s[g + _IN_CONTACT] > 0.5
    in_contact, count_on, count_off = contact_detector_step(
        was_in_contact, int(s[g + _COUNT_ON]), int(s[g + _COUNT_OFF]), force_norm,
        cfg.contact_force_on, cfg.contact_force_off, cfg.contact_samples_on,
        cfg.contact_samples_off)
    if not was_in_contact:
        if force_norm > cfg.contact_force_on:
            _accumulate_latch_window(s, offsets, x, v, F_e, first=s[g + _COUNT_ON] < 0.5)
        if in_contact:
            _latch(s, offsets, cfg)
            s[g + _ONSETS] += 1.0
    elif in_contact and force_norm >= cfg.contact_force_off:
        _rls_all_axes(s, offsets, x, v, F_e, cfg)
        s[g + _RLS_STEPS] += 1.0
    s[g + _IN_CONTACT] = 1.0 if in_contact else 0.0
    s[g + _COUNT_ON] = float(count_on)
    s[g + _COUNT_OFF] = float(count_off)
    for i, o in enumerate(offsets):
        s[o + _LAST_X] = x[i]
    return np.array(s, dtype=float)


def _accumulate_latch_window(s: list, offsets, x: list, v: list, F_e: list, first: bool):
    """Latch window (Remark 4): x_latch = the position at the first sample above
    contact_force_on; sums of x, x', F_e over the window initialise the offset b."""
    for i, o in enumerate(offsets):
        if first:
            s[o + _X_LATCH] = x[i]
            s[o + _SUM_X] = s[o + _SUM_V] = s[o + _SUM_F] = 0.0
        s[o + _SUM_X] += x[i]
        s[o + _SUM_V] += v[i]
        s[o + _SUM_F] += F_e[i]


def _latch(s: list, offsets, cfg: RlsConfig) -> None:
    """Contact made: b from the window means (``b0 = F_e - D^ x' - K^ (x - x_latch)``,
    the current, warm-started K^ and D^), Gamma reset to Gamma(0)."""
    count = float(cfg.contact_samples_on)
    inv_L = 1.0 / cfg.length_scale
    for o in offsets:
        mean_x, mean_v, mean_F = (s[o + k] / count for k in (_SUM_X, _SUM_V, _SUM_F))
        push = -mean_F  # the force on the tool (F_ext = -F_e)
        s[o + _PUSH] = (math.copysign(1.0, push) if abs(push) > cfg.push_sign_threshold
                        else 0.0)
        if cfg.Gamma0_offset > 0.0:
            s[o + _TH_B] = (mean_F - s[o + _TH_D] * (mean_v * inv_L)
                            - s[o + _TH_K] * ((mean_x - s[o + _X_LATCH]) * inv_L))
        else:
            s[o + _TH_B] = 0.0
        s[o + _G_KK:o + _G_DB + 1] = [cfg.Gamma0[0], cfg.Gamma0[1], cfg.Gamma0_offset,
                                      0.0, 0.0, 0.0]


def _rls_all_axes(s: list, offsets, x: list, v: list, F_e: list, cfg: RlsConfig) -> None:
    """One step of (13) per axis with phi = [(x - x_latch) / L, x' / L, 1] (module
    docstring)."""
    mu1, mu2, rho_M = cfg.mu1, cfg.mu2, cfg.rho_M
    inv_L = 1.0 / cfg.length_scale
    for i, o in enumerate(offsets):
        out = _rls_step_packed(*s[o:o + 9], (x[i] - s[o + _X_LATCH]) * inv_L, v[i] * inv_L,
                               1.0, F_e[i], mu1, mu2, rho_M)
        if out is None:
            continue  # numerical breakdown (never seen): hold this axis' estimate
        s[o:o + 9] = out[:9]
        if out[10]:
            s[o + _FREEZE] += 1.0


def _last_estimate_holds(state: np.ndarray, cfg: RlsConfig, num_axes: int) -> bool:
    """Whether the last contact's estimate still describes the world (module docstring):
    in contact, or after a release while the tool is not where that estimate predicts a
    push above ``contact_force_on`` (a surface that has moved away contradicts it)."""
    g = _NUM_AXIS_FIELDS * num_axes
    if state[g + _ONSETS] < 0.5:
        return False
    if state[g + _IN_CONTACT] > 0.5:
        return True
    L = cfg.length_scale
    Ke = np.maximum(_axis_field(state, _TH_K, num_axes) / L, 0.0)
    latch, b = _axis_field(state, _X_LATCH, num_axes), _axis_field(state, _TH_B, num_axes)
    xe = np.array([xe_from_offset(latch[i], Ke[i], b[i], cfg.xe_correction_max)
                   for i in range(num_axes)])
    push = -Ke * (_axis_field(state, _LAST_X, num_axes) - xe) * _axis_field(state, _PUSH,
                                                                            num_axes)
    return float(np.linalg.norm(np.maximum(push, 0.0))) <= cfg.contact_force_on


def estimator_outputs_reference(state, config: RlsConfig, num_axes: int = 3) -> dict:
    """The outputs of :class:`RlsEnvironmentEstimator` as functions of its main state (the
    reference implementation; module docstring): ``{name: array}`` for every output port."""
    cfg, n = config, num_axes
    state = np.asarray(state, dtype=float)
    g = _NUM_AXIS_FIELDS * n
    in_contact = bool(state[g + _IN_CONTACT] > 0.5)
    L = cfg.length_scale
    Ke = _axis_field(state, _TH_K, n) / L
    De = _axis_field(state, _TH_D, n) / L
    out = {}
    out["Ke_hat"] = np.maximum(Ke, cfg.Ke_min) if in_contact else np.full(n, cfg.Ke_prior)
    out["De_hat"] = np.maximum(De, cfg.De_min) if in_contact else np.full(n, cfg.De_prior)
    if not in_contact and state[g + _ONSETS] < 0.5:
        out["xe_hat"] = _axis_field(state, _LAST_X, n).copy()
    else:
        latch, b = _axis_field(state, _X_LATCH, n), _axis_field(state, _TH_B, n)
        out["xe_hat"] = np.array([xe_from_offset(latch[i], Ke[i], b[i], cfg.xe_correction_max)
                                  for i in range(n)])
    out["in_contact"] = np.array([1.0 if in_contact else 0.0])
    holds = _last_estimate_holds(state, cfg, n)
    out["Ke_last"] = np.maximum(Ke, cfg.Ke_min) if holds else np.full(n, cfg.Ke_prior)
    out["De_last"] = np.maximum(De, cfg.De_min) if holds else np.full(n, cfg.De_prior)
    out["push_sign"] = _axis_field(state, _PUSH, n).copy()
    return out


# ---------------------------------------------------------------------------------------------
# The compiled step the system runs: the reference above in one call, in place on the state
# (same operations in the same order, so the same numbers; tests compare them to 1e-12).

_P_MU1, _P_MU2, _P_RHO_M, _P_INV_L, _P_L = 0, 1, 2, 3, 4
_P_FORCE_ON, _P_FORCE_OFF, _P_SAMPLES_ON, _P_SAMPLES_OFF = 5, 6, 7, 8
_P_GAMMA0_K, _P_GAMMA0_D, _P_GAMMA0_B, _P_PUSH_THRESHOLD = 9, 10, 11, 12
_P_KE_PRIOR, _P_DE_PRIOR, _P_KE_MIN, _P_DE_MIN, _P_XE_MAX = 13, 14, 15, 16, 17
_NUM_PARAMS = 18


def _kernel_parameters(cfg: RlsConfig) -> np.ndarray:
    """The config as the float64 vector the compiled step reads (``_P_*`` indices)."""
    p = np.zeros(_NUM_PARAMS)
    p[[_P_MU1, _P_MU2, _P_RHO_M, _P_INV_L, _P_L]] = [cfg.mu1, cfg.mu2, cfg.rho_M,
                                                      1.0 / cfg.length_scale, cfg.length_scale]
    p[[_P_FORCE_ON, _P_FORCE_OFF, _P_SAMPLES_ON, _P_SAMPLES_OFF]] = [
        cfg.contact_force_on, cfg.contact_force_off, cfg.contact_samples_on,
        cfg.contact_samples_off]
    p[[_P_GAMMA0_K, _P_GAMMA0_D, _P_GAMMA0_B, _P_PUSH_THRESHOLD]] = [
        cfg.Gamma0[0], cfg.Gamma0[1], cfg.Gamma0_offset, cfg.push_sign_threshold]
    p[[_P_KE_PRIOR, _P_DE_PRIOR, _P_KE_MIN, _P_DE_MIN, _P_XE_MAX]] = [
        cfg.Ke_prior, cfg.De_prior, cfg.Ke_min, cfg.De_min, cfg.xe_correction_max]
    return p


_rls_step_packed_nb = njit(_rls_step_packed)
_contact_detector_step_nb = njit(contact_detector_step)
_xe_from_offset_nb = njit(xe_from_offset)


@njit
def _maximum_nb(value, floor):
    """``np.maximum(value, floor)`` on scalars (NaN propagates)."""
    return value if (value >= floor or value != value) else floor


@njit
def _rls_axis_nb(s, o, p0, p1, p2, y, mu1, mu2, rho_M):
    """:func:`_rls_step_packed` (compiled) on the axis block at ``s[o:]``, in place (held
    on a numerical breakdown; the freeze counter incremented when frozen)."""
    out = _rls_step_packed_nb(s[o + _TH_K], s[o + _TH_D], s[o + _TH_B], s[o + _G_KK],
                              s[o + _G_DD], s[o + _G_BB], s[o + _G_KD], s[o + _G_KB],
                              s[o + _G_DB], p0, p1, p2, y, mu1, mu2, rho_M)
    if out is None:
        return
    t0, t1, t2, a, b, c, d, e, f, _, frozen = out
    s[o + _TH_K], s[o + _TH_D], s[o + _TH_B] = t0, t1, t2
    s[o + _G_KK], s[o + _G_DD], s[o + _G_BB] = a, b, c
    s[o + _G_KD], s[o + _G_KB], s[o + _G_DB] = d, e, f
    if frozen:
        s[o + _FREEZE] += 1.0


@njit
def _outputs_nb(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign):
    """:func:`estimator_outputs_reference` of the main state ``s`` into the output arrays."""
    g = _NUM_AXIS_FIELDS * n
    in_contact = s[g + _IN_CONTACT] > 0.5
    no_onset = s[g + _ONSETS] < 0.5
    L, xe_max = p[_P_L], p[_P_XE_MAX]
    holds = not no_onset
    if holds and not in_contact:
        push_sq = 0.0
        for i in range(n):
            o = _NUM_AXIS_FIELDS * i
            Ke = _maximum_nb(s[o + _TH_K] / L, 0.0)
            xe = _xe_from_offset_nb(s[o + _X_LATCH], Ke, s[o + _TH_B], xe_max)
            push = _maximum_nb(-Ke * (s[o + _LAST_X] - xe) * s[o + _PUSH], 0.0)
            push_sq += push * push
        holds = math.sqrt(push_sq) <= p[_P_FORCE_ON]
    for i in range(n):
        o = _NUM_AXIS_FIELDS * i
        Ke = s[o + _TH_K] / L
        De = s[o + _TH_D] / L
        Ke_out = _maximum_nb(Ke, p[_P_KE_MIN])
        De_out = _maximum_nb(De, p[_P_DE_MIN])
        Ke_hat[i] = Ke_out if in_contact else p[_P_KE_PRIOR]
        De_hat[i] = De_out if in_contact else p[_P_DE_PRIOR]
        if not in_contact and no_onset:
            xe_hat[i] = s[o + _LAST_X]
        else:
            xe_hat[i] = _xe_from_offset_nb(s[o + _X_LATCH], Ke, s[o + _TH_B], xe_max)
        Ke_last[i] = Ke_out if holds else p[_P_KE_PRIOR]
        De_last[i] = De_out if holds else p[_P_DE_PRIOR]
        push_sign[i] = s[o + _PUSH]
    contact[0] = 1.0 if in_contact else 0.0


@njit
def _estimator_step_nb(state, x, v, f, force_norm, p, s, Ke_hat, De_hat, xe_hat, contact,
                       Ke_last, De_last, push_sign):
    """:func:`estimator_update_reference` of the main state ``state`` into ``s``, and the
    outputs of the new state (:func:`estimator_outputs_reference`) into the output arrays;
    ``p`` is :func:`_kernel_parameters`.

    ``force_norm`` is ``math.hypot(*F_ext)``, or negative: then the kernel computes it as
    ``sqrt(sum F_ext^2)`` (within a few ulps of hypot), which decides the contact detector's
    comparisons as hypot does unless it lies within a relative 1e-9 of a threshold; there it
    returns False having done nothing, for the caller to pass the exact hypot. Returns True
    when the update is done."""
    n = x.shape[0]
    g = _NUM_AXIS_FIELDS * n
    force_on, force_off = p[_P_FORCE_ON], p[_P_FORCE_OFF]
    sum_x, sum_v, sum_F = 0.0, 0.0, 0.0
    for i in range(n):
        sum_x += x[i]
        sum_v += v[i]
        sum_F += -f[i]
    finite = math.isfinite(sum_x + sum_v + sum_F)
    if finite and force_norm < 0.0:
        squares = 0.0
        for i in range(n):
            squares += f[i] * f[i]
        force_norm = math.sqrt(squares)
        if (abs(force_norm - force_on) <= 1e-9 * force_on
                or abs(force_norm - force_off) <= 1e-9 * force_off):
            return False
    s[:] = state
    if not finite:
        s[g + _NAN_EVENTS] += 1.0
        _outputs_nb(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign)
        return True
    inv_L = p[_P_INV_L]
    was_in_contact = s[g + _IN_CONTACT] > 0.5
    in_contact, count_on, count_off = _contact_detector_step_nb(
        was_in_contact, int(s[g + _COUNT_ON]), int(s[g + _COUNT_OFF]), force_norm, force_on,
        force_off, int(p[_P_SAMPLES_ON]), int(p[_P_SAMPLES_OFF]))
    if not was_in_contact:
        if force_norm > force_on:
            first = s[g + _COUNT_ON] < 0.5
            for i in range(n):
                o = _NUM_AXIS_FIELDS * i
                if first:
                    s[o + _X_LATCH] = x[i]
                    s[o + _SUM_X] = 0.0
                    s[o + _SUM_V] = 0.0
                    s[o + _SUM_F] = 0.0
                s[o + _SUM_X] += x[i]
                s[o + _SUM_V] += v[i]
                s[o + _SUM_F] += -f[i]
        if in_contact:
            count = p[_P_SAMPLES_ON]
            for i in range(n):
                o = _NUM_AXIS_FIELDS * i
                mean_x = s[o + _SUM_X] / count
                mean_v = s[o + _SUM_V] / count
                mean_F = s[o + _SUM_F] / count
                push = -mean_F
                s[o + _PUSH] = (math.copysign(1.0, push) if abs(push) > p[_P_PUSH_THRESHOLD]
                                else 0.0)
                if p[_P_GAMMA0_B] > 0.0:
                    s[o + _TH_B] = (mean_F - s[o + _TH_D] * (mean_v * inv_L)
                                    - s[o + _TH_K] * ((mean_x - s[o + _X_LATCH]) * inv_L))
                else:
                    s[o + _TH_B] = 0.0
                s[o + _G_KK] = p[_P_GAMMA0_K]
                s[o + _G_DD] = p[_P_GAMMA0_D]
                s[o + _G_BB] = p[_P_GAMMA0_B]
                s[o + _G_KD] = 0.0
                s[o + _G_KB] = 0.0
                s[o + _G_DB] = 0.0
            s[g + _ONSETS] += 1.0
    elif in_contact and force_norm >= force_off:
        mu1, mu2, rho_M = p[_P_MU1], p[_P_MU2], p[_P_RHO_M]
        for i in range(n):
            o = _NUM_AXIS_FIELDS * i
            _rls_axis_nb(s, o, (x[i] - s[o + _X_LATCH]) * inv_L, v[i] * inv_L, 1.0, -f[i],
                         mu1, mu2, rho_M)
        s[g + _RLS_STEPS] += 1.0
    s[g + _IN_CONTACT] = 1.0 if in_contact else 0.0
    s[g + _COUNT_ON] = float(count_on)
    s[g + _COUNT_OFF] = float(count_off)
    for i in range(n):
        s[_NUM_AXIS_FIELDS * i + _LAST_X] = x[i]
    _outputs_nb(s, p, n, Ke_hat, De_hat, xe_hat, contact, Ke_last, De_last, push_sign)
    return True


class RlsEnvironmentEstimator(LeafSystem):
    """Per-axis RLS estimate of the Kelvin-Voigt environment (8), eqs. (10)-(14), Remarks 4-5.

    .. pydrake_system::

        name: RlsEnvironmentEstimator
        input_ports:
        - tool_position
        - tool_velocity
        - F_ext
        output_ports:
        - Ke_hat
        - De_hat
        - xe_hat
        - in_contact
        - Ke_last
        - De_last
        - push_sign

    Inputs (``num_axes`` each, world frame): ``tool_position`` (m), ``tool_velocity`` (m/s),
    ``F_ext`` (N, the measured force on the tool by the environment; ``F_e = -F_ext``).
    Outputs: ``Ke_hat`` (N/m), ``De_hat`` (N s/m), ``xe_hat`` (m), ``num_axes`` each, and
    ``in_contact`` (1, 0.0 or 1.0); ``Ke_last``, ``De_last`` (the last contact's estimate, kept
    after a release; the prior before the first contact) and ``push_sign`` (-1, 0 or +1 per
    axis: the direction in which the environment pushed the tool at the latest contact onset),
    see "Unilateral contact" in the module docstring. One periodic discrete update at
    ``config.period`` (offset 0) reads the inputs, runs the contact detector and, in contact,
    one step of (13) per axis; the discrete and continuous readings, the offset parameter, the
    regressor's normalisation by ``length_scale`` and the contact, release and re-contact rules
    are in the module docstring.

    State: discrete group 0 holds the estimator's state (theta, Gamma, latch, counters); the
    outputs are functions of it only (:func:`estimator_outputs_reference`), computed in the
    update and held as one discrete group each (groups 1-7, in port order), so every output is
    a state output port (no callback, no direct feedthrough). A context whose state is set
    from outside must set all groups (``get_mutable_discrete_state().SetFrom(...)``, as the
    Simulator does). The update is one compiled call (:func:`_estimator_step_nb`, equal to
    :func:`estimator_update_reference`) and one copy of all groups into the result.
    """

    def __init__(self, config: RlsConfig, num_axes: int = 3):
        super().__init__()
        config.validate("estimator")
        require(isinstance(num_axes, int) and num_axes >= 1, "estimator.num_axes",
                f"must be an integer >= 1 (got {num_axes!r})")
        self._config = config
        self._n = num_axes
        self._global = _NUM_AXIS_FIELDS * num_axes
        self._params = _kernel_parameters(config)

        self._position_port = self.DeclareVectorInputPort("tool_position", num_axes)
        self._velocity_port = self.DeclareVectorInputPort("tool_velocity", num_axes)
        self._force_port = self.DeclareVectorInputPort("F_ext", num_axes)

        initial = self._initial_state()
        self._state_index = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)

        initial_outputs = estimator_outputs_reference(initial, config, num_axes)
        ports = {name: self.DeclareStateOutputPort(
            name, self.DeclareDiscreteState(initial_outputs[name])) for name in _OUTPUT_NAMES}
        # Workspace of the update (not state: fully rewritten by every update before it is
        # copied into the update's result): all groups, as arrays the compiled step fills.
        self._scratch = self.AllocateDiscreteVariables()
        self._scratch_groups = tuple(self._scratch.get_mutable_value(i)
                                     for i in range(self._scratch.num_groups()))
        self._Ke_port, self._De_port = ports["Ke_hat"], ports["De_hat"]
        self._xe_port, self._contact_port = ports["xe_hat"], ports["in_contact"]

    # -- state ------------------------------------------------------------------------------

    def _initial_state(self) -> np.ndarray:
        cfg = self._config
        block = np.zeros(_NUM_AXIS_FIELDS)
        L = cfg.length_scale
        block[[_TH_K, _TH_D, _TH_B]] = [cfg.Ke_prior * L, cfg.De_prior * L, 0.0]
        block[[_G_KK, _G_DD, _G_BB]] = [cfg.Gamma0[0], cfg.Gamma0[1], cfg.Gamma0_offset]
        return np.concatenate([np.tile(block, self._n), np.zeros(_NUM_GLOBAL_FIELDS)])

    def _state(self, context: Context) -> np.ndarray:
        return context.get_discrete_state(self._state_index).get_value()

    # -- the periodic update ----------------------------------------------------------------

    def _update(self, context: Context, discrete_state) -> None:
        """One compiled call computes the new state and outputs (all groups) from the inputs
        and the current state (``discrete_state`` holds a copy of it on entry, Drake's
        contract); one C++ copy writes them."""
        f = self._force_port.Eval(context)
        x, v = self._position_port.Eval(context), self._velocity_port.Eval(context)
        state = discrete_state.get_mutable_value(self._state_index)  # read only
        if not _estimator_step_nb(state, x, v, f, -1.0, self._params, *self._scratch_groups):
            _estimator_step_nb(state, x, v, f, math.hypot(*f.tolist()), self._params,
                               *self._scratch_groups)  # |F_ext| at a threshold: exact norm
        discrete_state.SetFrom(self._scratch)

    # -- accessors for analysis and tests ---------------------------------------------------

    def _axis_field(self, state: np.ndarray, field_id: int) -> np.ndarray:
        return _axis_field(state, field_id, self._n)

    def _in_contact(self, state: np.ndarray) -> bool:
        return bool(state[self._global + _IN_CONTACT] > 0.5)

    def get_theta(self, context: Context) -> np.ndarray:
        """Raw estimates (num_axes, 3): ``[K_e, D_e, b]`` per axis in SI units (N/m, N s/m,
        N; unclamped)."""
        return self.get_normalised_theta(context) / np.array(
            [self._config.length_scale, self._config.length_scale, 1.0])

    def get_normalised_theta(self, context: Context) -> np.ndarray:
        """The state (num_axes, 3): ``theta = [K_e L, D_e L, b]`` per axis (N, N s, N), the
        coordinates of ``Gamma``, ``rho_M`` and ``V_theta`` (14)."""
        state = self._state(context)
        return np.stack([self._axis_field(state, f) for f in (_TH_K, _TH_D, _TH_B)], axis=1)

    def get_covariances(self, context: Context) -> np.ndarray:
        """Gamma per axis, (num_axes, 3, 3), order ``[K_e L, D_e L, b]`` (normalised
        coordinates, :meth:`get_normalised_theta`; the last row and column are 0 with
        ``Gamma0_offset = 0``)."""
        state = self._state(context)
        a, b, c, d, e, f = (self._axis_field(state, k)
                            for k in (_G_KK, _G_DD, _G_BB, _G_KD, _G_KB, _G_DB))
        return np.stack([np.array([[a[i], d[i], e[i]], [d[i], b[i], f[i]], [e[i], f[i], c[i]]])
                         for i in range(self._n)])

    def get_latched_position(self, context: Context) -> np.ndarray:
        """x_latch per axis (m): the tool position at the latest contact onset."""
        return self._axis_field(self._state(context), _X_LATCH).copy()

    def get_nan_event_count(self, context: Context) -> int:
        """Samples skipped because an input was NaN or infinite."""
        return int(self._state(context)[self._global + _NAN_EVENTS])

    def get_freeze_counts(self, context: Context) -> np.ndarray:
        """Per axis, RLS steps with the covariance frozen (lambda_max(Gamma) >= rho_M)."""
        return self._axis_field(self._state(context), _FREEZE).astype(int)

    def get_contact_onset_count(self, context: Context) -> int:
        """Number of times contact was made (latches)."""
        return int(self._state(context)[self._global + _ONSETS])

    def get_rls_step_count(self, context: Context) -> int:
        """Number of samples on which the RLS ran."""
        return int(self._state(context)[self._global + _RLS_STEPS])

    def is_in_contact(self, context: Context) -> bool:
        """The contact flag in the state."""
        return self._in_contact(self._state(context))

    def run_metrics(self, context: Context) -> dict:
        """Counters for run.json: rejected samples, covariance freezes, contacts, RLS steps."""
        return {"nan_events": self.get_nan_event_count(context),
                "covariance_freeze_steps": self.get_freeze_counts(context).tolist(),
                "contact_onsets": self.get_contact_onset_count(context),
                "rls_steps": self.get_rls_step_count(context)}


def AddRlsEnvironmentEstimator(builder, config: RlsConfig, name: str = "estimator",
                               num_axes: int = 3) -> RlsEnvironmentEstimator:
    """Adds a named :class:`RlsEnvironmentEstimator` to ``builder`` (a ``DiagramBuilder``)."""
    return builder.AddNamedSystem(name, RlsEnvironmentEstimator(config, num_axes))
