"""The model-error bounds of (7) measured from the models: ``delta_MO, delta_CO, delta_GO``
and the friction bound ``delta_F`` of the controller's model against the plant's.

With the true plant ``M q'' + C q' + G + tau_f = tau + J^T F_ext`` and the law (30), multiplying
by the dynamically consistent inverse ``Jbar = M^-1 J^T Lambda`` (``Lambda = (J M^-1 J^T)^-1``,
the true task inertia ``M_O`` of Theorem 2) gives, with ``s' = x'' - x''_eq``,

    M_O s' + C_O s = -K_s s - d W sat(s) + dF + (null-space coupling),
    dF = Jbar^T [dM q''_eq + dC(q, q') q'_eq + dG + dtau_f],     d(.) = model - plant,

and ``q''_eq = J+ (x''_eq - J' q'_eq)``, ``q'_eq = J+ x'_eq``, so

    |dF| <= delta_MO |x''_eq| + delta_CO |x'_eq| + delta_GO + delta_F            (27)
    delta_MO = max |Jbar^T dM J+|,   delta_CO = max |Jbar^T (dC - dM J+ J') J+|,
    delta_GO = max |Jbar^T dG|,      delta_F  = max |Jbar^T (tau^_f - tau_f)|

(spectral norms), the maxima over sampled configurations around the scenario's start and
joint velocities within the controller's joint-speed guard. ``C`` is the Christoffel matrix,
``C(q, q') w = c((q' + w)/2) - c((q' - w)/2)`` by polarisation of Drake's bias term ``c``. The
null-space coupling (the posture torque through ``I - J^T J+^T``, not dynamically consistent)
is not a model error and is not in the bound: it is small with the default null-space gains.

The force measurement enters too: the law cancels the measured wrench ``-J^T F_ext`` while the
plant feels the true one, so ``dF`` holds ``F_true - F_ext`` (the disturbance ``F~`` of (7)).
:func:`sensor_error_bound` bounds it per axis from the sensor model (noise amplitude, bias,
spikes) and ``delta_F`` adds its weighted norm (``delta_F_sensor``; ``delta_F_friction`` is the
friction part).
"""

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable

from mfi_drake.robot import panda

__all__ = ["BOUND_NAMES", "measure_model_error_bounds", "sensor_error_bound"]

BOUND_NAMES = ("delta_MO", "delta_CO", "delta_GO", "delta_F")

_ROWS = [3, 4, 5, 0, 1, 2]  # Drake's [w; v] -> our [v; w]


def sensor_error_bound(sensor) -> np.ndarray:
    """Per-axis bound (6: N, N m) of ``|F_ext - F_true|`` for a station sensor config
    (:class:`mfi_drake.station.sensor.SensorConfig` or its dict): the noise amplitude
    (uniform) or 4 standard deviations (gaussian: a bound with probability 1 - 6e-5 per axis
    and sample, not a hard one), plus the bias, plus ``spike_force`` when spikes are on. The
    low-pass filter's lag (``cutoff_frequency``) and a tare error are not in it."""
    get = (sensor.get if isinstance(sensor, dict) else
           lambda name, default=None: getattr(sensor, name, default))
    scale = 1.0 if get("noise_distribution", "uniform") == "uniform" else 4.0
    bound = np.array([float(get("noise_force", 0.0))] * 3 + [float(get("noise_torque", 0.0))] * 3)
    bound = scale * bound + np.abs(np.concatenate([np.asarray(get("bias_force", [0.0] * 3), float),
                                                   np.asarray(get("bias_torque", [0.0] * 3),
                                                              float)]))
    if float(get("spike_rate", 0.0) or 0.0) > 0.0:
        bound[:3] += float(get("spike_force", 0.0))
    return bound


def _christoffel(plant, context, q, v) -> np.ndarray:
    """``C(q, q')`` (7x7) column by column by polarisation of the bias term."""
    n = len(v)
    C = np.empty((n, n))
    plant.SetPositions(context, q)
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        plant.SetVelocities(context, 0.5 * (v + e))
        plus = plant.CalcBiasTerm(context)
        plant.SetVelocities(context, 0.5 * (v - e))
        C[:, i] = plus - plant.CalcBiasTerm(context)
    return C


def _jacobian_and_derivative(plant, context, frame, q, v):
    world = plant.world_frame()
    plant.SetPositions(context, q)
    J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame, np.zeros(3),
                                          world, world)[_ROWS]
    h = 1e-7
    plant.SetPositions(context, q + h * v)
    J_h = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame,
                                            np.zeros(3), world, world)[_ROWS]
    plant.SetPositions(context, q)
    return J, (J_h - J) / h


