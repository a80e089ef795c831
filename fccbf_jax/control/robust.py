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

import jax
import jax.numpy as jnp

from ..linalg import dot, mtv, mv
from .belief import EnvironmentBelief
from .fccbf import BarrierParams, HalfSpace, normal_acceleration_halfspace
from .ndob import ObserverParams, observer_reconstruction
from .task import TaskState

__all__ = ["fast_root", "stiffness_bound", "robust_constraint", "lag_bound_update", "lag_bounds_update",
           "sensor_lag_size", "sensor_lag_init", "sensor_lag_update",
           "observer_normal_force", "default_force_margin", "default_contact_force", "contact_threshold", "contact_init", "contact_update",
           "CONTACT_FIELDS", "contact_normal", "push_offset", "PUSH_RATE"]

#: The entries of the controller's contact evidence (``ControllerState.contact``, ``(13,)``): whether contact
#: is established by the force reading; where it was established (the tool position, 3); the last position
#: before that where the reading did not show contact (3) and the force bound there; the largest stiffness
#: the measurements prove; whether they contradicted the belief (sticky, 0/1); the tool position of the last
#: sample (3; where the NDOB's reconstructed force of the last sample was).
CONTACT_FIELDS = ("established", "anchor_x", "anchor_y", "anchor_z", "free_x", "free_y", "free_z",
                  "free_force_ub", "stiffness_proven", "belief_violated", "last_x", "last_y", "last_z")

#: the penetration room (m) below which the robust barrier's brake is the stop within a sample
#: (:func:`robust_constraint`; 1e-12 m: far below any room at which the two differ)
ROOM_MIN = 1e-12


def contact_threshold(bp: BarrierParams):
    """The force reading (N) above which contact is certain: ``bp.contact_force``, or where that is 0,
    ``10 force_margin`` within ``[0.02, 0.25] force_max`` (5 sigma of a sensor whose margin is the commands'
    0.5 sigma; 2 % of the limit for the NDOB, whose margin is 0)."""
    auto = jnp.clip(10.0 * bp.force_margin, 0.02 * bp.force_max, 0.25 * bp.force_max)
    return jax.lax.stop_gradient(jnp.where(bp.contact_force > 0, bp.contact_force, auto))


def contact_init(dtype, position=None):
    """No contact established, nothing proven; the last sample's tool position is ``position`` ``(3,)``
    (the initial one: the NDOB's first reconstructed reading is read there; default the origin, for the
    helpers that do not use it)."""
    first = CONTACT_FIELDS.index("last_x")
    last = jnp.zeros(3, dtype) if position is None else jnp.asarray(position, dtype)
    return jnp.concatenate([jnp.zeros(first, dtype), last])     # (no scatter: the C generator's subset)


