"""Compiled kinematics and rigid-body dynamics of a serial chain of revolute joints.

The tool frame's pose, its geometric Jacobian ``J`` and ``J'`` (the task-space map of (2) and
its derivative), and the joint torques ``M(q) q'' + C(q, q') q' + G(q)`` of the rigid-body
model (1), each in one compiled call (:func:`mfi_drake._jit.njit`), equal to Drake's
``MultibodyPlant`` to round-off (tests/robot/test_chain_dynamics.py)::

    chain = SerialChain.from_plant(plant)
    kinematics(q, v, chain.arrays, R_WT, p_WT, J, Jdot, V)
    inverse_dynamics(q, v, vd, True, chain.arrays, tau)

``chain.arrays`` is one structured record (:func:`chain_dtype`): per moving body i (the child
of revolute joint i) the joint's inboard frame in the parent body, the joint axis, and the
mass, centre of mass and rotational inertia of body i with every body welded to it merged in
(flange, F/T sensor, tool), plus the tool frame in the last body and gravity. Outputs are
preallocated float64 C-contiguous arrays, overwritten entirely.

Frames: body i's frame is joint i's child-side frame M_i (Drake's ``joint.frame_on_child()``),
so the joint transform is ``(joint_R[i] Rot(axis[i], q_i), joint_p[i])`` whatever the frame
offsets; body -1 is the world. Conventions, all in world: ``J`` (6, n) has rows
``[J_v; J_w]`` (Drake's ``CalcJacobianSpatialVelocity(..., kV, tool, 0, W, W)`` with its rows
swapped), ``V = J v = [v_WT; w_WT]``, ``Jdot v`` is Drake's bias spatial acceleration, and
``inverse_dynamics`` follows the left-hand-side convention ``M vd + C v + g = tau`` with
``g = -CalcGravityGeneralizedForces``. Not modelled: joint damping and limits, rotor inertia
and every force element but the plant's uniform gravity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.multibody.tree import RevoluteJoint

from mfi_drake._jit import njit
from mfi_drake.robot import panda

__all__ = [
    "CHAIN_FIELDS",
    "SerialChain",
    "chain_dtype",
    "inverse_dynamics",
    "kinematics",
]

#: The fields of a chain record and their shapes for n joints (:func:`chain_dtype`).
CHAIN_FIELDS = (
    ("joint_R", (3, 3)),   # per joint: rotation of joint i's inboard frame in its parent body
    ("joint_p", (3,)),     # per joint: that frame's origin in the parent body (m)
    ("axis", (3,)),        # per joint: unit joint axis in the joint frame
    ("mass", ()),          # per body: mass, welded descendants merged in (kg)
    ("com", (3,)),         # per body: its centre of mass in body i's frame (m)
    ("inertia", (3, 3)),   # per body: rotational inertia about that com, body frame (kg m^2)
    ("tool_R", None),      # (3, 3): the tool frame's rotation in the last body's frame
    ("tool_p", None),      # (3,): the tool frame's origin in the last body's frame (m)
    ("gravity", None),     # (3,): gravity in world (m/s^2)
)
_FIXED_SHAPES = {"tool_R": (3, 3), "tool_p": (3,), "gravity": (3,)}


def chain_dtype(n: int) -> np.dtype:
    """The structured dtype of an n-joint chain record (:data:`CHAIN_FIELDS`)."""
    return np.dtype([(name, np.float64, _FIXED_SHAPES[name] if shape is None else (n, *shape))
                     for name, shape in CHAIN_FIELDS], align=True)


@dataclass(frozen=True, eq=False)
class SerialChain:
    """A serial chain of n revolute joints read from a finalized MultibodyPlant.

    ``arrays``: a one-element structured array of :func:`chain_dtype` (what the kernels take);
    its fields read as attributes (``chain.mass``, ``chain.joint_R``, ...). ``eq=False``:
    chains compare by identity.
    """

    n: int
    arrays: np.ndarray
    position_start: int   # index of q_0 in the plant's q (for plants with other instances)
    velocity_start: int = 0          # index of v_0 in the plant's v
    joint_names: tuple = ()          # the n revolute joints, base to tip

    def __getattr__(self, name):
        if name in _FIELD_NAMES:
            return self.arrays[0][name]
        raise AttributeError(name)

    @classmethod
    def from_plant(cls, plant, tool_frame: str = panda.TOOL_TIP_FRAME,
                   model_instance=None) -> SerialChain:
        """Reads the chain of ``model_instance`` (default: the instance named ``"panda"`` if
        the plant has one, else the only instance with degrees of freedom) from a finalized
        ``plant``, with ``tool_frame`` (a frame of that instance) as the tool frame.

        Raises ValueError, naming the joint, when the instance is not one serial chain of
        revolute joints from the world: a joint of another type, a branch, a chain joint whose
        parent is not welded to the previous moving body (or to the world for the first), a
        joint of another instance attached outboard of the chain, or q / v of the chain not
        contiguous in the plant's. Bodies welded to a moving body are merged into it; bodies
        welded to the world are ignored. Read on a default context: the plant's default
        parameters.
        """
        if not plant.is_finalized():
            raise ValueError("SerialChain.from_plant needs a finalized MultibodyPlant")
        instance = _resolve_instance(plant, model_instance)
        joints = _chain_joints(plant, instance)
        position_start, velocity_start = _contiguous_starts(joints)
        context = plant.CreateDefaultContext()
        record = np.zeros(1, dtype=chain_dtype(len(joints)))
        last_frame = _read_bodies(plant, context, joints, record[0])
        _read_tool(plant, context, joints[-1], last_frame, tool_frame, instance, record[0])
        record[0]["gravity"] = plant.gravity_field().gravity_vector()
        return cls(n=len(joints), arrays=record, position_start=int(position_start),
                   velocity_start=int(velocity_start),
                   joint_names=tuple(j.name() for j in joints))


_FIELD_NAMES = frozenset(name for name, _ in CHAIN_FIELDS)


def _resolve_instance(plant, model_instance):
    if model_instance is not None:
        return model_instance
    if plant.HasModelInstanceNamed("panda"):
        return plant.GetModelInstanceByName("panda")
    with_dofs = {plant.get_joint(j).model_instance() for j in plant.GetJointIndices()
                 if plant.get_joint(j).num_velocities() > 0}
    if len(with_dofs) != 1:
        raise ValueError("the plant has no model instance named 'panda' and "
                         f"{len(with_dofs)} instances with degrees of freedom: pass "
                         "model_instance")
    return with_dofs.pop()


def _moving_joints(plant, instance) -> list:
    """Every joint with degrees of freedom, of any instance; only revolute ones in
    ``instance``."""
    moving = []
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.num_velocities() == 0:
            continue
        if joint.model_instance() == instance and not isinstance(joint, RevoluteJoint):
            raise ValueError(
                f"joint {joint.name()!r} of model instance "
                f"{plant.GetModelInstanceName(instance)!r} is a {joint.type_name()} joint: "
                "SerialChain needs revolute joints only")
        moving.append(joint)
    return moving


def _chain_joints(plant, instance) -> list:
    """The revolute joints of ``instance`` from the world outward, checked to be one chain."""
    name = plant.GetModelInstanceName(instance)
    moving = _moving_joints(plant, instance)

    def outboard(body, own_instance_only):
        indices = {b.index() for b in plant.GetBodiesWeldedTo(body)}
        return [j for j in moving if j.parent_body().index() in indices
                and (not own_instance_only or j.model_instance() == instance)]

    chain = []
    next_joints = outboard(plant.world_body(), own_instance_only=True)
    while next_joints:
        if len(next_joints) > 1:
            names = ", ".join(repr(j.name()) for j in next_joints)
            raise ValueError(f"joints {names} branch from the same body: SerialChain needs a "
                             f"serial chain (model instance {name!r})")
        (joint,) = next_joints
        if not isinstance(joint, RevoluteJoint):
            raise ValueError(
                f"joint {joint.name()!r} ({joint.type_name()}, model instance "
                f"{plant.GetModelInstanceName(joint.model_instance())!r}) is attached "
                f"outboard of the chain of {name!r}: SerialChain needs a serial chain of "
                "revolute joints")
        chain.append(joint)
        next_joints = outboard(joint.child_body(), own_instance_only=False)
    on_chain = {j.index() for j in chain}
    missing = [j.name() for j in moving if j.model_instance() == instance
               and j.index() not in on_chain]
    if missing:
        raise ValueError(f"joint {missing[0]!r} of model instance {name!r} is not on the "
                         "serial chain from the world (not welded to the world or to the "
                         "previous moving body)")
    if not chain:
        raise ValueError(f"model instance {name!r} has no revolute joint")
    return chain


def _contiguous_starts(joints) -> tuple[int, int]:
    """The chain's first indices in the plant's q and v, checked contiguous base to tip."""
    position_start, velocity_start = joints[0].position_start(), joints[0].velocity_start()
    for i, joint in enumerate(joints):
        if (joint.position_start() != position_start + i
                or joint.velocity_start() != velocity_start + i):
            raise ValueError(f"joint {joint.name()!r}: the chain's positions / velocities are "
                             "not contiguous in the plant's q / v, base to tip")
    return position_start, velocity_start


def _read_bodies(plant, context, joints, record):
    """Fills the per-joint fields of ``record``; returns the last body's frame M_(n-1)."""
    previous_frame = plant.world_frame()
    for i, joint in enumerate(joints):
        # X_{M_{i-1} F_i}: fixed, since F_i's body is welded to M_{i-1}'s (or the world).
        X_PF = plant.CalcRelativeTransform(context, previous_frame, joint.frame_on_parent())
        record["joint_R"][i] = X_PF.rotation().matrix()
        record["joint_p"][i] = X_PF.translation()
        axis = np.asarray(joint.revolute_axis(), dtype=float)
        record["axis"][i] = axis / np.linalg.norm(axis)
        frame_M = joint.frame_on_child()
        bodies = plant.GetBodiesWeldedTo(joint.child_body())
        M_SMo_M = plant.CalcSpatialInertia(context, frame_M, [b.index() for b in bodies])
        record["mass"][i] = mass = M_SMo_M.get_mass()
        record["com"][i] = com = M_SMo_M.get_com() if mass > 0.0 else np.zeros(3)
        record["inertia"][i] = M_SMo_M.Shift(com).CalcRotationalInertia().CopyToFullMatrix3()
        previous_frame = frame_M
    return previous_frame


