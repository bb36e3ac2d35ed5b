"""Contact environments: the compliant hydroelastic surface (a layer of modulus E and
thickness h under a plane, pressure ``E depth / h``, as a half space or a box) and the rigid
hydroelastic tool tip; optionally a surface moving along its normal. Against the tip sphere of
radius r the force grows like ``F = pi r E delta^2 / h``, so the effective stiffness is
measured by the probe (:mod:`mfi_drake.station.probe`). docs/design/contact_world.md and
docs/design/station.md explain the choices.
"""

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddCompliantHydroelasticPropertiesForHalfSpace,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    HalfSpace,
    ProximityProperties,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    ModelInstanceIndex,
    PdControllerGains,
    PrismaticJoint,
    SpatialInertia,
    UnitInertia,
)
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake.errors import ConfigError, check_interval, check_positive, check_vector, require
from mfi_drake.robot import panda

MAX_MODULUS = 1.0e12              # Pa, hydroelastic modulus (steel: 2e11)
SLAB_THICKNESS = (1.0e-4, 1.0)    # m
#: m: the probe takes 12 s at 5 mm (the default), 24 s at 2 mm, minutes below; the run too.
TIP_RESOLUTION = (2.0e-3, 2.0 * panda.TOOL_TIP_RADIUS)

#: The moving surface: mass of the slab (kg), slide PD stiffness (N/m) and damping (N s/m):
#: 10 N of contact moves it by 10 um; critically damped (~110 Hz), implicit in SAP.
MOVING_SURFACE_MASS = 2.0
MOVING_SURFACE_KP = 1.0e6
MOVING_SURFACE_KD = 2.0 * np.sqrt(MOVING_SURFACE_KP * MOVING_SURFACE_MASS)


