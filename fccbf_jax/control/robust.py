"""The robust FCCBF: a force limit that does not rest on an exact stiffness.

The paper's barrier ``h = F_max - K_model s`` is a *position* barrier: the
limit holds only if ``K_model`` and the surface position are true. This one
is written on the *force* the controller can know (measured, or the NDOB
estimate plus a bound on its lag) and on a stated interval
``K in [K_lo, K_hi]`` and surface offset ``|e| <= delta``
(:class:`~fccbf_jax.control.belief.EnvironmentBelief`). The derivation, its
assumptions and what happens when they fail are in ``docs/robust_barrier.md``.
In short, with ``s_hat = n . (p - p_e)`` the believed penetration,
``v = s_hat_dot`` and ``lambda >= r > 0`` the two roots of the same
``s^2 + b s + a`` as the paper's barrier:

* ``F_ub = F_used + force_margin (+ lag bound E, observer only)``: an upper
  bound of the true normal force; ``h = F_max - F_ub``.
* ``K_bar = clip(p_max F_ub / (s_hat - delta), K_lo, K_hi)`` where
  ``s_hat > delta`` (else ``K_hi``): an upper bound of the local stiffness,
  since the true penetration is at least ``s_hat - delta``.
* A speed limit towards the surface, ``v <= v_cap = lambda h / K_bar +
  r d+``, with ``d = -(s_hat + delta)`` the distance to the earliest possible
  surface. In contact (``d <= 0``) and pressing (``v > 0``) it gives
  ``h' = -K v >= -(K / K_bar) lambda h >= -lambda h`` on any surface of the
  interval, so ``h >= 0`` (``F <= F_max``) is forward invariant; before
  contact it brakes the approach so that the first touch, anywhere within
  ``delta``, comes at most at ``lambda (F_max - margin) / K_hi``.
* The speed limit is kept by a first-order barrier of rate ``r`` with the
  worst case of ``v_cap``'s rate: ``s_ddot <= r (v_cap - v) - r v [d > 0]
  - lambda v+ [d <= 0]``. With ``K_bar = K`` the force then obeys
  ``h'' + (lambda + r) h' + lambda r h >= 0``: the paper's poles.

It is one upper bound on the normal acceleration ``s_ddot``, so the
closed-form projection of :mod:`fccbf_jax.control.fccbf` stays exact.

The NDOB's estimate lags the true force. Along the normal the estimation
error ``e = F - F_hat`` obeys ``e' ~ F' - L e`` with ``L`` the observer's
bandwidth for a normal force (``n^T J^-T Lambda M^-1 J_v^T n``), and in
contact ``F' <= K_hi v+``. Two lag bounds are integrated exactly over each
sample (with the velocity at its end, before the constraint is formed, so a
first touch is covered at once): ``E1' = K_hi v+ [d <= 0] - L E1``, so
``e <= E1``, and ``E2' = K1 v+ [d <= 0] - L E2`` with ``K1`` the stiffness
bound computed from ``F_hat + E1`` (a valid bound, since ``e <= E1``), so
``e <= E2 <= E1``; the barrier uses ``E2``. (Growing a bound with the
``K_bar`` computed from itself would underestimate the lag at first touch;
``E1`` alone is 20x too large on a 100 N/m surface when ``K_hi = 2000``.)
"""

from __future__ import annotations

import jax.numpy as jnp

from ..linalg import dot, mtv, mv
from .belief import EnvironmentBelief
from .fccbf import BarrierParams, HalfSpace, normal_acceleration_halfspace
from .task import TaskState

__all__ = ["fast_root", "stiffness_bound", "robust_constraint", "lag_bound_update", "lag_bounds_update",
           "observer_normal_force", "default_force_margin"]


def fast_root(a, b):
    """The larger root ``lambda_f`` of ``l^2 - b l + a`` (``s^2 + b s + a`` has
    roots ``-lambda_f`` and ``-a / lambda_f``); NaN-safe at ``b^2 = 4a``."""
    disc = jnp.maximum(b * b - 4.0 * a, 0.0)
    safe = jnp.where(disc > 0, disc, 1.0)
    return 0.5 * (b + jnp.where(disc > 0, jnp.sqrt(safe), 0.0))


def stiffness_bound(belief: EnvironmentBelief, force_ub, depth):
    """``K_bar``: upper bound of the local stiffness from the force bound and
    the smallest possible true penetration ``depth - delta`` (m)."""
    k_lo, k_hi = belief.stiffness_low, belief.stiffness_high
    den = depth - belief.surface_offset
    pos = den > 0
    secant = belief.law_exponent * jnp.maximum(force_ub, 0.0) / jnp.where(pos, den, 1.0)
    return jnp.where(pos, jnp.clip(secant, k_lo, k_hi), k_hi)


