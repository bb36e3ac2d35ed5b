"""SerialChain and its compiled kernels against Drake's MultibodyPlant.

Tier 1: what ``SerialChain.from_plant`` reads (RL / G inertials, mass_scale, the station's
plant with a moving surface, a hand-built chain with joint-frame offsets on both sides and
welded bodies) and the errors it raises. Tier 2: every kernel against the plant at 20 seeded
random states within the joint limits: the reference for these equations is Drake itself.
Tolerances are relative to the size of the compared quantity (max(1, max |expected|)):
1e-12 for what is arithmetic (both sides compute the same rigid-body quantities in different
orders; observed at most 8e-15 over these plants and states). The finite-difference check of
``Jdot`` is looser, 1e-8: a central difference with step h = 1e-5 has truncation error
~h^2 |d3J/dt3| / 6 and round-off ~eps |J| / h, observed up to 6e-10 relative; a wrong term
would be O(1) relative.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    JacobianWrtVariable,
    MultibodyForces,
    PrismaticJoint,
    RevoluteJoint,
    SpatialInertia,
    WeldJoint,
)
from pydrake.systems.framework import DiagramBuilder

from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import (
    CHAIN_FIELDS,
    SerialChain,
    chain_dtype,
    inverse_dynamics,
    kinematics,
)
from mfi_drake.station.environment import SurfaceConfig
from mfi_drake.station.station import AddStationPlant, MakeStation, StationConfig, station_plant

FIELD_NAMES = [name for name, _ in CHAIN_FIELDS]
NUM_STATES = 20
REL = 1e-12
REL_FD = 1e-8
REORDER = [3, 4, 5, 0, 1, 2]   # Drake's [w; v] rows -> our [v; w]
_CUBE = SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1)


# ------------------------------------------------------------------------------ plants

def _random_inertia(rng) -> SpatialInertia:
    """A valid spatial inertia about the body origin: a rotated box, com off the origin."""
    mass = rng.uniform(0.3, 3.0)
    box = SpatialInertia.SolidBoxWithMass(mass, *rng.uniform(0.02, 0.2, 3))
    R = RotationMatrix(RollPitchYaw(rng.uniform(-np.pi, np.pi, 3)))
    return box.ReExpress(R).Shift(-rng.uniform(-0.1, 0.1, 3))


def _random_pose(rng, scale=0.2) -> RigidTransform:
    return RigidTransform(RollPitchYaw(rng.uniform(-np.pi, np.pi, 3)),
                          rng.uniform(-scale, scale, 3))


def _offset_chain_plant(seed=7, other_first=True, finalize=True):
    """A 4-joint chain with offsets everywhere Drake allows them.

    A prismatic body of another instance comes first (so the chain's q starts at 1); the
    arm's base is welded to the world with an offset; each revolute joint has a
    FixedOffsetFrame on the parent side (on a body *welded* to the previous moving body from
    joint 1 on) and on the child side, and a skew unit axis; each moving body carries a
    welded extra body; the tool frame sits on the last extra body.
    """
    rng = np.random.default_rng(seed)
    plant = MultibodyPlant(time_step=0.0)
    if other_first:
        other = plant.AddModelInstance("other")
        slider = plant.AddRigidBody("slider", other, _random_inertia(rng))
        plant.AddJoint(PrismaticJoint("slide", plant.world_frame(), slider.body_frame(),
                                      [0.0, 0.0, 1.0]))
    arm = plant.AddModelInstance("arm")
    base = plant.AddRigidBody("base", arm, _random_inertia(rng))
    plant.WeldFrames(plant.world_frame(), base.body_frame(), _random_pose(rng))
    parent_body = base
    for i in range(4):
        body = plant.AddRigidBody(f"link{i}", arm, _random_inertia(rng))
        F = plant.AddFrame(FixedOffsetFrame(f"F{i}", parent_body.body_frame(),
                                            _random_pose(rng), arm))
        M = plant.AddFrame(FixedOffsetFrame(f"M{i}", body.body_frame(), _random_pose(rng), arm))
        axis = rng.normal(size=3)
        plant.AddJoint(RevoluteJoint(f"joint{i}", F, M, axis / np.linalg.norm(axis)))
        extra = plant.AddRigidBody(f"extra{i}", arm, _random_inertia(rng))
        plant.AddJoint(WeldJoint(f"weld{i}", body.body_frame(), extra.body_frame(),
                                 _random_pose(rng)))
        parent_body = extra
    plant.AddFrame(FixedOffsetFrame("tip", parent_body.body_frame(), _random_pose(rng), arm))
    if finalize:
        plant.Finalize()
    return plant


def _station_plant():
    config = StationConfig(surface=SurfaceConfig(motion_times=[0.0, 1.0],
                                                 motion_offsets=[0.0, -0.005]))
    plant, _ = AddStationPlant(DiagramBuilder(), config)
    return plant


PLANTS = {
    "RL": lambda: panda.MakeControllerPlant("RL"),
    "G": lambda: panda.MakeControllerPlant("G"),
    "G_scaled": lambda: panda.MakeControllerPlant("G", mass_scale=1.3),
    "station": _station_plant,
    "offsets": _offset_chain_plant,
}


class Case:
    def __init__(self, name):
        self.plant = PLANTS[name]()
        if name == "offsets":
            instance = self.plant.GetModelInstanceByName("arm")
            self.chain = SerialChain.from_plant(self.plant, "tip", instance)
            self.frame_T = self.plant.GetFrameByName("tip")
            self.q_min = -np.pi * np.ones(4)
            self.q_max = np.pi * np.ones(4)
        else:
            self.chain = SerialChain.from_plant(self.plant)
            self.frame_T = self.plant.GetFrameByName(panda.TOOL_TIP_FRAME)
            self.q_min, self.q_max = panda.Q_MIN, panda.Q_MAX
        self.context = self.plant.CreateDefaultContext()

    def states(self, seed=0):
        """(q, v, vd) of the chain and the plant's full (q, v) around them."""
        rng = np.random.default_rng(seed)
        n, nq, nv = self.chain.n, self.plant.num_positions(), self.plant.num_velocities()
        for _ in range(NUM_STATES):
            q = rng.uniform(self.q_min, self.q_max)
            v = rng.uniform(-2.0, 2.0, n)
            vd = rng.uniform(-5.0, 5.0, n)
            q_full = rng.uniform(-0.01, 0.01, nq)
            v_full = rng.uniform(-0.1, 0.1, nv)
            q_full[self.chain.position_start:self.chain.position_start + n] = q
            v_full[self.chain.velocity_start:self.chain.velocity_start + n] = v
            yield q, v, vd, q_full, v_full

    def chain_v(self, full):
        return full[self.chain.velocity_start:self.chain.velocity_start + self.chain.n]

    def jacobian(self, q_full):
        """Drake's J of the tool frame origin, rows [v; w], the chain's columns."""
        self.plant.SetPositions(self.context, q_full)
        W = self.plant.world_frame()
        J = self.plant.CalcJacobianSpatialVelocity(
            self.context, JacobianWrtVariable.kV, self.frame_T, [0.0, 0.0, 0.0], W, W)
        start = self.chain.velocity_start
        return J[REORDER, start:start + self.chain.n]


@pytest.fixture(scope="module", params=list(PLANTS))
def case(request):
    return Case(request.param)


def _close(actual, expected, rel=REL):
    scale = max(1.0, float(np.max(np.abs(expected))))
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=rel * scale)


