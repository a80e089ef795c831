"""Batch-minor evaluation of a per-example function: every scalar of the model one vector over the batch.

``jax.vmap`` of the library's per-example code puts the batch first: a
``(B, 6, 6)`` mass matrix, and each of the step's few thousand scalar
operations (the recursions and solves are unrolled, :mod:`fccbf_jax.linalg`)
reads its operands with a stride of 36 elements. XLA then compiles a step of
the closed loop into about 300 fused kernels whose inner loops do not
vectorise across the batch.

:func:`batch_minor` evaluates the same function's jaxpr with another
representation: every scalar of every intermediate is its own ``(B,)``
vector (a *lane*), kept in a NumPy object array of the intermediate's
shape. Slices, reshapes, transposes, stacks, broadcasts and gathers with
constant indices only rearrange lanes at trace time and emit nothing; what
remains is element-wise arithmetic on contiguous ``(B,)`` vectors, which XLA
fuses into a few wide kernels. Products and reductions over the small axes
(``dot_general``, ``reduce_sum``, ``argmax``) become sums and selects of lanes.

One source of truth: the physics stays the per-example code; this module
only changes how its jaxpr is evaluated. ``batch_minor(f)(*args)`` equals
``jax.vmap(f, in_axes=-1, out_axes=-1)(*args)`` up to summation order
(``tests/test_lanes.py`` checks the closed loop to 1e-12 in float64).

What it takes:

* Large intermediates (per-example size above ``PACKED_SIZE``, e.g. a
  trajectory of 3000 samples) stay ``(..., B)`` arrays and their operations
  go through ``jax.vmap`` with the batch last.
* ``scan`` bodies are evaluated lane-wise, with the carry and the per-step
  slices as ``(..., B)`` arrays between iterations.
* ``cond`` evaluates every branch and selects, except a branch chosen by the
  platform (``platform_index``: the default backend's).
* Differentiate first, then batch: ``batch_minor(jax.value_and_grad(loss))``.
  A ``custom_jvp`` rule inside the function is evaluated as its primal and
  cannot be differentiated afterwards (it raises rather than give a wrong
  derivative).
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

__all__ = ["batch_minor", "PACKED_SIZE", "LaneError"]

#: Per-example size above which an intermediate stays one ``(..., B)`` array instead of lanes.
PACKED_SIZE = 128


class LaneError(ValueError):
    """A jaxpr :func:`batch_minor` cannot evaluate (the message names the primitive)."""


# --------------------------------------------------------------------------------------------------------
# values: lanes (object arrays of () or (B,) elements) or packed arrays (shape + (B,), or shape if unbatched)


class _Packed:
    __slots__ = ("array", "batched", "shape")

    def __init__(self, array, batched, shape):
        self.array, self.batched, self.shape = array, batched, tuple(shape)


def _is_const(e) -> bool:
    return isinstance(e, np.generic)


_ELEMENTWISE = {
    "neg", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "sqrt",
    "rsqrt", "cbrt", "exp", "exp2", "expm1", "log", "log1p", "floor", "ceil", "round", "logistic", "erf", "erfc",
    "erf_inv", "lgamma", "digamma", "square", "is_finite", "sign", "abs", "not", "integer_pow", "convert_element_type",
    "add", "add_any", "sub", "mul", "div", "rem", "atan2", "pow", "nextafter", "max", "min", "eq", "ne", "lt", "le",
    "gt", "ge", "and", "or", "xor", "shift_left", "shift_right_arithmetic", "shift_right_logical", "select_n", "clamp",
    "real", "imag", "conj", "population_count", "clz", "reduce_precision", "copy", "copy_p",
}
_IDENTITY = {"reshape", "squeeze", "expand_dims"}          # same elements in C order, another shape
_PASS = {"stop_gradient", "optimization_barrier"}             # element by element, one call for all
_INLINE = {"pjit": "jaxpr", "jit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
           "checkpoint": "jaxpr", "remat": "jaxpr"}
_CUSTOM = {"custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr"}


def scan_counts(eqn) -> tuple[int, int]:
    """``(consts, carry)``: how many of a ``scan`` equation's operands are constants and how many the
    carry (the rest are the scanned inputs). JAX up to 0.10 names them (``num_consts``, ``num_carry``);
    JAX 0.11 gives the operands' three groups instead (``ft_in``, a flat tree whose ``elts`` are the
    constants, the carry and the inputs, each of one leaf per operand). Any other layout is refused with
    :class:`LaneError`, so that a JAX that changes it again fails here, loudly (``tests/test_lanes.py``)."""
    p = eqn.params
    if "num_consts" in p and "num_carry" in p:
        return int(p["num_consts"]), int(p["num_carry"])
    groups = getattr(p.get("ft_in"), "elts", None)   # jax 0.11: a flat tree of (consts, carry, xs)
    if isinstance(groups, tuple) and len(groups) == 3 and sum(len(g) for g in groups) == len(eqn.invars):
        return len(groups[0]), len(groups[1])
    raise LaneError(f"scan: this JAX ({jax.__version__}) gives a scan's operands as {sorted(p)}, which the "
                    "lane-wise evaluator does not know; use the vmap engine")


class LaneEvaluator:
    def __init__(self, batch: int, rewrites: dict | None = None, packed_size: int | None = None):
        self.batch = batch
        self.packed_size = PACKED_SIZE if packed_size is None else packed_size
        self.memo: dict = {}
        self.rewrites = rewrites or {}   # primitive name -> fn(evaluator, elements, params): exact equivalents

    @staticmethod
    def dtype_of(e):
        return _dtype(e)

    # -- conversions -------------------------------------------------------------------------------------
    def const_lanes(self, value, dtype) -> np.ndarray:
        value = np.asarray(value, dtype)
        out = np.empty(value.shape, object)
        for idx in np.ndindex(value.shape):
            out[idx] = value[idx]
        return out

    def lanes(self, v) -> np.ndarray:
        if isinstance(v, np.ndarray):
            return v
        out = np.empty(v.shape, object)
        for idx in np.ndindex(v.shape):
            out[idx] = v.array[idx]
        return out

    def widen(self, e, dtype=None):
        """One element as a ``(B,)`` vector."""
        e = jnp.asarray(e, dtype)
        return e if e.shape == (self.batch,) else lax.broadcast_in_dim(e, (self.batch,), ())

    def pack(self, v, dtype, batched=None) -> _Packed:
        if isinstance(v, _Packed):
            if batched and not v.batched:
                arr = lax.broadcast_in_dim(v.array, v.shape + (self.batch,), tuple(range(len(v.shape))))
                return _Packed(arr, True, v.shape)
            return v
        flat = list(v.reshape(-1))
        is_b = any(np.shape(e) == (self.batch,) for e in flat) if batched is None else batched
        if not flat:
            shape = v.shape + ((self.batch,) if is_b else ())
            return _Packed(jnp.zeros(shape, dtype), is_b, v.shape)
        if is_b:
            arr = jnp.stack([self.widen(e, dtype) for e in flat]).reshape(v.shape + (self.batch,))
        else:
            arr = jnp.stack([jnp.asarray(e, dtype) for e in flat]).reshape(v.shape)
        return _Packed(arr, is_b, v.shape)

    def output(self, v, aval):
        """A value as the caller's ``(*shape, B)`` array."""
        return self.pack(v, aval.dtype, batched=True).array

    # -- element operations ----------------------------------------------------------------------------
    def bind(self, prim, elems, params):
        """One primitive on elements: constants folded, exact identities (``x * 1``, ``x + 0``, a
        select on a constant) resolved, a repeated operation on the same elements shared."""
        if all(_is_const(e) for e in elems):
            with jax.ensure_compile_time_eval():
                out = prim.bind(*[np.asarray(e) for e in elems], **params)
            return np.asarray(out)[()]
        simple = _identity(prim.name, elems)
        if simple is not None:
            return simple
        try:
            key = (prim, tuple(_key(e) for e in elems), tuple(sorted((k, _hashable(v)) for k, v in params.items())))
            hash(key)
        except TypeError:
            key = None
        if key is not None and key in self.memo:
            return self.memo[key][0]
        if any(np.shape(e) == (self.batch,) for e in elems):
            args = [e if np.shape(e) == (self.batch,) else self.widen(e, _dtype(e)) for e in elems]
        else:
            args = [jnp.asarray(e) if _is_const(e) else e for e in elems]
        out = prim.bind(*args, **params)
        if key is not None:
            self.memo[key] = (out, elems)    # the elements kept alive, so that their ids stay theirs
        return out

    def elementwise(self, eqn, ins):
        shape = eqn.outvars[0].aval.shape
        arrs = [np.broadcast_to(self.lanes(x), shape) if np.ndim(self.lanes(x)) <= len(shape) else self.lanes(x)
                for x in ins]
        outs = [np.empty(shape, object) for _ in eqn.outvars]
        multi = len(eqn.outvars) > 1
        rewrite = self.rewrites.get(eqn.primitive.name)
        for idx in np.ndindex(shape):
            elems = [a[idx] for a in arrs]
            r = NotImplemented
            if rewrite is not None and not all(_is_const(e) for e in elems):
                r = rewrite(self, elems, eqn.params)
            if r is NotImplemented:
                r = self.bind(eqn.primitive, elems, eqn.params)
            if multi:
                for o, ri in zip(outs, r):
                    o[idx] = ri
            else:
                outs[0][idx] = r
        return outs

    def fold(self, prim, elems, params=None):
        acc = elems[0]
        for e in elems[1:]:
            acc = self.bind(prim, [acc, e], params or {})
        return acc

    # -- the interpreter --------------------------------------------------------------------------------
    def run(self, jaxpr, consts, args):
        env = {}
        for v, c in zip(jaxpr.constvars, consts):
            env[v] = c if isinstance(c, (np.ndarray, _Packed)) else self.const_lanes(c, v.aval.dtype)
        for v, a in zip(jaxpr.invars, args):
            env[v] = a

        def read(v):
            if isinstance(v, jcore.Literal):
                return self.const_lanes(v.val, v.aval.dtype)
            return env[v]

        for eqn in jaxpr.eqns:
            outs = self.eqn(eqn, [read(v) for v in eqn.invars])
            for v, o in zip(eqn.outvars, outs):
                if not isinstance(v, jcore.DropVar):
                    env[v] = o
        return [read(v) for v in jaxpr.outvars]

    def run_closed(self, closed, args):
        return self.run(closed.jaxpr, closed.consts, args)

    def eqn(self, eqn, ins):
        name = eqn.primitive.name
        if name in _INLINE:
            sub = eqn.params[_INLINE[name]]
            return self.run_closed(sub, ins) if hasattr(sub, "jaxpr") else self.run(sub, [], ins)
        if name in _CUSTOM:
            return self.custom(eqn, ins)
        if name == "scan":
            return self.scan(eqn, ins)
        if name == "cond":
            return self.cond(eqn, ins)
        if name == "platform_index":
            return [self.const_lanes(_platform_choice(eqn.params["platforms"]), eqn.outvars[0].aval.dtype)]
        sizes = [int(np.prod(v.aval.shape)) for v in list(eqn.invars) + list(eqn.outvars) if hasattr(v.aval, "shape")]
        big = max(sizes, default=0) > self.packed_size or any(
            isinstance(x, _Packed) and _size(x) > self.packed_size for x in ins)
        handler = getattr(self, "p_" + name.replace("-", "_"), None)
        if not big:
            if name in _ELEMENTWISE:
                return self.elementwise(eqn, ins)
            if name in _IDENTITY:
                return [self.lanes(ins[0]).reshape(eqn.outvars[0].aval.shape)]
            if name in _PASS:
                return [self.passthrough(eqn, x) for x in ins]
            if handler is not None:
                out = handler(eqn, *[self.lanes(x) for x in ins], **eqn.params)
                if out is not NotImplemented:
                    return out if isinstance(out, list) else [out]
        if any(hasattr(p, "jaxpr") or isinstance(p, jcore.Jaxpr) for p in eqn.params.values()):
            raise LaneError(f"primitive {name!r} with an inner jaxpr is not evaluated batch-minor")
        return self.packed(eqn, ins)

    def passthrough(self, eqn, x):
        x = self.lanes(x)
        out = np.empty(x.shape, object)
        for idx in np.ndindex(x.shape):
            e = x[idx]
            out[idx] = e if _is_const(e) else eqn.primitive.bind(e, **eqn.params)
        return out

    def packed(self, eqn, ins):
        """Any primitive through ``jax.vmap`` with the batch as the last axis."""
        packs = [self.pack(x, v.aval.dtype) for x, v in zip(ins, eqn.invars)]
        if not any(p.batched for p in packs):
            outs = eqn.primitive.bind(*[p.array for p in packs], **eqn.params)
            outs = outs if eqn.primitive.multiple_results else [outs]
            return [_Packed(o, False, v.aval.shape) for o, v in zip(outs, eqn.outvars)]

        def f(*a):
            return eqn.primitive.bind(*a, **eqn.params)

        axes = [-1 if p.batched else None for p in packs]
        outs = jax.vmap(f, in_axes=axes, out_axes=-1)(*[p.array for p in packs])
        outs = outs if eqn.primitive.multiple_results else [outs]
        return [_Packed(o, True, v.aval.shape) for o, v in zip(outs, eqn.outvars)]

    # -- control flow -----------------------------------------------------------------------------------
    def custom(self, eqn, ins):
        """A ``custom_jvp``/``custom_vjp`` function: its primal, which raises if differentiated later."""
        closed = eqn.params[_CUSTOM[eqn.primitive.name]]
        closed = closed if hasattr(closed, "jaxpr") else jcore.ClosedJaxpr(closed, ())
        flat_in, rebuild_in = _flatten_values(ins)
        if not flat_in:
            return self.run_closed(closed, ins)
        out_spec = []

        @jax.custom_jvp
        def primal(*flat):
            flat_out, rebuild_out = _flatten_values(self.run_closed(closed, rebuild_in(list(flat))))
            out_spec.append(rebuild_out)
            return flat_out

        @primal.defjvp
        def _no_jvp(primals, tangents):
            raise LaneError("a custom_jvp rule inside batch_minor cannot be differentiated: differentiate the "
                            "per-example function first, batch_minor(jax.grad(f))")

        flat_out = primal(*flat_in)
        return out_spec[-1](list(flat_out))

    def cond(self, eqn, ins):
        index, *ops = ins
        branches = eqn.params["branches"]
        idx = self.lanes(index)[()]
        if _is_const(idx):
            k = int(min(max(int(idx), 0), len(branches) - 1))
            return self.run_closed(branches[k], ops)
        results = [self.run_closed(br, ops) for br in branches]
        dt = _dtype(idx)
        last = len(branches) - 1
        # branch k is taken where clamp(index, 0, last) == k: select from the last branch down
        picks = [self.bind(lax.le_p, [idx, np.asarray(k, dt)[()]], {}) for k in range(last)]
        outs = []
        for j, v in enumerate(eqn.outvars):
            vals = [self.lanes(r[j]) for r in results]
            out = np.empty(v.aval.shape, object)
            for e in np.ndindex(v.aval.shape):
                acc = vals[last][e]
                for k in range(last - 1, -1, -1):
                    acc = self.bind(lax.select_n_p, [picks[k], acc, vals[k][e]], {})
                out[e] = acc
            outs.append(out)
        return outs

    def scan(self, eqn, ins):
        p = eqn.params
        n_c, n_k = scan_counts(eqn)
        body = p["jaxpr"]
        consts, carry, xs = ins[:n_c], ins[n_c:n_c + n_k], ins[n_c + n_k:]
        c_avals = [v.aval for v in eqn.invars[n_c:n_c + n_k]]
        x_avals = [v.aval for v in eqn.invars[n_c + n_k:]]
        carry0 = [self.pack(c, a.dtype, batched=True).array for c, a in zip(carry, c_avals)]
        x_packs = [self.pack(x, a.dtype) for x, a in zip(xs, x_avals)]
        x_batched = [xp.batched for xp in x_packs]
        x_shapes = [a.shape[1:] for a in x_avals]
        y_avals = [v.aval for v in eqn.outvars[n_k:]]

        def unpack(arr, shape, batched):
            pk = _Packed(arr, batched, shape)
            return pk if int(np.prod(shape)) > self.packed_size else self.lanes(pk)

        def step(c, x):
            c_in = [unpack(a, av.shape, True) for a, av in zip(c, c_avals)]
            x_in = [unpack(a, s, b) for a, s, b in zip(x, x_shapes, x_batched)]
            out = self.run_closed(body, list(consts) + c_in + x_in)
            c_out = [self.pack(o, av.dtype, batched=True).array for o, av in zip(out[:n_k], c_avals)]
            y_out = [self.pack(o, av.dtype, batched=True).array for o, av in zip(out[n_k:], y_avals)]
            return c_out, y_out

        c_fin, ys = lax.scan(step, carry0, [xp.array for xp in x_packs], length=p["length"], reverse=p["reverse"],
                             unroll=p["unroll"])
        res = [unpack(a, av.shape, True) for a, av in zip(c_fin, c_avals)]
        res += [_Packed(y, True, av.shape) for y, av in zip(ys, y_avals)]
        return res

    # -- structural rules (lanes in, lanes out; nothing emitted) -----------------------------------------
    def p_broadcast_in_dim(self, eqn, x, shape, broadcast_dimensions, **_):
        expanded = np.empty([1] * len(shape), object).reshape([1] * len(shape))
        view_shape = [1] * len(shape)
        for d, s in zip(broadcast_dimensions, x.shape):
            view_shape[d] = s
        expanded = x.reshape(view_shape) if x.size else np.empty(view_shape, object)
        return np.broadcast_to(expanded, shape)

    def p_transpose(self, eqn, x, permutation):
        return np.transpose(x, permutation)

    def p_slice(self, eqn, x, start_indices, limit_indices, strides):
        strides = strides or (1,) * len(start_indices)
        return x[tuple(slice(a, b, s) for a, b, s in zip(start_indices, limit_indices, strides))]

    def p_rev(self, eqn, x, dimensions):
        return np.flip(x, dimensions) if dimensions else x

    def p_concatenate(self, eqn, *xs, dimension):
        return np.concatenate(xs, axis=dimension)

    def p_stack(self, eqn, *xs, axis, **_):
        return np.stack(xs, axis=axis)

    def p_split(self, eqn, x, sizes, axis):
        return list(np.split(x, np.cumsum(sizes)[:-1], axis=axis))

    def p_unstack(self, eqn, x, axis, **_):
        return [p.reshape(p.shape[:axis] + p.shape[axis + 1:]) for p in np.split(x, x.shape[axis], axis=axis)]

    def p_iota(self, eqn, dtype, shape, dimension, **_):
        vals = np.broadcast_to(np.arange(shape[dimension], dtype=dtype).reshape(
            [-1 if d == dimension else 1 for d in range(len(shape))]), shape)
        return self.const_lanes(vals, dtype)

    def p_pad(self, eqn, x, value, padding_config):
        if any(interior for _, _, interior in padding_config) or any(lo < 0 or hi < 0 for lo, hi, _ in padding_config):
            return NotImplemented
        out = np.empty([lo + s + hi for (lo, hi, _), s in zip(padding_config, x.shape)], object)
        out[...] = value[()]
        out[tuple(slice(lo, lo + s) for (lo, _, _), s in zip(padding_config, x.shape))] = x
        return out

    # -- gathers and scatters with constant indices: the source of each element, found by running the op on ids
    def _const_index(self, ind):
        if not all(_is_const(e) for e in ind.reshape(-1)):
            return None
        return np.array([e for e in ind.reshape(-1)], dtype=ind.reshape(-1)[0].dtype if ind.size else np.int32
                        ).reshape(ind.shape)

    def p_gather(self, eqn, x, ind, **params):
        idx = self._const_index(ind)
        if idx is None:
            return NotImplemented
        ids = np.arange(1, x.size + 1, dtype=np.int64 if x.size > 2**30 else np.int32).reshape(x.shape)
        p = dict(params)
        if "fill_value" in p:
            p["fill_value"] = 0
        with jax.ensure_compile_time_eval():
            src = np.asarray(lax.gather_p.bind(jnp.asarray(ids), jnp.asarray(idx), **p))
        fill = params.get("fill_value")
        fill = np.asarray(np.nan if fill is None and np.issubdtype(eqn.outvars[0].aval.dtype, np.floating)
                          else (fill or 0), eqn.outvars[0].aval.dtype)[()]
        flat = x.reshape(-1)
        out = np.empty(src.shape, object)
        for k in np.ndindex(src.shape):
            out[k] = flat[src[k] - 1] if src[k] > 0 else fill
        return out

    def _scatter(self, eqn, x, ind, upd, params, add):
        idx = self._const_index(ind)
        if idx is None:
            return NotImplemented
        out = x.copy().reshape(-1)
        op_ids = np.zeros(x.shape, np.int32)
        flat_upd = upd.reshape(-1)
        p = {k: v for k, v in params.items() if k != "update_jaxpr"}
        p["update_jaxpr"] = None
        p["update_consts"] = ()
        for j in range(upd.size):          # where does update element j land?
            one = np.zeros(upd.shape, np.int32).reshape(-1)
            one[j] = 1
            with jax.ensure_compile_time_eval():
                hit = np.asarray(lax.scatter_add_p.bind(jnp.asarray(op_ids), jnp.asarray(idx),
                                                        jnp.asarray(one.reshape(upd.shape)), **p)).reshape(-1)
            for t in np.nonzero(hit)[0]:
                out[t] = self.bind(lax.add_p, [out[t], flat_upd[j]], {}) if add else flat_upd[j]
        return out.reshape(x.shape)

    def p_scatter(self, eqn, x, ind, upd, **params):
        return self._scatter(eqn, x, ind, upd, params, add=False)

    def p_scatter_add(self, eqn, x, ind, upd, **params):
        return self._scatter(eqn, x, ind, upd, params, add=True)

    def p_dynamic_slice(self, eqn, x, *starts, slice_sizes):
        if not all(_is_const(s[()]) for s in starts):
            return NotImplemented
        st = [int(min(max(int(s[()]), 0), n - k)) for s, n, k in zip(starts, x.shape, slice_sizes)]
        return x[tuple(slice(a, a + k) for a, k in zip(st, slice_sizes))]

    def p_dynamic_update_slice(self, eqn, x, upd, *starts):
        if not all(_is_const(s[()]) for s in starts):
            return NotImplemented
        st = [int(min(max(int(s[()]), 0), n - k)) for s, n, k in zip(starts, x.shape, upd.shape)]
        out = x.copy()
        out[tuple(slice(a, a + k) for a, k in zip(st, upd.shape))] = upd
        return out

    # -- reductions over the small axes ---------------------------------------------------------------
    def _reduce(self, eqn, x, axes, prim):
        keep = [d for d in range(x.ndim) if d not in axes]
        moved = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
        out = np.empty(moved.shape[:-1], object)
        for idx in np.ndindex(out.shape):
            elems = list(moved[idx])
            out[idx] = self.fold(prim, elems) if elems else NotImplemented
            if out[idx] is NotImplemented:
                return NotImplemented
        return out

    def p_reduce_sum(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.add_p)

    def p_reduce_prod(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.mul_p)

    def p_reduce_max(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.max_p)

    def p_reduce_min(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.min_p)

    def p_reduce_and(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.and_p)

    def p_reduce_or(self, eqn, x, axes, **_):
        return self._reduce(eqn, x, axes, lax.or_p)

    def _arg(self, eqn, x, axes, index_dtype, better):
        (axis,) = axes
        moved = np.moveaxis(x, axis, -1)
        out = np.empty(moved.shape[:-1], object)
        is_float = np.issubdtype(eqn.invars[0].aval.dtype, np.floating)
        for idx in np.ndindex(out.shape):
            row = moved[idx]
            best, arg = row[0], np.asarray(0, index_dtype)[()]
            for j in range(1, len(row)):
                v = row[j]
                take = self.bind(better, [v, best], {})
                if is_float:   # a NaN wins over a number, the first NaN over later ones
                    v_nan = self.bind(lax.ne_p, [v, v], {})
                    best_num = self.bind(lax.eq_p, [best, best], {})
                    take = self.bind(lax.or_p, [self.bind(lax.and_p, [take, best_num], {}),
                                                self.bind(lax.and_p, [v_nan, best_num], {})], {})
                best = self.bind(lax.select_n_p, [take, best, v], {})
                arg = self.bind(lax.select_n_p, [take, arg, np.asarray(j, index_dtype)[()]], {})
            out[idx] = arg
        return out

    def p_argmax(self, eqn, x, axes, index_dtype):
        return self._arg(eqn, x, axes, index_dtype, lax.gt_p)

    def p_argmin(self, eqn, x, axes, index_dtype):
        return self._arg(eqn, x, axes, index_dtype, lax.lt_p)

    def _cumulative(self, eqn, x, axis, reverse, prim):
        moved = np.moveaxis(x, axis, -1)
        out = np.empty(moved.shape, object)
        n = moved.shape[-1]
        order = range(n - 1, -1, -1) if reverse else range(n)
        for idx in np.ndindex(moved.shape[:-1]):
            acc = None
            for j in order:
                acc = moved[idx + (j,)] if acc is None else self.bind(prim, [acc, moved[idx + (j,)]], {})
                out[idx + (j,)] = acc
        return np.moveaxis(out, -1, axis)

    def p_cumsum(self, eqn, x, axis, reverse):
        return self._cumulative(eqn, x, axis, reverse, lax.add_p)

    def p_cumprod(self, eqn, x, axis, reverse):
        return self._cumulative(eqn, x, axis, reverse, lax.mul_p)

    def p_cummax(self, eqn, x, axis, reverse):
        return self._cumulative(eqn, x, axis, reverse, lax.max_p)

    def p_cummin(self, eqn, x, axis, reverse):
        return self._cumulative(eqn, x, axis, reverse, lax.min_p)

    def p_dot_general(self, eqn, a, b, dimension_numbers, preferred_element_type=None, **_):
        (lc, rc), (lb, rb) = dimension_numbers
        la = [d for d in range(a.ndim) if d not in lc and d not in lb]
        ra = [d for d in range(b.ndim) if d not in rc and d not in rb]
        a_t = np.transpose(a, list(lb) + la + list(lc))
        b_t = np.transpose(b, list(rb) + ra + list(rc))
        nb, nl, nr = len(lb), len(la), len(ra)
        k = int(np.prod([a.shape[d] for d in lc]))
        a_t = a_t.reshape(a_t.shape[:nb + nl] + (k,))
        b_t = b_t.reshape(b_t.shape[:nb + nr] + (k,))
        out_shape = a_t.shape[:nb] + a_t.shape[nb:nb + nl] + b_t.shape[nb:nb + nr]
        out = np.empty(out_shape, object)
        dtype = eqn.outvars[0].aval.dtype
        for idx in np.ndindex(out_shape):
            bi, li, ri = idx[:nb], idx[nb:nb + nl], idx[nb + nl:]
            terms = [self.bind(lax.mul_p, [a_t[bi + li + (j,)], b_t[bi + ri + (j,)]], {}) for j in range(k)]
            out[idx] = self.fold(lax.add_p, terms) if terms else np.asarray(0, dtype)[()]
        got = np.dtype(_dtype(out.reshape(-1)[0])) if out.size else np.dtype(dtype)
        if preferred_element_type is not None and np.dtype(preferred_element_type) != got:
            return NotImplemented
        return out