def _read_tool(plant, context, last_joint, last_frame, tool_frame, instance, record) -> None:
    """The tool frame in the last body's frame into ``record``; it must be on that body."""
    frame_T = plant.GetFrameByName(tool_frame, instance)
    last_bodies = {b.index() for b in plant.GetBodiesWeldedTo(last_joint.child_body())}
    if frame_T.body().index() not in last_bodies:
        raise ValueError(
            f"tool frame {tool_frame!r} is on body {frame_T.body().name()!r}, not on the "
            f"last moving body of the chain (child of joint {last_joint.name()!r})")
    X_MT = plant.CalcRelativeTransform(context, last_frame, frame_T)
    record["tool_R"] = X_MT.rotation().matrix()
    record["tool_p"] = X_MT.translation()


# ----------------------------------------------------------------------------- kernels
# Straight-line scalar code: helpers that take and return scalars are inlined into
# registers. "c" is the chain record (``chain[0]``); a rotation R is body i's frame in its
# parent's, R = joint_R[i] Rot(axis[i], q_i).

@njit
def _cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit
def _is_z(ax, ay, az):
    """Whether a joint turns about its frame's z axis (every URDF joint with axis "0 0 1"):
    then Rot is a plane rotation and the products skip its zeros."""
    return ax == 0.0 and ay == 0.0 and az == 1.0


