"""Station: structure, gravity hold, the F/T sensor, contact truth, the probe, and the tool
kinematics and Jacobians against the plant's."""

import numpy as np
import pytest
from pydrake.common import RandomGenerator
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator

from mfi_drake.errors import ConfigError
from mfi_drake.robot import panda
from mfi_drake.scenarios.definitions import make_scenario
from mfi_drake.station.environment import SurfaceConfig
from mfi_drake.station.probe import effective_stiffness
from mfi_drake.station.sensor import SensorConfig
from mfi_drake.station.station import MakeStation, StationConfig, station_plant

FAR_SURFACE = SurfaceConfig(point=[0.3, 0.0, 0.0])  # well below the tool


def make_station(**sensor):
    config = StationConfig(surface=FAR_SURFACE, sensor=SensorConfig(**sensor))
    station = MakeStation(config)
    plant = station_plant(station)
    context = station.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, panda.Q_HOME)
    return station, plant, context, plant_context


def test_ports():
    station, _, _, _ = make_station()
    assert station.GetInputPort("actuation").size() == 7
    sizes = {"state": 14, "tool_position": 3, "tool_velocity": 3, "tool_angular_velocity": 3,
             "F_ext": 3, "M_ext": 3, "F_true": 3, "tau_contact": 7}
    for name, size in sizes.items():
        assert station.GetOutputPort(name).size() == size
    station.GetOutputPort("contact_results")
    station.GetOutputPort("query_object")
    assert station.GetSubsystemByName("plant").time_step() == pytest.approx(0.001)


def hold_torque(plant, plant_context, force_W=None):
    tip = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    J = plant.CalcJacobianTranslationalVelocity(plant_context, JacobianWrtVariable.kV, tip,
                                                np.zeros(3), plant.world_frame(),
                                                plant.world_frame())
    force_W = np.zeros(3) if force_W is None else force_W
    return -plant.CalcGravityGeneralizedForces(plant_context) - J.T @ force_W


def test_gravity_compensated_hold_keeps_the_arm_still():
    station, plant, context, plant_context = make_station()
    station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context))
    Simulator(station, context).AdvanceTo(1.0)
    np.testing.assert_allclose(plant.GetPositions(plant_context), panda.Q_HOME, atol=1e-8)
    np.testing.assert_allclose(plant.GetVelocities(plant_context), 0.0, atol=1e-8)


def test_sensor_reads_zero_on_a_free_tool_after_gravity_compensation():
    station, plant, context, plant_context = make_station(noise_force=0.0, noise_torque=0.0)
    station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context))
    Simulator(station, context).AdvanceTo(0.05)
    np.testing.assert_allclose(station.GetOutputPort("F_ext").Eval(context), 0.0, atol=1e-9)
    np.testing.assert_allclose(station.GetOutputPort("M_ext").Eval(context), 0.0, atol=1e-9)


def test_sensor_without_gravity_compensation_reads_the_tool_weight():
    station, plant, context, plant_context = make_station(noise_force=0.0, noise_torque=0.0,
                                                         gravity_compensation=False)
    station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context))
    Simulator(station, context).AdvanceTo(0.05)
    mass, _ = panda.tool_mass_properties(plant)
    np.testing.assert_allclose(station.GetOutputPort("F_ext").Eval(context),
                               [0.0, 0.0, -9.81 * mass], atol=1e-9)


def test_sensor_reads_a_known_applied_force():
    station, plant, context, plant_context = make_station(noise_force=0.0, noise_torque=0.0)
    force = np.array([1.5, -2.0, 7.0])
    applied = ExternallyAppliedSpatialForce()
    applied.body_index = plant.GetBodyByName(panda.TOOL_BODY).index()
    applied.p_BoBq_B = panda.P_TOOL_TIP
    applied.F_Bq_W = SpatialForce(np.zeros(3), force)
    plant.get_applied_spatial_force_input_port().FixValue(plant_context, [applied])
    station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context, force))
    Simulator(station, context).AdvanceTo(0.1)
    np.testing.assert_allclose(station.GetOutputPort("F_ext").Eval(context), force, atol=1e-8)
    # Applied at the tool point: no moment about it.
    np.testing.assert_allclose(station.GetOutputPort("M_ext").Eval(context), 0.0, atol=1e-8)


