"""The safety filter's small QP, solved exactly: ``min 1/2 ||u - u_d||_W^2  s.t.  A u <= b``.

The filter of :mod:`fccbf_jax.control.fccbf` has one constraint and a closed form
(:func:`~fccbf_jax.control.fccbf.project_halfspace`). A real arm adds a few more, all linear in the torque:
its torque box, the rate limit as a box around the last command, joint position and velocity limits as
barriers on the joint acceleration. This module projects onto all of them at once, for the few rows
(``m``, tens at most) and joints (``n <= 7``) such a filter has:

* the problem is turned into least-distance programming, ``min ||x||  s.t.  G x >= h`` with
  ``x = L^T (u - u_d)`` (``W = L L^T``), ``G = -A L^-T`` and ``h = A u_d - b``;
* that is solved by Lawson and Hanson's NNLS active-set method (Lawson & Hanson, *Solving Least Squares
  Problems*, 1974, ch. 23): ``min ||E y - f||, y >= 0`` with ``E = [G^T; h^T]`` and ``f = e_{n+1}``; the
  residual ``r = E y - f`` gives ``x = -r_{1:n} / r_{n+1}``, and ``r = 0`` means the constraints admit no
  point. The method ends after finitely many steps (each visits a new active set); here it runs as a
  ``lax.while_loop`` bounded by ``3 m`` outer steps, so it jits and vmaps (the C generator of
  :mod:`fccbf_jax.jaxc.codegen` does not translate it: this solver is not on the real-time path yet);
* the answer is then recomputed from its active set by one equality-constrained solve, outside the search,
  so that its derivative is the exact one of the solution wherever the active set does not change (the
  search itself is not differentiated).

Where the rows cannot all hold (``QPSolution.feasible`` is false), :func:`solve_qp` keeps the rows in the
order of their priority, ``priority`` ascending (0 first): the longest prefix of priority classes that can
hold together is kept, and the rest are dropped (their rows reported in ``QPSolution.dropped``).

The controller's filter uses two solvers whose steps are ``n x n`` (not ``m x m``) systems on
:mod:`fccbf_jax.linalg`'s unrolled code, so they compile in seconds, and whose searches the C generator
writes as hand-written C (:mod:`fccbf_jax.jaxc.kernels`; the rest of each it translates):
:func:`project_box_halfspace` (the barrier's half-space and the torque box: the torque and rate limits;
``docs/real_loop.md``, "The torque and rate limits inside the filter") and :func:`project_limits` (the
same with two-sided rows: the joint position and velocity barriers; "Joint limits inside the filter").
:func:`solve_qp` (general rows, priorities; ``jnp.linalg``) is not on the real-time path.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import back_substitution_t, cholesky_factor, cholesky_solve_factored, forward_substitution, mm, mtv, mv

__all__ = ["QPSolution", "least_distance", "solve_qp", "BoxProjection", "project_box_halfspace", "LimitProjection",
           "project_limits", "BOX_SEARCH", "LIMITS_SEARCH"]


class QPSolution(NamedTuple):
    """``u`` ``(n,)``: the solution; ``active`` ``(m,)`` bool: the rows it holds with equality (the active
    set the derivative is taken on); ``feasible``: whether every row holds; ``dropped`` ``(m,)`` bool: the
    rows left out to make the rest hold (all false when ``feasible``); ``multipliers`` ``(m,)``: the rows'
    Lagrange multipliers (>= 0, 0 off the active set)."""

    u: jax.Array
    active: jax.Array
    feasible: jax.Array
    dropped: jax.Array
    multipliers: jax.Array


def _nnls(e, f, mask, iters):
    """Lawson-Hanson NNLS ``min ||e y - f||, y >= 0`` over the columns in ``mask`` (the rest fixed at 0),
    ``iters`` outer steps at most: ``(y, passive)``, ``passive`` the columns with ``y > 0`` (linearly
    independent, as the method keeps them)."""
    m = e.shape[1]
    dtype = e.dtype
    ete, etf = e.T @ e, e.T @ f
    tol = 10.0 * m * jnp.finfo(dtype).eps * jnp.maximum(jnp.max(jnp.abs(ete)), 1.0)

    def ls(passive):
        # min ||e_P z - f|| with z = 0 off P: the normal equations, the other rows replaced by z_j = 0
        d = passive.astype(dtype)
        mat = ete * d[:, None] * d[None, :] + jnp.diag(1.0 - d)
        return jnp.linalg.solve(mat, etf * d)

    def inner_body(c):
        y, passive, _, k = c
        z = ls(passive)
        bad = passive & (z <= tol)
        more = jnp.any(bad)
        # step from y towards z until the first passive coefficient reaches zero; those leave the set
        ratio = jnp.where(bad, y / jnp.where(bad, y - z, 1.0), jnp.inf)
        alpha = jnp.clip(jnp.min(ratio), 0.0, 1.0)
        y_new = jnp.where(more, y + alpha * (z - y), z)
        passive = passive & ~(more & (y_new <= tol))
        return jnp.where(passive, y_new, 0.0), passive, more, k + 1

    def outer_body(c):
        y, passive, _, it = c
        w = etf - ete @ y                      # the negative gradient
        j = jnp.argmax(jnp.where(mask & ~passive, w, -jnp.inf))
        y, passive, _, _ = jax.lax.while_loop(lambda c: c[2] & (c[3] < m), inner_body,
                                              (y, passive.at[j].set(True), jnp.asarray(True), 0))
        return y, passive, _more(y, passive), it + 1

    def _more(y, passive):
        w = etf - ete @ y
        return jnp.any(mask & ~passive & (w > tol))

    y0, p0 = jnp.zeros(m, dtype), jnp.zeros(m, bool)
    y, passive, _, _ = jax.lax.while_loop(lambda c: c[2] & (c[3] < iters), outer_body,
                                          (y0, p0, _more(y0, p0), 0))
    return y, passive


def least_distance(g, h, mask=None, iters=None):
    """``min ||x||  s.t.  g[mask] x >= h[mask]`` (``g`` ``(m, n)``, ``h`` ``(m,)``): ``(x, feasible,
    active)``, ``active`` the rows the NNLS holds (``y > 0``: linearly independent, and held with equality).

    Lawson and Hanson's reduction to NNLS; ``iters`` outer steps at most (default ``3 m``)."""
    m, n = g.shape
    mask = jnp.ones(m, bool) if mask is None else mask
    iters = 3 * m if iters is None else int(iters)
    e = jnp.concatenate([g.T, h[None, :]], axis=0)            # (n + 1, m)
    f = jnp.zeros(n + 1, g.dtype).at[n].set(1.0)
    y, passive = _nnls(e, f, mask, iters)
    r = e @ y - f
    feasible = jnp.abs(r[n]) > 1e3 * jnp.finfo(g.dtype).eps * (1.0 + jnp.linalg.norm(h))
    x = -r[:n] / jnp.where(feasible, r[n], 1.0)
    return jnp.where(feasible, x, 0.0), feasible, passive & feasible


