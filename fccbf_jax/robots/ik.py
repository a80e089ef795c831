"""Inverse kinematics of the tool frame (damped Newton), for start poses.

Any robot model with ``forward_kinematics(q)`` and ``jacobian(q)``
(:class:`~fccbf_jax.robots.dh.SerialArm`, :class:`~fccbf_jax.robots.tree.KinematicTree`).
For a redundant arm the extra freedom is used to stay near the seed.
"""

from __future__ import annotations

import jax
import numpy as np

from ..validation import ValidationError

__all__ = ["inverse_kinematics", "rotation_error"]


@jax.jit
def _pose_and_jacobian(robot, q):
    return robot.forward_kinematics(q), robot.jacobian(q)


def rotation_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, base frame) that turns ``r`` into ``r_target``."""
    e = r_target @ r.T
    v = 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    s = np.linalg.norm(v)
    # atan2 of sin and cos resolves every angle to the dtype's precision (arccos of a cos near 1 does
    # not: in float32 it cannot tell angles below about 3.5e-4 rad from zero)
    angle = np.arctan2(s, (np.trace(e) - 1.0) / 2.0)
    if angle < 1e-6:
        return v
    if np.pi - angle < 1e-6:  # half turn: axis from the symmetric part
        w, vecs = np.linalg.eigh((e + e.T) / 2)
        return angle * vecs[:, np.argmax(w)]
    return angle * v / s


def inverse_kinematics(robot, position, rotation, q_seed, *, tol: float = 1e-10, max_iter: int = 300,
                       damping: float = 1e-4) -> np.ndarray:
    """Joint position whose tool frame is at ``position`` ``(3,)`` with ``rotation`` ``(3, 3)``.

    Damped least-squares Newton steps from ``q_seed``, clipped to the joint
    limits; redundant joints are pulled towards the seed in the null space.
    Raises :class:`~fccbf_jax.validation.ValidationError` when no solution
    within the limits is found (the target is out of reach from this seed).
    """
    q = np.asarray(q_seed, float).copy()
    if q.shape != (robot.n_joints,):
        raise ValidationError(f"inverse kinematics: the seed has {q.size} joints, {robot.name} has {robot.n_joints}")
    seed = q.copy()
    lo, hi = np.asarray(robot.q_min, float), np.asarray(robot.q_max, float)
    position, rotation = np.asarray(position, float), np.asarray(rotation, float)
    err = np.inf
    for _ in range(max_iter):
        t, jac = (np.asarray(x) for x in _pose_and_jacobian(robot, q))
        # the residual the arithmetic can resolve: JAX computes in float32 without x64
        tol = max(tol, 50.0 * float(np.finfo(t.dtype).eps))
        t, jac = t.astype(float), jac.astype(float)
        e = np.concatenate([position - t[:3, 3], rotation_error(rotation, t[:3, :3])])
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        jjt = jac @ jac.T + damping**2 * np.eye(6)
        step = jac.T @ np.linalg.solve(jjt, e)
        if jac.shape[1] > 6:
            pinv = jac.T @ np.linalg.inv(jac @ jac.T)
            step = step + (np.eye(jac.shape[1]) - pinv @ jac) @ (0.5 * (seed - q))
        q = np.clip(q + step, lo, hi)
    if not err < max(tol, 1e-8):   # tol: at least 50 eps of the arithmetic's dtype
        raise ValidationError(f"inverse kinematics: no joint position within the limits puts {robot.name}'s tool at "
                              f"{position.tolist()} from this seed (residual {err:.3g}); choose another target or seed")
    return q