def robust_constraint(
    bp: BarrierParams,
    belief: EnvironmentBelief,
    ts: TaskState,
    force_normal,
    lag_bound,
    tau_ext,
    mass_solve,
) -> tuple[HalfSpace, jnp.ndarray]:
    """The robust half-space of admissible torques, and ``K_bar`` (N/m).

    ``force_normal``: the normal force the controller uses (sensor or NDOB,
    N); ``lag_bound``: the observer's lag bound ``E`` (0 for a sensor).
    """
    n = belief.normal
    depth = dot(n, ts.pose[:3] - belief.origin)
    v = dot(n, ts.velocity[:3])
    force_ub = force_normal + bp.force_margin + lag_bound
    h = bp.force_max - force_ub
    k_bar = stiffness_bound(belief, force_ub, depth)
    lam = fast_root(bp.a, bp.b)
    rate = bp.a / lam  # the slow root
    dist = -(depth + belief.surface_offset)  # to the earliest possible surface
    approaching = dist > 0
    v_cap = lam * h / k_bar + rate * jnp.maximum(dist, 0.0)
    v_cap_rate = jnp.where(approaching, rate * v, lam * jnp.maximum(v, 0.0))  # worst case of -d v_cap / dt
    beta = rate * (v_cap - v) - v_cap_rate
    g, offset = normal_acceleration_halfspace(n, ts, tau_ext, mass_solve, beta)
    return HalfSpace(normal=g, offset=offset, h=h, h_dot=-k_bar * v), k_bar


def lag_bound_update(lag_bound, bandwidth, k_high, v, depth, surface_offset, dt):
    """One exact sample of ``E' = K_hi v+ [d <= 0] - L E`` (``d = -(depth + delta)``)."""
    rate = jnp.where(depth + surface_offset >= 0, k_high * jnp.maximum(v, 0.0), 0.0)
    decay = jnp.exp(-bandwidth * dt)
    gain = jnp.where(bandwidth > 0, (1.0 - decay) / jnp.where(bandwidth > 0, bandwidth, 1.0), dt)
    return decay * lag_bound + gain * rate


def lag_bounds_update(bp: BarrierParams, belief: EnvironmentBelief, lag, bandwidth, force_normal, v, depth, dt):
    """``(E1, E2)`` one sample on (module docstring): ``E1`` grown with ``K_hi``,
    ``E2`` with the stiffness bound that ``F_hat + E1`` gives."""
    e1 = lag_bound_update(lag[0], bandwidth, belief.stiffness_high, v, depth, belief.surface_offset, dt)
    k1 = stiffness_bound(belief, force_normal + bp.force_margin + e1, depth)
    e2 = lag_bound_update(lag[1], bandwidth, k1, v, depth, belief.surface_offset, dt)
    return jnp.stack([e1, jnp.minimum(e2, e1)])


def observer_normal_force(bp: BarrierParams, belief: EnvironmentBelief, ts: TaskState, tau_ext, plain, lag, gain,
                          jacobian_solve, jacobian_solve_t, mass_solve, dt):
    """The NDOB's normal-force estimate and its lag bounds ``(E1, E2)`` for this sample.

    The estimate is ``x^T tau_e_hat / (n^T J_v x)`` with ``x = J^-1 [n; 0]``
    (``jacobian_solve``, damped or not): equal to ``n . J^-T tau_e_hat`` where
    ``J^-1`` is exact, and free of the damped inverse's bias near a
    singularity for a normal (frictionless) contact force. The bounds are
    updated over the sample that ends now, so a first touch is covered at
    once. ``plain``: ``n . J^-T tau_e_hat``, used where ``J`` cannot move
    along ``n``. ``gain``: the observer's ``Lambda`` diagonal.
    """
    n = belief.normal
    zeros3 = jnp.zeros(3, ts.pose.dtype)
    x = jacobian_solve(jnp.concatenate([n, zeros3]))
    normal_gain = dot(n, mv(ts.jacobian, x)[:3])
    ok = normal_gain > 0.5
    force_normal = jnp.where(ok, dot(x, tau_ext) / jnp.where(ok, normal_gain, 1.0), plain)
    # the observer's bandwidth for a normal force: n^T J^-T Lambda M^-1 J_v^T n
    bandwidth = dot(n, jacobian_solve_t(gain * mass_solve(mtv(ts.jacobian[:3], n)))[:3])
    depth = dot(n, ts.pose[:3] - belief.origin)
    lag = lag_bounds_update(bp, belief, lag, bandwidth, force_normal, dot(n, ts.velocity[:3]), depth, dt)
    return force_normal, lag


def default_force_margin(force_source: str, noise_std: float, bias: float) -> float:
    """The commands' default ``force_margin`` (N): ``0.5 noise_std + bias`` for
    a force sensor (the barrier low-passes white noise: at 1 kHz with poles of
    tens of 1/s the force moves by about a tenth of the noise std; measured in
    ``docs/robust_barrier.md``), 0 for the NDOB (it does not read the sensor)."""
    return 0.5 * float(noise_std) + float(bias) if force_source == "sensor" else 0.0
