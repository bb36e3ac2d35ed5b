"""Compiled kinematics and rigid-body dynamics of a serial chain of revolute joints.

The controller runs at 1 kHz and needs, every step, the tool frame's pose, its geometric
Jacobian ``J`` and ``J' q'`` (DIGEST eq. 2's task-space map and its derivative), and the joint
torques of the rigid-body model ``M(q) q'' + C(q, q') q' + G(q)`` (DIGEST eq. 1 / eq. 7's
estimated model). Asking a ``MultibodyPlant`` for these from Python costs tens of
microseconds of pybind calls per step; the kernels here compute the same numbers (round-off
level, tested against the plant) in one compiled call each.

:class:`SerialChain` reads the chain once from a finalized plant: per moving body i (the
child of revolute joint i) the joint's inboard frame in the parent body, the joint axis, and
the mass, centre of mass and rotational inertia of body i **with every body welded to it
merged in** (flange, F/T sensor, tool: that is how the tool's inertia enters), plus the tool
frame in the last body and gravity. The kernels (``numba``, :func:`mfi_drake._jit.njit`) take
float64 C-contiguous arrays, the chain's arrays as the trailing ``*chain.arrays``, and fill
preallocated outputs in place::

    chain = SerialChain.from_plant(plant)
    forward_kinematics(q, *chain.arrays, R_WT, p_WT)
    kinematics(q, v, *chain.arrays, R_WT, p_WT, J, Jdot, V)
    inverse_dynamics(q, v, vd, True, *chain.arrays, tau)
    mass_matrix(q, *chain.arrays, M)

Frames. Body i's frame in this module is joint i's *child-side* frame M_i (Drake's
``joint.frame_on_child()``), not necessarily Drake's body frame: the two coincide for a URDF
(Drake's parser puts the joint's child frame on the child body's frame) and differ by a
fixed offset in general. Using M_i makes the joint transform ``X_{M_{i-1} M_i}(q_i) =
(joint_R[i] Rot(axis[i], q_i), joint_p[i])`` exact whatever the offsets are; ``com``,
``inertia``, the next joint's frame and the tool frame are expressed in M_i accordingly.
Body -1 is the world.

What the model leaves out (the caller must check, as the controller does): joint damping,
joint limits, reflected rotor inertia of actuators, and every force element other than the
plant's uniform gravity field. Only the chain of the chosen model instance is read: other
instances (a moving surface on its slide, ...) are ignored unless they are attached to the
chain, which is an error (except bodies welded to a chain body, which are merged).

Conventions (all vectors in world unless stated):

- ``J`` (6, n): rows ``[J_v; J_w]``, translational velocity of the tool frame's origin T
  first, then the angular velocity of the tool body; ``V = J v = [v_WT; w_WT]``. Equal to
  Drake's ``CalcJacobianSpatialVelocity(ctx, kV, tool_frame, [0,0,0], world, world)`` with
  its rows reordered ``[3:6]`` then ``[0:3]``.
- ``Jdot`` (6, n): the exact time derivative of ``J`` along ``(q, v)``; ``Jdot v`` equals
  Drake's ``CalcBiasSpatialAcceleration(ctx, kV, tool_frame, [0,0,0], world, world)``
  reordered the same way.
- ``inverse_dynamics``: ``tau = M(q) vd + C(q, v) v + g(q)`` with ``g(q)`` only when
  ``with_gravity``; here ``g(q) = dV/dq`` is the torque that *holds* the arm against gravity
  (the left-hand-side convention ``M vd + C v + g = tau``). Drake writes the same dynamics as
  ``M vd + C v = tau + tau_g`` with ``tau_g = CalcGravityGeneralizedForces(ctx) = -g(q)``,
  so ``with_gravity=False`` equals ``CalcInverseDynamics(ctx, vd, MultibodyForces(plant))``
  (zero applied forces) and ``with_gravity=True`` equals that minus
  ``CalcGravityGeneralizedForces(ctx)``.
- ``mass_matrix``: ``M(q)``, equal to Drake's ``CalcMassMatrix``.

Allocation: ``forward_kinematics`` and ``kinematics`` allocate nothing (their outputs are
their scratch); ``inverse_dynamics`` and ``mass_matrix`` allocate one small work array
(``np.empty`` inside the kernel, (n, 5, 3) or (n, 3, 3) floats), whose cost the benchmark
``analysis/bench_chain_dynamics.py`` shows to be small against the call itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.multibody.tree import RevoluteJoint

from mfi_drake import panda
from mfi_drake._jit import njit

__all__ = [
    "SerialChain",
    "forward_kinematics",
    "kinematics",
    "inverse_dynamics",
    "mass_matrix",
]


def _matrix(rotation) -> np.ndarray:
    return np.ascontiguousarray(rotation.matrix(), dtype=float)


@dataclass(frozen=True, eq=False)
class SerialChain:
    """A serial chain of n revolute joints extracted from a finalized MultibodyPlant.

    "Body i's frame" is revolute joint i's child-side frame M_i (see the module docstring);
    the parent of body 0 is the world. Arrays are float64 and C-contiguous, ready for the
    kernels (pass ``*chain.arrays``). ``eq=False``: chains compare by identity.
    """

    n: int
    joint_R: np.ndarray   # (n,3,3) rotation of joint i's (inboard) frame in its parent body's frame
    joint_p: np.ndarray   # (n,3)   position of that frame's origin in the parent body frame
    axis: np.ndarray      # (n,3)   unit joint axis in the joint frame
    mass: np.ndarray      # (n,)    mass of moving body i, welded descendants merged in
    com: np.ndarray       # (n,3)   its centre of mass in body i's frame
    inertia: np.ndarray   # (n,3,3) its rotational inertia about that com, body i's frame
    tool_R: np.ndarray    # (3,3)   the tool frame's rotation in the last body's frame
    tool_p: np.ndarray    # (3,)    the tool frame's origin in the last body's frame
    gravity: np.ndarray   # (3,)    gravity vector in world (m/s^2)
    position_start: int   # index of q_0 in the plant's q (for plants with other instances)
    velocity_start: int = 0          # index of v_0 in the plant's v
    joint_names: tuple = ()          # the n revolute joints, base to tip

    @classmethod
    def from_plant(cls, plant, tool_frame: str = panda.TOOL_TIP_FRAME,
                   model_instance=None) -> SerialChain:
        """Reads the chain of ``model_instance`` (default: the instance named ``"panda"`` if
        the plant has one, else the only instance with degrees of freedom) from a finalized
        ``plant``, with ``tool_frame`` (a frame name of that instance) as the tool frame.

        Raises ValueError, naming the joint, when the instance is not one serial chain of
        revolute joints from the world: a joint of another type, a branch, a chain joint
        whose parent is not welded to the previous moving body (or to the world for the
        first), a joint of another instance attached outboard of the chain, or q / v of the
        chain not contiguous in the plant's. Bodies welded to a moving body are merged into
        it; bodies welded to the world are ignored.
        """
        if not plant.is_finalized():
            raise ValueError("SerialChain.from_plant needs a finalized MultibodyPlant")
        instance = _resolve_instance(plant, model_instance)
        instance_name = plant.GetModelInstanceName(instance)
        context = plant.CreateDefaultContext()

        moving = []  # every joint with degrees of freedom, any instance
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities() == 0:
                continue
            if joint.model_instance() == instance and not isinstance(joint, RevoluteJoint):
                raise ValueError(
                    f"joint {joint.name()!r} of model instance {instance_name!r} is a "
                    f"{joint.type_name()} joint: SerialChain needs revolute joints only")
            moving.append(joint)

        def outboard(bodies, own_instance_only):
            indices = {body.index() for body in bodies}
            return [j for j in moving if j.parent_body().index() in indices
                    and (not own_instance_only or j.model_instance() == instance)]

        chain = []
        parent_bodies = plant.GetBodiesWeldedTo(plant.world_body())
        next_joints = outboard(parent_bodies, own_instance_only=True)
        while next_joints:
            if len(next_joints) > 1:
                names = ", ".join(repr(j.name()) for j in next_joints)
                raise ValueError(
                    f"joints {names} branch from the same body: SerialChain needs a serial "
                    f"chain (model instance {instance_name!r})")
            (joint,) = next_joints
            if not isinstance(joint, RevoluteJoint):
                raise ValueError(
                    f"joint {joint.name()!r} ({joint.type_name()}, model instance "
                    f"{plant.GetModelInstanceName(joint.model_instance())!r}) is attached "
                    f"outboard of the chain of {instance_name!r}: SerialChain needs a serial "
                    "chain of revolute joints")
            chain.append(joint)
            parent_bodies = plant.GetBodiesWeldedTo(joint.child_body())
            next_joints = outboard(parent_bodies, own_instance_only=False)
        missing = [j.name() for j in moving if j.model_instance() == instance
                   and j.index() not in {c.index() for c in chain}]
        if missing:
            raise ValueError(
                f"joint {missing[0]!r} of model instance {instance_name!r} is not on the serial "
                "chain from the world (not welded to the world or to the previous moving body)")
        if not chain:
            raise ValueError(f"model instance {instance_name!r} has no revolute joint")

        n = len(chain)
        position_start = chain[0].position_start()
        velocity_start = chain[0].velocity_start()
        for i, joint in enumerate(chain):
            if (joint.position_start() != position_start + i
                    or joint.velocity_start() != velocity_start + i):
                raise ValueError(
                    f"joint {joint.name()!r}: the chain's positions / velocities are not "
                    "contiguous in the plant's q / v, base to tip")

        joint_R = np.empty((n, 3, 3))
        joint_p = np.empty((n, 3))
        axis = np.empty((n, 3))
        mass = np.empty(n)
        com = np.empty((n, 3))
        inertia = np.empty((n, 3, 3))
        previous_frame = plant.world_frame()
        for i, joint in enumerate(chain):
            # X_{M_{i-1} F_i}: fixed, since F_i's body is welded to M_{i-1}'s (or the world).
            X_PF = plant.CalcRelativeTransform(context, previous_frame, joint.frame_on_parent())
            joint_R[i] = _matrix(X_PF.rotation())
            joint_p[i] = X_PF.translation()
            a = np.asarray(joint.revolute_axis(), dtype=float)
            axis[i] = a / np.linalg.norm(a)
            frame_M = joint.frame_on_child()
            bodies = plant.GetBodiesWeldedTo(joint.child_body())
            M_SMo_M = plant.CalcSpatialInertia(context, frame_M, [b.index() for b in bodies])
            mass[i] = M_SMo_M.get_mass()
            com[i] = M_SMo_M.get_com() if mass[i] > 0.0 else np.zeros(3)
            M_SScm_M = M_SMo_M.Shift(com[i])
            inertia[i] = M_SScm_M.CalcRotationalInertia().CopyToFullMatrix3()
            previous_frame = frame_M

        frame_T = plant.GetFrameByName(tool_frame, instance)
        last_bodies = {b.index() for b in plant.GetBodiesWeldedTo(chain[-1].child_body())}
        if frame_T.body().index() not in last_bodies:
            raise ValueError(
                f"tool frame {tool_frame!r} is on body {frame_T.body().name()!r}, not on the "
                f"last moving body of the chain (child of joint {chain[-1].name()!r})")
        X_MT = plant.CalcRelativeTransform(context, previous_frame, frame_T)
        return cls(
            n=n, joint_R=joint_R, joint_p=joint_p, axis=axis, mass=mass, com=com,
            inertia=inertia, tool_R=_matrix(X_MT.rotation()),
            tool_p=np.ascontiguousarray(X_MT.translation(), dtype=float),
            gravity=np.ascontiguousarray(plant.gravity_field().gravity_vector(), dtype=float),
            position_start=int(position_start), velocity_start=int(velocity_start),
            joint_names=tuple(j.name() for j in chain))

    @property
    def arrays(self) -> tuple:
        """``(joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p, gravity)``."""
        return (self.joint_R, self.joint_p, self.axis, self.mass, self.com, self.inertia,
                self.tool_R, self.tool_p, self.gravity)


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


# ----------------------------------------------------------------------------- kernels
# Scalar code throughout: no temporaries. R below is always a rotation "child in parent".

@njit
def _joint_rotation(joint_R, axis, i, angle, R):
    """R (3,3) <- joint_R[i] @ Rot(axis[i], angle) (Rodrigues; X_{M_{i-1} M_i}'s rotation)."""
    ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
    c = np.cos(angle)
    s = np.sin(angle)
    t = 1.0 - c
    r00 = t * ax * ax + c
    r01 = t * ax * ay - s * az
    r02 = t * ax * az + s * ay
    r10 = t * ax * ay + s * az
    r11 = t * ay * ay + c
    r12 = t * ay * az - s * ax
    r20 = t * ax * az - s * ay
    r21 = t * ay * az + s * ax
    r22 = t * az * az + c
    for k in range(3):
        a0, a1, a2 = joint_R[i, k, 0], joint_R[i, k, 1], joint_R[i, k, 2]
        R[k, 0] = a0 * r00 + a1 * r10 + a2 * r20
        R[k, 1] = a0 * r01 + a1 * r11 + a2 * r21
        R[k, 2] = a0 * r02 + a1 * r12 + a2 * r22


@njit
def _cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit
def _forward_pose(q, joint_R, joint_p, axis, tool_R, tool_p, R_WT, p_WT):
    """R_WT, p_WT <- tool pose; the running body pose lives in the outputs."""
    n = q.shape[0]
    for r in range(3):
        p_WT[r] = 0.0
        for c in range(3):
            R_WT[r, c] = 1.0 if r == c else 0.0
    for i in range(n):
        # origin: p += R joint_p[i]; rotation: R <- R joint_R[i] Rot_i (rows in place)
        px, py, pz = joint_p[i, 0], joint_p[i, 1], joint_p[i, 2]
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        cq = np.cos(q[i])
        sq = np.sin(q[i])
        t = 1.0 - cq
        r00 = t * ax * ax + cq
        r01 = t * ax * ay - sq * az
        r02 = t * ax * az + sq * ay
        r10 = t * ax * ay + sq * az
        r11 = t * ay * ay + cq
        r12 = t * ay * az - sq * ax
        r20 = t * ax * az - sq * ay
        r21 = t * ay * az + sq * ax
        r22 = t * az * az + cq
        for k in range(3):
            w0, w1, w2 = R_WT[k, 0], R_WT[k, 1], R_WT[k, 2]
            p_WT[k] += w0 * px + w1 * py + w2 * pz
            b0 = w0 * joint_R[i, 0, 0] + w1 * joint_R[i, 1, 0] + w2 * joint_R[i, 2, 0]
            b1 = w0 * joint_R[i, 0, 1] + w1 * joint_R[i, 1, 1] + w2 * joint_R[i, 2, 1]
            b2 = w0 * joint_R[i, 0, 2] + w1 * joint_R[i, 1, 2] + w2 * joint_R[i, 2, 2]
            R_WT[k, 0] = b0 * r00 + b1 * r10 + b2 * r20
            R_WT[k, 1] = b0 * r01 + b1 * r11 + b2 * r21
            R_WT[k, 2] = b0 * r02 + b1 * r12 + b2 * r22
    _apply_tool(tool_R, tool_p, R_WT, p_WT)


@njit
def _apply_tool(tool_R, tool_p, R_WT, p_WT):
    """(R_WT, p_WT) holds the last body's pose; compose the tool frame onto it in place."""
    for k in range(3):
        w0, w1, w2 = R_WT[k, 0], R_WT[k, 1], R_WT[k, 2]
        p_WT[k] += w0 * tool_p[0] + w1 * tool_p[1] + w2 * tool_p[2]
        R_WT[k, 0] = w0 * tool_R[0, 0] + w1 * tool_R[1, 0] + w2 * tool_R[2, 0]
        R_WT[k, 1] = w0 * tool_R[0, 1] + w1 * tool_R[1, 1] + w2 * tool_R[2, 1]
        R_WT[k, 2] = w0 * tool_R[0, 2] + w1 * tool_R[1, 2] + w2 * tool_R[2, 2]


@njit
def forward_kinematics(q, joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p,
                       gravity, R_WT, p_WT):
    """Tool frame pose in world: fills ``R_WT`` (3,3) and ``p_WT`` (3,)."""
    _forward_pose(q, joint_R, joint_p, axis, tool_R, tool_p, R_WT, p_WT)


@njit
def kinematics(q, v, joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p, gravity,
               R_WT, p_WT, J, Jdot, V):
    """Tool pose, Jacobian, its time derivative and spatial velocity, in world.

    Fills ``R_WT`` (3,3), ``p_WT`` (3,), ``J`` (6,n) ``= [J_v; J_w]`` with columns
    ``J_w[:, i] = z_i``, ``J_v[:, i] = z_i x (p_WT - o_i)`` (z_i: joint i's axis in world,
    o_i: its origin), ``Jdot`` (6,n) its exact derivative along ``v``
    (``Jdot_w[:, i] = w_i x z_i``, ``Jdot_v[:, i] = Jdot_w[:, i] x (p_WT - o_i) + z_i x
    (v_WT - v_{o_i})``, w_i the angular velocity of body i), and ``V`` (6,) ``= J v =
    [v_WT; w_WT]``. ``Jdot v`` is the bias acceleration of DIGEST eq. 2's derivative.
    """
    n = q.shape[0]
    for r in range(3):
        p_WT[r] = 0.0
        for c in range(3):
            R_WT[r, c] = 1.0 if r == c else 0.0
    wx = wy = wz = 0.0   # angular velocity of the current body
    ux = uy = uz = 0.0   # velocity of the current body's origin
    for i in range(n):
        px, py, pz = joint_p[i, 0], joint_p[i, 1], joint_p[i, 2]
        # d = R_W(i-1) joint_p[i] (world), then o_i = p + d, v_{o_i} = u + w x d
        dx = R_WT[0, 0] * px + R_WT[0, 1] * py + R_WT[0, 2] * pz
        dy = R_WT[1, 0] * px + R_WT[1, 1] * py + R_WT[1, 2] * pz
        dz = R_WT[2, 0] * px + R_WT[2, 1] * py + R_WT[2, 2] * pz
        p_WT[0] += dx
        p_WT[1] += dy
        p_WT[2] += dz
        cx, cy, cz = _cross(wx, wy, wz, dx, dy, dz)
        ux += cx
        uy += cy
        uz += cz
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        cq = np.cos(q[i])
        sq = np.sin(q[i])
        t = 1.0 - cq
        r00 = t * ax * ax + cq
        r01 = t * ax * ay - sq * az
        r02 = t * ax * az + sq * ay
        r10 = t * ax * ay + sq * az
        r11 = t * ay * ay + cq
        r12 = t * ay * az - sq * ax
        r20 = t * ax * az - sq * ay
        r21 = t * ay * az + sq * ax
        r22 = t * az * az + cq
        for k in range(3):
            w0, w1, w2 = R_WT[k, 0], R_WT[k, 1], R_WT[k, 2]
            b0 = w0 * joint_R[i, 0, 0] + w1 * joint_R[i, 1, 0] + w2 * joint_R[i, 2, 0]
            b1 = w0 * joint_R[i, 0, 1] + w1 * joint_R[i, 1, 1] + w2 * joint_R[i, 2, 1]
            b2 = w0 * joint_R[i, 0, 2] + w1 * joint_R[i, 1, 2] + w2 * joint_R[i, 2, 2]
            J[3 + k, i] = b0 * ax + b1 * ay + b2 * az          # z_i (axis in world)
            R_WT[k, 0] = b0 * r00 + b1 * r10 + b2 * r20
            R_WT[k, 1] = b0 * r01 + b1 * r11 + b2 * r21
            R_WT[k, 2] = b0 * r02 + b1 * r12 + b2 * r22
        zx, zy, zz = J[3, i], J[4, i], J[5, i]
        wx += zx * v[i]
        wy += zy * v[i]
        wz += zz * v[i]
        ex, ey, ez = _cross(wx, wy, wz, zx, zy, zz)   # dz_i/dt
        Jdot[3, i] = ex
        Jdot[4, i] = ey
        Jdot[5, i] = ez
        J[0, i] = p_WT[0]      # o_i, until the second pass
        J[1, i] = p_WT[1]
        J[2, i] = p_WT[2]
        Jdot[0, i] = ux        # v_{o_i}, until the second pass
        Jdot[1, i] = uy
        Jdot[2, i] = uz
    # tool point: d = R_W(n-1) tool_p, v_T = u + w x d
    tx, ty, tz = tool_p[0], tool_p[1], tool_p[2]
    dx = R_WT[0, 0] * tx + R_WT[0, 1] * ty + R_WT[0, 2] * tz
    dy = R_WT[1, 0] * tx + R_WT[1, 1] * ty + R_WT[1, 2] * tz
    dz = R_WT[2, 0] * tx + R_WT[2, 1] * ty + R_WT[2, 2] * tz
    cx, cy, cz = _cross(wx, wy, wz, dx, dy, dz)
    vtx, vty, vtz = ux + cx, uy + cy, uz + cz
    _apply_tool(tool_R, tool_p, R_WT, p_WT)
    for i in range(n):
        rx, ry, rz = p_WT[0] - J[0, i], p_WT[1] - J[1, i], p_WT[2] - J[2, i]
        sx, sy, sz = vtx - Jdot[0, i], vty - Jdot[1, i], vtz - Jdot[2, i]
        zx, zy, zz = J[3, i], J[4, i], J[5, i]
        jx, jy, jz = _cross(zx, zy, zz, rx, ry, rz)
        e1x, e1y, e1z = _cross(Jdot[3, i], Jdot[4, i], Jdot[5, i], rx, ry, rz)
        e2x, e2y, e2z = _cross(zx, zy, zz, sx, sy, sz)
        J[0, i] = jx
        J[1, i] = jy
        J[2, i] = jz
        Jdot[0, i] = e1x + e2x
        Jdot[1, i] = e1y + e2y
        Jdot[2, i] = e1z + e2z
    V[0] = vtx
    V[1] = vty
    V[2] = vtz
    V[3] = wx
    V[4] = wy
    V[5] = wz


@njit
def inverse_dynamics(q, v, vd, with_gravity, joint_R, joint_p, axis, mass, com, inertia,
                     tool_R, tool_p, gravity, tau):
    """Recursive Newton-Euler: ``tau <- M(q) vd + C(q, v) v (+ g(q) if with_gravity)``.

    Left-hand-side convention: ``g(q)`` holds the arm up (``= -`` Drake's
    ``CalcGravityGeneralizedForces``); see the module docstring. Body-frame recursion: the
    outward pass carries each body's angular velocity and acceleration and its origin's
    acceleration (gravity enters as the base accelerating at ``-gravity``), the inward pass
    the force and moment (about the joint origin) each joint transmits; ``tau_i`` is the
    moment's component along the axis. One (n, 5, 3) work array holds, per body, its rotation
    in the parent and its own inertial force and moment.
    """
    n = q.shape[0]
    work = np.empty((n, 5, 3))   # per body: rotation in the parent (rows 0-2), F, n_o
    wx = wy = wz = 0.0     # angular velocity of the parent body, parent frame
    bx = by = bz = 0.0     # angular acceleration of the parent body
    if with_gravity:
        gx, gy, gz = -gravity[0], -gravity[1], -gravity[2]   # parent origin acceleration
    else:
        gx = gy = gz = 0.0
    for i in range(n):
        R = work[i]
        _joint_rotation(joint_R, axis, i, q[i], R)
        px, py, pz = joint_p[i, 0], joint_p[i, 1], joint_p[i, 2]
        # parent-frame origin acceleration of body i: a_P + b x p + w x (w x p)
        t1x, t1y, t1z = _cross(wx, wy, wz, px, py, pz)
        t2x, t2y, t2z = _cross(wx, wy, wz, t1x, t1y, t1z)
        t3x, t3y, t3z = _cross(bx, by, bz, px, py, pz)
        hx, hy, hz = gx + t3x + t2x, gy + t3y + t2y, gz + t3z + t2z
        # to body i's frame (R^T)
        gx = R[0, 0] * hx + R[1, 0] * hy + R[2, 0] * hz
        gy = R[0, 1] * hx + R[1, 1] * hy + R[2, 1] * hz
        gz = R[0, 2] * hx + R[1, 2] * hy + R[2, 2] * hz
        wpx = R[0, 0] * wx + R[1, 0] * wy + R[2, 0] * wz
        wpy = R[0, 1] * wx + R[1, 1] * wy + R[2, 1] * wz
        wpz = R[0, 2] * wx + R[1, 2] * wy + R[2, 2] * wz
        bpx = R[0, 0] * bx + R[1, 0] * by + R[2, 0] * bz
        bpy = R[0, 1] * bx + R[1, 1] * by + R[2, 1] * bz
        bpz = R[0, 2] * bx + R[1, 2] * by + R[2, 2] * bz
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        qd = v[i]
        qdd = vd[i]
        wx, wy, wz = wpx + ax * qd, wpy + ay * qd, wpz + az * qd
        cx, cy, cz = _cross(wpx, wpy, wpz, ax * qd, ay * qd, az * qd)
        bx, by, bz = bpx + ax * qdd + cx, bpy + ay * qdd + cy, bpz + az * qdd + cz
        # centre-of-mass acceleration and the body's inertial force / moment about its com
        sx, sy, sz = com[i, 0], com[i, 1], com[i, 2]
        t1x, t1y, t1z = _cross(wx, wy, wz, sx, sy, sz)
        t2x, t2y, t2z = _cross(wx, wy, wz, t1x, t1y, t1z)
        t3x, t3y, t3z = _cross(bx, by, bz, sx, sy, sz)
        m = mass[i]
        fx = m * (gx + t3x + t2x)
        fy = m * (gy + t3y + t2y)
        fz = m * (gz + t3z + t2z)
        Ic = inertia[i]
        iwx = Ic[0, 0] * wx + Ic[0, 1] * wy + Ic[0, 2] * wz
        iwy = Ic[1, 0] * wx + Ic[1, 1] * wy + Ic[1, 2] * wz
        iwz = Ic[2, 0] * wx + Ic[2, 1] * wy + Ic[2, 2] * wz
        ibx = Ic[0, 0] * bx + Ic[0, 1] * by + Ic[0, 2] * bz
        iby = Ic[1, 0] * bx + Ic[1, 1] * by + Ic[1, 2] * bz
        ibz = Ic[2, 0] * bx + Ic[2, 1] * by + Ic[2, 2] * bz
        gwx, gwy, gwz = _cross(wx, wy, wz, iwx, iwy, iwz)
        mcx, mcy, mcz = _cross(sx, sy, sz, fx, fy, fz)
        work[i, 3, 0] = fx
        work[i, 3, 1] = fy
        work[i, 3, 2] = fz
        work[i, 4, 0] = ibx + gwx + mcx     # moment about body i's origin
        work[i, 4, 1] = iby + gwy + mcy
        work[i, 4, 2] = ibz + gwz + mcz
    fx = fy = fz = 0.0   # force / moment body i+1 receives through joint i+1, frame i+1
    nx = ny = nz = 0.0
    for i in range(n - 1, -1, -1):
        F = work[i]
        if i < n - 1:
            # to body i's frame: R_{i,i+1} (work[i+1]), moment shifted by p_{i+1}
            R = work[i + 1]
            rf0 = R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz
            rf1 = R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz
            rf2 = R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz
            rn0 = R[0, 0] * nx + R[0, 1] * ny + R[0, 2] * nz
            rn1 = R[1, 0] * nx + R[1, 1] * ny + R[1, 2] * nz
            rn2 = R[2, 0] * nx + R[2, 1] * ny + R[2, 2] * nz
            mx, my, mz = _cross(joint_p[i + 1, 0], joint_p[i + 1, 1], joint_p[i + 1, 2],
                                rf0, rf1, rf2)
            fx, fy, fz = F[3, 0] + rf0, F[3, 1] + rf1, F[3, 2] + rf2
            nx = F[4, 0] + rn0 + mx
            ny = F[4, 1] + rn1 + my
            nz = F[4, 2] + rn2 + mz
        else:
            fx, fy, fz = F[3, 0], F[3, 1], F[3, 2]
            nx, ny, nz = F[4, 0], F[4, 1], F[4, 2]
        tau[i] = axis[i, 0] * nx + axis[i, 1] * ny + axis[i, 2] * nz


@njit
def mass_matrix(q, joint_R, joint_p, axis, mass, com, inertia, tool_R, tool_p, gravity, M):
    """Composite-rigid-body algorithm: ``M <- M(q)`` (n, n), symmetric.

    The composite of bodies i..n-1 is carried in body i's frame as mass ``m``, first moment
    ``h = m c`` and rotational inertia ``I_o`` about body i's origin (no division, so
    massless tails are fine). Column i is the momentum of that composite for a unit rate of
    joint i (``f = a_i x h``, ``n = I_o a_i`` about the joint origin), carried inward joint by
    joint; ``M[j, i]`` is the moment's component along joint j's axis.
    """
    n = q.shape[0]
    Rs = np.empty((n, 3, 3))
    for i in range(n):
        _joint_rotation(joint_R, axis, i, q[i], Rs[i])
    m = 0.0
    hx = hy = hz = 0.0
    I00 = I01 = I02 = I11 = I12 = I22 = 0.0
    for i in range(n - 1, -1, -1):
        if i < n - 1:
            # composite i+1 into body i's frame: h' = R h + m p;
            # I' = R I R^T + m (|p|^2 1 - p p^T) + 2 (Rh . p) 1 - (Rh p^T + p Rh^T)
            R = Rs[i + 1]
            px, py, pz = joint_p[i + 1, 0], joint_p[i + 1, 1], joint_p[i + 1, 2]
            rhx = R[0, 0] * hx + R[0, 1] * hy + R[0, 2] * hz
            rhy = R[1, 0] * hx + R[1, 1] * hy + R[1, 2] * hz
            rhz = R[2, 0] * hx + R[2, 1] * hy + R[2, 2] * hz
            # A = R I (rows), then (A R^T)
            a00 = R[0, 0] * I00 + R[0, 1] * I01 + R[0, 2] * I02
            a01 = R[0, 0] * I01 + R[0, 1] * I11 + R[0, 2] * I12
            a02 = R[0, 0] * I02 + R[0, 1] * I12 + R[0, 2] * I22
            a10 = R[1, 0] * I00 + R[1, 1] * I01 + R[1, 2] * I02
            a11 = R[1, 0] * I01 + R[1, 1] * I11 + R[1, 2] * I12
            a12 = R[1, 0] * I02 + R[1, 1] * I12 + R[1, 2] * I22
            a20 = R[2, 0] * I00 + R[2, 1] * I01 + R[2, 2] * I02
            a21 = R[2, 0] * I01 + R[2, 1] * I11 + R[2, 2] * I12
            a22 = R[2, 0] * I02 + R[2, 1] * I12 + R[2, 2] * I22
            J00 = a00 * R[0, 0] + a01 * R[0, 1] + a02 * R[0, 2]
            J01 = a00 * R[1, 0] + a01 * R[1, 1] + a02 * R[1, 2]
            J02 = a00 * R[2, 0] + a01 * R[2, 1] + a02 * R[2, 2]
            J11 = a10 * R[1, 0] + a11 * R[1, 1] + a12 * R[1, 2]
            J12 = a10 * R[2, 0] + a11 * R[2, 1] + a12 * R[2, 2]
            J22 = a20 * R[2, 0] + a21 * R[2, 1] + a22 * R[2, 2]
            pp = px * px + py * py + pz * pz
            hp = 2.0 * (rhx * px + rhy * py + rhz * pz)
            I00 = J00 + m * (pp - px * px) + hp - 2.0 * rhx * px
            I11 = J11 + m * (pp - py * py) + hp - 2.0 * rhy * py
            I22 = J22 + m * (pp - pz * pz) + hp - 2.0 * rhz * pz
            I01 = J01 - m * px * py - (rhx * py + px * rhy)
            I02 = J02 - m * px * pz - (rhx * pz + px * rhz)
            I12 = J12 - m * py * pz - (rhy * pz + py * rhz)
            hx, hy, hz = rhx + m * px, rhy + m * py, rhz + m * pz
        # add body i itself (about its origin): I_com + m_i (|c|^2 1 - c c^T)
        mi = mass[i]
        cx, cy, cz = com[i, 0], com[i, 1], com[i, 2]
        cc = cx * cx + cy * cy + cz * cz
        Ib = inertia[i]
        I00 += Ib[0, 0] + mi * (cc - cx * cx)
        I11 += Ib[1, 1] + mi * (cc - cy * cy)
        I22 += Ib[2, 2] + mi * (cc - cz * cz)
        I01 += Ib[0, 1] - mi * cx * cy
        I02 += Ib[0, 2] - mi * cx * cz
        I12 += Ib[1, 2] - mi * cy * cz
        m += mi
        hx += mi * cx
        hy += mi * cy
        hz += mi * cz
        # column i
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        fx, fy, fz = _cross(ax, ay, az, hx, hy, hz)
        nx = I00 * ax + I01 * ay + I02 * az
        ny = I01 * ax + I11 * ay + I12 * az
        nz = I02 * ax + I12 * ay + I22 * az
        M[i, i] = ax * nx + ay * ny + az * nz
        for j in range(i - 1, -1, -1):
            R = Rs[j + 1]
            f0 = R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz
            f1 = R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz
            f2 = R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz
            n0 = R[0, 0] * nx + R[0, 1] * ny + R[0, 2] * nz
            n1 = R[1, 0] * nx + R[1, 1] * ny + R[1, 2] * nz
            n2 = R[2, 0] * nx + R[2, 1] * ny + R[2, 2] * nz
            mx, my, mz = _cross(joint_p[j + 1, 0], joint_p[j + 1, 1], joint_p[j + 1, 2],
                                f0, f1, f2)
            fx, fy, fz = f0, f1, f2
            nx, ny, nz = n0 + mx, n1 + my, n2 + mz
            value = axis[j, 0] * nx + axis[j, 1] * ny + axis[j, 2] * nz
            M[j, i] = value
            M[i, j] = value
