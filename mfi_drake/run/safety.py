"""The safety monitor of every run: did the run stay within what a Panda can do?

Six rules (``joint_speed``, ``joint_limit``, ``contact_force``, ``torque_saturation``,
``desired_force``, ``workspace``; docs/design/runs.md states them) on the logged signals after
the run (:func:`evaluate_log`) and, with ``--stop-on-unsafe``, on the live signals at every step
(:class:`OnlineMonitor`), with the same thresholds; the first violation of each rule is
reported with its time.
"""

from dataclasses import dataclass

import numpy as np

from mfi_drake.errors import check_interval, check_positive
from mfi_drake.robot import panda

#: Distance (m) from the shoulder (joint 2's axis, 0.333 m above the base) to the farthest
#: tool point: Franka's stated reach, 0.855 m, plus the tool (0.1034 m flange to tool point
#: is Franka's hand; ours is shorter, so this bound is generous).
SHOULDER = np.array([0.0, 0.0, 0.333])
REACH = 0.855 + 0.12
SATURATION_FRACTION = 0.99
MONITORED_CONTROLLERS_WITH_MODEL_REACHING = ("c1", "c2", "c3", "c4")


@dataclass
class SafetyConfig:
    """Thresholds of the safety monitor."""

    joint_speed_fraction: float = 1.0   # of the Panda's V_MAX
    joint_limit_margin: float = 0.001   # rad
    max_contact_force: float = 250.0    # N, |F_true|
    saturation_time: float = 0.1        # s, torque at its limit this long without a break

    def validate(self, path: str) -> None:
        check_interval(self.joint_speed_fraction, f"{path}.joint_speed_fraction", 0.0, 10.0,
                       low_open=True)
        check_interval(self.joint_limit_margin, f"{path}.joint_limit_margin", 0.0, 0.5)
        check_interval(self.max_contact_force, f"{path}.max_contact_force", 0.0, 1.0e4,
                       low_open=True)
        check_positive(self.saturation_time, f"{path}.saturation_time")


@dataclass
class Limits:
    """Everything the rules compare against, resolved from a run config."""

    v_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    max_contact_force: float
    tau_max: np.ndarray
    saturation_time: float
    F_min: np.ndarray | None   # the replanner's bounds (c1), else None
    F_max: np.ndarray | None

    @classmethod
    def from_config(cls, config) -> "Limits":
        s = config.safety
        tau_max = panda.TAU_MAX.copy()
        if config.controller in MONITORED_CONTROLLERS_WITH_MODEL_REACHING:
            tau_max = np.minimum(tau_max, np.asarray(config.model_reaching.tau_max, float))
        replans = config.controller == "c1"
        return cls(v_max=s.joint_speed_fraction * panda.V_MAX,
                   q_min=panda.Q_MIN + s.joint_limit_margin,
                   q_max=panda.Q_MAX - s.joint_limit_margin,
                   max_contact_force=float(s.max_contact_force), tau_max=tau_max,
                   saturation_time=float(s.saturation_time),
                   F_min=np.asarray(config.replanner.F_min, float) if replans else None,
                   F_max=np.asarray(config.replanner.F_max, float) if replans else None)

    def as_dict(self) -> dict:
        return {"v_max": self.v_max.tolist(), "q_min": self.q_min.tolist(),
                "q_max": self.q_max.tolist(), "max_contact_force": self.max_contact_force,
                "tau_max": self.tau_max.tolist(), "saturation_time": self.saturation_time,
                "saturation_fraction": SATURATION_FRACTION,
                "F_min": None if self.F_min is None else self.F_min.tolist(),
                "F_max": None if self.F_max is None else self.F_max.tolist(),
                "reach": REACH}


def _first(t: np.ndarray, bad: np.ndarray):
    """Index of the first row where any column of ``bad`` holds, and that column (or None)."""
    bad = bad.reshape(len(t), -1)
    rows = np.flatnonzero(bad.any(axis=1))
    if rows.size == 0:
        return None, None
    i = int(rows[0])
    return i, int(np.flatnonzero(bad[i])[0])


def _violation(rule: str, time: float, message: str) -> dict:
    return {"rule": rule, "time": float(time), "message": message}


def check_joint_speed(t, v, limits: Limits):
    i, j = _first(t, np.abs(v) > limits.v_max)
    if i is None:
        return None
    return _violation("joint_speed", t[i], f"joint {j + 1} at {abs(v[i, j]):.2f} rad/s, beyond "
                                           f"its limit {limits.v_max[j]:.3f} rad/s")


def check_joint_limit(t, q, limits: Limits):
    i, j = _first(t, (q < limits.q_min) | (q > limits.q_max))
    if i is None:
        return None
    side = "lower" if q[i, j] < limits.q_min[j] else "upper"
    bound = panda.Q_MIN[j] if side == "lower" else panda.Q_MAX[j]
    return _violation("joint_limit", t[i], f"joint {j + 1} at {q[i, j]:.4f} rad reached its "
                                           f"{side} limit {bound:.4f} rad")