@njit
def _rot(b0, b1, b2, ax, ay, az, c, s):
    """The row vector (b0 b1 b2) @ Rot(a, angle), c, s = cos, sin(angle) (Rodrigues:
    Rot = c 1 + (1 - c) a a^T + s [a]x), or its plane-rotation form when a is z."""
    if _is_z(ax, ay, az):
        return b0 * c + b1 * s, b1 * c - b0 * s, b2
    t = 1.0 - c
    return (b0 * (t * ax * ax + c) + b1 * (t * ax * ay + s * az) + b2 * (t * ax * az - s * ay),
            b0 * (t * ax * ay - s * az) + b1 * (t * ay * ay + c) + b2 * (t * ay * az + s * ax),
            b0 * (t * ax * az + s * ay) + b1 * (t * ay * az - s * ax) + b2 * (t * az * az + c))


@njit
def _joint_row(c, i, k, cos_q, sin_q):
    """Row k of R = joint_R[i] Rot(axis[i], q_i)."""
    return _rot(c.joint_R[i, k, 0], c.joint_R[i, k, 1], c.joint_R[i, k, 2],
                c.axis[i, 0], c.axis[i, 1], c.axis[i, 2], cos_q, sin_q)


@njit
def _times(R, x, y, z):
    """R (x y z)^T, three scalars."""
    return (R[0, 0] * x + R[0, 1] * y + R[0, 2] * z, R[1, 0] * x + R[1, 1] * y + R[1, 2] * z,
            R[2, 0] * x + R[2, 1] * y + R[2, 2] * z)


