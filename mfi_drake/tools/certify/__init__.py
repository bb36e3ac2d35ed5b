"""Certificates of the paper's guarantees on a logged run (DIGEST sections 4, 6, 8).

``certify_run(run_dir)`` (and ``mfi-drake certify RUN_DIR``) reads ``run.npz`` / ``run.json``
(the log contract of the README) and checks, numerically and sample by sample, whether the
conditions of the paper's results held during the run, and where they could not apply:

* ``theorem2``: ``V = 1/2 s^T M_O s`` (Theorem 2, eq. 29) with ``M_O = (J M^-1 J^T)^-1`` of the
  *true* plant (``panda.MakeControllerPlant("G")``, the simulated inertias) at the logged ``q``,
  ``J = [J_v; J_w]`` the 6x7 geometric Jacobian of the ``tool_tip`` frame in W with the rows in
  the order of ``s`` (translation first, mfi_drake/model_reaching.py). The bound
  ``V' <= -(2 lambda_min(K_s)/k_r'') V - eps sqrt(2/k_r'') sqrt(V)`` (29) is tested per 1 ms step
  with ``V' = (V_{k+1} - V_k)/T`` against the bound at ``(V_k + V_{k+1})/2``. ``k_r''`` is the
  largest eigenvalue of ``M_O`` over the run (Property 1 on the visited configurations) and
  ``eps`` is the config's ``epsilon`` times ``min(robust_axis_scale)`` (the weighted robust term,
  model_reaching docstring). Samples where the theorem's premises do not hold are reported as
  *not applicable*, with a count per reason, never dropped silently: ``boundary_layer``
  (``||s|| < phi``: the robust term is a linear damping there and the theorem only gives
  ultimate boundedness), ``torque_saturation`` (``|tau_i|`` at its limit), ``rate_saturation``
  (``|tau_k - tau_{k-1}|`` at ``tau_rate_max T``), ``reference_reset`` (c1: the steps across
  which the replanner re-anchors ``x_r, x_r'`` to the measurement, a jump of ``s`` outside the
  theorem's continuous reference; counted per step), ``contact_transient`` (within
  ``contact_transient`` s of a change of the estimator's contact flag: the measured ``F_ext``
  the law cancels lags the true contact force) and ``non_finite``. Model error is *not* a reason:
  with the default estimated model (``controller_model = "RL"``) eq. (27)'s bounds must cover the
  error, and a failure then is a finding, reported with its margin and worst time.
* ``theorem1``: ``V_theta = theta~^T Gamma^-1 theta~`` (14) of the estimator stays bounded.
  The log holds ``Ke_hat, De_hat, xe_hat`` but not ``Gamma``, so the run's estimator
  (mfi_drake/estimation.py, its config from run.json) is replayed on the logged ``x``,
  ``x' = J_v q'`` and ``F_ext``; the replay must reproduce the logged ``K^_e`` (to 1e-6 relative,
  reported as ``max_Ke_mismatch``), else the certificate is not applicable. ``V_theta`` is
  taken along the dominant axis of the surface normal in the estimator's own (normalised)
  coordinates ``theta = [K_e L, D_e L, b]``. The "true" parameters are approximations, stated
  in the output: ``K_e`` the probe-measured effective normal stiffness at the operating force
  (run.json ``environment.effective_stiffness``, times ``n_i^2``; the hydroelastic contact is
  not linear), ``D_e`` the Hunt-Crossley dissipation times the operating force
  (``F = K delta (1 + d delta')`` gives ``D ~ d F``) and ``x_e`` the undeformed surface, so
  ``b = K_e (x_latch - x_e)``. The bound is Theorem 1's least-squares argument made
  computable: from each contact onset ``k0`` the RLS estimate minimises the exponentially
  weighted cost ``J_k``, whose value at the true parameters is
  ``B_k = mu1^(k-k0) V_theta(k0) + sum_j mu2 mu1^(k-j) w_j^2`` (``w`` the residual of the true
  Kelvin-Voigt model on the measured force: noise plus the contact's nonlinearity), and
  ``V_theta = J_k(theta_true) - J_k(theta^) <= B_k``. The certificate holds while
  ``V_theta <= (1 + theorem1) B`` on every contact sample and every value is finite. ``B``
  itself is bounded while the data are (bounded force and deflection, forgetting
  ``mu1 < 1``), which is the theorem's statement; right after an onset ``J_k(theta^) ~ 0`` (a
  few samples are fitted exactly), so ``V_theta ~ B`` there and the margin is about
  ``1 - 1/(1 + theorem1)``. A violation means an estimate further from the true parameters
  than the least-squares fit of the data allows (a covariance freeze, counted, is the one
  place where the law is not exact least squares).
* ``passivity`` (Remark 6): ``M_d' - 2 D_d <= 0`` and ``K_d' <= 0`` elementwise, from forward
  differences of the logged diagonals, within ``passivity`` tolerance (units of ``K_d'``, N/m/s).
* ``energy_balance`` (Remark 6): ``V_e(t) - V_e(0) <= int_0^t P dt + tol`` with
  ``V_e = 1/2 e'^T M_d e' + 1/2 e^T K_d e`` and the port power ``P = e'^T (-K_f e_fr)`` on the
  translational axes (``e = x - x_r``, ``e' = J_v q' - x_r'`` with ``x_r'`` by finite
  differences, ``e_fr = F_ext - F_r``). The target model (17) holds only on ``s = 0``: off it
  (24) adds the reaching power ``e'^T M_d (s' - A s)`` to ``V_e'``, and c1's replanner re-anchors
  ``x_r`` to ``x`` every 5 ms (a reset of the storage). Both are part of the real closed loop,
  so the balance is checked *with* the reaching power as a supply: ``V_e(t) - V_e(0) <=
  int_0^t (P + R) dt + energy`` (J), summed over the steps where ``x_r`` moved continuously;
  steps where it jumps (re-anchoring) are left out of both sides and counted as not
  applicable. The plain balance without ``R`` is reported too (``plain_excess_max``).
* ``reaching``: the time after which ``||s||`` (6-D, as the boundary layer uses) stays below
  ``s_reach`` (default: the run's boundary layer ``phi``); holds when that happens at least
  ``reach_dwell`` s before the end.

Each certificate reports ``status`` (``pass``, ``fail`` or ``not_applicable`` when the
controller has no such signal, e.g. ``pd``), ``holds``, ``margin`` (>= 0 when it holds; the unit
is stated), ``worst_time`` (s), and ``counts``. The run holds when no certificate fails.
"""