def contact_update(bp: BarrierParams, belief: EnvironmentBelief, ts: TaskState, reading, lag_bound, contact,
                   late: bool = False, normal=None):
    """This sample's contact evidence (``docs/robust_barrier.md``, "A force reading overrides the geometry").

    ``reading``: the normal force the controller reads (N): the sensor's, at the tool's position now, or
    with ``late`` the NDOB's reconstruction of the last sample's force, at the last sample's position.
    Contact is *established* at the first sample whose reading exceeds the threshold ``f_c``
    (:func:`contact_threshold`), which bounds one reading's error: the tool's position there is the
    *anchor*, where the true penetration is ``>= 0``; it stays established while the reading is positive
    or the tool is deeper than the anchor. From then on ``n . (p - p_anchor)`` is a lower bound of the
    true penetration that does not depend on where the believed plane is. The last position before that,
    where the reading did not show contact, is the *free point*: the secant from it,
    ``(reading - f_c - F_ub(free)) / n . (p - p_free)``, is a lower bound of the largest local stiffness
    met (the mean value theorem, the force being 0 out of contact). The belief is
    *violated* (sticky) when that proven stiffness exceeds ``K_hi``, when contact is established where no
    surface of the statement can be (``s_hat + delta < 0``), or, with a linear law (``p_max = 1``), when the
    reading is below what the softest stated surface would give at the smallest stated penetration
    (``reading + f_c < K_lo (s_hat - delta)``).

    ``normal``: the contact normal the penetrations are measured along (default the believed one; the
    robust barrier passes the one the force reading gives, :func:`contact_normal`). The geometry checks
    (``early``, ``missing``) use the believed plane.

    Returns the new evidence and the measured penetration bound ``n . (p - p_anchor)`` (m; meaningful
    where established).
    """
    f_c = contact_threshold(bp)
    n_b, now = belief.normal, ts.pose[:3]
    n = n_b if normal is None else normal
    valid, anchor, free, f_free = contact[0], contact[1:4], contact[4:7], contact[7]
    k_proven, violated, last = contact[8], contact[9], contact[10:13]
    p = last if late else now            # where the reading was
    proven = reading > f_c
    # contact stays while the reading shows force or the tool is deeper than the anchor (a flat, still
    # surface is there: a zero reading amid contact, as MuJoCo's soft contact gives every other sample,
    # is not taken for a lift-off)
    keep = (valid > 0.5) & ((reading > 0) | (dot(n, p - anchor) > 0))
    established = proven | keep
    new_anchor = proven & ~keep
    anchor = jnp.where(new_anchor, p, anchor)
    pen = dot(n, now - anchor)
    run = dot(n, p - free)
    tiny = jnp.finfo(run.dtype).eps
    ok = established & (run > tiny)
    secant = (reading - f_c - f_free) / jnp.where(ok, run, 1.0)
    k_proven = jnp.where(ok, jnp.maximum(k_proven, secant), k_proven)
    # the free point follows the reading's position until the reading shows contact
    free = jnp.where(established, free, p)
    f_free = jnp.where(established, f_free, jnp.maximum(reading, 0.0) + f_c + lag_bound)
    depth = dot(n_b, p - belief.origin)
    early = proven & (depth + belief.surface_offset < 0)
    # (a linear lower bound of the force holds for the linear law only: a Hertz contact starts with zero slope)
    missing = (~established & (belief.law_exponent <= 1.0)
               & (reading + f_c < belief.stiffness_low * (depth - belief.surface_offset)))
    stiffer = k_proven > belief.stiffness_high
    violated = jnp.where(early | missing | stiffer, 1.0, violated)
    one = jnp.ones((), p.dtype)
    new = jnp.concatenate([jnp.where(established, one, 0.0)[None], anchor, free, f_free[None], k_proven[None],
                           violated[None], now]).astype(contact.dtype)
    return new, pen      # differentiable where the evidence's values are (the anchor's position, say)


#: Where the measurements prove a stiffness above ``K_hi``, the cap of the stiffness bound is this many times
#: the proven one (times ``p_max``): at the first samples of such a contact the proof is a lower bound from a
#: contact that began somewhere within the last sample, and the truth can be several times higher; the
#: bound measured from the anchor, ``p_max F_ub / n . (p - p_anchor)``, takes over within a few samples.
PROVEN_STIFFNESS_FACTOR = 4.0

CONTACT_ESTABLISHED = CONTACT_FIELDS.index("established")
CONTACT_STIFFNESS = CONTACT_FIELDS.index("stiffness_proven")
CONTACT_VIOLATED = CONTACT_FIELDS.index("belief_violated")


def adapted_stiffness_high(belief: EnvironmentBelief, contact):
    """``K_hi`` raised to what the measurements prove: ``K_hi`` while they prove no more, else
    ``PROVEN_STIFFNESS_FACTOR p_max K_proven``."""
    proven = belief.law_exponent * contact[CONTACT_STIFFNESS]
    return jnp.where(proven > belief.stiffness_high, PROVEN_STIFFNESS_FACTOR * proven, belief.stiffness_high)