@njit
def _advance_rotation(R_WT, c, i, cos_q, sin_q):
    """``R_WT <- R_WT joint_R[i] Rot(axis[i], q_i)``: body i-1's rotation in world to body
    i's."""
    for k in range(3):
        w0, w1, w2 = R_WT[k, 0], R_WT[k, 1], R_WT[k, 2]
        b0 = w0 * c.joint_R[i, 0, 0] + w1 * c.joint_R[i, 1, 0] + w2 * c.joint_R[i, 2, 0]
        b1 = w0 * c.joint_R[i, 0, 1] + w1 * c.joint_R[i, 1, 1] + w2 * c.joint_R[i, 2, 1]
        b2 = w0 * c.joint_R[i, 0, 2] + w1 * c.joint_R[i, 1, 2] + w2 * c.joint_R[i, 2, 2]
        R_WT[k, 0], R_WT[k, 1], R_WT[k, 2] = _rot(b0, b1, b2, c.axis[i, 0], c.axis[i, 1],
                                                  c.axis[i, 2], cos_q, sin_q)


@njit
def kinematics(q, v, chain, R_WT, p_WT, J, Jdot, V):
    """Tool pose, Jacobian, its time derivative and spatial velocity, in world: the task-space
    map of (2) and its derivative.

    Fills ``R_WT`` (3,3), ``p_WT`` (3,) (m), ``J`` (6,n) ``= [J_v; J_w]`` with columns
    ``J_w[:, i] = z_i``, ``J_v[:, i] = z_i x (p_WT - o_i)`` (z_i: joint i's axis in world,
    o_i: its origin), ``Jdot`` (6,n) its exact derivative along ``v`` (``Jdot_w[:, i] =
    w_i x z_i``, ``Jdot_v[:, i] = Jdot_w[:, i] x (p_WT - o_i) + z_i x (v_WT - v_{o_i})``, w_i
    the angular velocity of body i, v_{o_i} the velocity of o_i) and ``V`` (6,) ``= J v =
    [v_WT; w_WT]``.
    """
    c = chain[0]
    _outward_kinematics(q, v, c, R_WT, p_WT, J, Jdot, V)
    _tool_point_columns(c, R_WT, p_WT, J, Jdot, V)


