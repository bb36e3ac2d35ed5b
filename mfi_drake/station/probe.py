"""Quasi-static probe of a surface's effective stiffness along its normal, and the drop test.

The tool's tip sphere, with the station's hydroelastic properties, rides a prismatic joint
along the surface normal (no gravity). The probe pushes it in by a force ramping from 0 to
twice the operating force (joint damping keeps it quasi-static): the effective stiffness is
the least-squares slope ``dF/d(delta)`` of the samples within +-20 % of the operating force.
The drop test lets a body of the arm's reflected mass meet the surface at the approach speed:
restitution, peak force, penetration, contact duration. Results are cached on disk
(``$XDG_CACHE_HOME/mfi-drake/probe.json``, else ``~/.cache``) keyed by a hash of the inputs; a
cache that cannot be read or written is ignored. docs/design/contact_world.md uses them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
from pydrake.geometry import Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    JacobianWrtVariable,
    PrismaticJoint,
    SpatialInertia,
    UnitInertia,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from mfi_drake.robot import panda
from mfi_drake.station.environment import (
    AddSurface,
    SurfaceConfig,
    ToolContactConfig,
    tip_contact_properties,
)
from mfi_drake.station.kelvin_voigt import AddKelvinVoigtPlate, KelvinVoigtConfig
from mfi_drake.station.restitution import (
    MIN_LINEAR_RESTITUTION,
    hunt_crossley_for_restitution,
    relaxation_time_for_restitution,
)
from mfi_drake.station.station import ContactForceOnTool

PROBE_RAMP_TIME = 3.0   # s, 0 -> 2 x operating force
PROBE_GAP = 0.001       # m, initial clearance
PROBE_BAND = 0.2        # fit window: operating force +- 20 %
_CACHE_VERSION = 3  # 3: the surface's geometry and the tip model enter the key


def _cache_path() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache")))
    return root / "mfi-drake" / "probe.json"


def _key(surface: SurfaceConfig, tool: ToolContactConfig, operating_force: float,
         time_step: float, extra=None) -> str:
    items = [asdict(surface), asdict(tool), operating_force, time_step,
             panda.TOOL_TIP_RADIUS, _CACHE_VERSION]
    if extra is not None:  # only then: the keys of earlier results stay valid
        items.append(extra)
    text = json.dumps(items, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def fit_effective_stiffness(penetration: np.ndarray, force: np.ndarray,
                            operating_force: float) -> float:
    """Least-squares slope dF/d(delta) (N/m) over samples within +-20 % of the operating force."""
    band = np.abs(force - operating_force) <= PROBE_BAND * operating_force
    if np.count_nonzero(band) < 3:
        raise RuntimeError("probe: too few samples near the operating force")
    slope, _ = np.polyfit(penetration[band], force[band], 1)
    return float(slope)


def _tip_on_slide(builder: DiagramBuilder, surface: SurfaceConfig, tool: ToolContactConfig,
                  mass: float, time_step: float, plate: KelvinVoigtConfig | None,
                  slide_damping: float, plate_damping: bool, approximation: str = "sap"):
    """A plant (no gravity) holding the surface (or an enabled ``plate``) and the tip sphere of
    ``mass`` (kg) on a prismatic joint along the surface normal, the sphere ``PROBE_GAP``
    above the surface at zero travel; returns ``(plant, joint, n)``, the plant not finalized."""
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=time_step, discrete_contact_approximation=approximation,
        contact_model="hydroelastic_with_fallback"), builder)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    body = plant.AddRigidBody(panda.TOOL_BODY, SpatialInertia(
        mass, np.zeros(3), UnitInertia.SolidSphere(panda.TOOL_TIP_RADIUS)))
    plant.RegisterCollisionGeometry(body, RigidTransform(), Sphere(panda.TOOL_TIP_RADIUS),
                                    "probe_tip", tip_contact_properties(tool, surface))
    if plate is not None and plate.enabled:
        AddKelvinVoigtPlate(plant, surface, plate, damping=plate_damping)
    else:
        AddSurface(plant, surface, rigid=tool.tip == "compliant")
    n = surface.unit_normal()
    X_WJ = RigidTransform(RotationMatrix.MakeFromOneVector(n, 2),
                          np.asarray(surface.point) + n * (panda.TOOL_TIP_RADIUS + PROBE_GAP))
    origin = plant.AddFrame(FixedOffsetFrame("probe_origin", plant.world_frame(), X_WJ))
    joint = plant.AddJoint(PrismaticJoint("probe_slide", origin, body.body_frame(),
                                          [0.0, 0.0, 1.0], damping=slide_damping))
    return plant, joint, n


def simulate_probe(surface: SurfaceConfig, tool: ToolContactConfig, operating_force: float,
                   time_step: float = 0.001, plate: KelvinVoigtConfig | None = None,
                   force_max: float | None = None, dissipation: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Runs the probe; returns (penetration m, normal contact force N) samples.

    The push ramps from 0 to ``force_max`` (default twice the operating force) at ``2
    operating_force / 3 s``. The contact's dissipation is off unless ``dissipation`` (so the
    force is the elastic one at any ramp speed: SAP's default 0.1 s would add about 7 % at
    10 N). With an enabled ``plate`` the probe pushes on it (its joint undamped: spring and
    contact in series).
    """
    force_max = 2.0 * operating_force if force_max is None else float(force_max)
    ramp_time = PROBE_RAMP_TIME * force_max / (2.0 * operating_force)
    if not dissipation:
        surface = dataclasses.replace(surface, relaxation_time=0.0,
                                      hunt_crossley_dissipation=0.0)
        tool = dataclasses.replace(tool, relaxation_time=0.0, hunt_crossley_dissipation=0.0)
    builder = DiagramBuilder()
    plant, joint, n = _tip_on_slide(builder, surface, tool, 0.1, time_step, plate,
                                    slide_damping=20.0, plate_damping=False)
    plant.AddJointActuator("probe_push", joint)
    plant.Finalize()
    push = PiecewisePolynomial.FirstOrderHold(
        [0.0, ramp_time], np.array([[0.0, -force_max]]))
    source = builder.AddSystem(TrajectorySource(push))
    builder.Connect(source.get_output_port(), plant.get_actuation_input_port())
    truth = builder.AddSystem(ContactForceOnTool(plant))
    builder.Connect(plant.get_contact_results_output_port(), truth.GetInputPort("contact_results"))
    force_log = builder.AddSystem(VectorLogSink(3, time_step))
    state_log = builder.AddSystem(VectorLogSink(plant.num_multibody_states(), time_step))
    builder.Connect(truth.get_output_port(), force_log.get_input_port())
    builder.Connect(plant.get_state_output_port(), state_log.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(ramp_time)
    context = simulator.get_context()
    force = force_log.FindLog(context).data().T @ n
    slide = state_log.FindLog(context).data()[joint.position_start()]
    penetration = -(slide + PROBE_GAP)
    return penetration, force


def effective_stiffness(surface: SurfaceConfig, tool: ToolContactConfig,
                        operating_force: float, time_step: float = 0.001,
                        use_cache: bool = True, plate: KelvinVoigtConfig | None = None) -> dict:
    """Effective normal stiffness of ``surface`` (or of an enabled Kelvin-Voigt ``plate``)
    around ``operating_force`` (N): ``{"stiffness": N/m, "penetration_at_operating_force": m,
    "operating_force": N, "cached": bool}``."""
    plate = plate if plate is not None and plate.enabled else None
    key = _key(surface, tool, operating_force, time_step,
               extra=asdict(plate) if plate is not None else None)

    def probe() -> dict:
        penetration, force = simulate_probe(surface, tool, operating_force, time_step, plate)
        return {"stiffness": fit_effective_stiffness(penetration, force, operating_force),
                "penetration_at_operating_force": float(np.interp(operating_force, force,
                                                                  penetration)),
                "operating_force": float(operating_force)}

    result, cached = _cached(key, use_cache, probe)
    return {**result, "cached": cached}


def _cached(key: str, use_cache: bool, compute):
    """``(value, cached)``: the value stored under ``key``, else ``compute()`` (JSON-able),
    stored when ``use_cache``."""
    value = _cache_get(key) if use_cache else None
    if value is not None:
        return value, True
    value = compute()
    if use_cache:
        _cache_put(key, value)
    return value, False


def _cache_get(key: str):
    """The cached probe result under ``key``, or None (no cache, unreadable, absent)."""
    try:
        return json.loads(_cache_path().read_text()).get(key)
    except (OSError, ValueError, AttributeError):
        return None


def _cache_put(key: str, value) -> None:
    """Stores ``value`` under ``key``, atomically (parallel runs may write at the same time:
    each writes its own file and renames it into place); a cache that cannot be written is
    skipped."""
    path = _cache_path()
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):
        cache = {}
    cache[key] = value
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        partial.write_text(json.dumps(cache, indent=1))
        os.replace(partial, path)
    except OSError:
        pass