def _equality_solution(u_d, w, a, b, active):
    """The minimiser of ``1/2 ||u - u_d||_W^2`` with the ``active`` rows held as equalities: the KKT system
    ``[W A^T; A 0] [u; lam] = [W u_d; b]`` with the other rows' multipliers fixed at 0 (differentiable)."""
    n = u_d.shape[0]
    d = active.astype(u_d.dtype)
    ad = a * d[:, None]
    top = jnp.concatenate([w, ad.T], axis=1)
    bottom = jnp.concatenate([ad, jnp.diag(1.0 - d)], axis=1)
    kkt = jnp.concatenate([top, bottom], axis=0)
    rhs = jnp.concatenate([w @ u_d, b * d])
    sol = jnp.linalg.solve(kkt, rhs)
    return sol[:n], sol[n:]


def solve_qp(u_d, w, a, b, priority=None, iters=None) -> QPSolution:
    """``min 1/2 ||u - u_d||_W^2  s.t.  A u <= b``, exactly (module docstring).

    ``u_d`` ``(n,)``; ``w`` ``(n, n)`` symmetric positive definite; ``a`` ``(m, n)``, ``b`` ``(m,)``;
    ``priority`` ``(m,)`` non-negative integers (static), the order in which rows give way when they cannot
    all hold: the rows of the lowest levels are kept as long as they can hold together, and the first level
    that cannot (and every level after it) is dropped. Default: one level; rows that cannot all hold then
    give ``feasible`` false and ``u = u_d``. Differentiable in ``u_d``, ``a`` and ``b`` wherever the
    active set is locally constant (``w`` enters the search without a derivative, the final solve with
    one)."""
    m = a.shape[0]
    chol = jnp.linalg.cholesky(jax.lax.stop_gradient(w))
    # x = L^T (u - u_d): A u <= b  <=>  (-A L^-T) x >= A u_d - b
    g = -jax.scipy.linalg.solve_triangular(chol, a.T, lower=True).T
    h = a @ u_d - b
    g_s, h_s = jax.lax.stop_gradient(g), jax.lax.stop_gradient(h)
    levels = sorted({0} if priority is None else {int(p) for p in priority})
    prio = jnp.zeros(m, int) if priority is None else jnp.asarray([int(p) for p in priority])
    # the longest prefix of priority levels that can hold together
    keep, active = jnp.zeros(m, bool), jnp.zeros(m, bool)
    any_ok, blocked = jnp.asarray(False), jnp.asarray(False)
    for lev in levels:
        mask = prio <= lev
        _, ok, act = least_distance(g_s, h_s, mask, iters)
        take = ok & ~blocked
        keep, active = jnp.where(take, mask, keep), jnp.where(take, act, active)
        any_ok, blocked = any_ok | take, blocked | ~ok
    feasible = any_ok & jnp.all(keep)
    u, lam = _equality_solution(u_d, w, a, b, active)
    u = jnp.where(any_ok, u, u_d)
    return QPSolution(u=u, active=active & any_ok, feasible=feasible, dropped=~keep & any_ok,
                      multipliers=jnp.where(active & any_ok, lam, 0.0))