@njit
def _outward_kinematics(q, v, c, R_WT, p_WT, J, Jdot, V):
    """The outward pass of :func:`kinematics`: body i's pose in ``R_WT, p_WT``, o_i in J's
    top rows and v_{o_i} in Jdot's (until the tool point is known), z_i in J's bottom rows,
    ``w_i x z_i`` in Jdot's; the last body's origin velocity and angular velocity in ``V``."""
    for r in range(3):
        p_WT[r] = 0.0
        for k in range(3):
            R_WT[r, k] = 1.0 if r == k else 0.0
    wx = wy = wz = 0.0   # angular velocity of the current body
    ux = uy = uz = 0.0   # velocity of the current body's origin
    for i in range(q.shape[0]):
        # d = R_W(i-1) joint_p[i] (world), then o_i = p + d, v_{o_i} = u + w x d
        dx, dy, dz = _times(R_WT, c.joint_p[i, 0], c.joint_p[i, 1], c.joint_p[i, 2])
        p_WT[0] += dx
        p_WT[1] += dy
        p_WT[2] += dz
        cx, cy, cz = _cross(wx, wy, wz, dx, dy, dz)
        ux += cx
        uy += cy
        uz += cz
        _advance_rotation(R_WT, c, i, np.cos(q[i]), np.sin(q[i]))
        ax, ay, az = c.axis[i, 0], c.axis[i, 1], c.axis[i, 2]
        if _is_z(ax, ay, az):   # z_i = R_W(i) axis[i]: Rot(axis, q) leaves the axis fixed
            zx, zy, zz = R_WT[0, 2], R_WT[1, 2], R_WT[2, 2]
        else:
            zx, zy, zz = _times(R_WT, ax, ay, az)
        J[3, i] = zx
        J[4, i] = zy
        J[5, i] = zz
        wx += zx * v[i]
        wy += zy * v[i]
        wz += zz * v[i]
        Jdot[3, i], Jdot[4, i], Jdot[5, i] = _cross(wx, wy, wz, zx, zy, zz)   # dz_i/dt
        J[0, i] = p_WT[0]      # o_i, until the second pass
        J[1, i] = p_WT[1]
        J[2, i] = p_WT[2]
        Jdot[0, i] = ux        # v_{o_i}, until the second pass
        Jdot[1, i] = uy
        Jdot[2, i] = uz
    V[0], V[1], V[2], V[3], V[4], V[5] = ux, uy, uz, wx, wy, wz


@njit
def _tool_point_columns(c, R_WT, p_WT, J, Jdot, V):
    """The tool point T (``d = R_W(n-1) tool_p``, ``v_T = u + w x d``), the tool frame's
    rotation, and J's and Jdot's translational rows from the outward pass's o_i, v_{o_i};
    ``V`` from (u, w) to ``[v_WT; w_WT]``."""
    wx, wy, wz = V[3], V[4], V[5]
    dx, dy, dz = _times(R_WT, c.tool_p[0], c.tool_p[1], c.tool_p[2])
    cx, cy, cz = _cross(wx, wy, wz, dx, dy, dz)
    vtx, vty, vtz = V[0] + cx, V[1] + cy, V[2] + cz
    p_WT[0] += dx
    p_WT[1] += dy
    p_WT[2] += dz
    for k in range(3):   # R_WT <- R_WT tool_R
        w0, w1, w2 = R_WT[k, 0], R_WT[k, 1], R_WT[k, 2]
        R_WT[k, 0] = w0 * c.tool_R[0, 0] + w1 * c.tool_R[1, 0] + w2 * c.tool_R[2, 0]
        R_WT[k, 1] = w0 * c.tool_R[0, 1] + w1 * c.tool_R[1, 1] + w2 * c.tool_R[2, 1]
        R_WT[k, 2] = w0 * c.tool_R[0, 2] + w1 * c.tool_R[1, 2] + w2 * c.tool_R[2, 2]
    for i in range(J.shape[1]):
        rx, ry, rz = p_WT[0] - J[0, i], p_WT[1] - J[1, i], p_WT[2] - J[2, i]
        sx, sy, sz = vtx - Jdot[0, i], vty - Jdot[1, i], vtz - Jdot[2, i]
        zx, zy, zz = J[3, i], J[4, i], J[5, i]
        J[0, i], J[1, i], J[2, i] = _cross(zx, zy, zz, rx, ry, rz)
        e1x, e1y, e1z = _cross(Jdot[3, i], Jdot[4, i], Jdot[5, i], rx, ry, rz)
        e2x, e2y, e2z = _cross(zx, zy, zz, sx, sy, sz)
        Jdot[0, i] = e1x + e2x
        Jdot[1, i] = e1y + e2y
        Jdot[2, i] = e1z + e2z
    V[0] = vtx
    V[1] = vty
    V[2] = vtz


