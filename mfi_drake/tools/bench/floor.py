"""The physics floor of ``mfi-drake bench``: the station's plant alone under Drake's C++
``JointStiffnessController``, pressing on the surface or replaying a logged run."""

import time

import numpy as np
from pydrake.math import RollPitchYaw
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import JointStiffnessController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from mfi_drake.control.task_space import orientation_error
from mfi_drake.robot import panda
from mfi_drake.tools.bench.timer import loop_figures

__all__ = ["FLOOR_KD", "FLOOR_KP", "build_physics_floor", "floor_setpoint",
           "pressing_configuration", "run_physics_floor"]

#: Joint stiffness (N m/rad) and damping (N m s/rad) of the floor's JointStiffnessController:
#: libfranka's joint-impedance example stiffnesses, damping low on the light wrist joints.
FLOOR_KP = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
FLOOR_KD = np.array([30.0, 30.0, 30.0, 20.0, 10.0, 5.0, 2.0])


def pressing_configuration(plant, target: np.ndarray, R_WT: np.ndarray, q_start: np.ndarray,
                           iterations: int = 50) -> np.ndarray:
    """Joint angles putting the tool point at ``target`` with orientation ``R_WT`` (Gauss-Newton
    on the 6-D pose error, minimum-norm steps from ``q_start``)."""
    context = plant.CreateDefaultContext()
    frame_T = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    world = plant.world_frame()
    q = np.array(q_start, dtype=float)
    for _ in range(iterations):
        plant.SetPositions(context, q)
        X = frame_T.CalcPoseInWorld(context)
        e_R = np.empty(3)
        orientation_error(X.rotation().matrix(), R_WT, e_R)
        error = np.concatenate([target - X.translation(), -e_R])
        if np.linalg.norm(error) < 1e-10:
            break
        J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, frame_T,
                                              np.zeros(3), world, world)[[3, 4, 5, 0, 1, 2]]
        q = q + np.linalg.lstsq(J, error, rcond=None)[0]
    return q