def fast_root(a, b):
    """The larger root ``lambda_f`` of ``l^2 - b l + a`` (``s^2 + b s + a`` has
    roots ``-lambda_f`` and ``-a / lambda_f``); NaN-safe at ``b^2 = 4a``."""
    disc = jnp.maximum(b * b - 4.0 * a, 0.0)
    safe = jnp.where(disc > 0, disc, 1.0)
    return 0.5 * (b + jnp.where(disc > 0, jnp.sqrt(safe), 0.0))


def stiffness_bound(belief: EnvironmentBelief, force_ub, penetration, k_high=None):
    """``K_bar``: upper bound of the local stiffness from the force bound and a lower bound of the true
    penetration (m): ``clip(p_max F_ub / penetration, K_lo, k_high)`` where it is positive, else
    ``k_high`` (default ``K_hi``; the adapted bound of :func:`robust_constraint` where given)."""
    k_lo = belief.stiffness_low
    k_hi = belief.stiffness_high if k_high is None else k_high
    pos = penetration > 0
    secant = belief.law_exponent * jnp.maximum(force_ub, 0.0) / jnp.where(pos, penetration, 1.0)
    return jnp.where(pos, jnp.clip(secant, k_lo, k_hi), k_hi)





def contact_normal(bp: BarrierParams, belief: EnvironmentBelief, force_vec, established):
    """The contact normal the robust barrier works along: the believed ``n`` until the force reading
    establishes contact, then ``f_c n + F`` normalised, ``F`` the force reading's vector and ``f_c`` the
    contact threshold (one reading's error bound): with a frictionless contact ``F`` is along the true
    normal, so a surface tilted from the believed one (a slope, a tilt) is followed as the force grows,
    and the reading's error turns the normal by at most about ``f_c / |F|`` rad."""
    n = belief.normal
    blend = contact_threshold(bp) * n + jnp.where(dot(force_vec, n) > 0, force_vec, 0.0)
    blended = blend / jnp.maximum(jnp.linalg.norm(blend), jnp.finfo(blend.dtype).tiny)
    return jnp.where(established, blended, n)


#: The share of the force headroom by which the push bound lets the push exceed the force's upper bound
#: (:func:`push_offset`): a contact that passes the push to the force at once then closes at most this share
#: of the gap to the limit a sample; the rest is left for what the motion adds and for a sample of delay.
PUSH_RATE = 0.5


def push_offset(bp: BarrierParams, ts: TaskState, n, g, force_ub, last_tau=None):
    """The push bound's offset for ``g^T tau`` (``docs/robust_barrier.md``, "The push bound").

    The push of a torque is ``P(tau) = m_eff a0_n(tau)``, ``a0_n`` the normal acceleration it gives without
    any contact force and ``m_eff = 1 / (n^T J_v M^-1 J_v^T n)``: the force a rigid contact takes from it at
    once. A contact with a rigid part (MuJoCo's soft contact is one: its force is ``d`` times the push plus
    a compliant part) passes a jump of the push to the force within the sample, which no speed limit can
    stop. With ``h = F_max - F_ub`` and ``m`` the force margin the bound is the smallest of

    * ``F_max - m``: the rigid contact at rest stays below the limit;
    * ``F_ub + PUSH_RATE max(h, 0)``: the push exceeds what the force can be now by at most half the
      headroom;
    * ``max(P(last_tau), 0) + max(h - m, 0)`` (with ``last_tau``, the torque returned last sample): the
      push grows by at most the headroom below ``F_max - m`` a sample, so a force that takes ``d`` of the
      push stays below ``F_max - m`` plus what its compliant part adds; from zero where the last torque
      pulled, so that the bound never holds the arm off the surface.

    On a contact whose force is a function of the penetration it bounds only the normal acceleration.
    ``g`` ``(n,)``: ``M^-1 J_v^T n``, the half-space's normal (:func:`robust_constraint` has it already).
    :func:`robust_constraint` applies it where the belief is proven wrong and a surface can be.
    """
    inv_m = dot(mtv(ts.jacobian[:3], n), g)        # 1 / m_eff
    h = bp.force_max - force_ub
    push_max = jnp.minimum(bp.force_max - bp.force_margin, force_ub + PUSH_RATE * jnp.maximum(h, 0.0))
    if last_tau is not None:
        # inv_m = 0 only where J^T n = 0 (singular along the normal): g = 0 there, nothing for the bound to act on
        safe_inv_m = jnp.maximum(inv_m, jnp.finfo(inv_m.dtype).tiny)
        last_push = (dot(g, last_tau - ts.bias) + dot(n, ts.jdot_qd[:3])) / safe_inv_m
        push_max = jnp.minimum(push_max, jnp.maximum(last_push, 0.0) + jnp.maximum(h - bp.force_margin, 0.0))
    # P(tau) <= push_max  <=>  g^T tau <= push_max / m_eff - n^T Jdot qd + g^T bias
    return push_max * inv_m - dot(n, ts.jdot_qd[:3]) + dot(g, ts.bias)