def test_sensor_noise_is_bounded_seeded_and_reproducible():
    def samples(seed):
        station, plant, context, plant_context = make_station(noise_force=0.2)
        station.SetRandomContext(context, RandomGenerator(seed))
        plant.SetPositions(plant_context, panda.Q_HOME)
        station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context))
        simulator = Simulator(station, context)
        out = []
        for k in range(1, 200):
            simulator.AdvanceTo(k * 0.001)
            out.append(station.GetOutputPort("F_ext").Eval(context).copy())
        return np.array(out)
    a, b, c = samples(1), samples(1), samples(2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.max(np.abs(a)) <= 0.2 + 1e-9
    assert np.std(a) > 0.05  # noise is really there (uniform on +-0.2: std 0.115)


def test_sensor_bias_and_filter_validation():
    with pytest.raises(ConfigError, match="sensor.noise_distribution"):
        SensorConfig(noise_distribution="pink").validate("sensor")
    with pytest.raises(ConfigError, match="sensor.cutoff_frequency"):
        SensorConfig(cutoff_frequency=900.0).validate("sensor")
    with pytest.raises(ConfigError, match="station.surface.normal"):
        StationConfig(surface=SurfaceConfig(normal=[0, 0, 0])).validate("station")


@pytest.mark.slow
def test_contact_truth_and_sensor_agree_in_contact():
    config = make_scenario("case1").station
    config.sensor = SensorConfig(noise_force=0.0, noise_torque=0.0)
    station = MakeStation(config)
    plant = station_plant(station)
    context = station.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, panda.Q_HOME)
    # Press the tool with 8 N onto the surface, 6 cm below: let it fall onto it under a
    # constant downward push and damping-free hold torques.
    push = np.array([0.0, 0.0, -8.0])
    station.GetInputPort("actuation").FixValue(context, hold_torque(plant, plant_context, -push))
    simulator = Simulator(station, context)
    simulator.AdvanceTo(0.6)
    F_true = station.GetOutputPort("F_true").Eval(context)
    F_ext = station.GetOutputPort("F_ext").Eval(context)
    assert F_true[2] > 1.0
    np.testing.assert_allclose(F_ext, F_true, atol=0.5)


def test_probe_case2_is_at_least_five_times_stiffer_than_case1():
    k = {}
    for name in ("case1", "case2"):
        s = make_scenario(name)
        k[name] = effective_stiffness(s.station.surface, s.station.tool_contact,
                                      s.operating_force, use_cache=False)["stiffness"]
    assert k["case1"] > 500.0
    assert k["case2"] > 5.0 * k["case1"]


# -- compiled paths against the plant's own kinematics (tier 2) -------------------------------
def _random_states(plant, count, seed=0):
    rng = np.random.default_rng(seed)
    arm = plant.GetModelInstanceByName("panda")
    context = plant.CreateDefaultContext()
    for _ in range(count):
        plant.SetPositions(context, arm, panda.Q_HOME + rng.uniform(-1.0, 1.0, 7))
        plant.SetVelocities(context, arm, rng.uniform(-2.0, 2.0, 7))
        yield plant.GetPositionsAndVelocities(context)


@pytest.mark.parametrize("moving_surface", [False, True])
def test_tool_kinematics_equal_the_plants(moving_surface):
    """The compiled tool kinematics against the plant's own frame pose and spatial velocity,
    also when a moving surface adds a degree of freedom to the plant."""
    surface = (SurfaceConfig(point=[0.3, 0.0, 0.0], motion_times=[0.0, 1.0],
                             motion_offsets=[0.0, 0.01]) if moving_surface else FAR_SURFACE)
    station = MakeStation(StationConfig(surface=surface))
    plant = station_plant(station)
    kinematics = station.GetSubsystemByName("tool_kinematics")
    context = kinematics.CreateDefaultContext()
    scratch = plant.CreateDefaultContext()
    tip, world = plant.GetFrameByName(panda.TOOL_TIP_FRAME), plant.world_frame()
    for x in _random_states(plant, 20):
        kinematics.get_input_port(0).FixValue(context, x)
        out = kinematics.get_output_port(0).Eval(context)
        plant.SetPositionsAndVelocities(scratch, x)
        X_WT = tip.CalcPoseInWorld(scratch)
        V_WT = tip.CalcSpatialVelocity(scratch, world, world)
        np.testing.assert_allclose(out[:3], X_WT.translation(), rtol=0.0, atol=1e-10)
        np.testing.assert_allclose(out[3:6], V_WT.translational(), rtol=0.0, atol=1e-10)
        np.testing.assert_allclose(out[6:9], V_WT.rotational(), rtol=0.0, atol=1e-10)
        np.testing.assert_allclose(out[9:].reshape(3, 3), X_WT.rotation().matrix(), rtol=0.0,
                                   atol=1e-10)