def measure_model_error_bounds(controller_model: str, mass_scale: float,
                               friction_compensation: bool, plant_inertials: str,
                               plant_friction: bool, q_center, *, samples: int = 48,
                               q_spread: float = 0.2, v_max_fraction: float = 0.6,
                               seed: int = 0, sigma_threshold: float = 0.05,
                               axis_weight=None, sensor_error=None) -> dict:
    """``delta_MO, delta_CO, delta_GO, delta_F`` (module docstring) of the controller's model
    (``controller_model`` inertials times ``mass_scale``, [G] friction if
    ``friction_compensation``) against the plant (``plant_inertials``, [G] friction if
    ``plant_friction``), over ``samples`` configurations ``q_center + U(-q_spread, q_spread)``
    (rad, clipped to the joint limits; the first is ``q_center``) and joint velocities
    ``U(-1, 1) v_max_fraction V_MAX``. Configurations whose smallest singular value of ``J``
    is below ``sigma_threshold`` are skipped and counted (``samples_near_singular``): there
    ``Lambda`` and ``J+`` are unbounded (Property 1 fails), the law damps its pseudo-inverse
    and Theorem 2 does not apply. ``axis_weight``: the metric
    ``W = S^2`` of the task coordinates (``robust_axis_scale``; None: 1, the paper's unweighted
    norm): the bounds are then of the weighted error ``S^-1 dF`` against the weighted
    ``S x''_eq, S x'_eq`` (module docstring). ``sensor_error`` (6, :func:`sensor_error_bound`):
    the force measurement's error bound, whose weighted norm ``delta_F`` adds. Returns the
    bounds and how they were measured."""
    model = panda.MakeControllerPlant(controller_model, mass_scale)
    truth = panda.MakeControllerPlant(plant_inertials)
    m_ctx, t_ctx = model.CreateDefaultContext(), truth.CreateDefaultContext()
    frame = truth.GetFrameByName(panda.TOOL_TIP_FRAME)
    rng = np.random.default_rng(seed)
    q_center = np.asarray(q_center, float)
    worst = {"delta_MO": 0.0, "delta_CO": 0.0, "delta_GO": 0.0, "delta_F": 0.0}
    v_limit = v_max_fraction * panda.V_MAX
    near_singular = 0
    W = np.ones(6) if axis_weight is None else np.asarray(axis_weight, float)
    S_inv = 1.0 / np.sqrt(W)  # the weighted coordinates' S^-1 (diagonal)
    for k in range(samples):
        q = q_center if k == 0 else np.clip(
            q_center + rng.uniform(-q_spread, q_spread, 7), panda.Q_MIN, panda.Q_MAX)
        v = rng.uniform(-1.0, 1.0, 7) * v_limit
        J, Jdot = _jacobian_and_derivative(truth, t_ctx, frame, q, v)
        if np.linalg.svd(J, compute_uv=False)[-1] < sigma_threshold:
            near_singular += 1
            continue
        truth.SetPositions(t_ctx, q)
        model.SetPositions(m_ctx, q)
        M = truth.CalcMassMatrix(t_ctx)
        dM = model.CalcMassMatrix(m_ctx) - M
        dG = truth.CalcGravityGeneralizedForces(t_ctx) - model.CalcGravityGeneralizedForces(m_ctx)
        dC = _christoffel(model, m_ctx, q, v) - _christoffel(truth, t_ctx, q, v)
        M_inv_JT = np.linalg.solve(M, J.T)
        Lambda = np.linalg.inv(J @ M_inv_JT)
        Jbar_T = Lambda @ M_inv_JT.T                       # (Jbar)^T = Lambda J M^-1
        J_pinv = J.T @ np.linalg.inv(J @ J.T)
        tau_f_model = panda.joint_friction_torque(v) if friction_compensation else np.zeros(7)
        tau_f_plant = panda.joint_friction_torque(v) if plant_friction else np.zeros(7)
        values = {
            "delta_MO": np.linalg.norm(S_inv[:, None] * (Jbar_T @ dM @ J_pinv) * S_inv, 2),
            "delta_CO": np.linalg.norm(S_inv[:, None] * (
                Jbar_T @ (dC - dM @ J_pinv @ Jdot) @ J_pinv) * S_inv, 2),
            "delta_GO": np.linalg.norm(S_inv * (Jbar_T @ dG)),
            "delta_F": np.linalg.norm(S_inv * (Jbar_T @ (tau_f_model - tau_f_plant))),
        }
        for name, value in values.items():
            worst[name] = max(worst[name], float(value))
    sensor = np.zeros(6) if sensor_error is None else np.asarray(sensor_error, float)
    delta_sensor = float(np.linalg.norm(S_inv * sensor))
    worst["delta_F_friction"] = worst["delta_F"]
    worst["delta_F_sensor"] = delta_sensor
    worst["delta_F"] += delta_sensor
    return {**worst, "source": "measured", "sensor_error": sensor.tolist(),
            "controller_model": controller_model, "mass_scale": float(mass_scale),
            "friction_compensation": bool(friction_compensation),
            "plant_inertials": plant_inertials, "plant_friction": bool(plant_friction),
            "samples": samples, "samples_near_singular": near_singular, "q_spread": q_spread,
            "v_max_fraction": v_max_fraction, "sigma_threshold": sigma_threshold, "seed": seed,
            "axis_weight": W.tolist()}