@njit
def inverse_dynamics(q, v, vd, with_gravity, chain, tau):
    """Recursive Newton-Euler: ``tau <- M(q) vd + C(q, v) v (+ g(q) if with_gravity)`` (N m),
    the left-hand side of (1) without friction; ``g(q) = -`` Drake's
    ``CalcGravityGeneralizedForces``. One (n, 15) work array holds, per body, its rotation in
    the parent and its own inertial force and moment."""
    c = chain[0]
    work = np.empty((q.shape[0], 15))
    _outward_newton_euler(q, v, vd, with_gravity, c, work)
    _inward_newton_euler(c, work, tau)


@njit
def _outward_newton_euler(q, v, vd, with_gravity, c, work):
    """Per body i, in its frame: angular velocity and acceleration, its origin's acceleration
    (gravity enters as the base accelerating at ``-gravity``); into ``work[i]`` its rotation
    in the parent (0:9) and its inertial force (9:12) and moment about its origin (12:15)."""
    wx = wy = wz = 0.0     # angular velocity of the parent body, parent frame
    bx = by = bz = 0.0     # angular acceleration of the parent body
    if with_gravity:
        gx, gy, gz = -c.gravity[0], -c.gravity[1], -c.gravity[2]   # parent origin accel.
    else:
        gx = gy = gz = 0.0
    for i in range(q.shape[0]):
        cos_q, sin_q = np.cos(q[i]), np.sin(q[i])
        r00, r01, r02 = _joint_row(c, i, 0, cos_q, sin_q)
        r10, r11, r12 = _joint_row(c, i, 1, cos_q, sin_q)
        r20, r21, r22 = _joint_row(c, i, 2, cos_q, sin_q)
        work[i, 0], work[i, 1], work[i, 2] = r00, r01, r02
        work[i, 3], work[i, 4], work[i, 5] = r10, r11, r12
        work[i, 6], work[i, 7], work[i, 8] = r20, r21, r22
        px, py, pz = c.joint_p[i, 0], c.joint_p[i, 1], c.joint_p[i, 2]
        # parent-frame acceleration of body i's origin: a_P + b x p + w x (w x p)
        t1x, t1y, t1z = _cross(wx, wy, wz, px, py, pz)
        t2x, t2y, t2z = _cross(wx, wy, wz, t1x, t1y, t1z)
        t3x, t3y, t3z = _cross(bx, by, bz, px, py, pz)
        hx, hy, hz = gx + t3x + t2x, gy + t3y + t2y, gz + t3z + t2z
        # into body i's frame (R^T)
        gx = r00 * hx + r10 * hy + r20 * hz
        gy = r01 * hx + r11 * hy + r21 * hz
        gz = r02 * hx + r12 * hy + r22 * hz
        wpx = r00 * wx + r10 * wy + r20 * wz
        wpy = r01 * wx + r11 * wy + r21 * wz
        wpz = r02 * wx + r12 * wy + r22 * wz
        bpx = r00 * bx + r10 * by + r20 * bz
        bpy = r01 * bx + r11 * by + r21 * bz
        bpz = r02 * bx + r12 * by + r22 * bz
        ax, ay, az = c.axis[i, 0], c.axis[i, 1], c.axis[i, 2]
        qd, qdd = v[i], vd[i]
        wx, wy, wz = wpx + ax * qd, wpy + ay * qd, wpz + az * qd
        cx, cy, cz = _cross(wpx, wpy, wpz, ax * qd, ay * qd, az * qd)
        bx, by, bz = bpx + ax * qdd + cx, bpy + ay * qdd + cy, bpz + az * qdd + cz
        _body_wrench(c, i, (wx, wy, wz), (bx, by, bz), (gx, gy, gz), work)


