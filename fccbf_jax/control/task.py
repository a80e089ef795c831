"""Task-space (Cartesian) coordinates and the controller's inputs.

The pose coordinate is ``zeta = [p; phi]``: the tool position ``p`` in the base
frame and ``phi = (roll, pitch, yaw)`` of the *relative* rotation
``R_ref^T R`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``), where ``R_ref`` is a fixed
orientation reference (for the paper's task: the tool pointing down). Using a
relative rotation keeps ``phi`` near zero during the task, far from the Euler
singularity at ``pitch = +-pi/2`` and without the wrap-around that absolute
roll-pitch-yaw has at a downward-pointing tool (roll = +-pi).

:class:`TaskState` is everything the controllers read. It can be filled from
a robot model (:func:`task_state`), from MuJoCo MJX, or from a real
robot's driver via :func:`task_state_from_geometric`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..linalg import lu_factor, lu_solve, mm, mtv, mv

__all__ = [
    "TaskState",
    "rpy_from_rotation",
    "rotation_from_rpy",
    "rpy_rate_matrix",
    "pose_coordinates",
    "task_state",
    "task_state_from_geometric",
    "analytic_jacobian",
    "analytic_jdot_qd",
]


class TaskState(NamedTuple):
    """The robot's dynamic quantities in the controller's coordinates.

    ``pose``: ``(6,)`` ``zeta``; ``velocity``: ``(6,)`` ``zeta_dot``;
    ``jacobian``: ``(6, n)`` analytic Jacobian ``d zeta / d q``; ``jdot_qd``:
    ``(6,)`` ``Jdot_a qd``; ``mass``: ``(n, n)``; ``bias``: ``(n,)``
    ``C qd + G``; ``qd``: ``(n,)`` joint velocity (the observer needs it);
    ``q``: ``(n,)`` joint position, or ``None`` (only a redundant arm's
    null-space posture term reads it).
    """

    pose: jax.Array
    velocity: jax.Array
    jacobian: jax.Array
    jdot_qd: jax.Array
    mass: jax.Array
    bias: jax.Array
    qd: jax.Array
    q: jax.Array | None = None


def rpy_from_rotation(rot: jax.Array) -> jax.Array:
    """``(roll, pitch, yaw)`` with ``rot = Rz(yaw) Ry(pitch) Rx(roll)``."""
    roll = jnp.arctan2(rot[2, 1], rot[2, 2])
    pitch = jnp.arctan2(-rot[2, 0], jnp.hypot(rot[0, 0], rot[1, 0]))
    yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    return jnp.stack([roll, pitch, yaw])


def rotation_from_rpy(rpy: jax.Array) -> jax.Array:
    """Inverse of :func:`rpy_from_rotation`."""
    cr, sr = jnp.cos(rpy[0]), jnp.sin(rpy[0])
    cp, sp = jnp.cos(rpy[1]), jnp.sin(rpy[1])
    cy, sy = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    return jnp.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_rate_matrix(rpy: jax.Array) -> jax.Array:
    """``E(phi)`` with ``omega = E(phi) phi_dot`` (omega in the reference frame)."""
    cp, sp = jnp.cos(rpy[1]), jnp.sin(rpy[1])
    cy, sy = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    zero, one = jnp.zeros_like(cp), jnp.ones_like(cp)
    return jnp.stack(
        [
            jnp.stack([cy * cp, -sy, zero]),
            jnp.stack([sy * cp, cy, zero]),
            jnp.stack([-sp, zero, one]),
        ]
    )


def pose_coordinates(tool_pose: jax.Array, orientation_ref: jax.Array) -> jax.Array:
    """``zeta = [p; rpy(R_ref^T R)]`` from a ``(4, 4)`` tool pose."""
    rel = mm(orientation_ref.T, tool_pose[:3, :3])
    return jnp.concatenate([tool_pose[:3, 3], rpy_from_rotation(rel)])


def task_state_from_geometric(
    tool_pose: jax.Array,
    jacobian: jax.Array,
    jdot_qd: jax.Array,
    mass: jax.Array,
    bias: jax.Array,
    qd: jax.Array,
    orientation_ref: jax.Array,
    q: jax.Array | None = None,
) -> TaskState:
    """Convert geometric quantities (any source: DH model, MJX, a robot driver).

    ``jacobian`` is the ``(6, n)`` geometric Jacobian ``[linear; angular]`` of
    the tool point in the base frame and ``jdot_qd`` its classical
    acceleration at ``qdd = 0``.
    """
    pose = pose_coordinates(tool_pose, orientation_ref)
    rpy = pose[3:]
    e = rpy_rate_matrix(rpy)
    lin_j, ang_j = jacobian[:3], jacobian[3:]
    ang_rel = mm(orientation_ref.T, ang_j)  # omega in the reference frame, per joint
    e_lu = lu_factor(e)
    rate_j = jax.vmap(lambda c: lu_solve(e_lu, c), in_axes=1, out_axes=1)(ang_rel)
    jac_a = jnp.concatenate([lin_j, rate_j])
    velocity = mv(jac_a, qd)
    rpy_dot = velocity[3:]
    e_dot = jax.jvp(rpy_rate_matrix, (rpy,), (rpy_dot,))[1]
    alpha_rel = mtv(orientation_ref, jdot_qd[3:])
    rpy_acc = lu_solve(e_lu, alpha_rel - mv(e_dot, rpy_dot))
    return TaskState(
        pose=pose,
        velocity=velocity,
        jacobian=jac_a,
        jdot_qd=jnp.concatenate([jdot_qd[:3], rpy_acc]),
        mass=mass,
        bias=bias,
        qd=qd,
        q=q,
    )


def task_state(robot, q: jax.Array, qd: jax.Array, orientation_ref: jax.Array) -> TaskState:
    """:class:`TaskState` of a robot model at ``(q, qd)``: any object with
    ``dynamics(q, qd)`` returning the geometric quantities
    (:class:`~fccbf_jax.robots.dh.SerialArm`, :class:`~fccbf_jax.robots.tree.KinematicTree`)."""
    dyn = robot.dynamics(q, qd)
    return task_state_from_geometric(
        dyn.tool_pose, dyn.jacobian, dyn.jdot_qd, dyn.mass, dyn.bias, qd, orientation_ref, q
    )


def analytic_jacobian(robot, q: jax.Array, orientation_ref: jax.Array) -> jax.Array:
    """``(6, n)`` Jacobian of :func:`pose_coordinates` with respect to ``q``."""
    return task_state(robot, q, jnp.zeros_like(q), orientation_ref).jacobian


def analytic_jdot_qd(
    robot, q: jax.Array, qd: jax.Array, orientation_ref: jax.Array
) -> jax.Array:
    """``Jdot_a(q, qd) qd`` for the pose coordinates, shape ``(6,)``."""
    return task_state(robot, q, qd, orientation_ref).jdot_qd