from mfi_drake.tools.certify.cli import add_subcommand
from mfi_drake.tools.certify.common import (
    EXIT_FAIL,
    EXIT_NOT_APPLICABLE,
    EXIT_OK,
    EXIT_USAGE,
    CertifyTolerances,
)
from mfi_drake.tools.certify.reaching import reaching_certificate
from mfi_drake.tools.certify.remark6 import (
    energy_balance_certificate,
    passivity_certificate,
    piecewise_derivative,
    reference_resets,
)
from mfi_drake.tools.certify.run import CERTIFICATES, certify_arrays, certify_run, load_run
from mfi_drake.tools.certify.theorem1 import (
    least_squares_on_run,
    replay_estimator,
    rls_residual_bound,
    rls_truth_bound,
    theorem1_certificate,
    theorem1_on_run,
)
from mfi_drake.tools.certify.theorem2 import (
    lyapunov_v,
    operational_space_kinematics,
    theorem2_bound_rate,
    theorem2_certificate,
)

__all__ = [
    "CERTIFICATES",
    "EXIT_FAIL",
    "EXIT_NOT_APPLICABLE",
    "EXIT_OK",
    "EXIT_USAGE",
    "CertifyTolerances",
    "add_subcommand",
    "certify_arrays",
    "certify_run",
    "energy_balance_certificate",
    "load_run",
    "lyapunov_v",
    "operational_space_kinematics",
    "passivity_certificate",
    "piecewise_derivative",
    "reaching_certificate",
    "reference_resets",
    "least_squares_on_run",
    "replay_estimator",
    "rls_residual_bound",
    "rls_truth_bound",
    "theorem1_certificate",
    "theorem1_on_run",
    "theorem2_bound_rate",
    "theorem2_certificate",
]
