"""The contact environment of eq. (8): a frictionless, unilateral spring.

The compliance frame is given by a rotation ``R`` (columns: compliance axes in
the base frame) and a rest position ``p_e`` on the surface. Compliance
coordinates are ``zeta_c = R^T (p - p_e)``. Following the project's reading of
the paper (see ``docs/conventions.md``), the third compliance axis points
*into* the surface, so its coordinate is the penetration. Each axis with
positive stiffness is a unilateral spring, literally as in eq. (8)::

    F_c[i] = K[i] * max(zeta_c[i], 0)

and the returned force is ``F = R F_c`` in the base frame: the force the robot
applies on the environment (the environment pushes back with ``-F``). The
paper's plane has stiffness only along the normal, the default here.

Contact laws (:data:`CONTACT_LAWS`, all one formula with traced numbers, so
a batch may mix them): with ``x = max(zeta_c, 0)`` and its rate ``x_dot``::

    F_c = K x^p (1 + 1.5 alpha x_dot),   clipped at 0 (no adhesion)

``p = 1, alpha = 0``: the paper's linear spring (default); ``p = 1.5,
alpha = 0``: Hertz; ``p = 1.5, alpha > 0``: Hunt-Crossley (nonlinear damping
``1.5 alpha K x^p x_dot``, zero at first touch, so no force jump at impact).
``K`` is in N/m^p; :func:`equivalent_stiffness_law` picks ``K`` so that the
force at a reference force equals a linear spring's. The controllers keep
their linear model whatever the plant's law.

For gradients, ``smoothing > 0`` (metres) replaces ``max(x, 0)`` by
``s * softplus(x / s)``, which is smooth, never below the exact force, within
``s * log 2`` of it, and equal to it as ``s -> 0``. ``smoothing = 0`` is exact.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .linalg import dot, mtv, mv
from .struct import Struct

__all__ = [
    "PlaneContact",
    "horizontal_plane",
    "compliance_coordinates",
    "penetration",
    "contact_force",
    "normal_force",
    "soft_relu",
    "CONTACT_LAWS",
    "contact_law",
]

#: ``name -> (exponent p, Hunt-Crossley alpha in s/m)`` of the shipped laws.
CONTACT_LAWS = {"spring": (1.0, 0.0), "hertz": (1.5, 0.0), "hunt-crossley": (1.5, 0.2)}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlaneContact(Struct):
    """A plane of any orientation with diagonal stiffness (eq. 8).

    ``rotation``: ``(3, 3)``, third column = unit normal pointing into the
    surface. ``origin``: ``(3,)`` rest position ``p_e``. ``stiffness``:
    ``(3,)`` N/m^p along the compliance axes. ``smoothing``: scalar, m (0 =
    exact ``max``). ``exponent`` (``p``, >= 1) and ``damping`` (Hunt-Crossley
    ``alpha``, s/m, >= 0): the contact law (module docstring); the defaults
    are the paper's linear spring.
    """

    rotation: jax.Array
    origin: jax.Array
    stiffness: jax.Array
    smoothing: jax.Array
    exponent: jax.Array = 1.0
    damping: jax.Array = 0.0

    @property
    def normal(self) -> jax.Array:
        """Unit contact axis (into the surface), base frame."""
        return self.rotation[:, 2]

    @property
    def normal_stiffness(self) -> jax.Array:
        return self.stiffness[2]



def horizontal_plane(height, stiffness, xy=(0.0, 0.0), *, smoothing=0.0, dtype=None) -> PlaneContact:
    """A horizontal surface at ``z = height``, approached from above.

    The contact axis is ``n = -z`` (the paper's ``R = I`` with the force
    measured positive into the surface). ``stiffness`` is the normal stiffness
    in N/m.
    """
    dtype = dtype or jnp.result_type(float)
    rot = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x: z_c = -z
    k = jnp.asarray(stiffness, dtype)
    return PlaneContact(
        rotation=jnp.asarray(rot, dtype),
        origin=jnp.asarray([xy[0], xy[1], height], dtype),
        stiffness=jnp.stack([jnp.zeros_like(k), jnp.zeros_like(k), k]),
        smoothing=jnp.asarray(smoothing, dtype),
        exponent=jnp.asarray(1.0, dtype),
        damping=jnp.asarray(0.0, dtype),
    )


def soft_relu(x: jax.Array, smoothing: jax.Array) -> jax.Array:
    """``max(x, 0)`` for ``smoothing == 0``, else ``s softplus(x / s)``.

    NaN-safe in value and gradient at ``smoothing == 0``.
    """
    x = jnp.asarray(x)
    s = jnp.asarray(smoothing, x.dtype)
    positive = s > 0
    s_safe = jnp.where(positive, s, jnp.ones_like(s))
    smooth = s_safe * jax.nn.softplus(x / s_safe)
    return jnp.where(positive, smooth, jnp.maximum(x, 0))


def compliance_coordinates(env: PlaneContact, position: jax.Array) -> jax.Array:
    """``zeta_c - zeta_c,e = R^T (p - p_e)``; component 2 is the penetration."""
    return mtv(env.rotation, position - env.origin)


def penetration(env: PlaneContact, position: jax.Array) -> jax.Array:
    """Signed depth along the contact axis (m); negative above the surface."""
    return dot(env.normal, position - env.origin)


def _power(x, p):
    """``x^p`` for ``x >= 0``, with finite gradients in ``x`` and ``p`` at ``x = 0``
    (and exactly ``x`` for ``p = 1``: the linear spring is not changed by rounding)."""
    pos = x > 0
    safe = jnp.where(pos, x, jnp.ones_like(x))
    return jnp.where(p == 1.0, x, jnp.where(pos, safe ** p, jnp.zeros_like(x)))


def contact_force(env: PlaneContact, position: jax.Array, velocity: jax.Array | None = None) -> jax.Array:
    """``(3,)`` force the robot applies on the environment, base frame.

    ``velocity`` (tool linear velocity, base frame) is needed only by the
    Hunt-Crossley damping; without it the damping term is left out.
    """
    zc = compliance_coordinates(env, position)
    x = soft_relu(zc, env.smoothing)
    p = jnp.asarray(env.exponent, x.dtype)
    fc = env.stiffness * _power(x, p)
    if velocity is not None:
        rate = mtv(env.rotation, velocity)
        fc = jnp.maximum(fc * (1.0 + 1.5 * jnp.asarray(env.damping, x.dtype) * rate), 0.0)
    return mv(env.rotation, fc)


def contact_law(env: PlaneContact, law: str, equivalent_stiffness=None, force_reference=None) -> PlaneContact:
    """``env`` with one of :data:`CONTACT_LAWS`.

    With ``equivalent_stiffness`` (N/m) and ``force_reference`` (N), the normal
    stiffness ``K`` (N/m^p) is chosen so that the static force equals
    ``force_reference`` at the depth where a linear spring of
    ``equivalent_stiffness`` gives it: ``K = F_ref^(1-p) K_eq^p`` (the local
    stiffness there is then ``p K_eq``). Otherwise the stiffness is kept.
    """
    if law not in CONTACT_LAWS:
        from .validation import ValidationError

        raise ValidationError(f"contact law: accepted values are {tuple(CONTACT_LAWS)}, got {law!r}")
    p, alpha = CONTACT_LAWS[law]
    dtype = env.stiffness.dtype
    stiffness = env.stiffness
    if equivalent_stiffness is not None:
        k_eq = jnp.asarray(equivalent_stiffness, dtype)
        k = k_eq if p == 1.0 else jnp.asarray(force_reference, dtype) ** (1.0 - p) * k_eq ** p
        stiffness = stiffness.at[2].set(k)
    return env.replace(stiffness=stiffness, exponent=jnp.asarray(p, dtype), damping=jnp.asarray(alpha, dtype))


def normal_force(env: PlaneContact, force: jax.Array) -> jax.Array:
    """Component of a base-frame force along the contact axis (N)."""
    return dot(env.normal, force)