def test_tool_jacobians_equal_drakes():
    """tool_jacobians against MultibodyPlant.CalcJacobianSpatialVelocity ([w; v] rows)."""
    from mfi_drake.robot.chain_dynamics import SerialChain
    from mfi_drake.station.station import tool_jacobians

    plant = panda.MakeControllerPlant("G")
    chain = SerialChain.from_plant(plant)
    context = plant.CreateDefaultContext()
    tip, world = plant.GetFrameByName(panda.TOOL_TIP_FRAME), plant.world_frame()
    q = panda.Q_HOME + np.random.default_rng(1).uniform(-1.0, 1.0, (8, 7))
    J = np.empty((8, 6, 7))
    tool_jacobians(q, chain.arrays, J)
    for i in range(8):
        plant.SetPositions(context, q[i])
        J_drake = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, tip,
                                                    np.zeros(3), world, world)
        np.testing.assert_allclose(J[i], np.vstack([J_drake[3:], J_drake[:3]]), rtol=0.0,
                                   atol=1e-12)


def test_station_tool_outputs_split_the_one_kinematics_output():
    station, plant, context, plant_context = make_station()
    plant.SetVelocities(plant_context, plant.GetModelInstanceByName("panda"),
                        np.linspace(-0.5, 0.5, 7))
    tip = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    world = plant.world_frame()
    V = tip.CalcSpatialVelocity(plant_context, world, world)
    np.testing.assert_allclose(station.GetOutputPort("tool_position").Eval(context),
                               tip.CalcPoseInWorld(plant_context).translation(), atol=1e-10)
    np.testing.assert_allclose(station.GetOutputPort("tool_velocity").Eval(context),
                               V.translational(), atol=1e-10)
    np.testing.assert_allclose(station.GetOutputPort("tool_angular_velocity").Eval(context),
                               V.rotational(), atol=1e-10)


def _pressed_station(normal):
    """A station whose surface (tilted normal) holds the tip sphere 1.5 mm deep at Q_HOME,
    the arm held against gravity; returns (station, plant, context, plant_context)."""
    plant0 = station_plant(MakeStation(StationConfig(surface=FAR_SURFACE)))
    context0 = plant0.CreateDefaultContext()
    plant0.SetPositions(context0, panda.Q_HOME)
    center = plant0.GetBodyByName(panda.TOOL_BODY).EvalPoseInWorld(context0) @ \
        panda.P_TOOL_SPHERE
    point = center - normal * (panda.TOOL_TIP_RADIUS - 0.0015)
    station = MakeStation(StationConfig(surface=SurfaceConfig(point=point.tolist(),
                                                              normal=normal.tolist())))
    plant = station_plant(station)
    context = station.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, plant.GetModelInstanceByName("panda"), panda.Q_HOME)
    station.GetInputPort("actuation").FixValue(
        context, -plant.CalcGravityGeneralizedForces(plant_context)[:7])
    return station, plant, context, plant_context


def test_contact_force_from_generalized_forces_equals_the_contact_truth():
    """F_true derived from the arm's generalized contact forces and the q the step started
    from (contact_force_series) equals the contact-results truth at every step of a press."""
    from mfi_drake.station.station import contact_force_is_derivable, contact_force_series

    normal = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    station, plant, context, plant_context = _pressed_station(normal)
    assert contact_force_is_derivable(plant)
    arm = plant.GetModelInstanceByName("panda")
    simulator = Simulator(station, context)
    simulator.Initialize()  # row 0: the initial state (AdvanceTo(0) would take a step)
    q, tau, truth = [], [], []
    for k in range(0, 21):
        if k:
            simulator.AdvanceTo(k * 0.001)
        q.append(plant.GetPositions(plant_context, arm).copy())
        tau.append(station.GetOutputPort("tau_contact").Eval(context).copy())
        truth.append(station.GetOutputPort("F_true").Eval(context).copy())
    truth = np.array(truth)
    assert np.all(truth[1:] @ normal > 0.1)  # pressed at every step
    assert np.ptp(np.array(q), axis=0).max() > 1e-6  # and the arm moves (q_(k-1) != q_k)
    derived = contact_force_series(plant, np.array(q), np.array(tau))
    np.testing.assert_allclose(derived, truth, rtol=0, atol=1e-11)