def _key(e):
    if _is_const(e):
        return ("const", e.dtype.str, e.tobytes())
    return ("value", id(e))


def _hashable(v):
    if isinstance(v, (list, tuple)):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    return v


def _const_is(e, value) -> bool:
    return _is_const(e) and not np.isnan(e) and bool(e == value)


def _identity(name, elems):
    """The result of an operation that an exact identity decides (the operand itself), or None."""
    if len(elems) == 2 and name in ("mul", "add", "add_any", "sub"):
        a, b = elems
        unit = 1 if name == "mul" else 0
        if _const_is(b, unit) and not _is_const(a):
            return a
        if name != "sub" and _const_is(a, unit) and not _is_const(b):
            return b
    elif name == "select_n" and _is_const(elems[0]):
        k = int(elems[0])
        if 0 <= k < len(elems) - 1:
            return elems[1 + k]
    elif name in ("and", "or") and len(elems) == 2:
        a, b = elems
        c, x = (a, b) if _is_const(a) else (b, a)
        if _is_const(c) and not _is_const(x) and c.dtype == np.bool_:
            if name == "and":
                return x if bool(c) else None
            return x if not bool(c) else None
    return None


def _dtype(e):
    return e.dtype if hasattr(e, "dtype") else np.asarray(e).dtype