def robust_constraint(
    bp: BarrierParams,
    belief: EnvironmentBelief,
    ts: TaskState,
    force_normal,
    lag_bound,
    tau_ext,
    mass_solve,
    contact,
    dt,
    force_late=None,
    force_vec=None,
    last_tau=None,
) -> tuple[HalfSpace, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The robust half-space of admissible torques, ``K_bar`` (N/m) and the new contact evidence.

    ``force_normal``: the normal force the controller uses (sensor or NDOB,
    N); ``lag_bound``: the observer's lag bound ``E`` (0 for a sensor);
    ``contact``: the evidence of the last sample (:func:`contact_update`); ``dt``: the sample time (s);
    ``force_late``: the NDOB's reconstruction of the last sample's normal force
    (:func:`observer_normal_force`; None with a sensor). With it the force bound is also
    ``F_late + margin + K_hi' v+ dt`` (what the force can have grown since, ``K_hi'`` the adapted bound),
    and the larger of the two bounds is used. ``force_vec`` ``(3,)``: the force reading as a vector (the
    sensor's, or the NDOB's reconstruction of the last sample), from which the contact normal is taken
    once contact is established (:func:`contact_normal`); None keeps the believed normal. Where the
    belief is proven wrong (``BELIEF_VIOLATED``) the push bound (:func:`push_offset`, with ``last_tau``
    ``(n,)``, the torque returned last sample, where given) is added.

    Where contact is established by the force reading, the barrier's geometry is the measurement's: no
    distance term, and the stiffness bound from the penetration measured since the anchor; before, the
    stiffness bound is the (adapted) ``K_hi`` and the distance to the earliest stated surface brakes the
    approach. ``K_hi`` is raised to what the measurements prove (:func:`adapted_stiffness_high`).
    Returns the half-space, ``K_bar``, the new evidence and the contact normal used.
    """
    depth = dot(belief.normal, ts.pose[:3] - belief.origin)
    n = belief.normal
    if force_vec is not None:      # the force reading's components along the normal the barrier works along
        n = contact_normal(bp, belief, force_vec, contact[CONTACT_ESTABLISHED] > 0.5)
        force_normal = force_normal + jnp.maximum(dot(n, force_vec) - dot(belief.normal, force_vec), 0.0)
        if force_late is not None:
            force_late = dot(n, force_vec)
    v = dot(n, ts.velocity[:3])
    force_ub = force_normal + bp.force_margin + lag_bound
    # the evidence is read from what bounds the force from below: the sensor's reading, or the NDOB's
    # reconstruction of the last sample (its filtered estimate lags above a falling force)
    reading = force_normal if force_late is None else force_late
    contact, pen = contact_update(bp, belief, ts, reading, lag_bound, contact, late=force_late is not None,
                                  normal=n)
    established = contact[CONTACT_ESTABLISHED] > 0.5
    k_high = adapted_stiffness_high(belief, contact)
    if force_late is not None:
        force_ub = jnp.maximum(force_ub, force_late + bp.force_margin + k_high * jnp.maximum(v, 0.0) * dt)
    h = bp.force_max - force_ub
    # the measured secant bounds the stiffness only where the reading shows the force (a reading at or below
    # one reading's error amid contact says nothing about the slope: the cap then)
    informative = established & (reading > contact_threshold(bp))
    k_bar = stiffness_bound(belief, force_ub, jnp.where(informative, pen, 0.0), k_high)
    lam = fast_root(bp.a, bp.b)
    rate = bp.a / lam  # the slow root
    # to the earliest possible surface; none where the force reading says contact, whatever the plane says
    dist = jnp.where(established, 0.0, -(depth + belief.surface_offset))
    approaching = dist > 0
    v_cap = lam * h / k_bar + rate * jnp.maximum(dist, 0.0)
    v_cap_rate = jnp.where(approaching, rate * v, lam * jnp.maximum(v, 0.0))  # worst case of -d v_cap / dt
    beta = rate * (v_cap - v) - v_cap_rate
    # well above the speed limit (the stiffness bound was just raised, or a surface came earlier than
    # stated; by more than one reading's error f_c can move the limit): slow to the limit within the
    # penetration the limit leaves at K_bar, h / K_bar, but no faster than stopping within a sample
    room = jnp.maximum(h, 0.0) / k_bar
    v_pos, cap_pos = jnp.maximum(v, 0.0), jnp.maximum(v_cap, 0.0)
    # where no room is left the brake is the stop within a sample; the division is not taken there at all,
    # so that its derivative (about 1 / room^2) cannot make a NaN of the gradient through a zero cotangent
    # (found by fccbf-tune's robust problem: every gradient NaN from the first run that reached h <= 0)
    has_room = room > ROOM_MIN
    stop = v_pos / dt
    brake = jnp.where(has_room, jnp.minimum((v_pos * v_pos - cap_pos * cap_pos)
                                            / (2.0 * jnp.where(has_room, room, 1.0)), stop), stop)
    # engaged from one to two readings' errors above the limit, continuously (no jump in the torque)
    far = jnp.clip((v - v_cap) * k_bar / (lam * contact_threshold(bp)) - 1.0, 0.0, 1.0)
    beta = beta + far * (jnp.minimum(beta, -brake) - beta)
    g, offset = normal_acceleration_halfspace(n, ts, tau_ext, mass_solve, beta)
    # where the measurements proved the belief wrong (from then on the contact may have a rigid part, as
    # MuJoCo's soft contact has) and a surface can be: contact established, or within the stated band
    gate = (contact[CONTACT_VIOLATED] > 0.5) & ~approaching
    offset = jnp.where(gate, jnp.minimum(offset, push_offset(bp, ts, n, g, force_ub, last_tau)), offset)
    return HalfSpace(normal=g, offset=offset, h=h, h_dot=-k_bar * v), k_bar, contact, n


def sensor_lag_size(delay: int, filter_order: int) -> int:
    """The entries of :func:`sensor_lag_update`'s state: ``3 (delay + 1)`` past tool positions and one
    error bound per filter section (``filter_order``, 0 without a filter)."""
    return 3 * (int(delay) + 1) + int(filter_order)


def sensor_lag_init(position, delay: int, filter_order: int):
    """:func:`sensor_lag_update`'s state at the start: the tool at ``position`` ``(3,)`` all along, the filter
    settled."""
    hist = jnp.broadcast_to(position, (int(delay) + 1, 3)).reshape(-1)
    return jnp.concatenate([hist, jnp.zeros(int(filter_order), position.dtype)])


def sensor_lag_update(belief: EnvironmentBelief, ts: TaskState, lag, k_high, delay: int, alpha, filter_order: int):
    """``(E, lag')``: a bound on how far the true normal force can be above the reading the controller gets,
    when the sensor's reading is ``delay`` samples old and then low-passed (``filter_order`` first-order
    sections of pole ``alpha``, 0: none), and the new state (positions, oldest first, then the sections'
    bounds).

    For a spring of stiffness at most ``K`` (``k_high``, the adapted bound), the force can grow between two
    samples by at most ``K`` times the tool's advance along the normal, ``F_i - F_j <= K (d_i - d_j)+``
    whatever the surface's position (the law's positive part is 1-Lipschitz and monotone), so

    * the delay: ``F_k - F_{k-D} <= K (d_k - d_{k-D})+``, from the positions of the last ``D + 1`` samples;
    * one section ``y_k = a y_{k-1} + (1 - a) x_k`` of the delayed force ``x_k = F_{k-D}``: its error
      ``e = x - y`` obeys ``e_k = a (e_{k-1} + dx_k)``, so ``E1_k = a (E1_{k-1} + K (d_{k-D} - d_{k-D-1})+)``
      bounds it from above (``E1_0 = e_0 = 0``: the filter settled at the start);
    * a second section ``y2`` of ``y1``: ``g = y1 - y2`` obeys ``g_k = a (g_{k-1} + dy1_k)`` with
      ``dy1_k = (1 - a)(e1_{k-1} + dx_k)``, so ``G_k = a (G_{k-1} + (1 - a)(E1_{k-1} + K dd+))``.

    ``E`` is their sum. The stiffness bound is the linear law's: with ``p_max > 1`` it is the secant of the
    stated range (``K_hi``), as the NDOB's lag bound is. The tool's advance is read along the believed normal.
    """
    n = belief.normal
    d = int(delay)
    hist = lag[:3 * (d + 1)].reshape(d + 1, 3)       # positions at k-D-1 .. k-1
    p = ts.pose[:3]
    window = jnp.concatenate([hist, p[None]])          # k-D-1 .. k
    depth = window @ n
    e_delay = k_high * jnp.maximum(depth[-1] - depth[1], 0.0) if d > 0 else jnp.zeros((), p.dtype)
    dx = k_high * jnp.maximum(depth[1] - depth[0], 0.0)      # the delayed force's last increment bound
    sections = lag[3 * (d + 1):]
    new_sections, total = [], e_delay
    if filter_order >= 1:
        e1 = alpha * (sections[0] + dx)
        new_sections.append(e1)
        total = total + e1
        if filter_order == 2:
            g = alpha * (sections[1] + (1.0 - alpha) * (sections[0] + dx))
            new_sections.append(g)
            total = total + g
    new_lag = jnp.concatenate([window[1:].reshape(-1), jnp.stack(new_sections) if new_sections else sections])
    return total, new_lag


def lag_bound_update(lag_bound, bandwidth, k_high, v, contact_possible, dt):
    """One exact sample of ``E' = K_hi v+ [contact possible] - L E``."""
    rate = jnp.where(contact_possible, k_high * jnp.maximum(v, 0.0), 0.0)
    decay = jnp.exp(-bandwidth * dt)
    gain = jnp.where(bandwidth > 0, (1.0 - decay) / jnp.where(bandwidth > 0, bandwidth, 1.0), dt)
    return decay * lag_bound + gain * rate


