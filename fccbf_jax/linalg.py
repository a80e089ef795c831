"""Small dense linear algebra, unrolled for the static sizes of an arm.

``jnp.linalg.solve`` lowers to a LAPACK/cuSOLVER custom call that XLA cannot
fuse with the rest of a scan body; for 6x6 systems the call overhead dominates
the arithmetic (and batched on a GPU it launches its own kernels). These
routines are plain unrolled element-wise code: fusable, vmappable and
differentiable. Sizes are static (Python loops over ``n``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["mv", "mtv", "mm", "dot", "cross", "LU", "lu_factor", "lu_solve", "lu_solve_transpose", "lu_rcond", "solve",
           "Cholesky", "cholesky_factor", "cholesky_solve_factored", "cholesky_solve", "is_positive_definite",
           "forward_substitution", "back_substitution_t"]


# Products are broadcast multiplies and sums, not einsum: a dot_general is its
# own kernel on a GPU (no fusion with its neighbours); these fuse. Measured on
# one H100, float32, batch 262144: 1.03e8 vs 8.0e7 steps/s with einsum.


def mv(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a @ x`` for a (stack of) small matrices."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def mtv(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a.T @ x`` for a matrix ``a`` and vector ``x``."""
    return jnp.sum(a * x[..., :, None], axis=-2)


def mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for (stacks of) small matrices."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def dot(x: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.sum(x * y, axis=-1)


def cross(u: jax.Array, v: jax.Array) -> jax.Array:
    """3-vector cross product, element-wise (``jnp.cross`` lowers to gathers)."""
    return jnp.stack(
        [
            u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
            u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
            u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0],
        ],
        axis=-1,
    )


class LU(NamedTuple):
    """Packed ``P A = L U`` with unit-lower ``L``; ``perm[i]`` = row of ``A`` in row ``i``.

    ``a`` is the factored matrix itself: derivatives of the solves flow through
    it by the custom JVP rules below (``dx = A^-1 (db - dA x)``), never through
    the unrolled factorisation, which keeps reverse mode cheap.
    """

    lu: jax.Array
    perm: jax.Array
    a: jax.Array


def lu_factor(a: jax.Array) -> LU:
    """LU factorisation with partial pivoting of a square ``(n, n)`` matrix.

    Row swaps are done with one-hot selects, not dynamic updates, so the whole
    factorisation stays element-wise and fuses.
    """
    a_in = a
    a = jax.lax.stop_gradient(a)
    n = a.shape[-1]
    idx = jnp.arange(n)
    perm = idx
    for k in range(n - 1):
        col = jnp.where(idx >= k, jnp.abs(a[:, k]), -jnp.ones_like(a[:, k]))
        p = jnp.argmax(col)
        is_k, is_p = idx == k, idx == p
        row_k, row_p = a[k], jnp.sum(jnp.where(is_p[:, None], a, jnp.zeros_like(a)), axis=0)
        a = jnp.where(is_k[:, None], row_p[None, :], jnp.where(is_p[:, None], row_k[None, :], a))
        perm_k, perm_p = perm[k], jnp.sum(jnp.where(is_p, perm, 0))
        perm = jnp.where(is_k, perm_p, jnp.where(is_p, perm_k, perm))
        pivot = a[k, k]
        safe = jnp.where(pivot == 0, jnp.ones_like(pivot), pivot)
        factors = a[k + 1 :, k] / safe
        lower = jnp.concatenate([a[: k + 1, k], factors])
        update = jnp.concatenate([jnp.zeros((k + 1, n), a.dtype),
                                  factors[:, None] * a[k][None, :]], axis=0)
        col_mask = idx > k
        a = jnp.where(col_mask[None, :], a - update, a)
        a = jnp.where((idx == k)[None, :], lower[:, None], a)
    return LU(a, perm, a_in)


def _permute(perm, b):
    """``b[perm]`` without a gather."""
    n = b.shape[-1]
    onehot = perm[:, None] == jnp.arange(n)[None, :]
    return jnp.sum(jnp.where(onehot, b[None, :], jnp.zeros_like(b)[None, :]), axis=1)


def lu_solve(f: LU, b: jax.Array) -> jax.Array:
    """Solve ``A x = b`` for a vector ``b`` given ``lu_factor(A)``."""
    return _lu_solve(f.lu, f.perm, f.a, b)


def lu_solve_transpose(f: LU, b: jax.Array) -> jax.Array:
    """Solve ``A^T x = b`` given ``lu_factor(A)``."""
    return _lu_solve_t(f.lu, f.perm, f.a, b)


def _lu_solve_raw(lu, perm, b):
    n = lu.shape[-1]
    y = _permute(perm, b)
    xs = []
    for i in range(n):  # forward, unit lower
        yi = y[i] - sum((lu[i, j] * xs[j] for j in range(i)), jnp.zeros_like(y[i]))
        xs.append(yi)
    out = [None] * n
    for i in reversed(range(n)):  # backward, upper
        acc = xs[i] - sum((lu[i, j] * out[j] for j in range(i + 1, n)), jnp.zeros_like(y[i]))
        out[i] = acc / lu[i, i]
    return jnp.stack(out)