def _size(p: _Packed) -> int:
    return int(np.prod(p.shape))


def _platform_choice(platforms) -> int:
    backend = jax.default_backend()
    names = {"gpu": ("cuda", "rocm", "gpu")}.get(backend, (backend,))
    for k, group in enumerate(platforms):
        if group is not None and any(n in group for n in names):
            return k
    for k, group in enumerate(platforms):
        if group is None:
            return k
    raise LaneError(f"platform_index: no branch for the backend {backend!r} among {platforms}")


def _flatten_values(values):
    """Values to a flat list of their traced parts (constant lanes stay in the structure), and back."""
    flat, spec = [], []
    for v in values:
        if isinstance(v, _Packed):
            spec.append(("packed", v.batched, v.shape))
            flat.append(v.array)
            continue
        slots = []
        for e in v.reshape(-1):
            slots.append(("c", e) if _is_const(e) else ("v", None))
            if not _is_const(e):
                flat.append(e)
        spec.append(("lanes", v.shape, slots))

    def rebuild(new_flat):
        out, pos = [], 0
        for s in spec:
            if s[0] == "packed":
                out.append(_Packed(new_flat[pos], s[1], s[2]))
                pos += 1
                continue
            _, shape, slots = s
            arr = np.empty(len(slots), object)
            for i, (kind, val) in enumerate(slots):
                if kind == "c":
                    arr[i] = val
                else:
                    arr[i] = new_flat[pos]
                    pos += 1
            out.append(arr.reshape(shape))
        return out

    return flat, rebuild


