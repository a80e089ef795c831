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
  :mod:`fccbf_jax.deploy.codegen` does not translate it: this solver is not on the real-time path yet);
* the answer is then recomputed from its active set by one equality-constrained solve, outside the search,
  so that its derivative is the exact one of the solution wherever the active set does not change (the
  search itself is not differentiated).

Where the rows cannot all hold (``QPSolution.feasible`` is false), :func:`solve_qp` keeps the rows in the
order of their priority, ``priority`` ascending (0 first): the longest prefix of priority classes that can
hold together is kept, and the rest are dropped (their rows reported in ``QPSolution.dropped``).

The controller's filter uses :func:`project_box_halfspace` instead: the barrier's half-space and the torque
box only (the torque and rate limits), whose steps are ``n x n`` (not ``m x m``) systems on
:mod:`fccbf_jax.linalg`'s unrolled code, so it compiles in seconds and the C generator translates it
(``docs/real_loop.md``, "The torque and rate limits inside the filter"). :func:`solve_qp` (general rows,
priorities; ``jnp.linalg``) is not on the real-time path.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..linalg import cholesky_factor, cholesky_solve_factored, mv

__all__ = ["QPSolution", "least_distance", "solve_qp", "BoxProjection", "project_box_halfspace"]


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
    steps at most (default ``4 (n + 1)``) that the C generator translates. The answer is then recomputed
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
    wg_full = cholesky_solve_factored(cholesky_factor(w), g)
    u_half = u_d - wg_full * jnp.maximum(jnp.sum(g * u_d) - c, 0.0) / jnp.sum(g * wg_full)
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
    u = jnp.where(optimal, z + p0 - nu * wg, u_search)
    return BoxProjection(u=u, at_lower=at_lo, at_upper=at_hi, half_active=half, held=held, converged=optimal)