@njit
def _body_wrench(c, i, w, b, g, work):
    """Body i's inertial force and moment about its origin (its frame) into ``work[i, 9:]``
    from its angular velocity w, angular acceleration b and origin acceleration g (3 each)."""
    (wx, wy, wz), (bx, by, bz), (gx, gy, gz) = w, b, g
    sx, sy, sz = c.com[i, 0], c.com[i, 1], c.com[i, 2]
    t1x, t1y, t1z = _cross(wx, wy, wz, sx, sy, sz)
    t2x, t2y, t2z = _cross(wx, wy, wz, t1x, t1y, t1z)
    t3x, t3y, t3z = _cross(bx, by, bz, sx, sy, sz)
    m = c.mass[i]
    fx = m * (gx + t3x + t2x)
    fy = m * (gy + t3y + t2y)
    fz = m * (gz + t3z + t2z)
    inertia = c.inertia[i]
    iwx, iwy, iwz = _times(inertia, wx, wy, wz)
    ibx, iby, ibz = _times(inertia, bx, by, bz)
    gwx, gwy, gwz = _cross(wx, wy, wz, iwx, iwy, iwz)
    mcx, mcy, mcz = _cross(sx, sy, sz, fx, fy, fz)
    work[i, 9] = fx
    work[i, 10] = fy
    work[i, 11] = fz
    work[i, 12] = ibx + gwx + mcx
    work[i, 13] = iby + gwy + mcy
    work[i, 14] = ibz + gwz + mcz


@njit
def _inward_newton_euler(c, work, tau):
    """The force and moment (about the joint origin) each joint transmits, tip to base;
    ``tau_i`` is the moment's component along the joint axis."""
    n = work.shape[0]
    fx = fy = fz = 0.0   # force / moment that joint i+1 transmits to body i+1, frame i+1
    nx = ny = nz = 0.0
    for i in range(n - 1, -1, -1):
        if i < n - 1:
            # into body i's frame with R_{i,i+1} (work[i+1]); the moment shifted by p_{i+1}
            j = i + 1
            rf0 = work[j, 0] * fx + work[j, 1] * fy + work[j, 2] * fz
            rf1 = work[j, 3] * fx + work[j, 4] * fy + work[j, 5] * fz
            rf2 = work[j, 6] * fx + work[j, 7] * fy + work[j, 8] * fz
            rn0 = work[j, 0] * nx + work[j, 1] * ny + work[j, 2] * nz
            rn1 = work[j, 3] * nx + work[j, 4] * ny + work[j, 5] * nz
            rn2 = work[j, 6] * nx + work[j, 7] * ny + work[j, 8] * nz
            mx, my, mz = _cross(c.joint_p[j, 0], c.joint_p[j, 1], c.joint_p[j, 2],
                                rf0, rf1, rf2)
            fx, fy, fz = work[i, 9] + rf0, work[i, 10] + rf1, work[i, 11] + rf2
            nx = work[i, 12] + rn0 + mx
            ny = work[i, 13] + rn1 + my
            nz = work[i, 14] + rn2 + mz
        else:
            fx, fy, fz = work[i, 9], work[i, 10], work[i, 11]
            nx, ny, nz = work[i, 12], work[i, 13], work[i, 14]
        tau[i] = c.axis[i, 0] * nx + c.axis[i, 1] * ny + c.axis[i, 2] * nz