def batch_minor(fun: Callable, in_axes: Any = -1) -> Callable:
    """``fun`` over a batch held in the last axis of its arguments, evaluated lane-wise (module docstring).

    ``in_axes``: ``-1`` (every argument batched in its last axis) or a pytree
    prefix of the arguments with ``-1`` for batched leaves and ``None`` for
    ones shared by the batch (gains, a robot model). Every output has the
    batch as its last axis. The same as ``jax.vmap(fun, in_axes,
    out_axes=-1)`` up to summation order; it is pure, so ``jax.jit`` it.
    """

    @functools.wraps(fun)
    def wrapped(*args):
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise LaneError(f"in_axes: expected {len(args)} entries (one per argument), got {len(axes)}")
        flat_args, tree = jax.tree_util.tree_flatten(args)
        flat_axes = []
        for a, ax in zip(args, axes):
            n = len(jax.tree_util.tree_leaves(a))
            if isinstance(ax, (int, type(None))):
                flat_axes += [ax] * n
            else:
                flat_axes += jax.tree_util.tree_leaves(ax, is_leaf=lambda x: x is None)
        if len(flat_axes) != len(flat_args):
            raise LaneError("in_axes: does not match the arguments' structure")
        sizes = {np.shape(x)[-1] for x, ax in zip(flat_args, flat_axes) if ax is not None}
        if len(sizes) != 1:
            raise LaneError(f"batch_minor: the batched arguments' last axes must have one size, got {sorted(sizes)}")
        (batch,) = sizes
        for x, ax in zip(flat_args, flat_axes):
            if ax not in (None, -1):
                raise LaneError(f"in_axes: each entry must be -1 (batched in the last axis) or None, got {ax}")
        example = [jax.ShapeDtypeStruct(np.shape(x)[:-1] if ax is not None else np.shape(x), jnp.result_type(x))
                   for x, ax in zip(flat_args, flat_axes)]
        closed, out_shape = jax.make_jaxpr(lambda *f: fun(*jax.tree_util.tree_unflatten(tree, f)),
                                           return_shape=True)(*example)
        ev = LaneEvaluator(int(batch))
        ins = []
        for x, ax, v in zip(flat_args, flat_axes, closed.jaxpr.invars):
            x = jnp.asarray(x)
            ins.append(_Packed(x, ax is not None, v.aval.shape))
            if int(np.prod(v.aval.shape)) <= PACKED_SIZE:
                ins[-1] = ev.lanes(ins[-1])
        outs = ev.run_closed(closed, ins)
        flat_out = [ev.output(o, v.aval) for o, v in zip(outs, closed.jaxpr.outvars)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), flat_out)

    return wrapped

