"""A whole batched loop as one GPU kernel (Pallas) or one generated C loop, from the per-example code.

Why: XLA compiles a step of the closed loop (the Puma 560, NDOB-FCSCC) into
about 300 fused kernels; a batched rollout launches them in turn every
sample, and every intermediate of a step makes a round trip through memory.
The arithmetic is a few thousand operations per step.

:func:`fused_scan` runs ``length`` iterations of a per-example ``body`` for a
whole batch. The body's jaxpr is evaluated lane-wise (:mod:`fccbf_jax.jaxc.lanes`:
every scalar of the model one vector over a block of examples, the slices and
stacks resolved while tracing), and then

* ``backend="pallas"`` (the default on a GPU without ``nvcc``): one ``pallas_call``; each
  program of the grid takes ``block`` examples and holds their carry in
  registers for the whole loop. Nothing leaves the kernel but the final carry.
* ``backend="cuda"`` (the default on a CUDA GPU where ``nvcc`` is found):
  the body through the C generator at a block of one, as one CUDA kernel
  with a thread per example (:mod:`fccbf_jax.jaxc.cuda`; ``block`` is
  the threads per CUDA block). It compiles in seconds where Triton takes
  minutes.
* ``backend="c"`` (the default on a CPU): the body at a block of one as C
  in GCC's vector extensions (:mod:`fccbf_jax.jaxc.vector_c`: every value
  one vector of ``FusedOptions.lanes`` examples, glibc's vector math for ``sin``
  and its kind, ``FusedOptions.libmvec``), in a driver that runs blocks of
  examples in parallel (OpenMP) and, per iteration, the body on the block's
  examples a vector at a time, so its intermediates stay in registers;
  XLA calls it as an FFI custom call on its own buffers
  (:mod:`fccbf_jax.jaxc.ffi`; else through ``jax.pure_callback``).
  Where the vector form does not
  apply (a block smaller than a vector, an operation it lacks, a compiler
  without vector types) the scalar C of :mod:`fccbf_jax.jaxc.codegen`
  runs the body one example at a time. The library is built once (about
  10 s for the closed loop) and cached by its source's hash.

One source of truth: ``body`` is the library's own per-example code
(:func:`~fccbf_jax.sim.rollout.loop_step`); :func:`monte_carlo_summary` is
the closed loop with running summaries of the force and status, the
quantities a Monte Carlo over stiffness reports.

:func:`fused_loop` is ``lax.scan`` with per-iteration inputs and outputs
(the whole trajectory, say) as one generated C loop, and it is
differentiable: its reverse mode is two more C loops (forward storing each
iteration's carry, backward recomputing one iteration at a time and
applying its transpose), built from ``jax.vjp`` of the same body.
:func:`~fccbf_jax.sim.batch.batch_rollout` with ``fused=True`` and
``TuningProblem(fused=True)`` (``fccbf-tune --fused``) run on it.

``interpret=True`` runs the Pallas kernel with Pallas' interpreter (any
backend, slow: for tests). :func:`fused_scan` and :func:`monte_carlo_summary`
are forward only.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import os
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero

from . import lanes as _lanes
from . import ffi
from ..validation import ValidationError

__all__ = ["fused_scan", "fused_loop", "monte_carlo_summary", "RolloutSummary", "FusedOptions", "default_backend",
           "C_BLOCK", "BACKENDS"]


#: Examples per C block: the unit of the OpenMP loop and of the per-step rows' layout; the body runs on
#: it ``FusedOptions.lanes`` examples at a time (two vectors of four). Measured with an earlier C (every operation
#: a loop over the block) on the 2-core Xeon, float64, batch 4096: 9.9e5 steps/s at 8 against 6.6e5 at 64.
C_BLOCK = 8


def _dce(closed):
    """``closed`` without the equations its outputs do not need (JAX's own dead-code elimination; it has
    no public name, so a JAX without it keeps every equation: slower C, the same numbers)."""
    try:
        from jax._src.interpreters import partial_eval as pe

        jaxpr, _ = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars), instantiate=True)
    except (ImportError, AttributeError, TypeError):
        return closed
    return jax.extend.core.ClosedJaxpr(jaxpr, closed.consts)


# operations whose Triton lowering is missing or differs, as exact equivalents
def _kernel_rewrites():
    def is_finite(ev, elems, params):
        (x,) = elems
        diff = ev.bind(lax.sub_p, [x, x], {})           # inf - inf and NaN - NaN are NaN, finite - finite is 0
        return ev.bind(lax.eq_p, [diff, np.asarray(0, ev.dtype_of(x))[()]], {})

    def integer_pow(ev, elems, params):
        (x,) = elems
        y = int(params["y"])
        if y < 0:
            return NotImplemented
        if y == 0:
            return ev.bind(lax.add_p, [ev.bind(lax.mul_p, [x, np.asarray(0, ev.dtype_of(x))[()]], {}),
                                       np.asarray(1, ev.dtype_of(x))[()]], {})
        acc = x
        for _ in range(y - 1):
            acc = ev.bind(lax.mul_p, [acc, x], {})
        return acc

    def square(ev, elems, params):
        (x,) = elems
        return ev.bind(lax.mul_p, [x, x], {})

    return {"is_finite": is_finite, "integer_pow": integer_pow, "square": square}


def default_backend() -> str:
    """The backend :func:`fused_scan` picks here: ``"cuda"`` on a CUDA GPU where ``nvcc`` is found,
    ``"pallas"`` on another GPU, ``"c"`` on a CPU."""
    if jax.default_backend() != "gpu":
        return "c"
    from . import cuda

    return "cuda" if cuda.available() else "pallas"


def fused_scan(body: Callable, carry: Any, length: int, *, block: int | None = None, backend: str | None = None,
               interpret: bool = False, num_warps: int | None = None, options: FusedOptions | None = None) -> Any:
    """``length`` iterations of ``carry = body(carry)`` for a batch, fused (module docstring).

    ``carry``: a pytree of arrays whose last axis is the batch (batch-minor,
    as :func:`fccbf_jax.jaxc.lanes.batch_minor`), per-example shapes small (the
    carry lives in registers); ``body``: the per-example function, carry to
    carry of the same structure. What the body closes over must be concrete
    (NumPy or a concrete ``jax.Array``: it is folded in while tracing); pass
    anything traced through the carry. ``block``: examples per program, C
    block or CUDA block (a power of two; default 128 for Pallas and CUDA, :data:`C_BLOCK` for C, less for a
    smaller batch). ``backend``: ``"cuda"``, ``"pallas"`` or ``"c"`` (default: CUDA on a GPU where nvcc
    is found, else Pallas; Pallas with ``interpret``; C on a CPU). ``options``: a :class:`FusedOptions`
    (``block`` and ``backend``, where given, override its own). Returns the final carry, batch-minor.
    """
    if backend is not None and backend not in BACKENDS:
        raise ValidationError(f"backend must be 'pallas', 'cuda' or 'c', got {backend!r}")
    options = _options(options, block=block, backend=backend)
    block, backend = options.block, options.backend
    if backend is None:
        backend = "pallas" if interpret else default_backend()
    if backend == "cuda" and jax.default_backend() != "gpu":
        raise ValidationError(f"backend='cuda' needs a CUDA GPU as JAX's default backend, not "
                              f"{jax.default_backend()!r}")
    if int(length) < 1:
        raise ValidationError(f"length must be >= 1, got {length}")
    if backend == "c":   # the C loop without per-iteration inputs or outputs
        return fused_loop(lambda c, _: (body(c), None), carry, length=int(length), options=options)[0]
    leaves, tree = jax.tree_util.tree_flatten(carry)
    leaves = [jnp.asarray(x) for x in leaves]
    if not leaves:
        raise ValidationError("carry: expected at least one array")
    batch = _batch_of(leaves, "carry")
    if block is None:      # (a given block is checked by FusedOptions)
        block = 128
    shapes = [x.shape[:-1] for x in leaves]
    dtypes = [x.dtype for x in leaves]
    example = [jax.ShapeDtypeStruct(s, d) for s, d in zip(shapes, dtypes)]

    def flat_body(*f):
        return jax.tree_util.tree_leaves(body(jax.tree_util.tree_unflatten(tree, f)))

    closed, out_shape = jax.make_jaxpr(flat_body, return_shape=True)(*example)
    got = [(tuple(o.shape), o.dtype) for o in out_shape]
    if got != [(tuple(s), d) for s, d in zip(shapes, dtypes)]:
        raise ValidationError(f"body: must return a carry of the same structure, shapes and dtypes; got {got}")
    for c in closed.consts:
        if isinstance(c, jax.core.Tracer):
            raise ValidationError("body: closes over a traced value; pass it through the carry instead")
    closed = _dce(closed)
    if backend == "cuda":
        return jax.tree_util.tree_unflatten(tree, _cuda_scan(closed, leaves, shapes, dtypes, batch, int(length),
                                                             block))

    # the operands: one (batch,) vector per scalar of the carry (booleans as int32)
    padded = -(-batch // block) * block
    rows = []
    for x, d in zip(leaves, dtypes):
        flat = x.reshape(-1, batch).astype(_store_dtype(d))
        if padded != batch:    # repeat the first example: no NaN from padding
            flat = jnp.concatenate([flat, jnp.broadcast_to(flat[:, :1], (flat.shape[0], padded - batch))], axis=1)
        rows.extend(flat[i] for i in range(flat.shape[0]))
    step = _row_step(closed, shapes, dtypes, block)
    out_rows = _pallas_rows(step, rows, int(length), block, padded, interpret, num_warps)
    return jax.tree_util.tree_unflatten(tree, _leaves_of_rows(out_rows, shapes, dtypes, batch))


def _c_block(batch):
    """The default C block: :data:`C_BLOCK`, or the power of two at or above a smaller batch (a single
    rollout runs as scalar code, no padding)."""
    return min(C_BLOCK, 1 << max(int(batch) - 1, 0).bit_length())


def _batch_of(leaves, what, lead=0):
    sizes = {x.shape[-1] if x.ndim > lead else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValidationError(f"{what}: every leaf needs the batch as its last axis (one size)"
                              + (" after the iteration axis" if lead else "")
                              + f", got shapes {[x.shape for x in leaves]}")
    return sizes.pop()


def _is_float(x):
    return jnp.issubdtype(x.dtype, jnp.inexact)


def fused_loop(body: Callable, carry: Any, xs: Any = None, length: int | None = None, *, reverse: bool = False,
               block: int | None = None, options: FusedOptions | None = None) -> tuple[Any, Any]:
    """``jax.lax.scan(body, carry, xs, length, reverse)`` for a batch, as one generated C loop (CPU),
    differentiable in reverse mode by two more generated C loops.

    ``body(carry, x) -> (carry, y)`` is the per-example function (what it
    closes over must be concrete); ``carry``'s leaves have the batch as their
    last axis, ``xs``' leaves ``(length, ..., batch)``; returns the final
    carry and the stacked ``ys`` ``(length, ..., batch)``, as ``lax.scan`` of
    ``jax.vmap(body)`` would. ``block``: examples per C block (default :data:`C_BLOCK`, or the
    power of two at or above a smaller batch). ``options``: a :class:`FusedOptions` (its vector width,
    vector math and FFI; ``block``, where given, overrides its own).

    Gradients (``jax.grad`` or ``jax.vjp`` of anything computed from the
    result) flow to the floating-point leaves of ``carry`` and ``xs``. Put
    what should get a gradient (gains, say) in the carry and return it
    unchanged: its cotangent accumulates over the iterations. The reverse
    pass stores the carry of every iteration (not the intermediates of the
    body; a leaf the body returns unchanged is stored once) and recomputes
    one iteration at a time: a C loop over the iterations forwards, one
    backwards; its memory is the changing carry times ``length`` times the
    batch (what a plain ``jax.checkpoint`` of the step stores). Each of the
    three loops is built once (for the closed loop on a 2-core VM, about
    10 s for the forward and 50 s for the other two) and cached.
    """
    plan, c_leaves, x_leaves = _trace_loop(body, carry, xs, length, reverse, block, options)
    c_out, ys = _loop(plan, c_leaves, x_leaves)
    return jax.tree_util.tree_unflatten(plan.c_tree, c_out), jax.tree_util.tree_unflatten(plan.y_tree, ys)


@dataclasses.dataclass(frozen=True, eq=False)
class _LoopPlan:
    """What :func:`fused_loop` traced: static, the ``nondiff`` argument of :func:`_loop` (compared by
    identity). ``body``: the flat per-example body ``(*carry_leaves, *x_leaves) -> carry_leaves + y_leaves``;
    ``*_ex``: one example's leaf types; ``passthrough``: which carry leaves the body
    returns unchanged (their cotangent is the sum of the iterations')."""

    body: Callable
    c_tree: Any
    x_tree: Any
    y_tree: Any
    c_ex: tuple
    x_ex: tuple
    y_ex: tuple
    passthrough: tuple
    batch: int
    length: int
    block: int
    reverse: bool
    options: FusedOptions

    @property
    def c_float(self):      # the float leaves get cotangents; the others (counters, status bits) ride along
        return [_is_float(e) for e in self.c_ex]

    @property
    def x_float(self):
        return [_is_float(e) for e in self.x_ex]

    @property
    def y_float(self):
        return [_is_float(e) for e in self.y_ex]

    @property
    def k_ex(self):         # the carry leaves the body changes: stored per iteration for the reverse loop
        return [e for e, pt in zip(self.c_ex, self.passthrough) if not pt]


def _trace_loop(body, carry, xs, length, reverse, block, options):
    """:func:`fused_loop`'s arguments checked and its body traced: ``(plan, carry leaves, x leaves)``."""
    c_leaves, c_tree = jax.tree_util.tree_flatten(carry)
    c_leaves = [jnp.asarray(x) for x in c_leaves]
    x_leaves, x_tree = jax.tree_util.tree_flatten(xs)
    x_leaves = [jnp.asarray(x) for x in x_leaves]
    if not c_leaves:
        raise ValidationError("carry: expected at least one array")
    batch = _batch_of(c_leaves, "carry")
    options = _options(options, block=None if block is None else int(block))   # checks it: a power of two
    block = _c_block(batch) if options.block is None else int(options.block)
    if x_leaves:
        if _batch_of(x_leaves, "xs", lead=1) != batch:
            raise ValidationError(f"xs: batch {x_leaves[0].shape[-1]} differs from the carry's {batch}")
        lengths = {x.shape[0] for x in x_leaves}
        if len(lengths) != 1 or (length is not None and int(length) not in lengths):
            want = "" if length is None else f" {length}"
            raise ValidationError(f"xs: every leaf needs the same leading length{want}, got shapes "
                                  f"{[x.shape for x in x_leaves]}")
        length = lengths.pop()
    if length is None or int(length) < 1:
        raise ValidationError(f"length must be >= 1 (or given by xs), got {length}")
    c_ex = [jax.ShapeDtypeStruct(x.shape[:-1], x.dtype) for x in c_leaves]
    x_ex = [jax.ShapeDtypeStruct(x.shape[1:-1], x.dtype) for x in x_leaves]
    nc = len(c_leaves)
    y_trees = []

    def flat_body(*f):
        c2, y = body(jax.tree_util.tree_unflatten(c_tree, f[:nc]), jax.tree_util.tree_unflatten(x_tree, f[nc:]))
        c2_leaves, c2_tree = jax.tree_util.tree_flatten(c2)
        if c2_tree != c_tree:
            raise ValidationError(f"body: must return a carry of the same structure; got {c2_tree}, want {c_tree}")
        y_leaves, y_tree = jax.tree_util.tree_flatten(y)
        y_trees.append(y_tree)
        return list(c2_leaves) + list(y_leaves)

    closed, out_shape = jax.make_jaxpr(flat_body, return_shape=True)(*c_ex, *x_ex)
    for c in closed.consts:
        if isinstance(c, jax.core.Tracer):
            raise ValidationError("body: closes over a traced value; pass it through the carry or xs instead")
    got = [(tuple(o.shape), o.dtype) for o in out_shape[:nc]]
    if got != [(tuple(e.shape), e.dtype) for e in c_ex]:
        raise ValidationError(f"body: the carry it returns must keep the shapes and dtypes; got {got}")
    passthrough = tuple(o is i for o, i in zip(closed.jaxpr.outvars[:nc], closed.jaxpr.invars[:nc]))
    plan = _LoopPlan(body=flat_body, c_tree=c_tree, x_tree=x_tree, y_tree=y_trees[-1],
                     c_ex=tuple(c_ex), x_ex=tuple(x_ex), y_ex=tuple(out_shape[nc:]), passthrough=passthrough,
                     batch=batch, length=int(length), block=block, reverse=bool(reverse), options=options)
    return plan, c_leaves, x_leaves


def _packed_places(y_types):
    """The C loop's packed outputs for y leaves of ``y_types`` (per example): each row's ``(array,
    position, dtype)`` (:func:`_layout`)."""
    dts = [_store_dtype(t.dtype) for t in y_types for _ in range(int(np.prod(t.shape)))]
    return [(a, p, d) for (a, _, p), d in zip(_layout(dts), dts)]


def _run_loop(plan: _LoopPlan, body_flat, cl, xl, y_types, rev, pre=None):
    """A C loop of ``body_flat(*carry_leaves, *x_leaves) -> carry_leaves + y_leaves`` (per example) over
    the plan's batch, length and block. ``pre``: ``(arrays, rows, types)``, the first x leaves (``types``:
    per example) as rows of another loop's packed outputs (``_c_rows``' ``x_pre``). Returns the carry and y
    leaves, and the y rows as packed (:func:`_packed_places` gives their places)."""
    batch, length, block = plan.batch, plan.length, plan.block
    cl = [jnp.asarray(x) for x in cl]
    pre_arrays, pre_rows, pre_types = pre if pre is not None else ([], [], [])
    c_types = [jax.ShapeDtypeStruct(x.shape[:-1], x.dtype) for x in cl]
    x_types = list(pre_types) + [jax.ShapeDtypeStruct(x.shape[1:-1], x.dtype) for x in xl]
    jx = _dce(jax.make_jaxpr(body_flat)(*c_types, *x_types))
    padded = -(-batch // block) * block

    def pad(a):
        return a if padded == batch else jnp.concatenate(
            [a, jnp.broadcast_to(a[..., :1], a.shape[:-1] + (padded - batch,))], axis=-1)

    rows = [r for x in cl for r in pad(x.reshape(-1, batch).astype(_store_dtype(x.dtype)))]
    x_rows = [r for x in xl for r in jnp.moveaxis(pad(x.reshape(length, -1, batch)
                                                      .astype(_store_dtype(x.dtype))), 1, 0)]
    y_rows_dt = [_store_dtype(t.dtype) for t in y_types for _ in range(int(np.prod(t.shape)))]
    step = _row_step(jx, [t.shape for t in c_types + x_types], [t.dtype for t in c_types + x_types], 1,
                     out_dtypes=[t.dtype for t in c_types + y_types])
    c_out, y_out, y_packed = _c_rows(step, rows, length, block, padded, x_rows, y_rows_dt, rev,
                                     x_pre=(pre_arrays, pre_rows) if pre_rows else None, options=plan.options)
    res_c = _leaves_of_rows(c_out, [t.shape for t in c_types], [t.dtype for t in c_types], batch)
    res_y, pos = [], 0
    for t in y_types:
        n = int(np.prod(t.shape))
        part = (jnp.stack(y_out[pos:pos + n], axis=1) if n
                else jnp.zeros((length, 0, padded), _store_dtype(t.dtype)))
        res_y.append(part[..., :batch].reshape((length,) + t.shape + (batch,)).astype(t.dtype))
        pos += n
    return res_c, res_y, y_packed


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _loop(plan: _LoopPlan, cl, xl):
    """The traced loop forwards: its final carry leaves and stacked y leaves."""
    c_out, ys, _ = _run_loop(plan, plan.body, cl, xl, list(plan.y_ex), plan.reverse)
    return tuple(c_out), tuple(ys)


def _loop_fwd(plan: _LoopPlan, cl, xl):
    """Forwards for the reverse mode: the loop also returns the carry each iteration started from (but the
    leaves it never changes), left packed as the C loop wrote it. Residuals: those packed carries, the x
    leaves, the unchanged carry leaves, and which inputs are differentiated (as ``None`` or a 0-d marker
    per leaf: static, in the residuals' tree structure)."""
    marks = lambda ps: tuple(jnp.zeros((), jnp.int8) if p.perturbed else None for p in ps)  # noqa: E731
    perturbed = (marks(cl), marks(xl))
    cl, xl = [p.value for p in cl], [p.value for p in xl]

    def with_carry(*f):
        out = plan.body(*f)
        return out + [v for v, pt in zip(f[:len(cl)], plan.passthrough) if not pt]

    c_out, ys, packed = _run_loop(plan, with_carry, cl, xl, list(plan.y_ex) + plan.k_ex, plan.reverse)
    consts = [v for v, pt in zip(cl, plan.passthrough) if pt]
    return (tuple(c_out), tuple(ys[:len(plan.y_ex)])), (packed, xl, consts, perturbed)


def _loop_bwd(plan: _LoopPlan, res, ct):
    """The reverse loop: the cotangent of the carry after each iteration to the one before it (and of
    its x), iterations from the last, each recomputed from its stored start (:func:`jax.vjp` of one
    iteration); the cotangent of an unchanged carry leaf is the sum of the iterations'."""
    cs_packed, xl, consts, (pert_c, pert_x) = res
    passthrough, c_float, x_float, y_float = plan.passthrough, plan.c_float, plan.x_float, plan.y_float
    c_ex, x_ex, y_ex, k_ex = plan.c_ex, plan.x_ex, plan.y_ex, plan.k_ex
    # where the stored carries lie in the forward loop's packed outputs (after the y rows)
    cs_rows = _packed_places(list(y_ex) + k_ex)[sum(int(np.prod(e.shape)) for e in y_ex):]
    ct_c, ct_y = ct
    nk, npt = len(k_ex), len(consts)
    # what the reverse loop carries and returns: the float carry (but an unchanged one that is not
    # differentiated), the differentiated float inputs; the outputs whose cotangent is not zero
    c_diff = [f and (pe is not None or not pt) for f, pe, pt in zip(c_float, pert_c, passthrough)]
    x_diff = [f and pe is not None for f, pe in zip(x_float, pert_x)]
    y_need = [f and not isinstance(g, SymbolicZero) for f, g in zip(y_float, ct_y)]
    ct_cf = [jnp.zeros(e.shape + (plan.batch,), e.dtype) if isinstance(g, SymbolicZero)
             else jnp.asarray(g, e.dtype) for g, e, d in zip(ct_c, c_ex, c_diff) if d]
    ct_yf = [jnp.asarray(g, e.dtype) for g, e, d in zip(ct_y, y_ex, y_need) if d]
    nf = len(ct_cf)

    def back(*f):   # cotangent of the carry after an iteration -> before it, and of the iteration's x
        g_c2, const = list(f[:nf]), list(f[nf:nf + npt])      # the constants ride in the reverse carry
        rest = f[nf + npt:]
        it_k, it_p = iter(rest[:nk]), iter(const)
        c_t = [next(it_p) if pt else next(it_k) for pt in passthrough]
        x_t, g_y = rest[nk:nk + len(x_ex)], rest[nk + len(x_ex):]

        def float_part(cf, xf):
            it_c, it_x = iter(cf), iter(xf)
            cc = [next(it_c) if d else v for v, d in zip(c_t, c_diff)]
            xx = [next(it_x) if d else v for v, d in zip(x_t, x_diff)]
            out = plan.body(*cc, *xx)
            return [o for o, d in zip(out, c_diff + y_need) if d]

        cf = [v for v, d in zip(c_t, c_diff) if d]
        xf = [v for v, d in zip(x_t, x_diff) if d]
        _, vjp = jax.vjp(float_part, cf, xf)
        g_cf, g_xf = vjp(g_c2 + list(g_y))
        return list(g_cf) + const + list(g_xf)

    xf_types = [e for e, d in zip(x_ex, x_diff) if d]
    g0, g_xs, _ = _run_loop(plan, back, ct_cf + list(consts), list(xl) + ct_yf, xf_types, not plan.reverse,
                            pre=(cs_packed, cs_rows, k_ex))
    it_c, it_x = iter(g0[:nf]), iter(g_xs)
    g_c = [next(it_c) if d else None for d in c_diff]
    g_x = [next(it_x) if d else None for d in x_diff]
    return g_c, g_x


_loop.defvjp(_loop_fwd, _loop_bwd, symbolic_zeros=True)


#: In a fused body every intermediate is lanes (a kernel has no room for large arrays, and Triton wants
#: power-of-two blocks); only one larger than this many elements per example would be kept whole.
_BODY_PACKED_SIZE = 1 << 16


def _cuda_scan(closed, leaves, shapes, dtypes, batch, length, threads):
    """:func:`fused_scan` as one CUDA kernel (:mod:`fccbf_jax.jaxc.cuda`): the carry's scalars
    grouped by dtype into ``(rows, batch)`` arrays, one thread per example, ``threads`` per CUDA block."""
    from . import cuda

    rows = [r for x, d in zip(leaves, dtypes) for r in x.reshape(-1, batch).astype(_store_dtype(d))]
    body, row_dts = _scalar_body(closed, shapes, dtypes)
    groups = dtype_groups(row_dts)
    packed = [jnp.stack([rows[i] for i in idx]) for _, idx in groups]
    out = cuda.loop_call(body, row_dts, length, packed, threads=threads)
    out_rows = [None] * len(rows)
    for arr, (_, idx) in zip(out, groups):
        for p, i in enumerate(idx):
            out_rows[i] = arr[p]
    return _leaves_of_rows(out_rows, shapes, dtypes, batch)


def _leaves_of_rows(rows, shapes, dtypes, batch):
    """The carry's leaves ``shape + (batch,)`` back from one row per scalar (rows possibly padded past
    ``batch``), in their own dtypes."""
    res, pos = [], 0
    for s, d in zip(shapes, dtypes):
        c = int(np.prod(s))
        part = jnp.stack(rows[pos:pos + c])[:, :batch] if c else jnp.zeros((0, batch), _store_dtype(d))
        pos += c
        res.append(part.reshape(tuple(s) + (batch,)).astype(d))
    return res


def _scalar_body(closed, shapes, dtypes):
    """The body's jaxpr at a block of one (``closed``: per example, ``shapes``/``dtypes`` its carry):
    one ``(1,)`` row per scalar of the carry in and out; returns it and the rows' dtypes."""
    row_dts = [_store_dtype(d) for s, d in zip(shapes, dtypes) for _ in range(int(np.prod(s)))]
    step = _row_step(closed, shapes, dtypes, 1)
    return jax.make_jaxpr(step)(*[jax.ShapeDtypeStruct((1,), d) for d in row_dts]), row_dts


def _store_dtype(d):
    return np.dtype(np.int32) if d == np.bool_ else np.dtype(d)


def _row_step(closed, shapes, dtypes, block, out_dtypes=None):
    """One iteration of the body on flat ``(block,)`` rows: the body's jaxpr evaluated lane-wise.
    ``shapes``/``dtypes``: the per-example inputs; ``out_dtypes``: the outputs' (default: ``dtypes``)."""
    counts = [int(np.prod(s)) for s in shapes]
    out_dtypes = dtypes if out_dtypes is None else out_dtypes

    def step(*vs):
        ev = _lanes.LaneEvaluator(block, rewrites=_kernel_rewrites(), packed_size=_BODY_PACKED_SIZE)
        ins, pos = [], 0
        for s, d, c in zip(shapes, dtypes, counts):
            arr = np.empty(c, object)
            for i in range(c):
                v = vs[pos + i]
                arr[i] = v.astype(jnp.bool_) if d == np.bool_ else v
            pos += c
            ins.append(arr.reshape(s))
        out = []
        for r, d in zip(ev.run_closed(closed, ins), out_dtypes, strict=True):
            for e in ev.lanes(r).reshape(-1):
                e = ev.widen(e, d)
                out.append(e.astype(_store_dtype(d)) if d == np.bool_ else e)
        return out

    return step


def _pallas_rows(step, rows, length, block, padded, interpret, num_warps):
    from jax.experimental import pallas as pl

    def kernel(*refs):
        n = len(rows)
        ins, outs = refs[:n], refs[n:]
        final = lax.fori_loop(0, length, lambda _, vs: step(*vs), [r[...] for r in ins])
        for r, v in zip(outs, final):
            r[...] = v

    spec = pl.BlockSpec((block,), lambda i: (i,))
    kwargs = {}
    if num_warps is not None and not interpret:
        from jax.experimental.pallas import triton as plgpu

        kwargs["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps)
    call = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((padded,), r.dtype) for r in rows],
        grid=(padded // block,),
        in_specs=[spec] * len(rows),
        out_specs=[spec] * len(rows),
        interpret=interpret,
        **kwargs,
    )
    return call(*rows)


def dtype_groups(dts):
    """Row indices by dtype, in first-seen order: the per-iteration rows of one dtype share one array."""
    out = {}
    for i, d in enumerate(dts):
        out.setdefault(np.dtype(d), []).append(i)
    return list(out.items())


def _c_rows(step, rows, length, block, padded, x_rows=(), y_dtypes=(), reverse=False, x_pre=None, options=None):
    """The loop as generated C (:func:`_c_library`: the body on vectors of examples, or one example at a
    time), inside a driver that runs every block's ``length`` iterations (blocks in parallel with
    OpenMP where the compiler has it), called as an XLA FFI custom call (:mod:`fccbf_jax.jaxc.ffi`,
    ``options.ffi``, :class:`FusedOptions`) or else through ``jax.pure_callback``.

    ``rows``: the carry, one ``(padded,)`` vector per scalar; ``x_rows``: the per-iteration inputs, one
    ``(length, padded)`` array per scalar; the step maps carry and input rows to carry and output
    rows (``y_dtypes``, each returned as ``(length, padded)``). ``reverse`` runs the iterations from
    the last: input and output ``t`` belong to iteration ``t`` either way, as in ``lax.scan``. The
    C loop reads and writes the per-iteration rows of one dtype as one ``(length, n_blocks, rows,
    block)`` array: what a block needs at an iteration is contiguous. ``x_pre``: ``(arrays, rows)``,
    input rows already in that form (another loop's packed outputs, the third value returned here),
    ``rows`` a list of ``(array, position, dtype)``; they are the step's first inputs, before ``x_rows``.
    Returns the carry rows, the output rows and the packed outputs."""
    pre_arrays, pre_rows = x_pre if x_pre is not None else ([], [])
    c_dts = [np.dtype(r.dtype) for r in rows]
    x_dts = [np.dtype(d) for _, _, d in pre_rows] + [np.dtype(r.dtype) for r in x_rows]
    y_dts = [np.dtype(d) for d in y_dtypes]
    layout = ([(a, pre_arrays[a].shape[2], p) for a, p, _ in pre_rows]
              + _layout(x_dts[len(pre_rows):], first=len(pre_arrays)))
    options = options or FusedOptions()
    lib = _c_library(step, c_dts, x_dts, y_dts, block, layout, options)
    nb = padded // block
    y_groups = dtype_groups(y_dts)
    x_packed = list(pre_arrays) + [
        jnp.stack([x_rows[i] for i in idx], axis=1).reshape(length, len(idx), nb, block).transpose(0, 2, 1, 3)
        for _, idx in dtype_groups(x_dts[len(pre_rows):])]
    y_types = [jax.ShapeDtypeStruct((length, nb, len(idx), block), d) for d, idx in y_groups]
    if options.ffi and jax.default_backend() == "cpu" and ffi.available():   # on XLA's buffers
        out = ffi.loop_call(lib.path, rows, x_packed, y_types, n_blocks=nb, length=length, padded=padded,
                                    reverse=reverse)
    else:
        out = jax.pure_callback(_host_loop(lib, c_dts, [a.dtype for a in x_packed], y_groups, length, nb, padded,
                                           reverse),
                                [jax.ShapeDtypeStruct((padded,), d) for d in c_dts] + y_types, *rows, *x_packed,
                                vmap_method="sequential")
    y_rows = [None] * len(y_dts)
    for packed, (_, idx) in zip(out[len(rows):], y_groups):
        flat = packed.transpose(0, 2, 1, 3).reshape(length, len(idx), padded)
        for p, i in enumerate(idx):
            y_rows[i] = flat[:, p]
    return out[:len(rows)], y_rows, list(out[len(rows):])


def _host_loop(lib, c_dts, x_dtypes, y_groups, length, nb, padded, reverse):
    """The loop as a host function of NumPy arrays, for ``jax.pure_callback``."""
    def pointers(arrays):
        return (ctypes.c_void_p * max(len(arrays), 1))(*[a.ctypes.data for a in arrays])

    def host(*arrays):
        nc = len(c_dts)
        carry = [np.array(a, dtype=d, order="C", copy=True) for a, d in zip(arrays[:nc], c_dts)]
        xs = [np.ascontiguousarray(a, dtype=d) for a, d in zip(arrays[nc:], x_dtypes)]
        ys = [np.empty((length, nb, len(idx), padded // nb), d) for d, idx in y_groups]
        rc = lib.fn(ctypes.c_int64(nb), ctypes.c_int64(length), ctypes.c_int64(padded),
                    ctypes.c_int64(1 if reverse else 0), pointers(carry), pointers(xs), pointers(ys))
        if rc != 0:
            raise RuntimeError(f"fused C loop returned {rc}")
        return carry + ys

    return host


class _CLoop:
    def __init__(self, path):
        from .codegen import load_library

        self.path = path
        self._lib = load_library(path)
        self.fn = self._lib.fccbf_fused_loop
        self.fn.restype = ctypes.c_int
        self.fn.argtypes = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 3


_C_CACHE: dict = {}
# -fno-trapping-math lets the compiler turn the body's selects into branch-free code (it changes no result:
# nothing here reads the floating-point exception flags); math stays IEEE, so the NaN checks hold
_C_FLAGS = ("-O2", "-fno-math-errno", "-fno-trapping-math")


def _env_lanes() -> int:
    text = os.environ.get("FCCBF_C_LANES", "4")
    if not text.strip().isdigit():
        raise ValidationError(f"FCCBF_C_LANES must be a non-negative integer (0: the scalar C body), got {text!r}")
    return int(text)


BACKENDS = ("c", "cuda", "pallas")


@dataclasses.dataclass(frozen=True)
class FusedOptions:
    """How a fused loop is built: frozen and hashable (what it names is part of the compiled program), passed
    to :func:`fused_loop`, :func:`fused_scan` and :func:`monte_carlo_summary` as ``options=`` (and to
    ``batch_rollout(fused_options=)``). The environment variables are only the defaults, read when an
    object is made.

    ``backend``: :func:`fused_scan`'s, ``"c"``, ``"cuda"`` (run on one H200 so far) or
    ``"pallas"``; None: :func:`default_backend`. ``block``: examples per C block or GPU program (a power of
    two; None: :data:`C_BLOCK` for C, or the power of two at or above a smaller batch; 128 on a GPU).
    ``lanes``: examples per vector in the C loop's vector form (GCC vector extensions,
    :mod:`fccbf_jax.jaxc.vector_c`; default ``$FCCBF_C_LANES`` or 4, one AVX2 register of float64); 0, or a
    count that does not divide the block, keeps the scalar C, one example per call of the body.
    ``libmvec``: whether the vector form calls glibc's vector math (``sin``, ``exp``, ``pow``, ... on four
    float64 lanes per call, within 4 ulp) where the compiler targets AVX2 and the library links, else each
    lane calls libm and the results equal the scalar C's bit for bit (default: on unless
    ``$FCCBF_LIBMVEC=0``). ``ffi``: whether XLA calls the C loop as an FFI custom call on its own buffers
    (:mod:`fccbf_jax.jaxc.ffi`, where a C++ compiler builds the handler) rather than through
    ``jax.pure_callback`` (default: on unless ``$FCCBF_C_FFI=0``)."""

    backend: str | None = None
    block: int | None = None
    lanes: int = dataclasses.field(default_factory=_env_lanes)
    libmvec: bool = dataclasses.field(default_factory=lambda: os.environ.get("FCCBF_LIBMVEC", "1") != "0")
    ffi: bool = dataclasses.field(default_factory=lambda: os.environ.get("FCCBF_C_FFI", "1") != "0")

    def __post_init__(self):
        if self.backend is not None and self.backend not in BACKENDS:
            raise ValidationError(f"backend must be one of {BACKENDS} (or None: the default), got {self.backend!r}")
        if self.block is not None and (isinstance(self.block, bool) or not isinstance(self.block, (int, np.integer))
                                       or self.block < 1 or self.block & (self.block - 1)):
            raise ValidationError(f"block must be a power of two (or None: the default), got {self.block!r}")
        if isinstance(self.lanes, bool) or not isinstance(self.lanes, (int, np.integer)) or self.lanes < 0:
            raise ValidationError(f"lanes must be an integer >= 0 (0: the scalar C body), got {self.lanes!r}")
        for name in ("libmvec", "ffi"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValidationError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    def replace(self, **changes) -> "FusedOptions":
        return dataclasses.replace(self, **changes)


def _options(options, **given) -> FusedOptions:
    """``options`` (default :class:`FusedOptions()`) with the keyword arguments a caller gave beside it
    (those not None) on top."""
    if options is None:
        options = FusedOptions()
    elif not isinstance(options, FusedOptions):
        raise ValidationError(f"options: expected a FusedOptions, got {type(options).__name__}")
    changes = {k: v for k, v in given.items() if v is not None}
    return options.replace(**changes) if changes else options


def _c_library(step, c_dts, x_dts, y_dts, block, x_layout=None, options=None):
    """The step (``step``: one example, a ``(1,)`` row per scalar) in a C driver
    ``int fccbf_fused_loop(n_blocks, length, padded, reverse, void **carry, void **xs, void **ys)``:
    ``carry[i]`` the ``(padded,)`` row of carry scalar ``i`` (updated in place), ``xs[g]`` and ``ys[g]``
    the ``(length, n_blocks, rows, block)`` inputs and outputs of dtype group ``g`` (:func:`dtype_groups`; the
    inputs where ``x_layout`` places them, if given: one ``(array, rows in it, position)`` per input row).

    Blocks run in parallel (OpenMP); within a block, each iteration runs the body on the block's
    examples ``options.lanes`` at a time (:class:`FusedOptions`), every value of the body one vector of that many examples
    (:func:`fccbf_jax.jaxc.vector_c.vector_function`), or, where the body has an operation that form
    lacks, the block is smaller than a vector, or the compiler refuses vector types, one example at a time
    through the scalar C of :func:`fccbf_jax.jaxc.codegen.c_module`. Either way the body's
    intermediates live in registers, not in memory."""
    from . import codegen

    options = options or FusedOptions()
    lanes = int(options.lanes)
    avals = [jax.ShapeDtypeStruct((1,), d) for d in c_dts + x_dts]
    closed = jax.make_jaxpr(step)(*avals)
    sources = [lambda: _c_scalar_source(closed, c_dts, x_dts, y_dts, block, x_layout)]
    if lanes > 1 and block % lanes == 0:
        sources.insert(0, lambda: _c_vector_source(closed, c_dts, x_dts, y_dts, block, lanes, x_layout))
    err = None
    attempts = [(("-march=native", "-fopenmp"), ()), (("-fopenmp",), ()), ((), ())]   # the best the compiler takes
    if options.libmvec:
        attempts.insert(0, (("-march=native", "-fopenmp", "-DFCCBF_LIBMVEC"), ("-lmvec",)))
    for make_source in sources:
        try:
            source = make_source()
        except codegen.CodegenError as exc:    # an operation the vector form lacks: the scalar C
            err = exc
            continue
        for extra, libs in attempts:
            try:
                lib = codegen.build_library(source, (*_C_FLAGS, *extra), prefix="fused", libs=libs)
                break
            except codegen.CodegenError as exc:
                err = exc
        else:
            continue
        break
    else:
        raise err
    if lib not in _C_CACHE:
        _C_CACHE[lib] = _CLoop(lib)
    return _C_CACHE[lib]


def _layout(dts, first=0):
    """Where each row lives in the per-dtype packed arrays (:func:`dtype_groups`): ``(array, rows in it, position)``,
    the arrays numbered from ``first``."""
    out = [None] * len(dts)
    for g, (_, idx) in enumerate(dtype_groups(dts)):
        for p, j in enumerate(idx):
            out[j] = (first + g, len(idx), p)
    return out


def _row_pointers(x_dts, y_dts, block, x_layout=None):
    """The C pointer expressions of each input and output row at lane ``l`` of step ``step``; ``x_layout``
    (default :func:`_layout`) places the input rows."""
    from . import codegen

    x_layout = _layout(x_dts) if x_layout is None else x_layout
    x_at = [f"(const {codegen.c_type(d)} *)xs[{a}] + (step * {n} + {p}) * {block} + l"
            for d, (a, n, p) in zip(x_dts, x_layout)]
    y_at = [f"({codegen.c_type(d)} *)ys[{a}] + (step * {n} + {p}) * {block} + l"
            for d, (a, n, p) in zip(y_dts, _layout(y_dts))]
    return x_at, y_at


def _driver(c_dts, block, inner, head="#pragma omp simd", stride=1):
    """The loop over blocks (parallel) and steps around ``inner`` (the lines of one iteration at lane ``l``
    of a block, which reads and writes the block's carry ``x{i}[block]``)."""
    from . import codegen

    ct = [codegen.c_type(d) for d in c_dts]
    lines = ["", "#include <stdint.h>", "#include <string.h>",
             "int fccbf_fused_loop(int64_t n_blocks, int64_t length, int64_t padded, int64_t reverse,",
             "                     void **carry, void **xs, void **ys) {",
             "    (void)padded; (void)xs; (void)ys;",
             "#pragma omp parallel for schedule(static)",
             "    for (int64_t b = 0; b < n_blocks; b++) {"]
    for i, t in enumerate(ct):
        lines += [f"        {t} x{i}[{block}];",
                  f"        memcpy(x{i}, ({t} *)carry[{i}] + b * {block}, sizeof x{i});"]
    lines += ["        for (int64_t s = 0; s < length; s++) {",
              "            const int64_t t = reverse ? length - 1 - s : s;",
              "            const int64_t step = t * n_blocks + b;",
              "            (void)step;",
              head,
              f"            for (int l = 0; l < {block}; {'l++' if stride == 1 else f'l += {stride}'}) {{",
              *["                " + x for x in inner],
              "            }",
              "        }"]
    lines += [f"        memcpy(({t} *)carry[{i}] + b * {block}, x{i}, sizeof x{i});" for i, t in enumerate(ct)]
    lines += ["    }", "    return 0;", "}", ""]
    return "\n".join(lines)


def _c_scalar_source(closed, c_dts, x_dts, y_dts, block, x_layout=None):
    """The driver around the scalar C body, one example per call (an ``omp simd`` loop over the block)."""
    from . import codegen

    nc, nx, ny = len(c_dts), len(x_dts), len(y_dts)
    body = codegen.c_module([(closed, "fccbf_fused_body", [f"arg_in{i}" for i in range(nc + nx)],
                              [f"arg_out{i}" for i in range(nc + ny)])],
                            header_comment="one iteration of a fused loop, one example", inline=True)
    ct = [codegen.c_type(d) for d in c_dts]
    x_at, y_at = _row_pointers(x_dts, y_dts, block, x_layout)
    args = [f"&u{i}" for i in range(nc)] + x_at + [f"&w{i}" for i in range(nc)] + y_at
    inner = ([f"{t} u{i} = x{i}[l], w{i};" for i, t in enumerate(ct)]
             + [f"fccbf_fused_body({', '.join(args)});", " ".join(f"x{i}[l] = w{i};" for i in range(nc))])
    return body + _driver(c_dts, block, inner)


def _c_vector_source(closed, c_dts, x_dts, y_dts, block, lanes, x_layout=None):
    """The driver around the vector C body: ``lanes`` examples per call, each value one vector."""
    from . import vector_c

    nc = len(c_dts)
    fn, dtypes, (in_t, out_t) = vector_c.vector_function(closed, "fccbf_fused_body", lanes)
    x_at, y_at = _row_pointers(x_dts, y_dts, block, x_layout)
    inner = [f"{t} u{i}, w{i}; memcpy(&u{i}, x{i} + l, sizeof u{i});" for i, t in enumerate(in_t[:nc])]
    inner += [f"{t} xv{j}; memcpy(&xv{j}, {p}, sizeof xv{j});" for j, (t, p) in enumerate(zip(in_t[nc:], x_at))]
    inner += [f"{t} yv{j};" for j, t in enumerate(out_t[nc:])]
    args = ([f"&u{i}" for i in range(nc)] + [f"&xv{j}" for j in range(len(x_at))]
            + [f"&w{i}" for i in range(nc)] + [f"&yv{j}" for j in range(len(y_at))])
    inner += [f"fccbf_fused_body({', '.join(args)});"]
    inner += [f"memcpy(x{i} + l, &w{i}, sizeof w{i});" for i in range(nc)]
    inner += [f"memcpy({p}, &yv{j}, sizeof yv{j});" for j, p in enumerate(y_at)]
    head = ["/* Generated by fccbf_jax.jaxc.fused from the jaxpr of one iteration; do not edit.",
            f" * One iteration of a fused loop, {lanes} examples at a time (GCC vector extensions). */",
            "#include <math.h>", "#include <stdint.h>", "#include <string.h>",
            vector_c.vector_types(lanes, dtypes)]
    return "\n".join(head) + "\n" + fn + _driver(c_dts, block, inner, head="    /* a vector of examples */",
                                                    stride=lanes)


class RolloutSummary(NamedTuple):
    """Per-example summaries of a closed loop, accumulated sample by sample."""

    peak_force: jax.Array  # max over samples of the true normal force (N)
    final_force: jax.Array  # the last sample's true normal force (N)
    status: jax.Array  # int32: the OR of every sample's status bits
    final_status: jax.Array  # int32: the last sample's status bits


def monte_carlo_summary(make_loop: Callable, batch_args: Any, steps: int, *, fused: bool = True,
                        block: int | None = None, backend: str | None = None, interpret: bool = False,
                        options: FusedOptions | None = None) -> RolloutSummary:
    """The closed loop for a batch, reduced to :class:`RolloutSummary` on the fly.

    ``make_loop(args) -> (carry0, step)`` builds one example's loop from its
    arguments (``args``: one example of ``batch_args``, whose leaves have the
    batch as their last axis); ``step(carry, k) -> (carry, record)`` is
    :func:`~fccbf_jax.sim.rollout.loop_step` with the example's plant, gains
    and belief bound. ``fused=True`` runs the batch in one Pallas kernel
    (:func:`fused_scan`); ``False`` in ``jax.vmap`` of ``lax.scan`` (the same
    numbers up to summation order: the reference); ``options``: its :class:`FusedOptions`. Returns
    batch-minor summaries ``(B,)``.
    """
    floats = [x for x in jax.tree_util.tree_leaves(batch_args) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
    dtype = jnp.result_type(*floats) if floats else jnp.result_type(float)

    def init(args):
        carry0, _ = make_loop(args)
        zero = jnp.zeros((), dtype)
        return (args, carry0, jnp.asarray(-jnp.inf, zero.dtype), zero, jnp.int32(0), jnp.int32(0), jnp.int32(0))

    def body(c):
        args, carry, peak, _, status, _, k = c
        _, step = make_loop(args)
        carry, rec = step(carry, k)
        f = rec.force_normal.astype(peak.dtype)
        return (args, carry, jnp.maximum(peak, f), f, status | rec.status, rec.status, k + 1)

    c0 = jax.vmap(init, in_axes=-1, out_axes=-1)(batch_args)
    if fused:
        c = fused_scan(body, c0, steps, block=block, backend=backend, interpret=interpret, options=options)
    else:
        c = jax.vmap(lambda c: lax.fori_loop(0, int(steps), lambda _, x: body(x), c), in_axes=-1, out_axes=-1)(c0)
    _, _, peak, last, status, final_status, _ = c
    return RolloutSummary(peak, last, status, final_status)