def test_contact_force_series_inverts_the_tool_jacobian():
    """Eq.: tau_c = J(q)^T [F; M] with the plant's own tool-point Jacobian; the series
    returns F (of the row's step start q_(k-1)) and exact zeros where tau_c is zero."""
    from mfi_drake.station.station import contact_force_series

    station, plant, _, _ = make_station()
    context = plant.CreateDefaultContext()
    arm = plant.GetModelInstanceByName("panda")
    rng = np.random.default_rng(3)
    q = panda.Q_HOME + 0.2 * rng.standard_normal((4, 7))
    wrenches = rng.standard_normal((4, 6)) * [20, 20, 20, 1, 1, 1]
    tau = np.zeros((4, 7))
    tip = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    for k in (1, 3):  # row k is the step from q[k-1]
        plant.SetPositions(context, arm, q[k - 1])
        J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, tip,
                                              np.zeros(3), plant.world_frame(),
                                              plant.world_frame())[:, :7]  # [w; v] rows
        tau[k] = J[3:].T @ wrenches[k, :3] + J[:3].T @ wrenches[k, 3:]
    F = contact_force_series(plant, q, tau)
    np.testing.assert_array_equal(F[[0, 2]], 0.0)
    np.testing.assert_allclose(F[[1, 3]], wrenches[[1, 3], :3], rtol=0, atol=1e-10)


@pytest.mark.parametrize("elbow_geometry", [False, True])
def test_contact_force_is_derived_only_when_the_tool_alone_can_touch(elbow_geometry):
    """With a collision geometry on another arm body, the arm's generalized contact forces
    are no longer the tool's contacts alone: F_true is then not derived from them."""
    from pydrake.geometry import Sphere
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import (
        AddMultibodyPlant,
        CoulombFriction,
        MultibodyPlantConfig,
    )
    from pydrake.systems.framework import DiagramBuilder

    from mfi_drake.station.environment import AddSurface, AddToolTipContact
    from mfi_drake.station.station import contact_force_is_derivable

    config = StationConfig(surface=FAR_SURFACE)
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=0.001, contact_model="hydroelastic_with_fallback"), DiagramBuilder())
    panda.AddPanda(plant, config.plant.inertials)
    AddToolTipContact(plant, config.tool_contact, config.surface)
    AddSurface(plant, config.surface, movable=True)
    if elbow_geometry:
        plant.RegisterCollisionGeometry(plant.GetBodyByName("panda_link5"), RigidTransform(),
                                        Sphere(0.05), "elbow", CoulombFriction(0.3, 0.3))
    plant.Finalize()
    assert contact_force_is_derivable(plant) is (not elbow_geometry)


def test_tool_kinematics_refuses_a_plant_that_is_not_a_serial_chain():
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, SpatialInertia

    from mfi_drake.station.station import ToolPointKinematics

    plant = MultibodyPlant(0.001)
    tool = plant.AddRigidBody(panda.TOOL_BODY, SpatialInertia.SolidSphereWithMass(0.1, 0.01))
    plant.AddJoint(PrismaticJoint("slide", plant.world_frame(), tool.body_frame(),
                                  [0.3, 0.0, 1.0]))
    plant.AddFrame(FixedOffsetFrame(panda.TOOL_TIP_FRAME, tool.body_frame(),
                                    RigidTransform(panda.P_TOOL_TIP)))
    plant.Finalize()
    with pytest.raises(ValueError, match="revolute"):
        ToolPointKinematics(plant)


def test_joint_friction_system_equals_the_friction_law_to_the_bit():
    """The station's JointFriction output is ``-tau_f(v)`` of [G]
    (:func:`mfi_drake.robot.panda.joint_friction_torque`) on the arm's velocities, bit for bit
    (its compiled kernel keeps the law's operations and order), and 0 on the other bodies'."""
    from mfi_drake.station.station import JointFriction

    system = JointFriction(7, 9)
    context = system.CreateDefaultContext()
    rng = np.random.default_rng(0)
    for _ in range(50):
        state = np.concatenate([rng.uniform(-2.0, 2.0, 7), rng.uniform(-2.5, 2.5, 7)])
        system.GetInputPort("state").FixValue(context, state)
        force = system.GetOutputPort("generalized_force").Eval(context)
        assert np.array_equal(force[:7], -panda.joint_friction_torque(state[7:]))
        assert np.array_equal(force[7:], np.zeros(2))
