"""Hand-written C for named JAX functions: the C generator calls these instead of translating them.

:mod:`.codegen` translates a jaxpr equation by equation, each into loops over its whole arrays. For
straight-line arithmetic that is as fast as hand-written C; for a search loop it is not. The body of
:func:`fccbf_jax.control.qp.project_limits`'s dual active-set search, translated that way, is about 6,000
lines that touch every row and slot at every step (a one-hot select per index, a mask per working-set
test): 2.7 us a step on this project's 2-core VM, 14 steps on a median sample of the Panda's franka loop.
Here the same steps are written once in C, with indices instead of one-hot masks, and the Gram matrix of
the working rows kept up to date as rows come and go (the same sums in the same order as computing it
afresh, so the steps are the translation's bit for bit) instead of recomputed at every step.

A kernel is registered under the name of a ``jax.jit``-wrapped function (``jit`` equations carry their
function's name); :meth:`codegen._Emitter.eqn` looks the name up before it inlines a ``jit``, so every
other translator (the lane-wise vector C of :mod:`.vector_c`, XLA itself) still sees the JAX function. The
kernel must compute what the JAX function computes, in the same order of operations where a rounding
could change a decision: ``tests/test_qp.py`` checks the generated C of the projection against the
compiled XLA one, and ``benchmarks/latency.py`` does on the Panda's recorded states.

Registered, each in float64 and float32: :data:`fccbf_jax.control.qp.LIMITS_SEARCH` (``fccbf_limits_search``)
and :data:`fccbf_jax.control.qp.BOX_SEARCH` (``fccbf_box_search``).
"""

from __future__ import annotations

import types

import numpy as np

__all__ = ["KERNELS", "limits_search_source", "box_search_source"]

#: the largest working set (joints) and row count the kernel's local arrays hold
MAX_N, MAX_M = 16, 128

_CHOLESKY = r"""
#ifndef FCCBF_CHOLESKY_@S@
#define FCCBF_CHOLESKY_@S@
/* The kernels' n x n Cholesky factor (in place, lower triangle of l) and solve, the operations in the order of
   fccbf_jax.linalg.cholesky_factor and cholesky_solve_factored (so the searches take the translation's steps). */
static void fccbf_cholesky_@S@(int n, @T@ *l) {
    for (int j = 0; j < n; j++) {
        @T@ s = 0;
        for (int k = 0; k < j; k++) s = s + l[j * n + k] * l[j * n + k];
        l[j * n + j] = sqrt(l[j * n + j] - s);
        for (int i = j + 1; i < n; i++) {
            @T@ t = 0;
            for (int k = 0; k < j; k++) t = t + l[i * n + k] * l[j * n + k];
            l[i * n + j] = (l[i * n + j] - t) / l[j * n + j];
        }
    }
}

/* x = (l l^T)^-1 b; y: scratch of n */
static void fccbf_cholesky_solve_@S@(int n, const @T@ *l, const @T@ *b, @T@ *y, @T@ *x) {
    for (int i = 0; i < n; i++) {
        @T@ s = 0;
        for (int k = 0; k < i; k++) s = s + l[i * n + k] * y[k];
        y[i] = (b[i] - s) / l[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) {
        @T@ s = 0;
        for (int k = i + 1; k < n; k++) s = s + l[k * n + i] * x[k];
        x[i] = (y[i] - s) / l[i * n + i];
    }
}
#endif
"""