def lag_bounds_update(bp: BarrierParams, belief: EnvironmentBelief, lag, bandwidth, force_normal, v, depth, dt,
                      contact=None, penetration=None):
    """``(E1, E2)`` one sample on (module docstring): ``E1`` grown with the (adapted) ``K_hi``, ``E2`` with
    the stiffness bound that ``F_hat + E1`` gives. Contact is possible where the stated surface can be
    (``depth + delta >= 0``), where contact is established, or where the estimate reads a tenth of the
    contact threshold or more (a surface earlier than stated); ``penetration``: the measured penetration
    bound where contact is established (:func:`contact_update`)."""
    contact = contact_init(depth.dtype) if contact is None else contact
    established = contact[CONTACT_ESTABLISHED] > 0.5
    possible = (depth + belief.surface_offset >= 0) | established | (force_normal > 0.1 * contact_threshold(bp))
    k_high = adapted_stiffness_high(belief, contact)
    e1 = lag_bound_update(lag[0], bandwidth, k_high, v, possible, dt)
    pen = jnp.where(established, 0.0 if penetration is None else penetration, 0.0)
    k1 = stiffness_bound(belief, force_normal + bp.force_margin + e1, pen, k_high)
    e2 = lag_bound_update(lag[1], bandwidth, k1, v, possible, dt)
    return jnp.stack([e1, jnp.minimum(e2, e1)])


