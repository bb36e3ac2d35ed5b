"""Our Panda model against the published figures (PANDA_FACTS.md)."""

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from mfi_drake.robot import panda, panda_data


def dh_forward_kinematics(q):
    """Flange pose (4x4) in the base frame from the published modified-DH table [D]."""
    T = np.eye(4)
    for i, (a, d, alpha) in enumerate(panda_data.DH_MODIFIED):
        theta = q[i] if i < panda.NUM_JOINTS else 0.0
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        T = T @ np.array([[ct, -st, 0, a],
                          [st * ca, ct * ca, -sa, -sa * d],
                          [st * sa, ct * sa, ca, ca * d],
                          [0, 0, 0, 1]])
    return T


@pytest.fixture(scope="module", params=["G", "RL"])
def plant_and_context(request):
    plant = panda.MakeControllerPlant(request.param)
    return plant, plant.CreateDefaultContext(), request.param


def test_urdf_parses_without_warnings_and_without_network(caplog):
    for inertials in panda.INERTIAL_SETS:
        text = panda.panda_urdf_path(inertials).read_text()
        assert "package://" not in text
        plant = MultibodyPlant(0.0)
        with caplog.at_level("WARNING", logger="drake"):
            Parser(plant).AddModels(str(panda.panda_urdf_path(inertials)))
        assert not [r for r in caplog.records if r.levelname == "WARNING"]


def test_names_and_actuators(plant_and_context):
    plant, _, _ = plant_and_context
    for i in range(9):
        plant.GetBodyByName(f"panda_link{i}")
    for name in panda.JOINT_NAMES:
        plant.GetJointByName(name)
    assert plant.num_positions() == 7
    assert plant.num_actuators() == 7
    plant.GetBodyByName("ft_sensor")
    plant.GetBodyByName("tool")


def test_forward_kinematics_matches_published_dh_table(plant_and_context):
    plant, context, _ = plant_and_context
    rng = np.random.default_rng(7)
    flange = plant.GetFrameByName("panda_link8")
    for _ in range(200):
        q = rng.uniform(panda.Q_MIN, panda.Q_MAX)
        plant.SetPositions(context, q)
        X = flange.CalcPoseInWorld(context).GetAsMatrix4()
        np.testing.assert_allclose(X, dh_forward_kinematics(q), atol=1e-9)


def test_flange_at_zero_configuration():
    np.testing.assert_allclose(dh_forward_kinematics(np.zeros(7))[:3, 3],
                               [0.088, 0.0, 0.926], atol=1e-12)


def test_limits_are_the_published_ones(plant_and_context):
    plant, _, _ = plant_and_context
    np.testing.assert_allclose(plant.GetPositionLowerLimits(), panda_data.Q_MIN)
    np.testing.assert_allclose(plant.GetPositionUpperLimits(), panda_data.Q_MAX)
    np.testing.assert_allclose(plant.GetVelocityUpperLimits(), panda_data.V_MAX)
    np.testing.assert_allclose(plant.GetEffortUpperLimits(), panda_data.TAU_MAX)


def test_mass_matrix_symmetric_positive_definite(plant_and_context):
    plant, context, _ = plant_and_context
    rng = np.random.default_rng(3)
    for _ in range(50):
        plant.SetPositions(context, rng.uniform(panda.Q_MIN, panda.Q_MAX))
        M = plant.CalcMassMatrix(context)
        np.testing.assert_allclose(M, M.T, atol=1e-12)
        assert np.linalg.eigvalsh(M).min() > 0


def test_link_masses_are_the_published_ones(plant_and_context):
    plant, context, inertials = plant_and_context
    table = panda_data.INERTIALS_G if inertials == "G" else panda_data.INERTIALS_RL
    for i, (mass, com, _) in enumerate(table):
        body = plant.GetBodyByName(f"panda_link{i + 1}")
        assert body.get_mass(context) == pytest.approx(mass)
        np.testing.assert_allclose(body.CalcCenterOfMassInBodyFrame(context), com)


def test_the_two_inertial_sets_differ_by_tens_of_percent():
    masses_g = np.array([m for m, _, _ in panda_data.INERTIALS_G])
    masses_rl = np.array([m for m, _, _ in panda_data.INERTIALS_RL])
    assert np.max(np.abs(masses_rl / masses_g - 1)) > 0.2


def test_tool_points_down_at_home():
    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, panda.Q_HOME)
    R = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(context).rotation().matrix()
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)


def test_friction_model_opposes_motion_and_vanishes_at_rest():
    """[G] Table I: tau_f(0) = 0, odd-signed around rest, and at v = -phi3 the sigmoid is 1/2,
    so tau_f = phi1 / 2 - phi1 / (1 + exp(-phi2 phi3)) (a closed form of the coefficients)."""
    np.testing.assert_allclose(panda.joint_friction_torque(np.zeros(7)), 0.0, atol=1e-15)
    assert np.all(panda.joint_friction_torque(np.full(7, 0.5)) > 0)
    assert np.all(panda.joint_friction_torque(np.full(7, -0.5)) < 0)
    phi1, phi2, phi3 = (np.asarray(c) for c in (panda_data.FRICTION_PHI1,
                                                 panda_data.FRICTION_PHI2,
                                                 panda_data.FRICTION_PHI3))
    np.testing.assert_allclose(panda.joint_friction_torque(-phi3),
                               phi1 / 2 - phi1 / (1 + np.exp(-phi2 * phi3)), rtol=1e-14)
    assert panda.joint_friction.py_func(panda.FRICTION, 3, -phi3[3]) == pytest.approx(
        phi1[3] / 2 - phi1[3] / (1 + np.exp(-phi2[3] * phi3[3])), rel=1e-14)