_LIMITS_SEARCH = r"""
/* The dual active-set search of fccbf_jax.control.qp.project_limits (_limits_search_impl), step for step:
   rows gx x <= hx (m x n, row-major), gnorm their norms, kind their class (0 box, 1 joint rows, 2 the
   half-space, the last row); from the working set slot0 (n slots, -1 empty; cm0 its normals, lam0 its
   multipliers) at x0; at most iters steps. Out: x, slot, relaxed (m), optimal, steps. */
static void fccbf_limits_search_@S@(int n, int m, const @T@ *gx, const @T@ *hx, const @T@ *gnorm,
        const int32_t *kind, const @T@ *x_half, const @T@ *x0, const @T@ *cm0, const int32_t *slot0,
        const @T@ *lam0, int32_t iters, @T@ eps, @T@ *x, int32_t *slot, uint8_t *relaxed, uint8_t *optimal_out,
        int32_t *steps_out) {
    @T@ cm[@MN@ * @MN@], gram[@MN@ * @MN@], lam[@MN@], xt[@MN@], z[@MN@], r[@MN@], rhs[@MN@], y[@MN@];
    @T@ l[@MN@ * @MN@], np_[@MN@];
    uint8_t in_work[@MM@], elig[@MM@];
    @T@ viol[@MM@];
    @T@ lam_p = 0;
    int32_t p = -1, it = 0;
    int optimal = 0;
    const @T@ inf = (@T@)INFINITY;
    for (int i = 0; i < n; i++) {
        x[i] = x0[i]; slot[i] = slot0[i]; lam[i] = lam0[i]; xt[i] = 0;
        for (int j = 0; j < n; j++) cm[i * n + j] = cm0[i * n + j];
    }
    for (int j = 0; j < m; j++) relaxed[j] = 0;
    /* the working rows' Gram matrix, kept up to date as rows come and go (the same sums, in the same order,
       as computing it afresh each step) */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            @T@ g = 0;
            for (int k = 0; k < n; k++) g = g + cm[i * n + k] * cm[j * n + k];
            gram[i * n + j] = g;
        }
    while (!optimal && it < iters) {
        /* the rows in the working set; the most violated row of the most important class not in it */
        for (int j = 0; j < m; j++) in_work[j] = 0;
        for (int s = 0; s < n; s++) if (slot[s] >= 0 && slot[s] < m) in_work[slot[s]] = 1;
        @T@ xx = 0;
        for (int i = 0; i < n; i++) xx = xx + x[i] * x[i];
        const @T@ xn = sqrt(xx);
        int kmin = 3;
        for (int j = 0; j < m; j++) {
            elig[j] = 0;
            if (relaxed[j] || in_work[j]) continue;
            @T@ v = 0;
            for (int i = 0; i < n; i++) v = v + gx[j * n + i] * x[i];
            v = v - hx[j];
            const @T@ tol = eps * (((@T@)1 + fabs(hx[j])) + gnorm[j] * xn);
            if (!(v > tol)) continue;
            elig[j] = 1; viol[j] = v;
            if (kind[j] < kmin) kmin = kind[j];
        }
        const int any_elig = kmin < 3;
        int32_t pick = 0;
        @T@ best = -inf;
        for (int j = 0; j < m; j++)
            if (elig[j] && kind[j] == kmin) { const @T@ q = viol[j] / gnorm[j]; if (q > best) { best = q; pick = j; } }
        const int have_p = p >= 0;
        optimal = !have_p && !any_elig;
        const int32_t pp = have_p ? p : pick;
        for (int i = 0; i < n; i++) np_[i] = gx[pp * n + i];
        /* r: the new row's normal in the working rows (their Gram matrix, an empty slot's row the
           identity's); z: the part off them */
        for (int i = 0; i < n; i++) {
            for (int j = 0; j <= i; j++) {
                @T@ g = gram[i * n + j];
                if (i == j) g = g + (@T@)(slot[i] < 0);
                l[i * n + j] = g;
            }
            @T@ b = 0;
            for (int k = 0; k < n; k++) b = b + cm[i * n + k] * np_[k];
            rhs[i] = b;
        }
        fccbf_cholesky_@S@(n, l);
        fccbf_cholesky_solve_@S@(n, l, rhs, y, r);
        @T@ rmax = 0;
        for (int s = 0; s < n; s++) { if (slot[s] < 0) r[s] = 0; if (fabs(r[s]) > rmax) rmax = fabs(r[s]); }
        @T@ zn = 0, npn = 0, viol_p = 0;
        for (int i = 0; i < n; i++) {
            @T@ t = 0;
            for (int s = 0; s < n; s++) t = t + cm[s * n + i] * r[s];
            z[i] = np_[i] - t;
            zn = zn + z[i] * z[i];
            npn = npn + np_[i] * np_[i];
            viol_p = viol_p + np_[i] * x[i];
        }
        viol_p = viol_p - hx[pp];
        /* z is zero where the working set is full (n independent rows span the space: what rounding leaves
           of it is not a direction, and a full step along it would overwrite a working row) */
        int nfree = 0;
        for (int s = 0; s < n; s++) nfree += slot[s] < 0;
        const int z_zero = nfree == 0 || zn <= eps * npn;
        if (z_zero) for (int i = 0; i < n; i++) z[i] = 0;
        const @T@ t_full = z_zero ? inf : viol_p / zn;
        const @T@ tol_r = eps * ((@T@)1 + rmax);
        int k1 = 0;
        @T@ t_part = inf;
        for (int s = 0; s < n; s++)
            if (slot[s] >= 0 && r[s] > tol_r && lam[s] / r[s] < t_part) { t_part = lam[s] / r[s]; k1 = s; }
        @T@ t = t_full < t_part ? t_full : t_part;
        const int infeasible = !optimal && isinf(t);
        const int full = !optimal && !infeasible && t_full <= t_part;
        const int partial = !optimal && !infeasible && !full;
        if (infeasible || optimal) t = 0;
        if (infeasible) {
            /* no common point of the new row and the working rows it combines: the least important of them
               gives way (the new row where it ties), and the search restarts without it */
            int k_slot = -1, j_slot = 0;
            for (int s = 0; s < n; s++)
                if (slot[s] >= 0 && r[s] < -tol_r && kind[slot[s]] > k_slot) { k_slot = kind[slot[s]]; j_slot = s; }
            const int32_t gives = k_slot > kind[pp] ? slot[j_slot] : pp;
            relaxed[gives] = 1;
            if (gives == m - 1) for (int i = 0; i < n; i++) xt[i] = x_half[i];
            for (int i = 0; i < n; i++) {
                x[i] = xt[i]; slot[i] = -1; lam[i] = 0;
                for (int j = 0; j < n; j++) { cm[i * n + j] = 0; gram[i * n + j] = 0; }
            }
            p = -1; lam_p = 0;
            it++;
            continue;
        }
        /* a step: full adds the row to the first empty slot, partial drops the working row whose multiplier
           reached zero first */
        for (int i = 0; i < n; i++) { x[i] = x[i] - t * z[i]; lam[i] = lam[i] - t * r[i]; }
        const @T@ lam_p_n = lam_p + t;
        if (full) {
            int e = 0;
            for (int s = 0; s < n; s++) if (slot[s] < 0) { e = s; break; }
            slot[e] = pp; lam[e] = lam_p_n;
            for (int i = 0; i < n; i++) {
                cm[e * n + i] = np_[i];
                gram[e * n + i] = gram[i * n + e] = i == e ? npn : rhs[i];   /* rhs: the old rows times np_ */
            }
            p = -1; lam_p = 0;
        } else {
            if (partial) {
                slot[k1] = -1; lam[k1] = 0;
                for (int i = 0; i < n; i++) { cm[k1 * n + i] = 0; gram[k1 * n + i] = gram[i * n + k1] = 0; }
            }
            p = pp; lam_p = lam_p_n;
        }
        it++;
    }
    *optimal_out = (uint8_t)optimal;
    *steps_out = it;
}
"""


