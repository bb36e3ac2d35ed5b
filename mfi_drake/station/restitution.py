"""Coefficient of restitution of a contact and the dissipation that gives it, in closed form.

A body of mass ``m`` meets a linear spring-damper (``k``, ``c = tau k``: SAP's law, never
pulling) at speed ``v0``; contact ends when the force vanishes. With ``w = sqrt(k / m)`` and
``zeta = tau w / 2``,

    e(zeta) = exp(-zeta (pi - 2 asin(zeta)) / sqrt(1 - zeta^2)),   0 <= zeta < 1

(Schwager and Poeschel, Phys. Rev. E 2007), independent of ``v0``. For Hunt-Crossley
``F = a delta^n (1 + d delta')`` with small dissipation, ``d = 3 (1 - e^2) / (4 v0)``
(Lankarani and Nikravesh 1990). docs/design/contact_world.md derives both and says why the
simulated drop refines them.
"""

import math

__all__ = [
    "MIN_LINEAR_RESTITUTION",
    "damping_ratio_for_restitution",
    "hunt_crossley_for_restitution",
    "linear_restitution",
    "relaxation_time_for_restitution",
]

#: The restitution of a critically damped linear spring-damper with the force rule (zeta -> 1).
MIN_LINEAR_RESTITUTION = math.exp(-2.0)


def linear_restitution(zeta: float) -> float:
    """Restitution of a linear spring-damper of damping ratio ``zeta`` in [0, 1), contact
    ending when the force vanishes (module docstring)."""
    if not 0.0 <= zeta < 1.0:
        raise ValueError(f"the damping ratio must be in [0, 1) (got {zeta:g})")
    return math.exp(-zeta * (math.pi - 2.0 * math.asin(zeta)) / math.sqrt(1.0 - zeta * zeta))


def damping_ratio_for_restitution(restitution: float) -> float:
    """The damping ratio ``zeta`` with ``linear_restitution(zeta) == restitution`` (bisection
    on the monotone closed form to 1e-12), for ``restitution`` in (exp(-2), 1]."""
    if not MIN_LINEAR_RESTITUTION < restitution <= 1.0:
        raise ValueError(f"restitution must be in ({MIN_LINEAR_RESTITUTION:.4f}, 1] for an "
                         f"underdamped linear contact (got {restitution:g})")
    low, high = 0.0, 1.0 - 1e-15
    while high - low > 1e-12:
        middle = 0.5 * (low + high)
        if linear_restitution(middle) > restitution:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def relaxation_time_for_restitution(restitution: float, stiffness: float, mass: float) -> float:
    """SAP relaxation time ``tau`` (s) of a linear contact of ``stiffness`` (N/m) that returns
    a body of ``mass`` (kg) with ``restitution``: ``tau = 2 zeta / sqrt(k / m)``."""
    if not (stiffness > 0.0 and mass > 0.0):
        raise ValueError(f"stiffness and mass must be > 0 (got {stiffness:g}, {mass:g})")
    return 2.0 * damping_ratio_for_restitution(restitution) / math.sqrt(stiffness / mass)


def hunt_crossley_for_restitution(restitution: float, speed: float) -> float:
    """Hunt-Crossley dissipation ``d`` (s/m) for ``restitution`` at impact ``speed`` (m/s):
    ``3 (1 - e^2) / (4 v0)`` (module docstring)."""
    if not (0.0 <= restitution <= 1.0 and speed > 0.0):
        raise ValueError(f"need 0 <= restitution <= 1 and speed > 0 (got {restitution:g}, "
                         f"{speed:g})")
    return 3.0 * (1.0 - restitution * restitution) / (4.0 * speed)
