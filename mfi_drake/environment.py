"""Contact environments: a compliant hydroelastic surface and the rigid hydroelastic tool tip.

The surface is a compliant hydroelastic box whose top face is the surface, rotated so that
its outward normal is ``normal`` (pressure = E * depth / slab thickness near the top face).
The tool tip is a rigid hydroelastic sphere whose tessellation is set by
``tip_resolution_hint``. Against a sphere of radius r the normal force grows like
``F = pi r E delta^2 / h`` (delta the penetration, h the slab thickness), so the effective
stiffness around an operating force is measured by a quasi-static probe
(:mod:`mfi_drake.probe`) rather than stated.
"""


from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    ProximityProperties,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant

from mfi_drake import panda
from mfi_drake.errors import check_positive, check_vector, require


@dataclass
class SurfaceConfig:
    """An unknown compliant surface (the controller is never told any of this)."""

    point: list[float] = field(default_factory=lambda: [0.307, 0.0, 0.40])  # m, on the surface, W
    normal: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])    # outward, W
    hydroelastic_modulus: float = 1.0e5   # Pa
    slab_thickness: float = 0.01          # m, compliant layer over the rigid core
    hunt_crossley_dissipation: float = 5.0  # s/m
    friction: float = 0.3                 # Coulomb coefficient (static = dynamic)
    visual_size: list[float] = field(default_factory=lambda: [0.4, 0.4, 0.02])  # m (x, y used)

    def validate(self, path: str) -> None:
        check_vector(self.point, f"{path}.point", 3)
        n = check_vector(self.normal, f"{path}.normal", 3)
        require(np.linalg.norm(n) > 1e-9, f"{path}.normal", "must be a non-zero vector")
        check_positive(self.hydroelastic_modulus, f"{path}.hydroelastic_modulus")
        check_positive(self.slab_thickness, f"{path}.slab_thickness")
        check_positive(self.hunt_crossley_dissipation, f"{path}.hunt_crossley_dissipation",
                       allow_zero=True)
        check_positive(self.friction, f"{path}.friction", allow_zero=True)
        size = check_vector(self.visual_size, f"{path}.visual_size", 3)
        require(bool(np.all(size > 0)), f"{path}.visual_size", "every entry must be > 0")

    def unit_normal(self) -> np.ndarray:
        n = np.asarray(self.normal, dtype=float)
        return n / np.linalg.norm(n)

    def pose(self) -> RigidTransform:
        """X_WS: surface frame with z along the outward normal, origin at ``point``."""
        n = self.unit_normal()
        return RigidTransform(RotationMatrix.MakeFromOneVector(n, 2), np.asarray(self.point))


@dataclass
class ToolContactConfig:
    """Hydroelastic properties of the tool's spherical tip."""

    tip_resolution_hint: float = 0.005  # m, tessellation of the rigid sphere
    friction: float = 0.3
    hunt_crossley_dissipation: float = 5.0  # s/m

    def validate(self, path: str) -> None:
        check_positive(self.tip_resolution_hint, f"{path}.tip_resolution_hint")
        check_positive(self.friction, f"{path}.friction", allow_zero=True)
        check_positive(self.hunt_crossley_dissipation, f"{path}.hunt_crossley_dissipation",
                       allow_zero=True)


def AddToolTipContact(plant: MultibodyPlant, config: ToolContactConfig) -> None:
    """Registers the tip sphere of the tool as rigid hydroelastic collision geometry."""
    props = ProximityProperties()
    AddRigidHydroelasticProperties(config.tip_resolution_hint, props)
    AddContactMaterial(dissipation=config.hunt_crossley_dissipation,
                       friction=CoulombFriction(config.friction, config.friction),
                       properties=props)
    tool = plant.GetBodyByName(panda.TOOL_BODY)
    plant.RegisterCollisionGeometry(tool, RigidTransform(panda.P_TOOL_SPHERE),
                                    Sphere(panda.TOOL_TIP_RADIUS), "tool_tip_collision", props)


def AddSurface(plant: MultibodyPlant, config: SurfaceConfig) -> None:
    """Welds the compliant hydroelastic surface (a box, visual and collision) to the world.

    The box's top face passes through ``point`` with outward normal ``normal``; it is
    ``2 * slab_thickness`` thick, so that Drake's box pressure field (zero on the boundary,
    ``hydroelastic_modulus`` at the deepest interior point, linear in between) rises by
    ``E / slab_thickness`` per metre of penetration below the top face, like a compliant
    slab of that thickness over a rigid core.
    """
    X_WS = config.pose()
    size = [config.visual_size[0], config.visual_size[1], 2.0 * config.slab_thickness]
    X_SBox = RigidTransform([0.0, 0.0, -config.slab_thickness])
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(config.slab_thickness, config.hydroelastic_modulus, props)
    AddContactMaterial(dissipation=config.hunt_crossley_dissipation,
                       friction=CoulombFriction(config.friction, config.friction),
                       properties=props)
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X_WS @ X_SBox, Box(*size), "surface_collision", props)
    plant.RegisterVisualGeometry(world, X_WS @ X_SBox, Box(*size), "surface_visual",
                                 np.array([0.3, 0.6, 0.9, 0.6]))