# -- the filter's QP: one half-space and a box (the torque and rate limits), n-sized steps -------------------


def _inside_box(u, lo, hi):
    """``u`` with its value clipped to the box ``[lo, hi]`` and its derivative ``u``'s. The box is the robot's
    torque and rate limits, which hold first: a bound held with equality comes out of the answer's solve
    rounded, by up to about 1e-9 N m on an ill-conditioned working set (a Panda run behind the franka loop,
    2026-12-25), and a robot that checks its rate limit exactly would clip (or abort) on that. At the
    optimum the clip moves ``u`` by rounding only, so the exact derivative of the working set is kept."""
    return u + jax.lax.stop_gradient(jnp.clip(u, lo, hi) - u)


class BoxProjection(NamedTuple):
    """The answer of :func:`project_box_halfspace`. ``u`` ``(n,)``; ``at_lower`` / ``at_upper`` ``(n,)``
    bool: the box bounds it holds with equality; ``half_active``: the half-space held with equality;
    ``held``: whether the half-space could hold inside the box at all (else ``u`` is the box's point
    nearest to the half-space's projection of ``u_d``); ``converged``: whether the
    search ended on a point that satisfies the optimality conditions (false: the ``iters`` cap was
    reached, or rounding made the search cycle on a very ill-conditioned ``W``; ``u`` is then the
    search's last point, which satisfies every row but is not the closest)."""

    u: jax.Array
    at_lower: jax.Array
    at_upper: jax.Array
    half_active: jax.Array
    held: jax.Array
    converged: jax.Array


def _halfspace_projection(u_d, fw, g, c):
    """The ``W``-projection of ``u_d`` on ``g^T u <= c`` (``fw``: the factor of ``W``): where that row gives
    way inside a box, the target the box's nearest point is taken to."""
    wg = cholesky_solve_factored(fw, g)
    return u_d - wg * jnp.maximum(jnp.sum(g * u_d) - c, 0.0) / jnp.sum(g * wg)


def _masked_system(w, free):
    """``D W D + (I - D)`` for the free mask ``D``, factored: the Hessian of the free coordinates."""
    d = free.astype(w.dtype)
    return cholesky_factor(w * d[:, None] * d[None, :] + jnp.diag(1.0 - d))


def _eqp_step(w, q, g, free, with_half):
    """The step ``p`` of ``min 1/2 p^T W p + q^T p`` with ``p = 0`` off ``free`` and, if ``with_half``,
    ``g^T p = 0``, and the half-space's multiplier ``nu``: ``W_F p = -(q + nu g)`` on the free set."""
    d = free.astype(w.dtype)
    fac = _masked_system(w, free)
    p0 = -cholesky_solve_factored(fac, q * d)
    wg = cholesky_solve_factored(fac, g * d)
    den = jnp.sum(g * wg)
    ok = with_half & (den > 1e3 * jnp.finfo(w.dtype).eps * jnp.maximum(jnp.sum(g * g * d), 1e-300))
    nu = jnp.where(ok, jnp.sum(g * p0) / jnp.where(ok, den, 1.0), 0.0)
    return p0 - nu * wg, nu


#: The name of :func:`project_box_halfspace`'s search in a jaxpr (as :data:`LIMITS_SEARCH`): the C generator
#: writes it as the hand-written ``fccbf_box_search_f64`` / ``_f32`` of :mod:`fccbf_jax.jaxc.kernels`.
BOX_SEARCH = "fccbf_box_search"


