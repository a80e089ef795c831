"""Kinematic trees of revolute and prismatic joints (what a URDF describes).

:class:`KinematicTree` is the robot model for arms that are not given by a
DH table: any number of joints, each with a fixed origin in its parent's
frame (URDF ``<joint><origin>``), an axis in its own frame, and the inertia
of the link it moves (with every link rigidly attached to it merged in).
``parents[i]`` is the joint that carries joint ``i`` (``-1``: the base);
joints are in topological order (``parents[i] < i``). The tool frame is
fixed in the link of joint ``tool_body``.

Everything numeric is an array leaf (traceable, differentiable); the tree's
structure (``parents``, joint types, tool body, names) is static.

Conventions are those of :mod:`fccbf_jax.robots.dh`: vectors in the base frame,
geometric Jacobian rows ``[linear; angular]`` of the tool point,
``jdot_qd`` the classical tool acceleration at ``qdd = 0``, mass matrix with
the rotor (armature) inertia on its diagonal, ``bias = C qd + G``.

Algorithms: recursive Newton-Euler and the composite-rigid-body algorithm in
the base frame, unrolled over the (static) joints; a branch that does not
carry the tool (a gripper's fingers, say) is handled like any other. The
DH model converts exactly (:func:`tree_from_dh`), which is how this code is
checked against the DH code's Robotics Toolbox tests; URDF arms are checked
against Pinocchio and MuJoCo (tests/test_tree.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import cross, dot, mm, mv
from ..struct import Struct
from .dh import ArmDynamics, SerialArm, _homogeneous

__all__ = ["KinematicTree", "tree_frames", "tree_dynamics", "tree_from_dh"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KinematicTree(Struct):
    """A fixed-base kinematic tree (``n`` joints).

    Shapes: ``origin_rotation`` ``(n, 3, 3)`` and ``origin_position``
    ``(n, 3)``: joint ``i``'s frame in its parent's (at the parent's
    ``q = 0`` motion applied); ``axis`` ``(n, 3)``: unit axis in joint
    ``i``'s frame; ``mass`` ``(n,)``, ``com`` ``(n, 3)``, ``inertia``
    ``(n, 3, 3)``: the link moved by joint ``i``, in joint ``i``'s frame
    (inertia about the centre of mass); ``armature`` ``(n,)`` (kg m^2 or kg,
    on the mass matrix diagonal); ``q_min``, ``q_max``, ``effort`` ``(n,)``;
    ``gravity`` ``(3,)``; ``base`` ``(4, 4)`` (root link in the world);
    ``tool`` ``(4, 4)`` (tool frame in joint ``tool_body``'s frame).
    ``locked``: ``((joint name, value), ...)`` of the source's movable
    joints that were held fixed (see :mod:`fccbf_jax.robots.urdf`).
    """

    origin_rotation: jax.Array
    origin_position: jax.Array
    axis: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    armature: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    effort: jax.Array
    gravity: jax.Array
    base: jax.Array
    tool: jax.Array
    parents: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    prismatic: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    tool_body: int = dataclasses.field(default=-1, metadata=dict(static=True))
    joint_names: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    tool_name: str = dataclasses.field(default="tool", metadata=dict(static=True))
    name: str = dataclasses.field(default="arm", metadata=dict(static=True))
    locked: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    def __post_init__(self):
        n = len(self.parents)
        if len(self.prismatic) != n or (self.joint_names and len(self.joint_names) != n):
            raise ValueError("KinematicTree: parents, prismatic and joint_names must have one entry per joint")
        if any(not (-1 <= p < i) for i, p in enumerate(self.parents)):
            raise ValueError(f"KinematicTree: parents must be in topological order (-1 <= parents[i] < i), "
                             f"got {self.parents}")
        if not -1 <= self.tool_body < n:
            raise ValueError(f"KinematicTree: tool_body must be a joint index or -1, got {self.tool_body}")

    @property
    def n_joints(self) -> int:
        return len(self.parents)

    @property
    def reflected_inertia(self) -> jax.Array:
        return self.armature

    def astype(self, dtype) -> "KinematicTree":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    @property
    def tool_chain(self) -> tuple[int, ...]:
        """The joints that move the tool, from the base out."""
        chain, j = [], self.tool_body
        while j >= 0:
            chain.append(j)
            j = self.parents[j]
        return tuple(reversed(chain))

    def ancestry(self) -> np.ndarray:
        """``A[i, j]``: joint ``i`` is ``j`` or one of its ancestors (static)."""
        n = self.n_joints
        a = np.eye(n, dtype=bool)
        for j in range(n):
            p = self.parents[j]
            if p >= 0:
                a[:, j] |= a[:, p]
        return a

    # the interface every robot model offers (see fccbf_jax.robots.dh.SerialArm)
    def dynamics(self, q, qd) -> ArmDynamics:
        return tree_dynamics(self, q, qd)

    def forward_kinematics(self, q) -> jax.Array:
        f = tree_frames(self, q)
        return _homogeneous(f[2], f[3])

    def jacobian(self, q) -> jax.Array:
        return _jacobian(self, tree_frames(self, q))

    def mass_matrix(self, q) -> jax.Array:
        return _crba(self, tree_frames(self, q))

    def inverse_dynamics(self, q, qd, qdd, gravity: bool = True) -> jax.Array:
        return _rnea(self, tree_frames(self, q), qd, qdd, gravity)[0]

    def bias_forces(self, q, qd) -> jax.Array:
        return self.inverse_dynamics(q, qd, jnp.zeros_like(qd))


def _axis_rotation(axis, angle):
    """Rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(angle), jnp.sin(angle)
    v = 1.0 - c
    return jnp.stack([
        jnp.stack([c + x * x * v, x * y * v - z * s, x * z * v + y * s]),
        jnp.stack([y * x * v + z * s, c + y * y * v, y * z * v - x * s]),
        jnp.stack([z * x * v - y * s, z * y * v + x * s, c + z * z * v]),
    ])


def tree_frames(tree: KinematicTree, q):
    """Joint frames in the base: ``(rotations (n,3,3), origins (n,3), tool_rotation, tool_position, axes (n,3))``.

    ``rotations[i]``/``origins[i]`` are joint ``i``'s frame after its own
    motion (the frame of the link it moves); ``axes[i]`` its axis in the base.
    """
    base_r, base_p = tree.base[:3, :3], tree.base[:3, 3]
    rots, origins, axes = [], [], []
    for i, p in enumerate(tree.parents):
        pr, pp = (base_r, base_p) if p < 0 else (rots[p], origins[p])
        r0 = mm(pr, tree.origin_rotation[i])
        o = pp + mv(pr, tree.origin_position[i])
        z = mv(r0, tree.axis[i])
        if tree.prismatic[i]:
            rots.append(r0)
            origins.append(o + q[i] * z)
        else:
            rots.append(mm(r0, _axis_rotation(tree.axis[i], q[i])))
            origins.append(o)
        axes.append(z)
    tr, tp = (base_r, base_p) if tree.tool_body < 0 else (rots[tree.tool_body], origins[tree.tool_body])
    tool_rot = mm(tr, tree.tool[:3, :3])
    tool_pos = tp + mv(tr, tree.tool[:3, 3])
    return jnp.stack(rots), jnp.stack(origins), tool_rot, tool_pos, jnp.stack(axes)


def _jacobian(tree: KinematicTree, f) -> jax.Array:
    _, origins, _, tool_pos, axes = f
    dtype = tool_pos.dtype
    chain = set(tree.tool_chain)
    cols = []
    for i in range(tree.n_joints):
        if i not in chain:
            cols.append(jnp.zeros(6, dtype))
        elif tree.prismatic[i]:
            cols.append(jnp.concatenate([axes[i], jnp.zeros(3, dtype)]))
        else:
            cols.append(jnp.concatenate([cross(axes[i], tool_pos - origins[i]), axes[i]]))
    return jnp.stack(cols, axis=1)


def _rnea(tree: KinematicTree, f, qd, qdd, gravity: bool):
    """Recursive Newton-Euler over the tree, base frame: ``(tau, tool acceleration [a; alpha])``.

    The tool acceleration excludes gravity (with ``qdd = 0`` it is ``Jdot qd``).
    """
    rots, origins, tool_rot, tool_pos, axes = f
    dtype = origins.dtype
    n = tree.n_joints
    a0 = -tree.gravity if gravity else jnp.zeros(3, dtype)
    zero = jnp.zeros(3, dtype)
    base_o = tree.base[:3, 3]
    w, dw, acc = [], [], []  # angular velocity/acceleration of link i, acceleration of its frame origin
    coms, acc_com, inertias = [], [], []
    for i, p in enumerate(tree.parents):
        wp, dwp, ap, op = (zero, zero, a0, base_o) if p < 0 else (w[p], dw[p], acc[p], origins[p])
        z = axes[i]
        if tree.prismatic[i]:
            r = origins[i] - op
            ai = ap + cross(dwp, r) + cross(wp, cross(wp, r)) + qdd[i] * z + 2.0 * qd[i] * cross(wp, z)
            wi, dwi = wp, dwp
        else:
            r = origins[i] - op  # the joint's origin is fixed in the parent link
            ai = ap + cross(dwp, r) + cross(wp, cross(wp, r))
            wi = wp + qd[i] * z
            dwi = dwp + qdd[i] * z + qd[i] * cross(wp, z)
        c_rel = mv(rots[i], tree.com[i])
        coms.append(origins[i] + c_rel)
        acc_com.append(ai + cross(dwi, c_rel) + cross(wi, cross(wi, c_rel)))
        inertias.append(mm(mm(rots[i], tree.inertia[i]), rots[i].T))
        w.append(wi)
        dw.append(dwi)
        acc.append(ai)
    if tree.tool_body >= 0:
        t = tree.tool_body
        lever = tool_pos - origins[t]
        tool_acc = acc[t] + cross(dw[t], lever) + cross(w[t], cross(w[t], lever)) - a0
        tool_alpha = dw[t]
    else:
        tool_acc, tool_alpha = zero, zero

    # backward: force and moment (about the joint's origin) the parent exerts on each subtree
    force = [None] * n
    moment = [None] * n
    for i in range(n):
        m = tree.mass[i]
        force[i] = m * acc_com[i]
        moment[i] = (mv(inertias[i], dw[i]) + cross(w[i], mv(inertias[i], w[i]))
                     + cross(coms[i] - origins[i], m * acc_com[i]))
    tau = [None] * n
    for i in reversed(range(n)):
        z = axes[i]
        tau[i] = dot(z, force[i]) if tree.prismatic[i] else dot(z, moment[i])
        p = tree.parents[i]
        if p >= 0:
            force[p] = force[p] + force[i]
            moment[p] = moment[p] + moment[i] + cross(origins[i] - origins[p], force[i])
    tau = jnp.stack(tau) + tree.armature * qdd
    return tau, jnp.concatenate([tool_acc, tool_alpha])


def _crba(tree: KinematicTree, f) -> jax.Array:
    """Composite-rigid-body mass matrix (base-frame Plucker coordinates, as :func:`fccbf_jax.robots.dh._crba`).

    Joint ``j``'s motion is ``S_j = [z; o x z]`` (revolute) or ``[0; z]``
    (prismatic); the composite of ``j``'s subtree has mass ``m``, first moment
    ``h`` and rotational inertia ``I_o`` about the base origin, momentum
    ``F_j = [I_o w + h x v; m v - h x w]`` for ``S_j = [w; v]``, and
    ``M_ij = S_i . F_j`` where ``i`` is ``j`` or an ancestor of ``j`` (0 where
    neither carries the other).
    """
    rots, origins, _, _, axes = f
    n = tree.n_joints
    c = origins + mv(rots, tree.com)
    m = tree.mass
    i_com = mm(mm(rots, tree.inertia), jnp.swapaxes(rots, 1, 2))
    eye = jnp.eye(3, dtype=c.dtype)
    cc = jnp.sum(c * c, axis=1)
    i_origin = i_com + m[:, None, None] * (cc[:, None, None] * eye[None] - c[:, :, None] * c[:, None, :])
    mc, hc, ic = list(m), list(m[:, None] * c), list(i_origin)
    for i in reversed(range(n)):
        p = tree.parents[i]
        if p >= 0:
            mc[p], hc[p], ic[p] = mc[p] + mc[i], hc[p] + hc[i], ic[p] + ic[i]
    mc, hc, ic = jnp.stack(mc), jnp.stack(hc), jnp.stack(ic)
    revolute = jnp.asarray([0.0 if pr else 1.0 for pr in tree.prismatic], c.dtype)[:, None]
    s_ang = revolute * axes
    s_lin = revolute * cross(origins, axes) + (1.0 - revolute) * axes
    ang = mv(ic, s_ang) + cross(hc, s_lin)
    lin = mc[:, None] * s_lin - cross(hc, s_ang)
    p = jnp.sum(s_ang[:, None, :] * ang[None, :, :] + s_lin[:, None, :] * lin[None, :, :], axis=-1)  # S_i . F_j
    anc = tree.ancestry()
    mass = jnp.where(anc, p, jnp.where(anc.T, p.T, 0.0))
    return mass + jnp.diag(tree.armature)


def tree_dynamics(tree: KinematicTree, q, qd) -> ArmDynamics:
    """Pose, geometric Jacobian, ``Jdot qd``, mass matrix and bias forces, the frames computed once."""
    f = tree_frames(tree, q)
    bias, jdot_qd = _rnea(tree, f, qd, jnp.zeros_like(qd), gravity=True)
    return ArmDynamics(tool_pose=_homogeneous(f[2], f[3]), jacobian=_jacobian(tree, f), jdot_qd=jdot_qd,
                       mass=_crba(tree, f), bias=bias)


def _rx(alpha):
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def tree_from_dh(arm: SerialArm) -> KinematicTree:
    """The same arm as a chain: joint ``i``'s frame is DH frame ``i-1`` turned by ``q_i`` about its ``z``.

    DH link ``i`` is ``Rz(q_i) [Rz(offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)]``: the bracket is a fixed
    transform after the joint, which becomes the next joint's origin and carries the link's inertia.
    The DH numbers must be concrete (this is a conversion, not a traced function).
    """
    a = jax.tree_util.tree_map(np.asarray, arm)
    n = arm.n_joints
    fixed_r = [_rz(a.offset[i]) @ _rx(a.alpha[i]) for i in range(n)]
    fixed_p = [_rz(a.offset[i]) @ np.array([a.a[i], 0.0, a.d[i]]) for i in range(n)]
    origin_r = np.stack([np.eye(3)] + fixed_r[:-1])
    origin_p = np.stack([np.zeros(3)] + fixed_p[:-1])
    com = np.stack([fixed_p[i] + fixed_r[i] @ a.com[i] for i in range(n)])
    inertia = np.stack([fixed_r[i] @ a.inertia[i] @ fixed_r[i].T for i in range(n)])
    tool = np.eye(4)
    tool[:3, :3] = fixed_r[-1] @ a.tool[:3, :3]
    tool[:3, 3] = fixed_p[-1] + fixed_r[-1] @ a.tool[:3, 3]
    return KinematicTree(
        origin_rotation=origin_r, origin_position=origin_p, axis=np.tile([0.0, 0.0, 1.0], (n, 1)),
        mass=a.mass, com=com, inertia=inertia, armature=a.gear_ratio**2 * a.motor_inertia,
        q_min=a.q_min, q_max=a.q_max, effort=np.full(n, np.inf), gravity=a.gravity, base=a.base, tool=tool,
        parents=tuple(range(-1, n - 1)), prismatic=(False,) * n, tool_body=n - 1,
        joint_names=tuple(f"joint{i + 1}" for i in range(n)), name=arm.name,
    )
