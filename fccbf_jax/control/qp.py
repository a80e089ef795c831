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
hold together is kept, and the rest are dropped (their rows reported in ``QPSolution.dropped``). The
filter puts joint limits and the force limit first and the torque box last.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["QPSolution", "least_distance", "solve_qp"]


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