def _box_search_impl(ws, gs, lo_s, hi_s, ud_s, cs, u0, at_lo0, at_hi0, iters, eps, scale_u):
    """The primal active-set search of :func:`project_box_halfspace` (its arguments the caller's
    ``stop_gradient``): from the feasible ``u0`` with the bounds ``at_lo0`` / ``at_hi0`` held, ``iters``
    steps at most; ``(u, at_lo, at_hi, half, optimal)``."""
    n = ud_s.shape[0]

    def body(carry):
        u, at_lo, at_hi, half, _, it = carry
        free = ~(at_lo | at_hi)
        q = mv(ws, u - ud_s)
        p, nu = _eqp_step(ws, q, gs, free, half)
        small = jnp.max(jnp.abs(p)) <= eps * scale_u
        # p = 0: the multipliers; the most negative one leaves the working set (none: optimal)
        grad = q + jnp.where(half, nu, 0.0) * gs
        mult = jnp.where(at_hi, -grad, jnp.where(at_lo, grad, jnp.inf))
        mult_h = jnp.where(half, nu, jnp.inf)
        worst_b = jnp.argmin(mult)
        tol_m = eps * (1.0 + jnp.max(jnp.abs(grad)))
        drop_h = half & (mult_h < -tol_m) & (mult_h <= jnp.min(mult))
        drop_b = ~drop_h & (jnp.min(mult) < -tol_m)
        optimal = small & ~drop_h & ~drop_b
        onehot_b = jnp.arange(n) == worst_b
        # p != 0: step to the first blocking row
        gp = jnp.sum(gs * p)
        r_hi = jnp.where(free & (p > 0), (hi_s - u) / jnp.where(p > 0, p, 1.0), jnp.inf)
        r_lo = jnp.where(free & (p < 0), (lo_s - u) / jnp.where(p < 0, p, 1.0), jnp.inf)
        r_h = jnp.where(~half & (gp > 0), (cs - jnp.sum(gs * u)) / jnp.where(gp > 0, gp, 1.0), jnp.inf)
        r_b = jnp.minimum(r_hi, r_lo)
        j = jnp.argmin(r_b)
        alpha = jnp.clip(jnp.minimum(jnp.min(r_b), r_h), 0.0, 1.0)
        block_h = r_h <= jnp.min(r_b)
        blocked = alpha < 1.0
        onehot_j = jnp.arange(n) == j
        u_new = jnp.where(small, u, u + alpha * p)
        # the blocking bound is set exactly (no drift past it)
        hit_hi = ~small & blocked & ~block_h & onehot_j & (p > 0)
        hit_lo = ~small & blocked & ~block_h & onehot_j & (p < 0)
        u_new = jnp.where(hit_hi, hi_s, jnp.where(hit_lo, lo_s, u_new))
        at_hi_n = jnp.where(small, at_hi & ~(drop_b & onehot_b), at_hi | hit_hi)
        at_lo_n = jnp.where(small, at_lo & ~(drop_b & onehot_b), at_lo | hit_lo)
        half_n = jnp.where(small, half & ~drop_h, half | (blocked & block_h))
        return u_new, at_lo_n, at_hi_n, half_n, optimal, it + 1

    carry0 = (u0, at_lo0, at_hi0, jnp.asarray(False), jnp.asarray(False), jnp.asarray(0, jnp.int32))
    u_search, at_lo, at_hi, half, optimal, _ = jax.lax.while_loop(lambda c_: ~c_[4] & (c_[5] < iters), body, carry0)
    return u_search, at_lo, at_hi, half, optimal


_box_search_impl.__name__ = BOX_SEARCH
_box_search = jax.jit(_box_search_impl)


def project_box_halfspace(u_d, w, g, c, lo, hi, iters=None) -> BoxProjection:
    """``min 1/2 ||u - u_d||_W^2  s.t.  g^T u <= c,  lo <= u <= hi``, exactly: the safety filter's
    half-space with the arm's torque box (its torque limits and its rate limit around the last command).

    The box is what the robot can do, so it always holds; where the half-space cannot hold inside it
    (``c < min over the box of g^T u``; ``held`` false) the answer is the box's point nearest (in ``W``)
    to the half-space's projection of ``u_d``: the torque the half-space asked for, as nearly as the box
    lets it come (not the box's vertex of least ``g^T u``, a bang-bang torque that a rate-limited loop
    rings with). ``lo <= hi`` is the caller's (an empty box is
    read as ``hi``). Solved by the primal active-set method (Nocedal and Wright, *Numerical
    Optimization*, 2nd ed., algorithm 16.3) over the ``2 n + 1`` rows, from a feasible point (the box's
    projection of ``u_d``, moved toward the box's vertex of least ``g^T u`` until the half-space holds);
    each step solves one masked ``n x n`` system, so the search is a ``lax.while_loop`` of ``iters``
    steps at most (default ``4 (n + 1)``), in a ``jax.jit`` named :data:`BOX_SEARCH` that the C generator
    writes as the hand-written C of :mod:`fccbf_jax.jaxc.kernels`. The answer is then recomputed
    from the final active set by one equality-constrained solve, so that its derivative is exact wherever
    the active set is locally constant (the search is not differentiated). ``w`` symmetric positive
    definite."""
    n = u_d.shape[0]
    dtype = u_d.dtype
    iters = 4 * (n + 1) if iters is None else int(iters)
    lo = jnp.minimum(lo, hi)
    sg = jax.lax.stop_gradient
    gmin = jnp.sum(jnp.where(g > 0, g * lo, g * hi))
    held = sg(c) >= sg(gmin)
    # the half-space cannot hold inside the box: the box point nearest (in W) to the half-space's own
    # projection of u_d, with the row left out (it cannot be met, and the box's vertex of least g^T u, the
    # point that comes closest to it, is a bang-bang torque that a rate-limited loop rings with)
    u_half = _halfspace_projection(u_d, cholesky_factor(w), g, c)
    u_d = jnp.where(held, u_d, u_half)
    g = jnp.where(held, g, 0.0)
    c_eff = jnp.where(held, c, 1.0)
    ws, gs, lo_s, hi_s, ud_s, cs = sg((w, g, lo, hi, u_d, c_eff))
    eps = 1e3 * jnp.finfo(dtype).eps
    scale_u = 1.0 + jnp.max(jnp.abs(hi_s - lo_s))

    # a feasible start: the box's projection, moved toward the vertex of least g^T u if the half-space cuts
    u_box = jnp.clip(ud_s, lo_s, hi_s)
    vertex = jnp.where(gs > 0, lo_s, jnp.where(gs < 0, hi_s, u_box))
    over = jnp.sum(gs * u_box) - cs
    t = jnp.where(over > 0, jnp.clip(over / jnp.maximum(jnp.sum(gs * (u_box - vertex)), jnp.finfo(dtype).tiny),
                                      0.0, 1.0), 0.0)
    u0 = u_box + t * (vertex - u_box)
    at_lo0 = (u0 <= lo_s) & (ud_s < lo_s)
    at_hi0 = (u0 >= hi_s) & (ud_s > hi_s) & ~at_lo0

    u_search, at_lo, at_hi, half, optimal = _box_search(ws, gs, lo_s, hi_s, ud_s, cs, u0, at_lo0, at_hi0,
                                                        jnp.asarray(iters, jnp.int32), jnp.asarray(eps, dtype),
                                                        scale_u)

    # the answer from the final active set, differentiably
    fixed = at_lo | at_hi
    z = jnp.where(at_lo, lo, jnp.where(at_hi, hi, u_d))
    d = (~fixed).astype(dtype)
    fac = _masked_system(w, ~fixed)
    p0 = -cholesky_solve_factored(fac, mv(w, z - u_d) * d)
    wg = cholesky_solve_factored(fac, g * d)
    den = jnp.sum(g * wg)
    ok = half & (sg(den) > 0)
    nu = jnp.where(ok, (jnp.sum(g * (z + p0)) - c_eff) / jnp.where(ok, den, 1.0), 0.0)
    # not converged (the cap reached, or rounding cycling on a very ill-conditioned W): the search's last
    # point, which satisfies every row (the method keeps its iterates feasible), without a derivative
    u = _inside_box(jnp.where(optimal, z + p0 - nu * wg, u_search), lo, hi)
    return BoxProjection(u=u, at_lower=at_lo, at_upper=at_hi, half_active=half, held=held, converged=optimal)


