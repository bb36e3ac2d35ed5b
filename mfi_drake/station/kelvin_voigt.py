"""A Kelvin-Voigt environment with an exact truth (8): a light plate on a spring ``K_e`` and a
damper ``D_e`` along the surface normal, touched through a much stiffer hydroelastic contact.
The effects of the series contact and of the plate's inertia are bounded by
:func:`truth_error_bounds`; docs/design/station.md gives their sizes.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import AddCompliantHydroelasticProperties, Box, ProximityProperties
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    PrismaticJoint,
    PrismaticSpring,
    SpatialInertia,
    UnitInertia,
)

from mfi_drake.errors import check_positive, check_vector, require
from mfi_drake.robot import panda
from mfi_drake.station.environment import AddDissipativeContactMaterial, SurfaceConfig

__all__ = ["KelvinVoigtConfig", "AddKelvinVoigtPlate", "truth_error_bounds"]

PLATE_BODY = "kv_plate"
PLATE_JOINT = "kv_slide"


@dataclass
class KelvinVoigtConfig:
    """The Kelvin-Voigt plate (``enabled``: it replaces the hydroelastic surface)."""

    enabled: bool = False
    K_e: float = 3000.0           # N/m, spring stiffness (case1's 3.2 kN/m at 10 N)
    D_e: float = 100.0            # N s/m, joint damping (relaxation time D_e / K_e = 33 ms)
    plate_mass: float = 0.05      # kg
    plate_size: list[float] = field(default_factory=lambda: [0.2, 0.2, 0.01])  # m
    contact_modulus: float = 1.0e10  # Pa, hydroelastic modulus of the plate's top layer
    # (the contact in series with the spring: -0.7 % on K_e at 10 N, module docstring)

    def validate(self, path: str) -> None:
        require(isinstance(self.enabled, bool), f"{path}.enabled", "must be a bool")
        check_positive(self.K_e, f"{path}.K_e")
        check_positive(self.D_e, f"{path}.D_e", allow_zero=True)
        check_positive(self.plate_mass, f"{path}.plate_mass")
        size = check_vector(self.plate_size, f"{path}.plate_size", 3)
        require(bool(np.all(size > 0)), f"{path}.plate_size", "every entry must be > 0")
        check_positive(self.contact_modulus, f"{path}.contact_modulus")


def contact_stiffness(config: KelvinVoigtConfig, force: float) -> float:
    """The tool-plate contact's own local stiffness (N/m) at ``force`` (N), sphere of the tool
    tip's radius on a compliant layer of half the plate's thickness (module docstring)."""
    layer = 0.5 * config.plate_size[2]
    return 2.0 * math.sqrt(math.pi * panda.TOOL_TIP_RADIUS * config.contact_modulus
                           * max(force, 0.0) / layer)


def truth_error_bounds(config: KelvinVoigtConfig, force: float, frequency: float) -> dict:
    """Relative effect on the truth of the series contact (``K / K_e - 1`` at ``force``) and
    of the plate's inertia (``m w^2 / K_e`` at ``frequency`` Hz)."""
    k_c = contact_stiffness(config, force)
    series = config.K_e * k_c / (config.K_e + k_c) if k_c > 0 else 0.0
    w = 2.0 * math.pi * frequency
    return {"contact_stiffness": k_c, "series_stiffness": series,
            "series_effect": series / config.K_e - 1.0,
            "inertia_effect": config.plate_mass * w * w / config.K_e}


def AddKelvinVoigtPlate(plant: MultibodyPlant, surface: SurfaceConfig,
                        config: KelvinVoigtConfig, damping: bool = True) -> PrismaticJoint:
    """Adds the plate, its slide along ``surface``'s normal (top face at ``surface.point`` at
    rest under the plant's gravity), the spring and the damping to ``plant`` (before
    ``Finalize``); returns the slide. ``damping=False`` leaves the joint undamped (the
    elastic probe)."""
    X_WS = surface.pose()
    size = list(map(float, config.plate_size))
    instance = plant.AddModelInstance(PLATE_BODY)
    body = plant.AddRigidBody(PLATE_BODY, instance, SpatialInertia(
        config.plate_mass, np.zeros(3), UnitInertia.SolidBox(*size)))
    origin = plant.AddFrame(FixedOffsetFrame("kv_origin", plant.world_frame(), X_WS))
    slide = plant.AddJoint(PrismaticJoint(PLATE_JOINT, origin, body.body_frame(),
                                          [0.0, 0.0, 1.0],
                                          damping=config.D_e if damping else 0.0))
    # Spring force -K_e (q - q0) balances the weight m g.n at q = 0: q0 = -m g.n / K_e.
    weight_along_normal = config.plate_mass * float(
        plant.gravity_field().gravity_vector() @ surface.unit_normal())
    plant.AddForceElement(PrismaticSpring(slide, -weight_along_normal / config.K_e,
                                          config.K_e))
    X_BBox = RigidTransform([0.0, 0.0, -0.5 * size[2]])
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(0.5 * size[2], config.contact_modulus, props)
    AddDissipativeContactMaterial(props, surface)
    plant.RegisterCollisionGeometry(body, X_BBox, Box(*size), "surface_collision", props)
    plant.RegisterVisualGeometry(body, X_BBox, Box(*size), "surface_visual",
                                 np.array([0.9, 0.6, 0.3, 0.7]))
    return slide