def floor_setpoint(plant, q_eq: np.ndarray, F_on_tool: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Desired joint angles of a joint stiffness law that balances ``F_on_tool`` (N, world, at
    the tool point) at ``q_eq``: ``K_p (q_d - q_eq) + J_v^T F = 0`` (gravity is compensated)."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q_eq)
    frame_T = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    J_v = plant.CalcJacobianTranslationalVelocity(context, JacobianWrtVariable.kV, frame_T,
                                                  np.zeros(3), plant.world_frame(),
                                                  plant.world_frame())
    return q_eq - (J_v.T @ F_on_tool) / kp


def run_physics_floor(config, chunks: int = 10, replay=None) -> dict:
    """The station's plant alone under Drake's C++ JointStiffnessController for the run's
    duration, in ``chunks`` slices: pressing the tool on the surface with the operating force
    (``replay=None``), or replaying a logged run ``replay = (times (N,), states (N, 14),
    torques (N, 7))``: its torques as feedforward, its states as the tracked reference."""
    simulator, plant, plant_context, n = build_physics_floor(config, replay)
    duration = config.scenario.duration
    tool = plant.GetBodyByName(panda.TOOL_BODY).index()
    wall, cpu, forces = 0.0, 0.0, []
    for k in range(1, chunks + 1):
        start, start_cpu = time.perf_counter(), time.thread_time()
        simulator.AdvanceTo(duration * k / chunks)
        wall += time.perf_counter() - start
        cpu += time.thread_time() - start_cpu
        forces.append(_normal_contact_force(plant, plant_context, tool, n))
    steps = int(round(duration / config.scenario.station.plant.time_step))
    return {**loop_figures(wall, cpu, float(simulator.get_context().get_time()), steps),
            "contact_force_N": {"min": float(min(forces)), "max": float(max(forces)),
                                "final": float(forces[-1])},
            "kp": FLOOR_KP.tolist(), "kd": FLOOR_KD.tolist()}


def build_physics_floor(config, replay=None):
    """``(simulator, plant, plant_context, n)`` of :func:`run_physics_floor`'s diagram,
    initialized at t = 0 (``n``: the surface normal). The replay holds the logged torques
    (less the gravity torque the controller adds) and first-order-holds the logged states."""
    from mfi_drake.station.probe import effective_stiffness
    from mfi_drake.station.station import AddStationPlant

    station = config.scenario.station
    surface = station.surface
    n = surface.unit_normal()
    probe = effective_stiffness(surface, station.tool_contact, config.scenario.operating_force,
                                station.plant.time_step)
    target = np.asarray(surface.point) - n * probe["penetration_at_operating_force"]
    builder = DiagramBuilder()
    plant, _ = AddStationPlant(builder, station)
    instance = plant.GetModelInstanceByName("panda")
    R_WT = RollPitchYaw(config.scenario.rpy_d).ToRotationMatrix().matrix()
    q_eq = pressing_configuration(plant, target, R_WT, np.asarray(config.scenario.q0))
    q_d = floor_setpoint(plant, q_eq, config.scenario.operating_force * n, FLOOR_KP)
    controller = builder.AddNamedSystem("joint_stiffness",
                                        JointStiffnessController(plant, FLOOR_KP, FLOOR_KD))
    actuation = controller.get_output_port_actuation()
    if replay is None:
        desired = builder.AddNamedSystem("desired_state", ConstantVectorSource(
            np.concatenate([q_d, np.zeros(7)])))
        x_start = np.concatenate([q_eq, np.zeros(7)])
    else:
        times, states, torques = (np.asarray(a, dtype=float) for a in replay)
        desired = builder.AddNamedSystem("desired_state", TrajectorySource(
            PiecewisePolynomial.FirstOrderHold(times, states.T)))
        x_start = states[0]
        feedforward = torques - _gravity_torques(config, states[:, :7])
        source = builder.AddNamedSystem("feedforward", TrajectorySource(
            PiecewisePolynomial.ZeroOrderHold(times, feedforward.T)))
        adder = builder.AddNamedSystem("sum", Adder(2, 7))
        builder.Connect(actuation, adder.get_input_port(0))
        builder.Connect(source.get_output_port(), adder.get_input_port(1))
        actuation = adder.get_output_port()
    builder.Connect(plant.get_state_output_port(instance),
                    controller.get_input_port_estimated_state())
    builder.Connect(desired.get_output_port(), controller.get_input_port_desired_state())
    builder.Connect(actuation, plant.get_actuation_input_port(instance))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositionsAndVelocities(plant_context, instance, x_start)
    simulator.Initialize()
    return simulator, plant, plant_context, n


def _gravity_torques(config, q: np.ndarray) -> np.ndarray:
    """``G(q)`` (N m, the torque that holds the arm) of the simulated robot at each row of q."""
    plant = panda.MakeControllerPlant(config.scenario.station.plant.inertials)
    context = plant.CreateDefaultContext()
    out = np.empty_like(q)
    for k, q_k in enumerate(q):
        plant.SetPositions(context, q_k)
        out[k] = -plant.CalcGravityGeneralizedForces(context)
    return out


def _normal_contact_force(plant, plant_context, tool_index, n) -> float:
    """Contact force on the tool along the surface normal (N) from the plant's results."""
    results = plant.get_contact_results_output_port().Eval(plant_context)
    tool_geometries = set(plant.GetCollisionGeometriesForBody(plant.get_body(tool_index)))
    total = np.zeros(3)
    for i in range(results.num_hydroelastic_contacts()):
        info = results.hydroelastic_contact_info(i)
        force = info.F_Ac_W().translational()
        if info.contact_surface().id_M() in tool_geometries:
            total += force
        elif info.contact_surface().id_N() in tool_geometries:
            total -= force
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        sign = 1.0 if info.bodyB_index() == tool_index else (
            -1.0 if info.bodyA_index() == tool_index else 0.0)
        total += sign * info.contact_force()
    return float(total @ n)
