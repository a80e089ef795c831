"""Serial-arm kinematics and rigid-body dynamics from a standard DH table.

Every function here is pure and jittable. The arm is a pytree whose numbers
(DH lengths, masses, inertias, motor inertias, gear ratios) are array leaves,
so they can be traced, vmapped or differentiated; only the name is static.

Conventions
-----------
* Standard (distal) DH: ``A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with
  ``theta_i = q_i + offset_i``. Joint ``i`` turns about ``z_{i-1}``.
* Link ``i``'s centre of mass ``com[i]`` and inertia ``inertia[i]`` (about the
  centre of mass) are given in frame ``i``, as in the Robotics Toolbox.
* All vectors below are expressed in the base frame. The geometric Jacobian
  has rows ``[linear; angular]`` and the linear rows are the velocity of the
  tool point.
* The joint-space inertia includes the reflected rotor inertia ``G^2 Jm`` on
  its diagonal, exactly as the Robotics Toolbox's ``inertia()`` does. Rotor
  gyroscopic coupling is neglected, as there.

Algorithms: recursive Newton-Euler (bias forces, gravity, tool acceleration)
and the composite-rigid-body algorithm (mass matrix), written in the base
frame and unrolled over the (static) number of joints. No nested autodiff.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..linalg import cross, dot, mm, mv
from ..struct import Struct

__all__ = [
    "SerialArm",
    "Frames",
    "ArmDynamics",
    "link_frames",
    "forward_kinematics",
    "geometric_jacobian",
    "mass_matrix",
    "bias_forces",
    "gravity_torques",
    "inverse_dynamics",
    "arm_dynamics",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SerialArm(Struct):
    """A serial arm of revolute joints described by a standard DH table.

    Shapes (``n`` joints): ``d, a, alpha, offset, mass, motor_inertia,
    gear_ratio, q_min, q_max``: ``(n,)``; ``com``: ``(n, 3)``; ``inertia``:
    ``(n, 3, 3)``; ``gravity``: ``(3,)`` (base frame, m/s^2); ``base`` and
    ``tool``: ``(4, 4)``.
    """

    d: jax.Array
    a: jax.Array
    alpha: jax.Array
    offset: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    motor_inertia: jax.Array
    gear_ratio: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    gravity: jax.Array
    base: jax.Array
    tool: jax.Array
    name: str = dataclasses.field(default="arm", metadata=dict(static=True))

    @property
    def n_joints(self) -> int:
        return int(self.d.shape[0])

    def astype(self, dtype) -> "SerialArm":
        """The same arm with every array leaf cast to ``dtype``."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    @property
    def reflected_inertia(self) -> jax.Array:
        """``G^2 Jm`` per joint (kg m^2), added to the mass matrix diagonal."""
        return self.gear_ratio**2 * self.motor_inertia

    # the interface every robot model offers (also fccbf_jax.robots.tree.KinematicTree)
    def dynamics(self, q, qd) -> "ArmDynamics":
        """:func:`arm_dynamics` at ``(q, qd)``."""
        return arm_dynamics(self, q, qd)

    def forward_kinematics(self, q) -> jax.Array:
        return forward_kinematics(self, q)

    def jacobian(self, q) -> jax.Array:
        return geometric_jacobian(self, q)

    def mass_matrix(self, q) -> jax.Array:
        return mass_matrix(self, q)

    def inverse_dynamics(self, q, qd, qdd, gravity: bool = True) -> jax.Array:
        return inverse_dynamics(self, q, qd, qdd, gravity)

    def bias_forces(self, q, qd) -> jax.Array:
        return bias_forces(self, q, qd)


class Frames(NamedTuple):
    """Link frames in the base frame: index 0 is the base, index i is link i."""

    rotations: jax.Array  # (n+1, 3, 3)
    origins: jax.Array  # (n+1, 3)
    tool_rotation: jax.Array  # (3, 3)
    tool_position: jax.Array  # (3,)


class ArmDynamics(NamedTuple):
    """The quantities a model-based controller needs, at one state.

    ``jdot_qd`` is the classical acceleration ``[a; alpha]`` of the tool point
    when ``qdd = 0`` (i.e. ``Jdot qd`` of the geometric Jacobian).
    """

    tool_pose: jax.Array  # (4, 4)
    jacobian: jax.Array  # (6, n) geometric, [linear; angular]
    jdot_qd: jax.Array  # (6,)
    mass: jax.Array  # (n, n)
    bias: jax.Array  # (n,)  C(q, qd) qd + G(q)