def check_contact_force(t, F_true, limits: Limits):
    magnitude = np.linalg.norm(F_true.reshape(len(t), 3), axis=1)
    i, _ = _first(t, magnitude > limits.max_contact_force)
    if i is None:
        return None
    return _violation("contact_force", t[i], f"contact force {magnitude[i]:.1f} N beyond the "
                                             f"bound {limits.max_contact_force:g} N "
                                             "(safety.max_contact_force)")


def saturation_runs(t, tau, limits: Limits):
    """(first index, joint, start index) where a joint's torque has stayed at its limit for
    ``saturation_time``, or (None, None, None)."""
    saturated = np.abs(tau) >= SATURATION_FRACTION * limits.tau_max
    best = (None, None, None)
    for j in range(saturated.shape[1]):
        start = None
        for i in np.flatnonzero(saturated[:, j]):
            if start is None or not saturated[i - 1, j]:
                start = i
            if t[i] - t[start] >= limits.saturation_time - 1e-12:
                if best[0] is None or i < best[0]:
                    best = (int(i), j, int(start))
                break
    return best


def check_torque_saturation(t, tau, limits: Limits):
    i, j, start = saturation_runs(t, tau, limits)
    if i is None:
        return None
    return _violation("torque_saturation", t[i],
                      f"joint {j + 1} torque at its limit {limits.tau_max[j]:g} N m since "
                      f"t = {t[start]:.3f} s ({limits.saturation_time:g} s without a break)")


def check_desired_force(t, F_d, limits: Limits):
    F_d = F_d.reshape(len(t), 3)
    bad = np.linalg.norm(F_d, axis=1)[:, None] > limits.max_contact_force
    rule = f"beyond safety.max_contact_force {limits.max_contact_force:g} N"
    if limits.F_max is not None:
        outside = (F_d > limits.F_max) | (F_d < limits.F_min)
        i, j = _first(t, outside)
        if i is not None:
            return _violation("desired_force", t[i], f"F_d[{j}] = {F_d[i, j]:g} N outside the "
                              f"replanner's [{limits.F_min[j]:g}, {limits.F_max[j]:g}] N")
    i, _ = _first(t, bad)
    if i is None:
        return None
    return _violation("desired_force", t[i], f"|F_d| = {np.linalg.norm(F_d[i]):g} N {rule}")


def check_workspace(t, x_d, limits: Limits):
    del limits
    distance = np.linalg.norm(x_d.reshape(len(t), 3) - SHOULDER, axis=1)
    i, _ = _first(t, distance > REACH)
    if i is None:
        return None
    return _violation("workspace", t[i], f"desired tool point {np.round(x_d[i], 3).tolist()} is "
                                         f"{distance[i]:.3f} m from the shoulder, beyond the "
                                         f"Panda's reach {REACH:.3f} m")


def evaluate_log(log: dict, limits: Limits) -> list[dict]:
    """The first violation of each rule in a run's log, in time order."""
    t = np.asarray(log["t"], float)
    if t.size == 0:
        return []
    found = [check_joint_speed(t, log["v"], limits), check_joint_limit(t, log["q"], limits),
             check_contact_force(t, log["F_true"], limits),
             check_torque_saturation(t, log["tau"], limits),
             check_desired_force(t, log["F_d"], limits), check_workspace(t, log["x_d"], limits)]
    return sorted((v for v in found if v is not None), key=lambda v: v["time"])


def safety_report(violations: list[dict], limits: Limits) -> dict:
    """The ``safety`` entry of run.json."""
    return {"unsafe": bool(violations), "violations": violations, "limits": limits.as_dict()}


class OnlineMonitor:
    """The same rules on the live signals, one sample per simulator step (for
    ``--stop-on-unsafe``): ``check(t, q, v, tau, F_true, F_d, x_d)`` returns the first
    violation or None. Keeps the start of each joint's torque saturation between samples."""

    def __init__(self, limits: Limits):
        self.limits = limits
        self._since = np.full(panda.NUM_JOINTS, np.nan)
        self.violation = None

    def check(self, t, q, v, tau, F_true, F_d, x_d):
        lim = self.limits
        tt = np.array([t])
        for found in (check_joint_speed(tt, v[None], lim), check_joint_limit(tt, q[None], lim),
                      check_contact_force(tt, F_true[None], lim),
                      check_desired_force(tt, F_d[None], lim),
                      check_workspace(tt, x_d[None], lim)):
            if found is not None:
                self.violation = found
                return found
        saturated = np.abs(tau) >= SATURATION_FRACTION * lim.tau_max
        self._since[~saturated] = np.nan
        self._since[saturated & np.isnan(self._since)] = t
        held = t - self._since >= lim.saturation_time - 1e-12
        if np.any(held):
            j = int(np.flatnonzero(held)[0])
            self.violation = _violation(
                "torque_saturation", t, f"joint {j + 1} torque at its limit {lim.tau_max[j]:g} "
                f"N m since t = {self._since[j]:.3f} s ({lim.saturation_time:g} s without a "
                "break)")
            return self.violation
        return None