_BOX_SEARCH = r"""
/* The primal active-set search of fccbf_jax.control.qp.project_box_halfspace (_box_search_impl), step for
   step: min 1/2 |u - ud|_W^2 s.t. g^T u <= c, lo <= u <= hi from the feasible u0 (bounds at_lo0 / at_hi0
   held), at most iters steps. Out: u, at_lo, at_hi, half, optimal. */
static void fccbf_box_search_@S@(int n, const @T@ *w, const @T@ *g, const @T@ *lo, const @T@ *hi, const @T@ *ud,
        @T@ c, const @T@ *u0, const uint8_t *at_lo0, const uint8_t *at_hi0, int32_t iters, @T@ eps, @T@ scale_u,
        @T@ eps_eqp, @T@ *u, uint8_t *at_lo, uint8_t *at_hi, uint8_t *half_out, uint8_t *optimal_out) {
    @T@ l[@MN@ * @MN@], q[@MN@], d[@MN@], y[@MN@], p0[@MN@], wg[@MN@], p[@MN@], rhs[@MN@];
    const @T@ inf = (@T@)INFINITY;
    int half = 0, optimal = 0;
    int32_t it = 0;
    for (int i = 0; i < n; i++) { u[i] = u0[i]; at_lo[i] = at_lo0[i]; at_hi[i] = at_hi0[i]; }
    while (!optimal && it < iters) {
        for (int i = 0; i < n; i++) {
            d[i] = (@T@)!(at_lo[i] || at_hi[i]);
            @T@ t = 0;
            for (int j = 0; j < n; j++) t = t + w[i * n + j] * (u[j] - ud[j]);
            q[i] = t;
        }
        /* the step on the free set: the masked Hessian factored as fccbf_jax.linalg.cholesky_factor */
        for (int i = 0; i < n; i++)
            for (int j = 0; j <= i; j++) l[i * n + j] = (w[i * n + j] * d[i]) * d[j] + (i == j ? (@T@)1 - d[i] : (@T@)0);
        fccbf_cholesky_@S@(n, l);
        for (int i = 0; i < n; i++) rhs[i] = q[i] * d[i];
        fccbf_cholesky_solve_@S@(n, l, rhs, y, p0);
        for (int i = 0; i < n; i++) rhs[i] = g[i] * d[i];
        fccbf_cholesky_solve_@S@(n, l, rhs, y, wg);
        @T@ den = 0, ggd = 0, gp0 = 0;
        for (int i = 0; i < n; i++) {
            p0[i] = -p0[i];
            den = den + g[i] * wg[i]; ggd = ggd + (g[i] * g[i]) * d[i]; gp0 = gp0 + g[i] * p0[i];
        }
        const int ok = half && den > eps_eqp * (ggd > (@T@)1e-300 ? ggd : (@T@)1e-300);
        const @T@ nu = ok ? gp0 / den : (@T@)0;
        @T@ pmax = 0;
        for (int i = 0; i < n; i++) { p[i] = p0[i] - nu * wg[i]; if (fabs(p[i]) > pmax) pmax = fabs(p[i]); }
        const int small = pmax <= eps * scale_u;
        /* p = 0: the multipliers; the most negative one leaves the working set (none: optimal) */
        @T@ gmax = 0, mmin = inf;
        int worst_b = 0;
        for (int i = 0; i < n; i++) {
            const @T@ gr = q[i] + (half ? nu : (@T@)0) * g[i];
            if (fabs(gr) > gmax) gmax = fabs(gr);
            const @T@ mu = at_hi[i] ? -gr : (at_lo[i] ? gr : inf);
            if (mu < mmin) { mmin = mu; worst_b = i; }
        }
        const @T@ tol_m = eps * ((@T@)1 + gmax);
        const @T@ mult_h = half ? nu : inf;
        const int drop_h = half && mult_h < -tol_m && mult_h <= mmin;
        const int drop_b = !drop_h && mmin < -tol_m;
        optimal = small && !drop_h && !drop_b;
        /* p != 0: step to the first blocking row */
        @T@ gp = 0, gu = 0, rmin = inf;
        int jb = 0;
        for (int i = 0; i < n; i++) {
            gp = gp + g[i] * p[i]; gu = gu + g[i] * u[i];
            const int fr = !(at_lo[i] || at_hi[i]);
            const @T@ rh = fr && p[i] > 0 ? (hi[i] - u[i]) / p[i] : inf;
            const @T@ rl = fr && p[i] < 0 ? (lo[i] - u[i]) / p[i] : inf;
            const @T@ rb = rh < rl ? rh : rl;
            if (rb < rmin) { rmin = rb; jb = i; }
        }
        const @T@ r_h = !half && gp > 0 ? (c - gu) / gp : inf;
        @T@ alpha = rmin < r_h ? rmin : r_h;
        alpha = alpha < 0 ? (@T@)0 : (alpha > 1 ? (@T@)1 : alpha);
        const int block_h = r_h <= rmin;
        const int blocked = alpha < 1;
        for (int i = 0; i < n; i++) {
            const int hit_hi = !small && blocked && !block_h && i == jb && p[i] > 0;
            const int hit_lo = !small && blocked && !block_h && i == jb && p[i] < 0;
            if (!small) u[i] = u[i] + alpha * p[i];
            if (hit_hi) u[i] = hi[i]; else if (hit_lo) u[i] = lo[i];
            if (small) {
                if (drop_b && i == worst_b) { at_hi[i] = 0; at_lo[i] = 0; }
            } else {
                at_hi[i] = at_hi[i] || hit_hi; at_lo[i] = at_lo[i] || hit_lo;
            }
        }
        half = small ? half && !drop_h : half || (blocked && block_h);
        it++;
    }
    *half_out = (uint8_t)half;
    *optimal_out = (uint8_t)optimal;
}
"""