def _lu_solve_t_raw(lu, perm, b):
    n = lu.shape[-1]
    # A^T = U^T L^T P, so U^T w = b, L^T v = w, x = P^T v
    w = [None] * n
    for i in range(n):
        acc = b[i] - sum((lu[j, i] * w[j] for j in range(i)), jnp.zeros_like(b[i]))
        w[i] = acc / lu[i, i]
    v = [None] * n
    for i in reversed(range(n)):
        v[i] = w[i] - sum((lu[j, i] * v[j] for j in range(i + 1, n)), jnp.zeros_like(b[i]))
    v = jnp.stack(v)
    # x[perm] = v  <=>  x = P^T v
    n_ = v.shape[-1]
    onehot = perm[:, None] == jnp.arange(n_)[None, :]
    return jnp.sum(jnp.where(onehot, v[:, None], jnp.zeros_like(v)[:, None]), axis=0)


def _solve_with_jvp(raw, contract):
    """Wrap a raw solve ``x = A^-1 b`` (or ``A^-T b``) with the rule
    ``dx = A^-1 (db - dA x)``; ``contract`` is ``mv`` (or ``mtv``)."""

    @jax.custom_jvp
    def solve_(lu, perm, a, b):
        return raw(lu, perm, b)

    @solve_.defjvp
    def _jvp(primals, tangents):
        lu, perm, a, b = primals
        _, _, da, db = tangents  # custom_jvp instantiates zero tangents
        x = raw(lu, perm, b)
        return x, raw(lu, perm, db - contract(da, x))

    return solve_


_lu_solve = _solve_with_jvp(_lu_solve_raw, mv)
_lu_solve_t = _solve_with_jvp(_lu_solve_t_raw, mtv)


def lu_rcond(f: LU) -> jax.Array:
    """Cheap conditioning indicator ``min |u_ii| / max |u_ii|`` (0 when singular)."""
    d = jnp.abs(jnp.diagonal(f.lu))
    return jnp.min(d) / jnp.maximum(jnp.max(d), jnp.finfo(d.dtype).tiny)


def solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^{-1} b`` for a small square ``a`` and vector ``b`` (partial pivoting)."""
    return lu_solve(lu_factor(a), b)


class Cholesky(NamedTuple):
    """Lower factor ``l`` of ``m = l l^T`` and ``m`` itself (for the derivative)."""

    l: jax.Array
    m: jax.Array


def cholesky_factor(m: jax.Array) -> Cholesky:
    """Cholesky factorisation of a small symmetric positive-definite matrix."""
    m_in = m
    m = jax.lax.stop_gradient(m)
    n = m.shape[-1]
    l = [[None] * n for _ in range(n)]
    for j in range(n):
        s = m[j, j] - sum((l[j][k] ** 2 for k in range(j)), jnp.zeros_like(m[j, j]))
        l[j][j] = jnp.sqrt(s)
        for i in range(j + 1, n):
            s = m[i, j] - sum((l[i][k] * l[j][k] for k in range(j)), jnp.zeros_like(m[i, j]))
            l[i][j] = s / l[j][j]
    zero = jnp.zeros_like(m[0, 0])
    low = jnp.stack([jnp.stack([l[i][j] if j <= i else zero for j in range(n)]) for i in range(n)])
    return Cholesky(low, m_in)


def is_positive_definite(m: jax.Array) -> jax.Array:
    """Whether a small symmetric ``m`` is positive definite: every Cholesky pivot positive (a NaN pivot is not)."""
    return jnp.all(jnp.diagonal(cholesky_factor(m).l) > 0)


def cholesky_solve_factored(c: Cholesky, b: jax.Array) -> jax.Array:
    """``m^{-1} b`` given ``c = cholesky_factor(m)``."""
    return _chol_solve(c.l, c.m, b)


@jax.custom_jvp
def _chol_solve(l, m, b):
    return _chol_solve_raw(l, b)


@_chol_solve.defjvp
def _chol_solve_jvp(primals, tangents):
    l, m, b = primals
    _, dm, db = tangents
    x = _chol_solve_raw(l, b)
    return x, _chol_solve_raw(l, db - mv(dm, x))


def _chol_solve_raw(l, b):
    return back_substitution_t(l, forward_substitution(l, b))


def forward_substitution(l: jax.Array, b: jax.Array) -> jax.Array:
    """``L^-1 b`` for a lower-triangular ``l`` ``(n, n)`` and ``b`` ``(n,)`` or ``(n, m)`` (unrolled; no
    derivative rule of its own)."""
    n = l.shape[-1]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((l[i, k] * y[k] for k in range(i)), jnp.zeros_like(b[i]))) / l[i, i]
    return jnp.stack(y)


def back_substitution_t(l: jax.Array, y: jax.Array) -> jax.Array:
    """``L^-T y`` for a lower-triangular ``l`` ``(n, n)`` and ``y`` ``(n,)`` or ``(n, m)`` (unrolled)."""
    n = l.shape[-1]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((l[k, i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(y[i]))) / l[i, i]
    return jnp.stack(x)


def cholesky_solve(m: jax.Array, b: jax.Array) -> jax.Array:
    """``m^{-1} b`` for a small symmetric positive-definite ``m`` (a mass matrix)."""
    return cholesky_solve_factored(cholesky_factor(m), b)