def _dh_transform(theta, d, a, alpha):
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero = jnp.zeros_like(theta)
    rot = jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa]),
            jnp.stack([st, ct * ca, -ct * sa]),
            jnp.stack([zero, sa, ca]),
        ]
    )
    pos = jnp.stack([a * ct, a * st, d + zero])
    return rot, pos


def link_frames(robot: SerialArm, q: jax.Array) -> Frames:
    """Rotations and origins of the base frame and every link frame."""
    theta = q + robot.offset
    rot = robot.base[:3, :3]
    pos = robot.base[:3, 3]
    rotations, origins = [rot], [pos]
    for i in range(robot.n_joints):
        r_i, p_i = _dh_transform(theta[i], robot.d[i], robot.a[i], robot.alpha[i])
        pos = pos + mv(rot, p_i)
        rot = mm(rot, r_i)
        rotations.append(rot)
        origins.append(pos)
    tool_rot = mm(rot, robot.tool[:3, :3])
    tool_pos = pos + mv(rot, robot.tool[:3, 3])
    return Frames(jnp.stack(rotations), jnp.stack(origins), tool_rot, tool_pos)


def _homogeneous(rot, pos):
    bottom = jnp.zeros((1, 4), rot.dtype).at[0, 3].set(1.0)
    return jnp.concatenate([jnp.concatenate([rot, pos[:, None]], axis=1), bottom])


def forward_kinematics(robot: SerialArm, q: jax.Array) -> jax.Array:
    """``(4, 4)`` homogeneous pose of the tool in the base frame."""
    f = link_frames(robot, q)
    return _homogeneous(f.tool_rotation, f.tool_position)


def _jacobian_from_frames(f: Frames, n: int) -> jax.Array:
    axes = f.rotations[:n, :, 2]  # z_{i-1}, (n, 3)
    lever = f.tool_position[None, :] - f.origins[:n]
    linear = cross(axes, lever)
    return jnp.concatenate([linear.T, axes.T], axis=0)


def geometric_jacobian(robot: SerialArm, q: jax.Array) -> jax.Array:
    """``(6, n)`` geometric Jacobian of the tool point, rows ``[linear; angular]``."""
    return _jacobian_from_frames(link_frames(robot, q), robot.n_joints)


def _rnea(robot: SerialArm, f: Frames, qd, qdd, gravity: bool):
    """Base-frame recursive Newton-Euler. Returns torques and tool acceleration.

    The tool acceleration excludes the gravity offset, so with ``qdd = 0`` it is
    ``Jdot qd``.
    """
    n = robot.n_joints
    dtype = f.origins.dtype
    a0 = -robot.gravity if gravity else jnp.zeros(3, dtype)
    w = jnp.zeros(3, dtype)
    dw = jnp.zeros(3, dtype)
    acc = a0  # linear acceleration of the origin of the current frame
    coms, acc_com, inertias, ws, dws = [], [], [], [], []
    for i in range(n):
        z = f.rotations[i][:, 2]
        dw = dw + qdd[i] * z + qd[i] * cross(w, z)
        w = w + qd[i] * z
        r = f.origins[i + 1] - f.origins[i]
        acc = acc + cross(dw, r) + cross(w, cross(w, r))
        rot = f.rotations[i + 1]
        c_rel = mv(rot, robot.com[i])
        a_c = acc + cross(dw, c_rel) + cross(w, cross(w, c_rel))
        coms.append(f.origins[i + 1] + c_rel)
        acc_com.append(a_c)
        inertias.append(mm(mm(rot, robot.inertia[i]), rot.T))
        ws.append(w)
        dws.append(dw)
    tool_lever = f.tool_position - f.origins[n]
    tool_acc = acc + cross(dw, tool_lever) + cross(w, cross(w, tool_lever))
    tool_acc = tool_acc - a0

    f_next = jnp.zeros(3, dtype)
    n_next = jnp.zeros(3, dtype)
    tau = [None] * n
    for i in reversed(range(n)):
        m = robot.mass[i]
        f_i = m * acc_com[i] + f_next
        inertia_w = mv(inertias[i], ws[i])
        n_i = (
            mv(inertias[i], dws[i])
            + cross(ws[i], inertia_w)
            + n_next
            + cross(coms[i] - f.origins[i], m * acc_com[i])
            + cross(f.origins[i + 1] - f.origins[i], f_next)
        )
        tau[i] = dot(f.rotations[i][:, 2], n_i)
        f_next, n_next = f_i, n_i
    tau = jnp.stack(tau) + robot.reflected_inertia * qdd
    return tau, jnp.concatenate([tool_acc, dw])