def _source(template: str, ctype: str) -> str:
    suffix = {"double": "f64", "float": "f32"}[ctype]
    f = "f" if ctype == "float" else ""            # fabsf / sqrtf: no round trip through double
    text = (_CHOLESKY + template).replace("fabs(", f"fabs{f}(").replace("sqrt(", f"sqrt{f}(")
    return (text.replace("@T@", ctype).replace("@S@", suffix).replace("@MN@", str(MAX_N))
            .replace("@MM@", str(MAX_M)))


def box_search_source(ctype: str) -> str:
    """The box search's C for ``double`` or ``float``: ``fccbf_box_search_f64`` / ``_f32``."""
    return _source(_BOX_SEARCH, ctype)


def limits_search_source(ctype: str) -> str:
    """The search's C for ``double`` or ``float``: ``fccbf_limits_search_f64`` / ``_f32``."""
    return _source(_LIMITS_SEARCH, ctype)


def _copy_in(em, arrays, names, types):
    for a, name, t in zip(arrays, names, types):
        em.line(f"{t} ks_{name}[{max(a.size, 1)}];")
        em.line(f"for (int i = 0; i < {max(a.size, 1)}; i++) ks_{name}[i] = ({t}){a.at('i')};")


def _copy_out(em, pairs, ctype_of):
    """Each kernel output ``(out, local, size)`` written from the kernel's local array (``size`` elements;
    0: the scalar ``local`` itself), cast to the output's C type."""
    for out, local, size in pairs:
        t = ctype_of(out.dtype)
        if size:
            em.line(f"for (int i = 0; i < {size}; i++) {out.name}[i] = ({t}){local}[i];")
        else:
            em.line(f"{out.name}[0] = ({t}){local};")