def _downsample_curve(penetration: np.ndarray, force: np.ndarray, num: int = 400):
    """The loading curve in contact (force > 0) up to its largest force (a probe pushed
    deeper than a compliant layer's deepest point sees the force fall again: not a loading
    curve), at most ``num`` samples evenly in time."""
    peak = int(np.argmax(force)) + 1
    penetration, force = penetration[:peak], force[:peak]
    inside = force > 0.0
    penetration, force = penetration[inside], force[inside]
    if penetration.size > num:
        index = np.unique(np.linspace(0, penetration.size - 1, num).round().astype(int))
        penetration, force = penetration[index], force[index]
    return penetration, force


def force_penetration_curve(surface: SurfaceConfig, tool: ToolContactConfig,
                            operating_force: float, force_max: float,
                            time_step: float = 0.001, plate: KelvinVoigtConfig | None = None,
                            use_cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The elastic loading curve along the normal, ``(penetration m, force N)``, from 0 to
    ``force_max`` (at most 400 samples in contact), cached on disk."""
    plate = plate if plate is not None and plate.enabled else None
    key = "curve2-" + _key(surface, tool, operating_force, time_step,
                          extra=[float(force_max), asdict(plate) if plate else None])

    def curve() -> dict:
        penetration, force = _downsample_curve(*simulate_probe(
            surface, tool, operating_force, time_step, plate, force_max=force_max))
        return {"delta": penetration.tolist(), "force": force.tolist()}

    value, _ = _cached(key, use_cache, curve)
    return np.asarray(value["delta"]), np.asarray(value["force"])


def contact_relaxation_time(surface: SurfaceConfig, tool: ToolContactConfig,
                            operating_force: float, time_step: float = 0.001,
                            use_cache: bool = True) -> dict:
    """The contact's damping as SAP models it, measured: the probe with dissipation on and
    off; within +-20 % of the operating force the extra force is ``D delta'`` and ``tau = D /
    (dF/d(delta))`` (s). Returns the median ``tau`` and the configured sum it is compared
    with, cached on disk."""
    key = "tau-" + _key(surface, tool, operating_force, time_step)
    return _cached(key, use_cache, lambda: _measure_relaxation_time(
        surface, tool, operating_force, time_step))[0]


def _measure_relaxation_time(surface, tool, operating_force, time_step) -> dict:
    delta_off, force_off = simulate_probe(surface, tool, operating_force, time_step)
    delta_on, force_on = simulate_probe(surface, tool, operating_force, time_step,
                                        dissipation=True)
    loading = np.flatnonzero(force_off > 0.0)
    delta_off, force_off = delta_off[loading], force_off[loading]
    order = np.argsort(delta_off)
    rate = np.gradient(delta_on, time_step)
    band = (np.abs(force_on - operating_force) <= PROBE_BAND * operating_force) & (rate > 0)
    elastic = np.interp(delta_on[band], delta_off[order], force_off[order])
    slope = fit_effective_stiffness(delta_off, force_off, operating_force)
    tau = (force_on[band] - elastic) / (slope * rate[band])
    return {"relaxation_time": float(np.median(tau)), "samples": int(tau.size),
            "configured_sum": float(surface.relaxation_time + tool.relaxation_time),
            "stiffness": slope, "penetration_rate": float(np.median(rate[band]))}


# -- The drop test: restitution, peak force, penetration and duration of one impact ----------

#: Force (N) above which a drop sample is in contact.
DROP_FORCE_EPS = 1e-9
#: The drop ends this many samples after the force has fallen to zero with the body moving
#: away (its speed is then constant: no gravity, nothing else acts on it).
DROP_SEPARATION_SAMPLES = 3
#: Longest drop simulated (s): a body that has not left the surface by then is an error.
DROP_MAX_TIME = 3.0
#: Which dissipation field of the surface each contact approximation reads.
DISSIPATION_FIELDS = {"sap": "relaxation_time", "tamsi": "hunt_crossley_dissipation",
                      "similar": "hunt_crossley_dissipation",
                      "lagged": "hunt_crossley_dissipation"}


def reflected_mass(q, normal, inertials: str = "G") -> float:
    """The arm's passive reflected mass (kg) at the tool point along ``normal`` at ``q``:
    ``1 / (n^T J_v M^-1 J_v^T n)``, the tool free to rotate (the mass an impulse along ``n``
    at the tip meets)."""
    plant = panda.MakeControllerPlant(inertials)
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(q, dtype=float))
    world = plant.world_frame()
    J_v = plant.CalcJacobianTranslationalVelocity(
        context, JacobianWrtVariable.kV, plant.GetFrameByName(panda.TOOL_TIP_FRAME),
        np.zeros(3), world, world)
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    mobility = n @ J_v @ np.linalg.solve(plant.CalcMassMatrix(context), J_v.T) @ n
    return float(1.0 / mobility)


@dataclasses.dataclass
class DropResult:
    """One impact of a passive body on the surface (:func:`drop_test`); SI units."""

    mass: float               # kg, the dropped body
    impact_speed: float       # m/s, just before contact
    rebound_speed: float      # m/s, after the contact force has fallen to zero
    restitution: float        # rebound_speed / impact_speed
    peak_force: float         # N, largest normal contact force
    max_penetration: float    # m, deepest point of the sphere below the undeformed surface
    contact_duration: float   # s, while the normal force is > 0
    contact_approximation: str = "sap"
    cached: bool = False

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def simulate_drop(surface: SurfaceConfig, tool: ToolContactConfig, mass: float, speed: float,
                  time_step: float = 0.001, plate: KelvinVoigtConfig | None = None,
                  contact_approximation: str = "sap") -> dict[str, np.ndarray]:
    """A body of ``mass`` (kg) carrying the tip sphere on the slide (no gravity, no joint
    damping) starts ``PROBE_GAP`` above the surface (or an enabled ``plate``) at ``speed``
    (m/s) towards it, until it has left the surface; returns per step ``t`` (s),
    ``penetration`` (m), ``velocity`` (m/s, outward) and ``force`` (N, normal, on the body)."""
    builder = DiagramBuilder()
    plant, joint, n = _tip_on_slide(builder, surface, tool, mass, time_step, plate,
                                    slide_damping=0.0, plate_damping=True,
                                    approximation=contact_approximation)
    plant.Finalize()
    truth = builder.AddSystem(ContactForceOnTool(plant))
    builder.Connect(plant.get_contact_results_output_port(), truth.GetInputPort("contact_results"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(root)
    truth_context = truth.GetMyContextFromRoot(root)
    joint.set_translation_rate(plant_context, -float(speed))
    samples = {"t": [], "penetration": [], "velocity": [], "force": []}
    separated = []

    def record(context):
        samples["t"].append(context.get_time())
        samples["penetration"].append(-(joint.get_translation(plant_context) + PROBE_GAP))
        samples["velocity"].append(joint.get_translation_rate(plant_context))
        samples["force"].append(float(truth.get_output_port().Eval(truth_context) @ n))
        touched = np.asarray(samples["force"]) > DROP_FORCE_EPS
        free = samples["force"][-1] <= DROP_FORCE_EPS and samples["velocity"][-1] > 0.0
        separated.append(bool(touched.any()) and free)
        if len(separated) >= DROP_SEPARATION_SAMPLES and all(
                separated[-DROP_SEPARATION_SAMPLES:]):
            return EventStatus.ReachedTermination(diagram, "the body has left the surface")
        return EventStatus.Succeeded()

    simulator.set_monitor(record)
    simulator.Initialize()
    status = simulator.AdvanceTo(DROP_MAX_TIME)
    if status.reason() != status.ReturnReason.kReachedTerminationCondition:
        raise RuntimeError(f"drop test: the body has not left the surface in {DROP_MAX_TIME} s")
    return {key: np.asarray(value, dtype=float) for key, value in samples.items()}


def drop_result(samples: dict[str, np.ndarray], mass: float,
                contact_approximation: str = "sap") -> DropResult:
    """Restitution, peak force, penetration and duration of the first contact of a drop's
    samples (:func:`simulate_drop`)."""
    force, velocity = samples["force"], samples["velocity"]
    touching = np.flatnonzero(force > DROP_FORCE_EPS)
    first, last = int(touching[0]), int(touching[-1])
    time_step = float(samples["t"][1] - samples["t"][0])
    impact = -float(velocity[max(first - 1, 0)])
    rebound = float(velocity[-1])
    return DropResult(
        mass=float(mass), impact_speed=impact, rebound_speed=rebound,
        restitution=rebound / impact, peak_force=float(force.max()),
        max_penetration=float(samples["penetration"].max()),
        contact_duration=time_step * int(np.count_nonzero(force[first:last + 1] > DROP_FORCE_EPS)),
        contact_approximation=contact_approximation)


def drop_test(surface: SurfaceConfig, tool: ToolContactConfig, mass: float, speed: float,
              time_step: float = 0.001, plate: KelvinVoigtConfig | None = None,
              contact_approximation: str = "sap", use_cache: bool = True) -> DropResult:
    """The passive drop of a body of ``mass`` (kg) at ``speed`` (m/s) on the surface
    (:func:`simulate_drop`, :func:`drop_result`), cached on disk."""
    plate = plate if plate is not None and plate.enabled else None
    key = "drop1-" + _key(surface, tool, 0.0, time_step,
                          extra=[float(mass), float(speed), contact_approximation,
                                 asdict(plate) if plate else None])
    value, cached = _cached(key, use_cache, lambda: drop_result(simulate_drop(
        surface, tool, mass, speed, time_step, plate, contact_approximation), mass,
        contact_approximation).as_dict())
    return DropResult(**{**value, "cached": cached})


def calibrate_dissipation(surface: SurfaceConfig, tool: ToolContactConfig, mass: float,
                          speed: float, restitution: float, time_step: float = 0.001,
                          contact_approximation: str = "sap", tolerance: float = 0.002,
                          max_iterations: int = 40) -> tuple[float, DropResult]:
    """The surface's dissipation whose drop returns ``restitution`` within ``tolerance``:
    ``relaxation_time`` (s) for SAP, ``hunt_crossley_dissipation`` (s/m) for the others.
    Returns ``(value, drop)``: the closed form of :mod:`mfi_drake.station.restitution` as the
    first guess (SAP: ``w = pi / T`` of the elastic drop, target ``e / e_0``), then a bracket
    and a bisection on the simulated drop (docs/design/contact_world.md).
    """
    name = DISSIPATION_FIELDS[contact_approximation]

    def drop(value: float) -> DropResult:
        return drop_test(dataclasses.replace(surface, **{name: value}), tool, mass, speed,
                         time_step, contact_approximation=contact_approximation,
                         use_cache=False)

    elastic = drop(0.0)
    if restitution >= elastic.restitution:
        raise ValueError(f"restitution {restitution:g} is above the elastic drop's "
                         f"{elastic.restitution:.3f} (the time step's own loss)")
    if name == "relaxation_time":
        w = np.pi / elastic.contact_duration
        guess = relaxation_time_for_restitution(
            max(restitution / elastic.restitution, MIN_LINEAR_RESTITUTION + 1e-6),
            mass * w * w, mass) - tool.relaxation_time
    else:
        guess = hunt_crossley_for_restitution(restitution, speed)
    low, high = 0.0, max(guess, 1e-6)
    value, result = high, drop(high)
    while result.restitution > restitution:
        low, high = high, 2.0 * high
        value, result = high, drop(high)
    for _ in range(max_iterations):
        if abs(result.restitution - restitution) <= tolerance:
            return float(value), result
        value = 0.5 * (low + high)
        result = drop(value)
        low, high = (value, high) if result.restitution > restitution else (low, value)
    raise RuntimeError(f"calibrate_dissipation: no {name} within {tolerance:g} of "
                       f"restitution {restitution:g} in {max_iterations} drops")
