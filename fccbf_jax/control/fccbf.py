"""The force-constrained control barrier function (12)-(15) and the QP (16).

Barrier. With the controller's *model* of the environment (stiffness ``K``,
contact axis ``n`` into the surface, rest position ``p_e``) and the
penetration ``s = n . (p - p_e)``::

    h     = F_max - K s            (N; affine in s, used on both sides of the
                                     surface, so it also brakes the approach)
    h_dot = -K s_dot,   h_ddot = -K s_ddot

The FCCBF condition (15) is ``h_ddot + b h_dot + a h >= 0``: ``a`` multiplies
``h`` and ``b`` multiplies ``h_dot``, so the characteristic polynomial is
``s^2 + b s + a`` (the paper's text swaps the two; see docs/conventions.md).
Its roots must be real and negative: ``a > 0``, ``b > 0``, ``b^2 >= 4 a``.

With ``qdd = M^{-1} (tau - C qd - G - tau_ext)`` and
``s_ddot = n^T (J_v qdd + Jdot_v qd)``, dividing (15) by ``K > 0`` gives one
half-space in torque, in acceleration units (m/s^2)::

    g^T tau <= beta,   g = M^{-1} J_v^T n,
    beta = a (F_max / K - s) - b s_dot - n^T Jdot_v qd + g^T (C qd + G + tau_ext)

QP (16). ``min 1/2 ||tau - tau_d||_W^2  s.t.  g^T tau <= beta`` has the closed
form ``tau = tau_d - W^{-1} g * max(0, g^T tau_d - beta) / (g^T W^{-1} g)``.
Two metrics are offered (:data:`METRICS`):

* ``"torque"``: ``W = I``, the paper's literal Euclidean norm on joint torque.
  ``W^{-1} g = g``; the correction also accelerates the tool tangentially and
  in orientation.
* ``"task"`` (default): ``W = M^{-1} J_a^T J_a M^{-1}``, the Euclidean norm of
  the change in commanded task acceleration. ``W^{-1} g = M J_a^{-1} [n; 0]``:
  only the acceleration along the contact normal changes (dynamically
  consistent).

``smoothing > 0`` (m/s^2) replaces ``max(0, r)`` by ``s softplus(r / s)``,
which is smooth (gradients flow while the constraint is inactive), always
satisfies the constraint (``softplus >= max``) and recovers the exact
projection as ``s -> 0``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..environment import PlaneContact, soft_relu
from ..linalg import dot, mm, mtv, mv
from ..struct import Struct
from ..validation import ValidationError
from .task import TaskState

__all__ = [
    "BarrierParams",
    "HalfSpace",
    "METRICS",
    "fccbf_constraint",
    "projection_direction",
    "filter_metric",
    "NULL_SPACE_WEIGHT",
    "project_halfspace",
    "cbf_coefficients_from_poles",
    "cbf_poles",
]

METRICS = ("task", "torque")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BarrierParams(Struct):
    """FCCBF coefficients: ``a`` (1/s^2), ``b`` (1/s), ``force_max`` (N),
    ``smoothing`` (m/s^2, 0 = exact projection).

    ``force_margin`` (N, >= 0) is used by the robust barrier only
    (:mod:`fccbf_jax.control.robust`): it is added to the force the controller uses,
    to cover sensor noise and bias (e.g. 3 sigma + |bias|).

    ``contact_force`` (N, >= 0; robust barrier only): the force reading above
    which contact is certain, a bound on the error of one sample of the force
    used (about 5 sigma of a sensor's noise plus its bias). 0 (the default)
    means ``10 force_margin`` within ``[0.02, 0.25] force_max``. Once the reading exceeds
    it, the barrier takes its geometry from the measurement, not from the
    believed plane (``docs/robust_barrier.md``).
    """

    a: jax.Array
    b: jax.Array
    force_max: jax.Array
    smoothing: jax.Array
    force_margin: jax.Array = 0.0
    contact_force: jax.Array = 0.0



class HalfSpace(NamedTuple):
    """``normal @ tau <= offset``, with the barrier's value and rate (N, N/s)."""

    normal: jax.Array
    offset: jax.Array
    h: jax.Array
    h_dot: jax.Array


def cbf_coefficients_from_poles(lambda_1, lambda_2):
    """``(a, b)`` whose polynomial ``s^2 + b s + a`` has roots ``-lambda_1, -lambda_2``."""
    return lambda_1 * lambda_2, lambda_1 + lambda_2


def cbf_poles(a, b):
    """Roots ``(r1, r2)`` of ``s^2 + b s + a`` (complex if ``b^2 < 4a``)."""
    disc = jnp.sqrt(jnp.asarray(b * b - 4 * a, dtype=complex))
    return (-b - disc) / 2, (-b + disc) / 2


def normal_acceleration_halfspace(n, ts: TaskState, tau_ext, mass_solve, acc_max) -> tuple:
    """``s_ddot <= acc_max`` as ``(g, offset)`` with ``g^T tau <= offset``.

    ``s_ddot = n^T (J_v qdd + Jdot_v qd)``, ``qdd = M^-1 (tau - C qd - G - tau_ext)``.
    """
    g = mass_solve(mtv(ts.jacobian[:3], n))
    return g, acc_max - dot(n, ts.jdot_qd[:3]) + dot(g, ts.bias + tau_ext)


def fccbf_constraint(
    bp: BarrierParams,
    model: PlaneContact,
    ts: TaskState,
    tau_ext: jax.Array,
    mass_solve,
) -> HalfSpace:
    """The paper's half-space of admissible torques at this state (eq. 15 / 16).

    ``model`` is the believed plane with its stiffness ``K`` (the barrier is
    exact only when both are true). ``tau_ext`` is the joint torque of the
    contact force (measured via ``J^T F_e`` or estimated by the observer);
    ``mass_solve(v)`` is ``M^{-1} v``.
    """
    n = model.normal
    k = model.normal_stiffness
    s = dot(n, ts.pose[:3] - model.origin)
    s_dot = dot(n, ts.velocity[:3])
    g, offset = normal_acceleration_halfspace(n, ts, tau_ext, mass_solve, bp.a * (bp.force_max / k - s) - bp.b * s_dot)
    return HalfSpace(normal=g, offset=offset, h=bp.force_max - k * s, h_dot=-k * s_dot)


def projection_direction(metric: str, ts: TaskState, model, g: jax.Array, jacobian_solve):
    """``W^{-1} g`` for the chosen metric (see module docstring); ``model``: the believed plane, or the
    contact normal itself ``(3,)`` (the robust barrier's, which may come from the force reading)."""
    if metric == "torque":
        return g
    if metric == "task":
        normal = model.normal if isinstance(model, PlaneContact) else model
        dir_task = jnp.concatenate([normal, jnp.zeros(3, g.dtype)])
        return mv(ts.mass, jacobian_solve(dir_task))
    raise ValidationError(f"metric must be one of {METRICS}, got {metric!r}")


#: the null-space weight of the QP's ``"task"`` metric, relative to its trace ratio (:func:`filter_metric`)
NULL_SPACE_WEIGHT = 1e-3


def filter_metric(metric: str, ts: TaskState, mass_solve) -> jax.Array:
    """The QP's metric ``W`` ``(n, n)`` as a matrix, for the filter with more rows than the half-space
    (:func:`fccbf_jax.control.qp.project_box_halfspace`): ``I`` (``"torque"``), or (``"task"``)
    ``M^-1 J^T J M^-1 + eps M^-1`` with ``eps = NULL_SPACE_WEIGHT tr(M^-1 J^T J M^-1) / tr(M^-1)``: the
    change in task acceleration, made positive definite by a small dynamically consistent term (a
    redundant arm's null space, or a singular ``J``). Its projection on the half-space alone tends to
    :func:`projection_direction`'s as ``eps -> 0``; at ``NULL_SPACE_WEIGHT = 1e-3`` it is within about
    1e-3 (relative) of it away from singularities, where the QP takes over from the closed form. A smaller
    weight (it was ``sqrt(machine eps)`` before 2026-12-25) left the metric's condition number at about 5e8 on
    the 7-joint Panda, where two correct implementations of the QP's search (the generated C step and
    XLA's) took different paths on rounding; at 1e-3 it is about 2e5 (docs/real_loop.md)."""
    n = ts.jacobian.shape[-1]
    dtype = ts.jacobian.dtype
    eye = jnp.eye(n, dtype=dtype)
    if metric == "torque":
        return eye
    if metric != "task":
        raise ValidationError(f"metric must be one of {METRICS}, got {metric!r}")
    minv_jt = jax.vmap(mass_solve, in_axes=1, out_axes=1)(ts.jacobian.T)     # (n, 6)
    minv = jax.vmap(mass_solve, in_axes=1, out_axes=1)(eye)
    minv = 0.5 * (minv + minv.T)
    w = mm(minv_jt, minv_jt.T)
    eps = NULL_SPACE_WEIGHT * jnp.trace(w) / jnp.trace(minv)
    return w + eps * minv


def project_halfspace(u_d, normal, offset, direction, smoothing=0.0):
    """Closed-form solution of ``min ||u - u_d||_W^2 s.t. normal @ u <= offset``.

    ``direction`` is ``W^{-1} normal``. Returns ``(u, violation)`` where
    ``violation = normal @ u_d - offset`` (> 0: the nominal input was cut).
    """
    violation = dot(normal, u_d) - offset
    step = soft_relu(violation, smoothing) / dot(normal, direction)
    return u_d - step * direction, violation