def _outputs(n):
    return (np.empty((3, 3)), np.empty(3), np.empty((6, n)), np.empty((6, n)), np.empty(6))


# ------------------------------------------------------------------------ tier 1: structure

def test_panda_chain_structure():
    chain = SerialChain.from_plant(panda.MakeControllerPlant("RL"))
    assert chain.n == 7 and chain.position_start == 0 and chain.velocity_start == 0
    assert chain.joint_names == tuple(panda.JOINT_NAMES)
    record = chain.arrays
    assert record.shape == (1,) and record.flags.c_contiguous and record.flags.writeable
    assert record.dtype == chain_dtype(7)
    for name, shape in zip(FIELD_NAMES, [(7, 3, 3), (7, 3), (7, 3), (7,), (7, 3), (7, 3, 3),
                                         (3, 3), (3,), (3,)], strict=True):
        assert getattr(chain, name).shape == shape
    np.testing.assert_allclose(np.linalg.norm(chain.axis, axis=1), 1.0)
    np.testing.assert_allclose(chain.gravity, [0.0, 0.0, -9.81])
    np.testing.assert_allclose(chain.inertia, np.swapaxes(chain.inertia, 1, 2))
    # URDF: the tool tip sits on the tool, welded to link 7 through flange and sensor
    np.testing.assert_allclose(chain.tool_R, np.eye(3), atol=1e-15)
    assert chain.tool_p[2] > 0.2