def _emit_limits_search(em, ins, avals, ctype_of):
    """The call of the search for the jit equation ``(gx, hx, gnorm, kind, x_half, x0, cm0, slot0, lam0,
    iters, eps) -> (x, slot, relaxed, optimal, steps)``; ``None`` where the kernel does not apply (the
    generator then translates the JAX function)."""
    gx = ins[0]
    if len(ins) != 11 or len(gx.shape) != 2:
        return None
    m, n = gx.shape
    dtype = np.dtype(gx.dtype)
    if dtype not in (np.float64, np.float32) or n > MAX_N or m > MAX_M:
        return None
    ct = ctype_of(dtype)
    em.helpers.add(limits_search_source(ct))
    outs = [em.new(av.shape, av.dtype) for av in avals]
    names = ("gx", "hx", "gn", "kd", "xh", "x0", "cm", "sl", "lm")
    types = (ct, ct, ct, "int32_t", ct, ct, ct, "int32_t", ct)
    em.line("{ /* kernel fccbf_limits_search */")
    em.depth += 1
    _copy_in(em, ins[:9], names, types)
    x, slot, relaxed, optimal, steps = outs
    em.line(f"int32_t ks_slot[{n}]; uint8_t ks_rel[{m}], ks_opt; int32_t ks_steps;")
    em.line(f"fccbf_limits_search_{'f64' if ct == 'double' else 'f32'}({n}, {m}, ks_gx, ks_hx, ks_gn, ks_kd, "
            f"ks_xh, ks_x0, ks_cm, ks_sl, ks_lm, (int32_t){ins[9].at('0')}, ({ct}){ins[10].at('0')}, "
            f"{x.name}, ks_slot, ks_rel, &ks_opt, &ks_steps);")
    _copy_out(em, ((slot, "ks_slot", n), (relaxed, "ks_rel", m), (optimal, "ks_opt", 0), (steps, "ks_steps", 0)),
              ctype_of)
    em.depth -= 1
    em.line("}")
    return outs