# -- the filter's QP with joint limits: the box, two-sided rows and the half-space, in priority order -----------


class LimitProjection(NamedTuple):
    """The answer of :func:`project_limits`. ``u`` ``(n,)``; ``at_lower`` / ``at_upper`` ``(n,)``: the box
    bounds held with equality; ``rows_lower`` / ``rows_upper`` ``(k,)``: the two-sided rows held at a
    bound; ``half_active``: the half-space held with equality; ``rows_held`` ``(k,)``: the rows that hold
    (false: the row gave way, it could not hold inside the box); ``held``: the half-space holds (false: it
    gave way, and ``u`` comes as near to its projection of ``u_d`` as the box and the rows let it);
    ``converged``: the search ended on the optimum within its ``iters`` steps (false: ``u`` is the
    search's last point, clipped to the box, and may break a row); ``steps``: the search's steps."""

    u: jax.Array
    at_lower: jax.Array
    at_upper: jax.Array
    rows_lower: jax.Array
    rows_upper: jax.Array
    half_active: jax.Array
    rows_held: jax.Array
    held: jax.Array
    converged: jax.Array
    steps: jax.Array


def _pick(onehot, values):
    """``values[i]`` for the one-hot mask ``onehot`` of ``i`` (no gather: the C generator's subset)."""
    if values.ndim == 1:
        return jnp.sum(jnp.where(onehot, values, jnp.zeros_like(values)))
    return jnp.sum(jnp.where(onehot[:, None], values, jnp.zeros_like(values)), axis=0)


#: The name under which :func:`project_limits`'s search appears in a jaxpr (a ``jit`` of that name): the C
#: generator (:mod:`fccbf_jax.jaxc.codegen`) writes it as one hand-written C function of the same steps
#: (``fccbf_limits_search_f64`` / ``_f32``) instead of translating its ``while_loop`` equation by equation.
LIMITS_SEARCH = "fccbf_limits_search"


