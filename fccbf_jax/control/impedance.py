"""The Cartesian impedance law, eqs. (9)-(10): the nominal controller.

Eq. (10) written out is ``gamma_d = M_zeta zeta_dd_cmd + C_zeta zeta_dot +
G_zeta + J^T F_e`` with the commanded acceleration of the target impedance (9)::

    zeta_dd_cmd = zeta_dd_ref + M_d^{-1} (F_d - F_e - D_d (zeta_dot - zeta_dot_ref)
                                          - K_d (zeta - zeta_ref))

For a redundant arm (``n > 6``) ``J^{-1}`` is the dynamically consistent
inverse ``Jbar = M^-1 J^T Lambda``, ``Lambda = (J M^-1 J^T)^-1``, so that
``M Jbar = J^T Lambda``: the law is then the operational-space impedance law,
with a posture torque in the null space (:func:`nullspace_torque`).

Since ``M_zeta = M J^{-1}`` and ``C_zeta zeta_dot = C qd - M J^{-1} Jdot qd``,
this is ``gamma_d = M J^{-1} (zeta_dd_cmd - Jdot qd) + C qd + G + J^T F_e``,
which is how it is evaluated here (one solve with ``J``, no inverse).
``F_e`` is the force the robot applies on the environment (measured, or
estimated by the observer), in pose coordinates: ``[f; 0]`` for a pure force.
"""

from __future__ import annotations

import dataclasses

import jax

from ..linalg import dot, mtv, mv, solve
from ..struct import Struct
from .task import TaskState

__all__ = ["ImpedanceGains", "NullSpaceGains", "Reference", "impedance_acceleration", "impedance_torque",
           "nullspace_torque", "desired_normal_force"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ImpedanceGains(Struct):
    """Diagonals of ``M_d``, ``D_d``, ``K_d``, each ``(6,)`` (all positive)."""

    mass: jax.Array
    damping: jax.Array
    stiffness: jax.Array



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NullSpaceGains(Struct):
    """Posture control in the null space of a redundant arm (``n > 6`` joints).

    ``stiffness`` (N m/rad), ``damping`` (N m s/rad), ``posture`` (rad), each
    ``(n,)``: the joint-space torque ``tau_0 = -K_n (q - q_posture) - D_n qd``
    enters through ``N^T = I - J^T Lambda J M^-1``, which leaves the task
    acceleration, and so the impedance and the barrier, unchanged.
    """

    stiffness: jax.Array
    damping: jax.Array
    posture: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference(Struct):
    """Reference motion and desired force, in pose coordinates ``zeta``.

    ``orientation_frame`` is ``R_ref`` of :mod:`fccbf_jax.control.task`: the
    orientation coordinates are measured relative to it.
    ``force`` is ``F_d`` (``(6,)``, force the robot should apply, base frame).
    """

    pose: jax.Array
    velocity: jax.Array
    acceleration: jax.Array
    force: jax.Array
    orientation_frame: jax.Array

    def at(self, t) -> "Reference":
        """The reference ``t`` seconds after its start, moving with its velocity and acceleration
        (position only; the orientation is held): ``p + v t + a t^2 / 2``, ``v + a t``. A reference at rest
        (the paper's) is itself at every ``t``; the closed loop follows :meth:`at` of its sample time."""
        pos = self.pose[:3] + self.velocity[:3] * t + 0.5 * self.acceleration[:3] * t * t
        vel = self.velocity[:3] + self.acceleration[:3] * t
        return self.replace(pose=self.pose.at[:3].set(pos), velocity=self.velocity.at[:3].set(vel))



def desired_normal_force(ref: Reference, normal: jax.Array) -> jax.Array:
    """``F_d`` along the contact axis ``normal`` (into the surface), N: ``n . F_d[:3]``.

    The one definition the scenarios, batches and costs use (any plane, not
    only a horizontal one)."""
    return dot(normal, ref.force[:3])


def impedance_acceleration(
    gains: ImpedanceGains, ref: Reference, ts: TaskState, f_ext: jax.Array
) -> jax.Array:
    """Commanded task acceleration of the target impedance (9), ``(6,)``."""
    err = ts.pose - ref.pose
    err_dot = ts.velocity - ref.velocity
    spring = ref.force - f_ext - gains.damping * err_dot - gains.stiffness * err
    return ref.acceleration + spring / gains.mass


def impedance_torque(
    gains: ImpedanceGains,
    ref: Reference,
    ts: TaskState,
    f_ext: jax.Array,
    tau_ext: jax.Array,
    jacobian_solve=None,
) -> jax.Array:
    """Nominal joint torque ``gamma_d`` of eq. (10), ``(n,)``.

    ``tau_ext = J^T F_e`` (passed in so that an observer's joint-space estimate
    is used as it is). ``jacobian_solve(v)`` returns ``J^{-1} v``; by default a
    pivoted solve with ``ts.jacobian``.
    """
    if jacobian_solve is None:
        jacobian_solve = lambda v: solve(ts.jacobian, v)  # noqa: E731
    acc = impedance_acceleration(gains, ref, ts, f_ext)
    qdd = jacobian_solve(acc - ts.jdot_qd)
    return mv(ts.mass, qdd) + ts.bias + tau_ext


def nullspace_torque(gains: NullSpaceGains, ts: TaskState, jacobian_solve_t) -> jax.Array:
    """``N^T tau_0 = tau_0 - J^T Jbar^T tau_0`` (``(n,)``), the posture torque projected into the null space.

    ``jacobian_solve_t(tau) = Jbar^T tau = Lambda J M^-1 tau`` (the dynamically
    consistent inverse's transpose), so ``J M^-1 N^T tau_0 = 0``: the task
    acceleration does not see this torque. ``ts.q`` is needed.
    """
    tau0 = -gains.stiffness * (ts.q - gains.posture) - gains.damping * ts.qd
    return tau0 - mtv(ts.jacobian, jacobian_solve_t(tau0))