class _NoDeformableHalfSpaceWarning(logging.Filter):
    """Drops Drake's warning that a half space takes no part in deformable (FEM) contact:
    no body here is deformable."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "half spaces are not currently supported for deformable" not in record.getMessage()


logging.getLogger("drake").addFilter(_NoDeformableHalfSpaceWarning())


#: The surface's collision geometry: a compliant half space (the field analytic, the cheapest)
#: or a compliant box ``2 * slab_thickness`` thick (the same field down to ``slab_thickness``).
SURFACE_GEOMETRIES = ("half_space", "box")
#: Which side carries the compliance: the surface (``rigid`` tip) or the tip (``compliant``,
#: a study option: :func:`equivalent_tip_modulus` on a rigid surface).
TIP_MODELS = ("rigid", "compliant")
#: Largest offset (m) and speed (m/s) a prescribed surface motion may have.
MOVING_SURFACE_MAX_OFFSET = 0.2
MOVING_SURFACE_MAX_SPEED = 1.0


@dataclass
class SurfaceConfig:
    """An unknown compliant surface (the controller is never told any of this)."""

    point: list[float] = field(default_factory=lambda: [0.307, 0.0, 0.40])  # m, on the surface, W
    normal: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])    # outward, W
    hydroelastic_modulus: float = 1.0e5   # Pa
    slab_thickness: float = 0.01          # m, compliant layer over the rigid core
    # s, SAP's dissipation (damping = tau x stiffness, tau summed over the pair); the default
    # is Drake's for a pair with none set. The scenarios state theirs from a restitution.
    relaxation_time: float = 0.2
    hunt_crossley_dissipation: float = 5.0  # s/m, TAMSI / similar / lagged only
    friction: float = 0.3  # Coulomb, static = dynamic (Drake combines a pair's harmonically)
    geometry: str = "half_space"          # collision representation, SURFACE_GEOMETRIES
    visual_size: list[float] = field(default_factory=lambda: [0.4, 0.4, 0.02])  # m (x, y used)
    # Prescribed motion along the outward normal (contact fault): knot times (s) and offsets
    # (m, + outward), piecewise linear, held outside the knots; both empty = a welded surface.
    motion_times: list[float] = field(default_factory=list)
    motion_offsets: list[float] = field(default_factory=list)

    def validate(self, path: str) -> None:
        check_vector(self.point, f"{path}.point", 3)
        n = check_vector(self.normal, f"{path}.normal", 3)
        require(np.linalg.norm(n) > 1e-9, f"{path}.normal", "must be a non-zero vector")
        modulus = check_positive(self.hydroelastic_modulus, f"{path}.hydroelastic_modulus")
        require(modulus <= MAX_MODULUS, f"{path}.hydroelastic_modulus",
                f"must be <= {MAX_MODULUS:g} Pa (steel is 2e11; got {modulus:g})")
        check_interval(self.slab_thickness, f"{path}.slab_thickness", *SLAB_THICKNESS)
        check_positive(self.hunt_crossley_dissipation, f"{path}.hunt_crossley_dissipation",
                       allow_zero=True)
        check_positive(self.relaxation_time, f"{path}.relaxation_time", allow_zero=True)
        check_positive(self.friction, f"{path}.friction", allow_zero=True)
        require(self.geometry in SURFACE_GEOMETRIES, f"{path}.geometry",
                f"must be one of {list(SURFACE_GEOMETRIES)} (got {self.geometry!r})")
        size = check_vector(self.visual_size, f"{path}.visual_size", 3)
        require(bool(np.all(size > 0)), f"{path}.visual_size", "every entry must be > 0")
        check_surface_motion(self.motion_times, self.motion_offsets, path)

    def is_moving(self) -> bool:
        """Whether the surface follows a prescribed motion (else it is welded to the world)."""
        return len(self.motion_times) > 0

    def unit_normal(self) -> np.ndarray:
        n = np.asarray(self.normal, dtype=float)
        return n / np.linalg.norm(n)

    def pose(self) -> RigidTransform:
        """X_WS: surface frame with z along the outward normal, origin at ``point``."""
        n = self.unit_normal()
        return RigidTransform(RotationMatrix.MakeFromOneVector(n, 2), np.asarray(self.point))


def check_surface_motion(times, offsets, path: str) -> None:
    """Rules of a prescribed surface motion; raises ConfigError naming the field."""
    require(isinstance(times, list | tuple), f"{path}.motion_times", "must be a list of times")
    require(isinstance(offsets, list | tuple), f"{path}.motion_offsets",
            "must be a list of offsets")
    require(len(times) == len(offsets), f"{path}.motion_offsets",
            f"must have as many entries as motion_times ({len(times)}); got {len(offsets)}")
    if not times:
        return
    require(len(times) >= 2, f"{path}.motion_times", "needs at least two knots (or none)")
    t = check_vector(times, f"{path}.motion_times", len(times))
    o = check_vector(offsets, f"{path}.motion_offsets", len(offsets))
    require(bool(t[0] >= 0.0), f"{path}.motion_times", f"must be >= 0 (got {t[0]:g})")
    require(bool(np.all(np.diff(t) > 0)), f"{path}.motion_times", "must be strictly increasing")
    require(bool(np.all(np.abs(o) <= MOVING_SURFACE_MAX_OFFSET)), f"{path}.motion_offsets",
            f"every entry must be within +-{MOVING_SURFACE_MAX_OFFSET:g} m")
    speed = np.abs(np.diff(o) / np.diff(t))
    require(bool(np.all(speed <= MOVING_SURFACE_MAX_SPEED)), f"{path}.motion_offsets",
            f"the surface's speed must be <= {MOVING_SURFACE_MAX_SPEED:g} m/s "
            f"(got {float(np.max(speed)):g} m/s)")


def surface_offset(t: float, times, offsets) -> tuple[float, float]:
    """(offset m, rate m/s) of a piecewise-linear surface motion at time t (held outside)."""
    times = np.asarray(times, dtype=float)
    offsets = np.asarray(offsets, dtype=float)
    if times.size == 0:
        return 0.0, 0.0
    if t <= times[0]:
        return float(offsets[0]), 0.0
    if t >= times[-1]:
        return float(offsets[-1]), 0.0
    k = int(np.searchsorted(times, t, side="right")) - 1
    rate = (offsets[k + 1] - offsets[k]) / (times[k + 1] - times[k])
    return float(offsets[k] + rate * (t - times[k])), float(rate)


class SurfaceMotionSource(LeafSystem):
    """Desired state ``[o(t), o'(t)]`` (2) of the surface slide from a prescribed motion."""

    def __init__(self, config: "SurfaceConfig"):
        super().__init__()
        config.validate("surface")
        self._times = list(config.motion_times)
        self._offsets = list(config.motion_offsets)
        self.DeclareVectorOutputPort("desired_state", 2, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        output.SetFromVector(surface_offset(context.get_time(), self._times, self._offsets))


@dataclass
class ToolContactConfig:
    """Hydroelastic properties of the tool's spherical tip."""

    tip_resolution_hint: float = 0.005  # m, tessellation of the sphere
    tip: str = "rigid"  # TIP_MODELS: the compliance on the surface (rigid tip) or on the tip
    # Pa, modulus of a compliant tip; 0 = equivalent_tip_modulus(surface). Unused when rigid.
    tip_modulus: float = 0.0
    friction: float = 0.3
    relaxation_time: float = 0.0  # s, added to the surface's (a steel ball loses none)
    # s/m: Drake takes the compliant geometry's, so a rigid tip's is never used.
    hunt_crossley_dissipation: float = 5.0

    def validate(self, path: str) -> None:
        hint = check_positive(self.tip_resolution_hint, f"{path}.tip_resolution_hint")
        low, high = TIP_RESOLUTION
        require(low <= hint <= high, f"{path}.tip_resolution_hint",
                f"must be in [{low:g}, {high:g}] m: finer meshes the 10 mm tip sphere so densely "
                f"that a run does not end, coarser is no sphere (got {hint:g})")
        require(self.tip in TIP_MODELS, f"{path}.tip",
                f"must be one of {list(TIP_MODELS)} (got {self.tip!r})")
        check_positive(self.tip_modulus, f"{path}.tip_modulus", allow_zero=True)
        check_positive(self.friction, f"{path}.friction", allow_zero=True)
        check_positive(self.hunt_crossley_dissipation, f"{path}.hunt_crossley_dissipation",
                       allow_zero=True)
        check_positive(self.relaxation_time, f"{path}.relaxation_time", allow_zero=True)


def AddDissipativeContactMaterial(props: ProximityProperties, config) -> None:
    """Friction and both dissipation models (Hunt-Crossley and SAP's relaxation time)."""
    AddContactMaterial(dissipation=config.hunt_crossley_dissipation,
                       friction=CoulombFriction(config.friction, config.friction),
                       properties=props)
    props.AddProperty("material", "relaxation_time", config.relaxation_time)


def equivalent_tip_modulus(surface: SurfaceConfig) -> float:
    """Modulus (Pa) of a compliant tip sphere on a rigid plane with the surface's force law:
    a rigid sphere in the layer carries ``F = pi r E delta^2 / h``, a compliant sphere (field
    ``E_t (1 - rho / r)``) on a plane ``F = pi E_t delta^2`` to first order: ``E_t = E r / h``.
    """
    return surface.hydroelastic_modulus * panda.TOOL_TIP_RADIUS / surface.slab_thickness


def tip_contact_properties(config: ToolContactConfig, surface: SurfaceConfig
                           ) -> ProximityProperties:
    """Hydroelastic properties of the tip sphere: rigid, or compliant with the modulus of
    :func:`equivalent_tip_modulus` (or ``config.tip_modulus``) and the surface's
    Hunt-Crossley dissipation when ``config.tip == "compliant"`` (Drake takes a
    rigid-compliant pair's from the compliant geometry)."""
    props = ProximityProperties()
    if config.tip == "compliant":
        modulus = config.tip_modulus or equivalent_tip_modulus(surface)
        AddCompliantHydroelasticProperties(config.tip_resolution_hint, modulus, props)
        config = dataclasses.replace(
            config, hunt_crossley_dissipation=surface.hunt_crossley_dissipation)
    else:
        AddRigidHydroelasticProperties(config.tip_resolution_hint, props)
    AddDissipativeContactMaterial(props, config)
    return props


def AddToolTipContact(plant: MultibodyPlant, config: ToolContactConfig,
                      surface: SurfaceConfig | None = None) -> None:
    """Registers the tip sphere of the tool as hydroelastic collision geometry (rigid unless
    ``config.tip == "compliant"``, which needs the ``surface`` it stands in for)."""
    if config.tip == "compliant" and surface is None:
        raise ConfigError("tool_contact.tip", "a compliant tip needs the surface's config")
    props = tip_contact_properties(config, surface if surface is not None else SurfaceConfig())
    tool = plant.GetBodyByName(panda.TOOL_BODY)
    plant.RegisterCollisionGeometry(tool, RigidTransform(panda.P_TOOL_SPHERE),
                                    Sphere(panda.TOOL_TIP_RADIUS), "tool_tip_collision", props)


def AddSurface(plant: MultibodyPlant, config: SurfaceConfig,
               movable: bool = False, rigid: bool = False) -> ModelInstanceIndex | None:
    """Adds the compliant hydroelastic surface (collision and a box visual) to ``plant``.

    The plane passes through ``point`` with outward normal ``normal``; a ``box`` is ``2 *
    slab_thickness`` thick, so that Drake's box field rises by the half space's ``E /
    slab_thickness`` per metre down to ``slab_thickness``. ``rigid``: rigid hydroelastic
    (for a compliant tip). Welded to the world unless ``movable`` and the config prescribes a
    motion: then the box is a body of model instance ``surface`` on the PD-actuated prismatic
    joint ``surface_slide`` along the normal, and that instance is returned (else None).
    """
    X_WS = config.pose()
    size = [config.visual_size[0], config.visual_size[1], 2.0 * config.slab_thickness]
    X_SBox = RigidTransform([0.0, 0.0, -config.slab_thickness])
    props = ProximityProperties()
    if rigid:
        AddRigidHydroelasticProperties(props)
    elif config.geometry == "half_space":
        AddCompliantHydroelasticPropertiesForHalfSpace(config.slab_thickness,
                                                       config.hydroelastic_modulus, props)
    else:
        AddCompliantHydroelasticProperties(config.slab_thickness, config.hydroelastic_modulus,
                                           props)
    AddDissipativeContactMaterial(props, config)
    # The half space's frame has its boundary plane z = 0 and outward normal +z: the frame S.
    shape, X_SC = ((HalfSpace(), RigidTransform()) if config.geometry == "half_space"
                   else (Box(*size), X_SBox))
    color = np.array([0.3, 0.6, 0.9, 0.6])
    if not (movable and config.is_moving()):
        world = plant.world_body()
        plant.RegisterCollisionGeometry(world, X_WS @ X_SC, shape, "surface_collision", props)
        plant.RegisterVisualGeometry(world, X_WS @ X_SBox, Box(*size), "surface_visual", color)
        return None
    if plant.HasModelInstanceNamed("surface"):
        raise ConfigError("surface", "a moving surface is already in this plant")
    instance = plant.AddModelInstance("surface")
    body = plant.AddRigidBody("surface_body", instance, SpatialInertia(
        MOVING_SURFACE_MASS, np.zeros(3), UnitInertia.SolidBox(*size)))
    origin = plant.AddFrame(FixedOffsetFrame("surface_origin", plant.world_frame(), X_WS))
    slide = plant.AddJoint(PrismaticJoint("surface_slide", origin, body.body_frame(),
                                          [0.0, 0.0, 1.0]))
    slide.set_default_translation(surface_offset(0.0, config.motion_times,
                                                 config.motion_offsets)[0])
    actuator = plant.AddJointActuator("surface_drive", slide)
    actuator.set_controller_gains(PdControllerGains(p=MOVING_SURFACE_KP, d=MOVING_SURFACE_KD))
    plant.RegisterCollisionGeometry(body, X_SC, shape, "surface_collision", props)
    plant.RegisterVisualGeometry(body, X_SBox, Box(*size), "surface_visual", color)
    return instance


def surface_weight_feedforward(plant: MultibodyPlant, config: SurfaceConfig) -> float:
    """Slide force (N) that holds the moving surface's weight: ``-m g . n``."""
    return float(-MOVING_SURFACE_MASS * plant.gravity_field().gravity_vector()
                 @ config.unit_normal())