def _limits_search_impl(gx, hx, gnorm, kind, x_half, x0, cm0, slot0, lam0, iters, eps):
    """The dual active-set search of :func:`project_limits` in ``x = L^T (u - u_d)``: rows ``gx x <= hx``
    (``(m, n)``; ``gnorm`` their norms, ``kind`` their priority class, 0 the box, 2 the half-space, which is
    row ``m - 1``; ``x_half`` the point the search restarts from once the half-space gave way), from the
    working set ``slot0`` (``(n,)``, row indices, -1 an empty slot; ``cm0`` their normals, ``lam0`` their
    multipliers) at ``x0``; ``iters`` steps at most, ``eps`` the relative tolerance. Returns ``(x, slot,
    relaxed, optimal, steps)``: the last point, the final working set, the rows that gave way, whether the
    search ended on the optimum, its steps. No derivative (its inputs are the caller's ``stop_gradient``)."""
    m, n = gx.shape
    dtype = gx.dtype
    rows = jnp.arange(m)
    slots = jnp.arange(n)

    def restart(xt, relaxed, it):
        return (xt, jnp.zeros((n, n), dtype), jnp.full((n,), -1, jnp.int32), jnp.zeros(n, dtype),
                jnp.asarray(-1, jnp.int32), jnp.zeros((), dtype), relaxed, xt, jnp.asarray(False), it)

    def body(carry):
        x, cm, slot, lam, p, lam_p, relaxed, xt, _, it = carry
        in_work = jnp.any(slot[:, None] == rows[None, :], axis=0)
        viol = mv(gx, x) - hx
        tol = eps * (1.0 + jnp.abs(hx) + gnorm * jnp.sqrt(jnp.sum(x * x)))
        elig = ~relaxed & ~in_work & (viol > tol)
        kmin = jnp.min(jnp.where(elig, kind, 3))
        pick = jnp.argmax(jnp.where(elig & (kind == kmin), viol / gnorm, -jnp.inf)).astype(jnp.int32)
        have_p = p >= 0
        optimal = ~have_p & ~jnp.any(elig)
        pp = jnp.where(have_p, p, pick)
        oh_p = rows == pp
        np_ = _pick(oh_p, gx)
        empty = slot < 0
        # the step: z, the part of the new row's normal off the working rows; r, its working-row part
        fac = cholesky_factor(mm(cm, cm.T) + jnp.diag(empty.astype(dtype)))
        r = jnp.where(empty, 0.0, cholesky_solve_factored(fac, mv(cm, np_)))
        # z is zero where the working set is full (n independent rows span the space: what rounding leaves
        # of it is not a direction, and a full step along it would overwrite a working row)
        z = np_ - mtv(cm, r)
        zn = jnp.sum(z * z)
        z_zero = ~jnp.any(empty) | (zn <= eps * jnp.sum(np_ * np_))
        z = jnp.where(z_zero, 0.0, z)
        viol_p = jnp.sum(np_ * x) - _pick(oh_p, hx)
        t_full = jnp.where(z_zero, jnp.inf, viol_p / jnp.where(z_zero, 1.0, zn))
        tol_r = eps * (1.0 + jnp.max(jnp.abs(r)))
        ratio = jnp.where(~empty & (r > tol_r), lam / jnp.where(r > tol_r, r, 1.0), jnp.inf)
        k1 = jnp.argmin(ratio)
        t_part = jnp.min(ratio)
        t = jnp.minimum(t_full, t_part)
        infeasible = ~optimal & jnp.isinf(t)
        full = ~optimal & ~infeasible & (t_full <= t_part)
        partial = ~optimal & ~infeasible & ~full
        t = jnp.where(infeasible | optimal, 0.0, t)
        # a set of rows with no common point: the new row and the working rows it combines; its least
        # important row gives way (the new row where it ties), the search restarts without it
        cert = ~empty & (r < -tol_r)
        slot_kind = jnp.sum(jnp.where(slot[:, None] == rows[None, :], kind[None, :], 0), axis=1)
        k_slot = jnp.max(jnp.where(cert, slot_kind, -1))
        j_slot = jnp.argmax(jnp.where(cert, slot_kind, -1))
        gives = jnp.where(k_slot > _pick(oh_p, kind), _pick(slots == j_slot, slot), pp)
        relaxed_n = relaxed | (infeasible & (rows == gives))
        xt_n = jnp.where(infeasible & (gives == m - 1), x_half, xt)
        # a step: full adds the row to the first free slot, partial drops the working row whose multiplier
        # reached zero first
        x_n = x - t * z
        lam_n = lam - t * r
        lam_p_n = lam_p + t
        oh_e = slots == jnp.argmax(empty)
        oh_k = slots == k1
        slot_n = jnp.where(full & oh_e, pp, jnp.where(partial & oh_k, -1, slot))
        cm_n = jnp.where((full & oh_e)[:, None], np_[None, :], jnp.where((partial & oh_k)[:, None], 0.0, cm))
        lam_n = jnp.where(full & oh_e, lam_p_n, jnp.where(partial & oh_k, 0.0, lam_n))
        stepped = (x_n, cm_n, slot_n, lam_n, jnp.where(full, -1, pp).astype(jnp.int32),
                   jnp.where(full, 0.0, lam_p_n), relaxed_n, xt_n, optimal, it + 1)
        again = restart(xt_n, relaxed_n, it + 1)
        return jax.tree_util.tree_map(lambda s_, r_: jnp.where(infeasible, r_, s_), stepped, again)

    carry0 = (x0, cm0, slot0, lam0, jnp.asarray(-1, jnp.int32), jnp.zeros((), dtype), jnp.zeros(m, bool),
              jnp.zeros(n, dtype), jnp.asarray(False), jnp.asarray(0, jnp.int32))
    x, _, slot, _, _, _, relaxed, _, optimal, steps = jax.lax.while_loop(
        lambda c_: ~c_[8] & (c_[9] < iters), body, carry0)
    return x, slot, relaxed, optimal, steps