@pytest.mark.parametrize("inertials", panda.INERTIAL_SETS)
def test_last_body_merges_flange_sensor_and_tool(inertials):
    """Body 7's mass is link 7 + link 8 + sensor + tool; the others are the links'."""
    plant = panda.MakeControllerPlant(inertials)
    chain = SerialChain.from_plant(plant)
    links = [plant.GetBodyByName(f"panda_link{i}").default_mass() for i in range(1, 9)]
    tail = (plant.GetBodyByName(panda.SENSOR_BODY).default_mass()
            + plant.GetBodyByName(panda.TOOL_BODY).default_mass())
    np.testing.assert_allclose(chain.mass[:6], links[:6], rtol=1e-15)
    np.testing.assert_allclose(chain.mass[6], links[6] + links[7] + tail, rtol=1e-14)


def test_mass_scale_scales_mass_and_inertia_only():
    base = SerialChain.from_plant(panda.MakeControllerPlant("G"))
    scaled = SerialChain.from_plant(panda.MakeControllerPlant("G", mass_scale=1.3))
    np.testing.assert_allclose(scaled.mass, 1.3 * base.mass, rtol=1e-14)
    np.testing.assert_allclose(scaled.inertia, 1.3 * base.inertia, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(scaled.com, base.com, rtol=1e-12, atol=1e-16)
    for name in ("joint_R", "joint_p", "axis", "tool_R", "tool_p", "gravity"):
        np.testing.assert_array_equal(getattr(scaled, name), getattr(base, name))


def test_station_plant_with_moving_surface():
    plant = _station_plant()
    assert plant.num_positions() == 8
    chain = SerialChain.from_plant(plant)
    assert chain.n == 7 and chain.position_start == 0
    reference = SerialChain.from_plant(panda.MakeControllerPlant("G"))
    for name in FIELD_NAMES:
        np.testing.assert_allclose(getattr(chain, name), getattr(reference, name), rtol=1e-14,
                                   atol=1e-16)


def test_make_station_plant():
    chain = SerialChain.from_plant(station_plant(MakeStation(StationConfig())))
    assert chain.n == 7 and chain.position_start == 0
    assert chain.joint_names == tuple(panda.JOINT_NAMES)


def test_other_instance_first_shifts_position_start():
    plant = _offset_chain_plant()
    with pytest.raises(ValueError, match="pass model_instance"):
        SerialChain.from_plant(plant, "tip")   # no "panda", two instances with dofs
    chain = SerialChain.from_plant(plant, "tip", plant.GetModelInstanceByName("arm"))
    assert chain.n == 4 and chain.position_start == 1 and chain.velocity_start == 1
    assert chain.joint_names == ("joint0", "joint1", "joint2", "joint3")


def _plant_with(extra):
    """The Panda plus whatever ``extra(plant, instance)`` adds, finalized."""
    plant = MultibodyPlant(time_step=0.0)
    instance = panda.AddPanda(plant, "RL")
    extra(plant, instance)
    plant.Finalize()
    return plant


def _prismatic(plant, instance):
    body = plant.AddRigidBody("carriage", instance, _CUBE)
    plant.AddJoint(PrismaticJoint("rail", plant.GetFrameByName("tool", instance),
                                  body.body_frame(), [1.0, 0.0, 0.0]))


def _branch(plant, instance):
    body = plant.AddRigidBody("side", instance, _CUBE)
    plant.AddJoint(RevoluteJoint("side_joint", plant.GetFrameByName("panda_link3", instance),
                                 body.body_frame(), [1.0, 0.0, 0.0]))


def _foreign(plant, instance):
    other = plant.AddModelInstance("gripper")
    body = plant.AddRigidBody("finger", other, _CUBE)
    plant.AddJoint(PrismaticJoint("finger_slide", plant.GetFrameByName("tool", instance),
                                  body.body_frame(), [1.0, 0.0, 0.0]))


def _floating(plant, instance):
    plant.AddRigidBody("loose", instance, _CUBE)


def _off_chain(plant, instance):
    other = plant.AddModelInstance("cart")
    cart = plant.AddRigidBody("cart", other, _CUBE)
    plant.AddJoint(PrismaticJoint("cart_slide", plant.world_frame(), cart.body_frame(),
                                  [1.0, 0.0, 0.0]))
    arm = plant.AddRigidBody("second_arm", instance, _CUBE)
    plant.AddJoint(RevoluteJoint("second_arm_joint", cart.body_frame(), arm.body_frame(),
                                 [0.0, 0.0, 1.0]))


@pytest.mark.parametrize("extra, match", [
    (_prismatic, "'rail'.*prismatic"),
    (_branch, "side_joint.*branch|branch.*side_joint"),
    (_foreign, "'finger_slide'.*outboard"),
    (_floating, "floating|quaternion"),
    (_off_chain, "'second_arm_joint'.*not on the serial chain"),
], ids=["prismatic", "branch", "foreign", "floating", "off_chain"])
def test_errors_name_the_joint(extra, match):
    with pytest.raises(ValueError, match=match):
        SerialChain.from_plant(_plant_with(extra))


def test_errors_tool_frame_off_the_last_body_and_plant_not_finalized():
    plant = panda.MakeControllerPlant("RL")
    with pytest.raises(ValueError, match="panda_link3.*not on the last"):
        SerialChain.from_plant(plant, "panda_link3")
    with pytest.raises(ValueError, match="finalized"):
        SerialChain.from_plant(_offset_chain_plant(finalize=False))


# ------------------------------------------------------------- tier 2: against the plant

def test_pose_and_jacobian(case):
    chain = case.chain
    R_WT, p_WT, J, Jdot, V = _outputs(chain.n)
    for q, v, _, q_full, _ in case.states(1):
        kinematics(q, v, chain.arrays, R_WT, p_WT, J, Jdot, V)
        case.plant.SetPositions(case.context, q_full)
        X_WT = case.frame_T.CalcPoseInWorld(case.context)
        _close(R_WT, X_WT.rotation().matrix())
        _close(p_WT, X_WT.translation())
        _close(J, case.jacobian(q_full))
        _close(V, J @ v)


def test_velocity_and_bias_acceleration(case):
    """V = J v is the tool frame's spatial velocity; Jdot v is Drake's bias acceleration."""
    chain, plant, context = case.chain, case.plant, case.context
    R_WT, p_WT, J, Jdot, V = _outputs(chain.n)
    W = plant.world_frame()
    s = chain.velocity_start
    for q, v, _, q_full, v_full in case.states(2):
        v_full = np.zeros_like(v_full)   # only the chain moves (the kernel knows no other dof)
        v_full[s:s + chain.n] = v
        plant.SetPositionsAndVelocities(context, np.concatenate([q_full, v_full]))
        kinematics(q, v, chain.arrays, R_WT, p_WT, J, Jdot, V)
        V_drake = case.frame_T.CalcSpatialVelocityInWorld(context).get_coeffs()
        _close(V, V_drake[REORDER])
        bias = plant.CalcBiasSpatialAcceleration(
            context, JacobianWrtVariable.kV, case.frame_T, [0.0, 0.0, 0.0], W, W).get_coeffs()
        _close(Jdot @ v, bias[REORDER])


def test_jdot_is_the_derivative_of_j(case):
    """Jdot against a central difference of J along v (looser: truncation + round-off)."""
    chain = case.chain
    R_WT, p_WT, J, Jdot, V = _outputs(chain.n)
    J_plus, J_minus = np.empty((6, chain.n)), np.empty((6, chain.n))
    h = 1e-5
    for q, v, _, _, _ in case.states(3):
        kinematics(q, v, chain.arrays, R_WT, p_WT, J, Jdot, V)
        kinematics(q + h * v, v, chain.arrays, R_WT, p_WT, J_plus, np.empty_like(J), V)
        kinematics(q - h * v, v, chain.arrays, R_WT, p_WT, J_minus, np.empty_like(J), V)
        _close(Jdot, (J_plus - J_minus) / (2.0 * h), rel=REL_FD)


def test_inverse_dynamics_and_gravity(case):
    """tau = M vd + C v (+ g) == CalcInverseDynamics (- CalcGravityGeneralizedForces)."""
    chain, plant, context = case.chain, case.plant, case.context
    tau = np.empty(chain.n)
    zero = np.zeros(chain.n)
    forces = MultibodyForces(plant)
    s = chain.velocity_start
    for q, v, vd, q_full, v_full in case.states(5):
        v_full = np.zeros_like(v_full)
        v_full[s:s + chain.n] = v
        vd_full = np.zeros_like(v_full)
        vd_full[s:s + chain.n] = vd
        plant.SetPositionsAndVelocities(context, np.concatenate([q_full, v_full]))
        no_gravity = plant.CalcInverseDynamics(context, vd_full, forces)[s:s + chain.n]
        tau_g = plant.CalcGravityGeneralizedForces(context)[s:s + chain.n]
        inverse_dynamics(q, v, vd, False, chain.arrays, tau)
        _close(tau, no_gravity)
        inverse_dynamics(q, v, vd, True, chain.arrays, tau)
        _close(tau, no_gravity - tau_g)
        inverse_dynamics(q, zero, zero, True, chain.arrays, tau)
        _close(tau, -tau_g)
        # and the parts fit together: M vd + C v from Drake's mass matrix and bias term
        M = plant.CalcMassMatrix(context)[s:s + chain.n, s:s + chain.n]
        bias = plant.CalcBiasTerm(context)[s:s + chain.n]
        inverse_dynamics(q, v, vd, False, chain.arrays, tau)
        _close(tau, M @ vd + bias)


def test_outputs_are_overwritten_entirely():
    """Nothing is read from the output arrays: NaN-filled outputs give the same numbers."""
    chain = SerialChain.from_plant(panda.MakeControllerPlant("RL"))
    rng = np.random.default_rng(11)
    q, v, vd = rng.uniform(panda.Q_MIN, panda.Q_MAX), rng.normal(size=7), rng.normal(size=7)
    clean = _outputs(7)
    for out in clean:
        out[...] = 0.0
    dirty = _outputs(7)
    for out in dirty:
        out[...] = np.nan
    kinematics(q, v, chain.arrays, *clean)
    kinematics(q, v, chain.arrays, *dirty)
    for a, b in zip(clean, dirty, strict=True):
        np.testing.assert_array_equal(a, b)
    for fill in (0.0, np.nan):
        tau = np.full(7, fill)
        inverse_dynamics(q, v, vd, True, chain.arrays, tau)
        assert np.all(np.isfinite(tau))