def _emit_box_search(em, ins, avals, ctype_of):
    """The call of the box search for the jit equation ``(w, g, lo, hi, ud, c, u0, at_lo0, at_hi0, iters, eps,
    scale_u) -> (u, at_lo, at_hi, half, optimal)``; ``None`` where the kernel does not apply."""
    w = ins[0]
    if len(ins) != 12 or len(w.shape) != 2:
        return None
    n = w.shape[0]
    dtype = np.dtype(w.dtype)
    if dtype not in (np.float64, np.float32) or n > MAX_N:
        return None
    ct = ctype_of(dtype)
    em.helpers.add(box_search_source(ct))
    outs = [em.new(av.shape, av.dtype) for av in avals]
    u, at_lo, at_hi, half, optimal = outs
    em.line("{ /* kernel fccbf_box_search */")
    em.depth += 1
    _copy_in(em, ins[:9], ("w", "g", "lo", "hi", "ud", "c", "u0", "al", "ah"),
             (ct, ct, ct, ct, ct, ct, ct, "uint8_t", "uint8_t"))
    em.line(f"uint8_t ks_lo_o[{n}], ks_hi_o[{n}], ks_half, ks_opt;")
    eps_eqp = _literal_eps(dtype)
    em.line(f"fccbf_box_search_{'f64' if ct == 'double' else 'f32'}({n}, ks_w, ks_g, ks_lo, ks_hi, ks_ud, ks_c[0], "
            f"ks_u0, ks_al, ks_ah, (int32_t){ins[9].at('0')}, ({ct}){ins[10].at('0')}, ({ct}){ins[11].at('0')}, "
            f"{eps_eqp}, {u.name}, ks_lo_o, ks_hi_o, &ks_half, &ks_opt);")
    _copy_out(em, ((at_lo, "ks_lo_o", n), (at_hi, "ks_hi_o", n), (half, "ks_half", 0), (optimal, "ks_opt", 0)),
              ctype_of)
    em.depth -= 1
    em.line("}")
    return outs


def _literal_eps(dtype) -> str:
    """``1e3 * finfo(dtype).eps`` exactly, as a C literal (the threshold of ``qp._eqp_step``)."""
    v = 1e3 * np.finfo(dtype).eps
    return float(np.asarray(v, dtype)).hex() + ("f" if np.dtype(dtype) == np.float32 else "")


#: name of a ``jax.jit``-wrapped function -> ``emit(emitter, ins, avals, ctype_of)`` (returns the
#: outputs, or ``None`` to translate the function itself)
KERNELS = types.MappingProxyType({"fccbf_limits_search": _emit_limits_search, "fccbf_box_search": _emit_box_search})