_limits_search_impl.__name__ = LIMITS_SEARCH
_limits_search = jax.jit(_limits_search_impl)


def _rows_unheld_in_box(a, a_lo, a_hi, lo, hi):
    """``(k,)``: the rows ``a_lo <= a u <= a_hi`` that no ``u`` of the box ``[lo, hi]`` meets, by the range
    of each ``a_i u`` over the box (exact for one row; infinite bounds allowed), less a rounding margin."""
    pos, neg = a > 0, a < 0
    lo_r, hi_r = jnp.broadcast_to(lo[None, :], a.shape), jnp.broadcast_to(hi[None, :], a.shape)
    top = jnp.sum(jnp.where(pos, a * hi_r, jnp.where(neg, a * lo_r, 0.0)), axis=1)
    bottom = jnp.sum(jnp.where(pos, a * lo_r, jnp.where(neg, a * hi_r, 0.0)), axis=1)
    tol = 1e3 * jnp.finfo(a.dtype).eps
    return ((top < a_lo - tol * (1.0 + jnp.abs(top) + jnp.abs(a_lo)))
            | (bottom > a_hi + tol * (1.0 + jnp.abs(bottom) + jnp.abs(a_hi))))


def project_limits(u_d, w, g, c, lo, hi, a, a_lo, a_hi, iters=None) -> LimitProjection:
    """``min 1/2 ||u - u_d||_W^2`` under three kinds of rows, in the order in which they give way:

    1. the box ``lo <= u <= hi`` (what the robot can do: the torque and rate limits), which always holds;
    2. ``k`` two-sided rows ``a_lo <= a u <= a_hi`` (the joint position and velocity barriers);
    3. the half-space ``g^T u <= c`` (the force barrier).

    Where they cannot all hold, a row gives way only as the least important member of a set of rows that
    cannot hold together (kind 3 before kind 2; a row of kind 2 before the box), and the ones that gave way
    are said (``rows_held``, ``held``). A row of kind 2 that cannot hold inside the box alone (the range of
    ``a_i u`` over the box, by interval arithmetic, misses ``[a_lo_i, a_hi_i]``: a joint already past what
    its torques can stop) gives way before the search, as it must in any order; the search then resolves the
    rest (without that, its conflict could take a second row with it that can hold: on the Panda behind
    the franka loop, 2026-12-25, 29 of 350 QPs gave one such row away, 5 since, and the search's steps
    went from a p99 of 83 to 68). Where the half-space gives way, the answer is the point nearest to
    the half-space's projection of ``u_d`` that the box and the rows allow (as in
    :func:`project_box_halfspace`), not the bare ``u_d``. Infinite bounds (an unlimited joint) are allowed;
    ``lo <= hi`` and ``a_lo <= a_hi`` are the caller's (an empty interval is read as its upper end).

    Solved by the dual active-set method of Goldfarb and Idnani (*Math. Programming* 27, 1983, the method
    of quadprog), in the coordinates ``x = L^T (u - u_d)`` (``W = L L^T``) in which the metric is the
    identity: from the unconstrained minimum, the most violated row of the most important kind is added
    at each step, the rows whose multipliers reach zero leave; the working set stays linearly independent,
    so it has ``n`` rows at most, and each step is one ``n x n`` Cholesky factorisation of the working
    rows' Gram matrix (the search is a ``lax.while_loop`` of ``iters`` steps at most, default
    ``4 (2 n + 2 k + 1)``, in a ``jax.jit`` named :data:`LIMITS_SEARCH`, which the C generator writes as the
    hand-written C of :mod:`fccbf_jax.jaxc.kernels`: the same steps, tested equal). Where a row cannot be added (its normal is a
    non-positive combination of the working rows', the certificate that this set of rows has no common
    point), the least important row of that set gives way and the search restarts without it. The search
    starts with the box bounds ``u_d`` breaks already in its working set where that point is dual feasible
    (a crash start: the steps that would add them one by one are skipped). The answer
    is then recomputed from the final working set by one equality-constrained solve, so that its derivative
    is exact wherever the working set is locally constant. ``w`` symmetric positive definite."""
    n, k = u_d.shape[0], a.shape[0]
    m = 2 * n + 2 * k + 1
    dtype = u_d.dtype
    iters = 4 * m if iters is None else int(iters)
    sg = jax.lax.stop_gradient
    big = jnp.sqrt(jnp.finfo(dtype).max)
    fin = lambda v: jnp.clip(v, -big, big)  # noqa: E731   an infinite bound: a row that never binds
    lo, a_lo = jnp.minimum(lo, hi), jnp.minimum(a_lo, a_hi)
    alone = sg(_rows_unheld_in_box(a, a_lo, a_hi, lo, hi))     # rows that cannot hold inside the box alone
    a_lo, a_hi = jnp.where(alone, -jnp.inf, a_lo), jnp.where(alone, jnp.inf, a_hi)
    eye = jnp.eye(n, dtype=dtype)
    normals = jnp.concatenate([eye, -eye, a, -a, g[None, :]], axis=0)                       # (m, n)
    bounds = jnp.concatenate([fin(hi), -fin(lo), fin(a_hi), -fin(a_lo), jnp.reshape(c, (1,))])
    kind = jnp.asarray(np.concatenate([np.zeros(2 * n), np.ones(2 * k), [2]]).astype(np.int32))
    rows = jnp.arange(m)
    slots = jnp.arange(n)

    # the search, without a derivative, in x = L^T (u - u_d): rows G x <= h
    fw = cholesky_factor(w)           # one factorisation: the search reads its factor, the answer its solves
    ud_s, n_s, b_s = sg((u_d, normals, bounds))
    ls = sg(fw.l)
    half = forward_substitution(ls, jnp.concatenate([eye, sg(a), sg(g)[None, :]], axis=0).T).T       # L^-1 of each
    gx = jnp.concatenate([half[:n], -half[:n], half[n:n + k], -half[n:n + k], half[n + k:]], axis=0)  # (m, n)
    hx = b_s - mv(n_s, ud_s)
    gnorm = jnp.maximum(jnp.sqrt(jnp.sum(gx * gx, axis=1)), jnp.finfo(dtype).tiny)
    g_h, h_h = gx[m - 1], hx[m - 1]
    x_half = g_h * jnp.minimum(h_h, 0.0) / (gnorm[m - 1] ** 2)   # the half-space's projection of x = 0
    eps = 1e3 * jnp.finfo(dtype).eps

    # a crash start: the box bounds u_d breaks, held as equalities, where that point is dual feasible (every
    # multiplier >= 0: then it is the search's state after adding them, without the steps); else empty
    x0 = jnp.zeros(n, dtype)
    up, dn = -hx[:n] > eps * (1.0 + jnp.abs(hx[:n])), -hx[n:2 * n] > eps * (1.0 + jnp.abs(hx[n:2 * n]))
    dn = dn & ~up
    on0 = up | dn
    cm0 = jnp.where(up[:, None], gx[:n], jnp.where(dn[:, None], gx[n:2 * n], 0.0))
    h0 = jnp.where(up, hx[:n], jnp.where(dn, hx[n:2 * n], 0.0))
    mu0 = cholesky_solve_factored(cholesky_factor(mm(cm0, cm0.T) + jnp.diag((~on0).astype(dtype))), -h0)
    crash = jnp.any(on0) & jnp.all(jnp.where(on0, mu0, 0.0) >= 0.0)
    slot0 = jnp.where(up, slots, jnp.where(dn, slots + n, -1)).astype(jnp.int32)
    x, slot, relaxed, optimal, steps = _limits_search(
        gx, hx, gnorm, kind, x_half, jnp.where(crash, -mtv(cm0, mu0), x0), jnp.where(crash, cm0, 0.0),
        jnp.where(crash, slot0, -1).astype(jnp.int32), jnp.where(crash & on0, mu0, 0.0),
        jnp.asarray(iters, jnp.int32), jnp.asarray(eps, dtype))

    # the answer from the final working set, differentiably: u = u_t - W^-1 A^T lam, (A W^-1 A^T) lam = A u_t - b
    u_t = jnp.where(relaxed[m - 1], _halfspace_projection(u_d, fw, g, c), u_d)
    on = slot[:, None] == rows[None, :]                                                    # (n, m)
    empty = slot < 0
    at = jnp.maximum(slot, 0)          # point gathers (the C generator's subset): the working rows' normals
    a_w = jnp.where(empty[:, None], 0.0, normals[at[:, None], slots[None, :]])            # (n, n)
    b_w = jnp.where(empty, 0.0, bounds[at])
    wia = jax.vmap(lambda v: cholesky_solve_factored(fw, v))(a_w)                          # rows W^-1 a_i
    gram = mm(a_w, wia.T) + jnp.diag(empty.astype(dtype))
    lam = cholesky_solve_factored(cholesky_factor(gram), jnp.where(empty, 0.0, mv(a_w, u_t) - b_w))
    u_exact = u_t - mtv(wia, lam)
    converged = optimal & ~jnp.any(relaxed[:2 * n])
    u_search = jnp.clip(ud_s + back_substitution_t(ls, x), lo, hi)
    u = _inside_box(jnp.where(converged, u_exact, u_search), lo, hi)
    act = jnp.any(on, axis=0)
    return LimitProjection(u=u, at_upper=act[:n], at_lower=act[n:2 * n], rows_upper=act[2 * n:2 * n + k],
                           rows_lower=act[2 * n + k:2 * n + 2 * k], half_active=act[m - 1],
                           rows_held=~(relaxed[2 * n:2 * n + k] | relaxed[2 * n + k:2 * n + 2 * k] | alone),
                           held=~relaxed[m - 1], converged=converged, steps=steps)