def _crba(robot: SerialArm, f: Frames) -> jax.Array:
    """Composite-rigid-body mass matrix, base-frame Plucker coordinates.

    Each composite body (links i..n) is kept as its mass ``m``, first moment
    ``h = sum m c`` and rotational inertia about the base origin ``I_o``. For
    joint ``j`` with motion ``S_j = [z; o x z]`` the composite's spatial
    momentum is ``F_j = [I_o z + h x v ; m v - h x z]``, and
    ``M_ij = S_i . F_j`` for ``i <= j``.
    """
    n = robot.n_joints
    rot = f.rotations[1:]
    c = f.origins[1:] + mv(rot, robot.com)  # COMs
    m = robot.mass
    i_com = mm(mm(rot, robot.inertia), jnp.swapaxes(rot, 1, 2))
    # parallel axis to the base origin: I_c + m (|c|^2 1 - c c^T)
    eye = jnp.eye(3, dtype=c.dtype)
    cc = jnp.sum(c * c, axis=1)
    i_origin = i_com + m[:, None, None] * (cc[:, None, None] * eye[None] - c[:, :, None] * c[:, None, :])
    rev = lambda x: jnp.cumsum(x[::-1], axis=0)[::-1]  # noqa: E731  composite of links j..n
    mc, hc, ic = rev(m), rev(m[:, None] * c), rev(i_origin)
    z = f.rotations[:n, :, 2]
    v = cross(f.origins[:n], z)
    ang = mv(ic, z) + cross(hc, v)
    lin = mc[:, None] * v - cross(hc, z)
    p = jnp.sum(z[:, None, :] * ang[None, :, :] + v[:, None, :] * lin[None, :, :], axis=-1)  # S_i . F_j
    idx = jnp.arange(n)
    upper = idx[:, None] <= idx[None, :]
    mass = jnp.where(upper, p, p.T)
    return mass + jnp.diag(robot.reflected_inertia)


def mass_matrix(robot: SerialArm, q: jax.Array) -> jax.Array:
    """``(n, n)`` joint-space inertia, including the reflected rotor inertia."""
    return _crba(robot, link_frames(robot, q))


def inverse_dynamics(robot: SerialArm, q, qd, qdd, gravity: bool = True) -> jax.Array:
    """``M(q) qdd + C(q, qd) qd + G(q)`` by recursive Newton-Euler."""
    return _rnea(robot, link_frames(robot, q), qd, qdd, gravity)[0]


def bias_forces(robot: SerialArm, q: jax.Array, qd: jax.Array) -> jax.Array:
    """``C(q, qd) qd + G(q)``, shape ``(n,)``."""
    return inverse_dynamics(robot, q, qd, jnp.zeros_like(qd))


def gravity_torques(robot: SerialArm, q: jax.Array) -> jax.Array:
    """``G(q)``, shape ``(n,)``."""
    zero = jnp.zeros_like(q)
    return inverse_dynamics(robot, q, zero, zero)


def arm_dynamics(robot: SerialArm, q: jax.Array, qd: jax.Array) -> ArmDynamics:
    """Pose, geometric Jacobian, ``Jdot qd``, mass matrix and bias forces at once.

    The link frames are computed once and shared by every quantity; this is
    what the rollouts call at every step.
    """
    f = link_frames(robot, q)
    bias, jdot_qd = _rnea(robot, f, qd, jnp.zeros_like(qd), gravity=True)
    return ArmDynamics(
        tool_pose=_homogeneous(f.tool_rotation, f.tool_position),
        jacobian=_jacobian_from_frames(f, robot.n_joints),
        jdot_qd=jdot_qd,
        mass=_crba(robot, f),
        bias=bias,
    )
