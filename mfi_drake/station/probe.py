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
from pydrake.geometry import (
    AddRigidHydroelasticProperties,
    ProximityProperties,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from mfi_drake.robot import panda
from mfi_drake.station.environment import (
    AddDissipativeContactMaterial,
    AddSurface,
    SurfaceConfig,
    ToolContactConfig,
)
from mfi_drake.station.station import ContactForceOnTool

PROBE_RAMP_TIME = 3.0   # s, 0 -> 2 x operating force
PROBE_GAP = 0.001       # m, initial clearance
PROBE_BAND = 0.2        # fit window: operating force +- 20 %
_CACHE_VERSION = 2


def _cache_path() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache")))
    return root / "mfi-drake" / "probe.json"


def _key(surface: SurfaceConfig, tool: ToolContactConfig, operating_force: float,
         time_step: float) -> str:
    text = json.dumps([asdict(surface), asdict(tool), operating_force, time_step,
                       panda.TOOL_TIP_RADIUS, _CACHE_VERSION], sort_keys=True)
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
                   time_step: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Runs the probe; returns (penetration m, normal contact force N) samples.

    The contact's dissipation (SAP's relaxation time, Hunt-Crossley) is switched off in the
    probe so that the contact force is the elastic one at any ramp speed (with SAP's default
    0.1 s relaxation time the damping force adds tau F / t, about 7 % at 10 N on this ramp);
    the prismatic joint's own damping keeps the probe quasi-static.
    """
    surface = dataclasses.replace(surface, relaxation_time=0.0, hunt_crossley_dissipation=0.0)
    tool = dataclasses.replace(tool, relaxation_time=0.0, hunt_crossley_dissipation=0.0)
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=time_step, discrete_contact_approximation="sap",
        contact_model="hydroelastic_with_fallback"), builder)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    body = plant.AddRigidBody(panda.TOOL_BODY, SpatialInertia(
        0.1, np.zeros(3), UnitInertia.SolidSphere(panda.TOOL_TIP_RADIUS)))
    props = ProximityProperties()
    AddRigidHydroelasticProperties(tool.tip_resolution_hint, props)
    AddDissipativeContactMaterial(props, tool)
    plant.RegisterCollisionGeometry(body, RigidTransform(), Sphere(panda.TOOL_TIP_RADIUS),
                                    "probe_tip", props)
    AddSurface(plant, surface)
    n = surface.unit_normal()
    X_WJ = RigidTransform(RotationMatrix.MakeFromOneVector(n, 2),
                          np.asarray(surface.point) + n * (panda.TOOL_TIP_RADIUS + PROBE_GAP))
    origin = plant.AddFrame(FixedOffsetFrame("probe_origin", plant.world_frame(), X_WJ))
    joint = plant.AddJoint(PrismaticJoint("probe_slide", origin, body.body_frame(),
                                          [0.0, 0.0, 1.0], damping=20.0))
    plant.AddJointActuator("probe_push", joint)
    plant.Finalize()
    push = PiecewisePolynomial.FirstOrderHold(
        [0.0, PROBE_RAMP_TIME], np.array([[0.0, -2.0 * operating_force]]))
    source = builder.AddSystem(TrajectorySource(push))
    builder.Connect(source.get_output_port(), plant.get_actuation_input_port())
    truth = builder.AddSystem(ContactForceOnTool(plant))
    builder.Connect(plant.get_contact_results_output_port(), truth.GetInputPort("contact_results"))
    force_log = builder.AddSystem(VectorLogSink(3, time_step))
    state_log = builder.AddSystem(VectorLogSink(2, time_step))
    builder.Connect(truth.get_output_port(), force_log.get_input_port())
    builder.Connect(plant.get_state_output_port(), state_log.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_RAMP_TIME)
    context = simulator.get_context()
    force = force_log.FindLog(context).data().T @ n
    slide = state_log.FindLog(context).data()[0]
    penetration = -(slide + PROBE_GAP)
    return penetration, force


def effective_stiffness(surface: SurfaceConfig, tool: ToolContactConfig,
                        operating_force: float, time_step: float = 0.001,
                        use_cache: bool = True) -> dict:
    """Effective normal stiffness (N/m) of ``surface`` around ``operating_force`` (N).

    Returns ``{"stiffness": N/m, "penetration_at_operating_force": m, "operating_force": N,
    "cached": bool}``.
    """
    key = _key(surface, tool, operating_force, time_step)
    path = _cache_path()
    cache: dict = {}
    if use_cache:
        try:
            cache = json.loads(path.read_text())
        except (OSError, ValueError):
            cache = {}
        if key in cache:
            return {**cache[key], "cached": True}
    penetration, force = simulate_probe(surface, tool, operating_force, time_step)
    result = {
        "stiffness": fit_effective_stiffness(penetration, force, operating_force),
        "penetration_at_operating_force": float(np.interp(operating_force, force, penetration)),
        "operating_force": float(operating_force),
    }
    if use_cache:
        cache[key] = result
        try:  # atomic: parallel runs (reproduce --jobs) may write at the same time
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            partial.write_text(json.dumps(cache, indent=1))
            os.replace(partial, path)
        except OSError:
            pass
    return {**result, "cached": False}