def observer_normal_force(bp: BarrierParams, belief: EnvironmentBelief, ts: TaskState, tau_ext, plain, lag, gain,
                          jacobian_solve, jacobian_solve_t, mass_solve, dt, contact=None, last_tau_ext=None):
    """The NDOB's normal-force estimate, its lag bounds ``(E1, E2)``, and the force of the last sample
    reconstructed from the observer (its normal component, N, and its vector ``(3,)``) for this sample.

    The reconstruction inverts the observer's one-sample update: with the plant and the observer on the
    same model, ``d_hat(k+1) = d_hat(k) + dt Lambda M^-1 (d(k) - d_hat(k))`` exactly, so the contact torque
    of the last sample is ``tau_e(k-1) = tau_e_hat(k-1) + M Lambda^-1 (tau_e_hat(k) - tau_e_hat(k-1)) / dt``
    (``last_tau_ext``: the estimate of the last sample; ``M`` of this one). It is what the observer has
    learnt from the last sample's acceleration, one sample late and unfiltered: the robust barrier takes
    it as a second upper bound of the force (:func:`robust_constraint`), so that a contact stiffer than
    stated is seen within a sample, not after the observer's lag ``1 / L``.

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
    contact = contact_init(depth.dtype) if contact is None else contact
    pen = dot(n, ts.pose[:3] - contact[1:4])
    lag = lag_bounds_update(bp, belief, lag, bandwidth, force_normal, dot(n, ts.velocity[:3]), depth, dt, contact,
                            pen)
    last = tau_ext if last_tau_ext is None else last_tau_ext
    tau_late = observer_reconstruction(ObserverParams(gain), tau_ext, last, ts.mass, dt)
    late_vec = jacobian_solve_t(tau_late)[:3]
    late = jnp.where(ok, dot(x, tau_late) / jnp.where(ok, normal_gain, 1.0), dot(n, late_vec))
    return force_normal, lag, late, late_vec


def default_contact_force(force_source: str, noise_std: float, bias: float) -> float:
    """The commands' default ``contact_force`` (N): ``5 noise_std + bias`` for a force sensor with noise or
    bias (one reading above it is contact with probability 1 - 3e-7 per sample and axis), else 0 (the
    automatic threshold of :func:`contact_threshold`)."""
    if force_source == "sensor" and (noise_std > 0 or bias > 0):
        return 5.0 * float(noise_std) + float(bias)
    return 0.0


def default_force_margin(force_source: str, noise_std: float, bias: float) -> float:
    """The commands' default ``force_margin`` (N): ``0.5 noise_std + bias`` for
    a force sensor (the barrier low-passes white noise: at 1 kHz with poles of
    tens of 1/s the force moves by about a tenth of the noise std; measured in
    ``docs/robust_barrier.md``), 0 for the NDOB (it does not read the sensor)."""
    return 0.5 * float(noise_std) + float(bias) if force_source == "sensor" else 0.0
