"""Quasi-static probe of a surface's effective stiffness along its normal.

The tool's tip sphere, with the same hydroelastic properties as in the station, rides a
prismatic joint along the surface normal (no gravity, joint damping for quasi-statics) and is
pushed into the surface by a force that ramps slowly from 0 to twice the operating force. The
effective linear stiffness is the slope ``dF/d(delta)`` of a least-squares line through the
samples whose force lies within +-20 % of the operating force (delta = penetration of the
sphere's lowest point below the undeformed surface). Results are cached on disk
(``$XDG_CACHE_HOME/mfi-drake/probe.json``, else ``~/.cache``) keyed by a hash of the configs,
so runs stay fast; a cache that cannot be read or written is ignored.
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
from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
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


def simulate_probe(surface: SurfaceConfig, tool: ToolContactConfig, operating_force: float,
                   time_step: float = 0.001, plate: KelvinVoigtConfig | None = None,
                   force_max: float | None = None, dissipation: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Runs the probe; returns (penetration m, normal contact force N) samples.

    The contact's dissipation (SAP's relaxation time, Hunt-Crossley) is switched off in the
    probe so that the contact force is the elastic one at any ramp speed (with SAP's default
    0.1 s relaxation time the damping force adds tau F / t, about 7 % at 10 N on this ramp);
    the prismatic joint's own damping keeps the probe quasi-static. ``dissipation=True`` keeps
    it (:func:`contact_relaxation_time` compares the two). The push ramps from 0 to
    ``force_max`` (default twice the operating force) at ``2 operating_force / 3 s``. With an
    enabled ``plate`` (:mod:`mfi_drake.station.kelvin_voigt`) the probe pushes on the plate (its
    joint
    undamped: the elastic force of spring and contact in series).
    """
    force_max = 2.0 * operating_force if force_max is None else float(force_max)
    ramp_time = PROBE_RAMP_TIME * force_max / (2.0 * operating_force)
    if not dissipation:
        surface = dataclasses.replace(surface, relaxation_time=0.0,
                                      hunt_crossley_dissipation=0.0)
        tool = dataclasses.replace(tool, relaxation_time=0.0, hunt_crossley_dissipation=0.0)
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=time_step, discrete_contact_approximation="sap",
        contact_model="hydroelastic_with_fallback"), builder)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    body = plant.AddRigidBody(panda.TOOL_BODY, SpatialInertia(
        0.1, np.zeros(3), UnitInertia.SolidSphere(panda.TOOL_TIP_RADIUS)))
    plant.RegisterCollisionGeometry(body, RigidTransform(), Sphere(panda.TOOL_TIP_RADIUS),
                                    "probe_tip", tip_contact_properties(tool, surface))
    if plate is not None and plate.enabled:
        AddKelvinVoigtPlate(plant, surface, plate, damping=False)
    else:
        AddSurface(plant, surface, rigid=tool.tip == "compliant")
    n = surface.unit_normal()
    X_WJ = RigidTransform(RotationMatrix.MakeFromOneVector(n, 2),
                          np.asarray(surface.point) + n * (panda.TOOL_TIP_RADIUS + PROBE_GAP))
    origin = plant.AddFrame(FixedOffsetFrame("probe_origin", plant.world_frame(), X_WJ))
    joint = plant.AddJoint(PrismaticJoint("probe_slide", origin, body.body_frame(),
                                          [0.0, 0.0, 1.0], damping=20.0))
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
    """Effective normal stiffness (N/m) of ``surface`` (or of an enabled Kelvin-Voigt
    ``plate``) around ``operating_force`` (N).

    Returns ``{"stiffness": N/m, "penetration_at_operating_force": m, "operating_force": N,
    "cached": bool}``.
    """
    plate = plate if plate is not None and plate.enabled else None
    key = _key(surface, tool, operating_force, time_step)
    if plate is not None:
        key = _key(surface, tool, operating_force, time_step, extra=asdict(plate))
    cached = _cache_get(key) if use_cache else None
    if cached is not None:
        return {**cached, "cached": True}
    penetration, force = simulate_probe(surface, tool, operating_force, time_step, plate)
    result = {
        "stiffness": fit_effective_stiffness(penetration, force, operating_force),
        "penetration_at_operating_force": float(np.interp(operating_force, force, penetration)),
        "operating_force": float(operating_force),
    }
    if use_cache:
        _cache_put(key, result)
    return {**result, "cached": False}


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
    ``force_max`` (:func:`simulate_probe` without dissipation; at most 400 samples in
    contact), cached on disk as :func:`effective_stiffness`."""
    plate = plate if plate is not None and plate.enabled else None
    key = "curve2-" + _key(surface, tool, operating_force, time_step,
                          extra=[float(force_max), asdict(plate) if plate else None])
    cached = _cache_get(key) if use_cache else None
    if cached is not None:
        return np.asarray(cached["delta"]), np.asarray(cached["force"])
    penetration, force = _downsample_curve(*simulate_probe(
        surface, tool, operating_force, time_step, plate, force_max=force_max))
    if use_cache:
        _cache_put(key, {"delta": penetration.tolist(), "force": force.tolist()})
    return penetration, force


def contact_relaxation_time(surface: SurfaceConfig, tool: ToolContactConfig,
                            operating_force: float, time_step: float = 0.001,
                            use_cache: bool = True) -> dict:
    """The contact's damping as SAP models it, measured: the probe with dissipation on and
    off on the same ramp; at each penetration within +-20 % of the operating force the extra
    force is ``D delta'``, and ``tau = D / (dF/d(delta))`` (s). Returns the median ``tau`` and
    the sum of the two geometries' relaxation times it is compared with (cached on disk as
    :func:`effective_stiffness`)."""
    key = "tau-" + _key(surface, tool, operating_force, time_step)
    cached = _cache_get(key) if use_cache else None
    if cached is not None:
        return cached
    result = _measure_relaxation_time(surface, tool, operating_force, time_step)
    if use_cache:
        _cache_put(key, result)
    return result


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
