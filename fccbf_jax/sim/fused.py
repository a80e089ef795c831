"""A whole batched loop as one GPU kernel (Pallas) or one generated C loop, from the per-example code.

Why: XLA compiles a step of the closed loop (the Puma 560, NDOB-FCSCC) into
about 300 fused kernels; a batched rollout launches them in turn every
sample, and every intermediate of a step makes a round trip through memory.
The arithmetic is a few thousand operations per step.

:func:`fused_scan` runs ``length`` iterations of a per-example ``body`` for a
whole batch. The body's jaxpr is evaluated lane-wise (:mod:`fccbf_jax.lanes`:
every scalar of the model one vector over a block of examples, the slices and
stacks resolved while tracing), and then

* ``backend="pallas"`` (the default on a GPU): one ``pallas_call``; each
  program of the grid takes ``block`` examples and holds their carry in
  registers for the whole loop. Nothing leaves the kernel but the final carry.
* ``backend="c"`` (the default on a CPU): the lane-wise body through the C
  generator (:mod:`fccbf_jax.deploy.codegen`; one loop over the block per
  operation, which the compiler vectorises) in a driver that runs the blocks
  in parallel (OpenMP), called through ``jax.pure_callback``. The library is
  built once (about 80 s for the closed loop) and cached by its source's hash.

One source of truth: ``body`` is the library's own per-example code
(:func:`~fccbf_jax.sim.rollout.loop_step`); :func:`monte_carlo_summary` is
the closed loop with running summaries of the force and status, the
quantities a Monte Carlo over stiffness reports.

``interpret=True`` runs the Pallas kernel with Pallas' interpreter (any
backend, slow: for tests). Both compute forward only: differentiate
:func:`~fccbf_jax.sim.rollout.rollout` with ``jax.grad`` instead.
"""

from __future__ import annotations

import ctypes
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import lanes as _lanes
from ..validation import ValidationError

__all__ = ["fused_scan", "monte_carlo_summary", "RolloutSummary"]


def _dce(closed):
    from jax._src.interpreters import partial_eval as pe

    jaxpr, _ = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars), instantiate=True)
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


def fused_scan(body: Callable, carry: Any, length: int, *, block: int | None = None, backend: str | None = None,
               interpret: bool = False, num_warps: int | None = None) -> Any:
    """``length`` iterations of ``carry = body(carry)`` for a batch, fused (module docstring).

    ``carry``: a pytree of arrays whose last axis is the batch (batch-minor,
    as :func:`fccbf_jax.lanes.batch_minor`), per-example shapes small (the
    carry lives in registers); ``body``: the per-example function, carry to
    carry of the same structure. What the body closes over must be concrete
    (NumPy or a concrete ``jax.Array``: it is folded in while tracing); pass
    anything traced through the carry. ``block``: examples per program or C
    block (a power of two; default 128 for Pallas, 64 for C). ``backend``:
    ``"pallas"`` or ``"c"`` (default: Pallas on a GPU or with ``interpret``,
    else C). Returns the final carry, batch-minor.
    """
    if backend is None:
        backend = "pallas" if jax.default_backend() == "gpu" or interpret else "c"
    if backend not in ("pallas", "c"):
        raise ValidationError(f"backend must be 'pallas' or 'c', got {backend!r}")
    if block is None:
        block = 128 if backend == "pallas" else 64
    if int(length) < 1:
        raise ValidationError(f"length must be >= 1, got {length}")
    if block < 1 or block & (block - 1):
        raise ValidationError(f"block must be a power of two, got {block}")

    leaves, tree = jax.tree_util.tree_flatten(carry)
    leaves = [jnp.asarray(x) for x in leaves]
    if not leaves:
        raise ValidationError("carry: expected at least one array")
    sizes = {x.shape[-1] if x.ndim else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValidationError(f"carry: every leaf needs the batch as its last axis (one size), got shapes "
                              f"{[x.shape for x in leaves]}")
    (batch,) = sizes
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

    # the operands: one (batch,) vector per scalar of the carry (booleans as int32)
    padded = -(-batch // block) * block
    rows = []
    for x, d in zip(leaves, dtypes):
        flat = x.reshape(-1, batch).astype(_store_dtype(d))
        if padded != batch:    # repeat the first example: no NaN from padding
            flat = jnp.concatenate([flat, jnp.broadcast_to(flat[:, :1], (flat.shape[0], padded - batch))], axis=1)
        rows.extend(flat[i] for i in range(flat.shape[0]))
    step = _row_step(closed, shapes, dtypes, block)
    if backend == "pallas":
        out_rows = _pallas_rows(step, rows, int(length), block, padded, interpret, num_warps)
    else:
        out_rows = _c_rows(step, rows, int(length), block, padded)
    res, pos = [], 0
    for s, d in zip(shapes, dtypes):
        c = int(np.prod(s))
        block_rows = jnp.stack(out_rows[pos:pos + c]) if c else jnp.zeros((0, padded), _store_dtype(d))
        pos += c
        res.append(block_rows[:, :batch].reshape(s + (batch,)).astype(d))
    return jax.tree_util.tree_unflatten(tree, res)


#: In a fused body every intermediate is lanes (a kernel has no room for large arrays, and Triton wants
#: power-of-two blocks); only one larger than this many elements per example would be kept whole.
_BODY_PACKED_SIZE = 1 << 16


def _store_dtype(d):
    return np.dtype(np.int32) if d == np.bool_ else np.dtype(d)


def _row_step(closed, shapes, dtypes, block):
    """One iteration of the body on flat ``(block,)`` rows: the body's jaxpr evaluated lane-wise."""
    counts = [int(np.prod(s)) for s in shapes]

    def step(*vs):
        ev = _lanes._Eval(block, rewrites=_kernel_rewrites(), packed_size=_BODY_PACKED_SIZE)
        ins, pos = [], 0
        for s, d, c in zip(shapes, dtypes, counts):
            arr = np.empty(c, object)
            for i in range(c):
                v = vs[pos + i]
                arr[i] = v.astype(jnp.bool_) if d == np.bool_ else v
            pos += c
            ins.append(arr.reshape(s))
        out = []
        for r, d in zip(ev.run_closed(closed, ins), dtypes):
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


def _c_rows(step, rows, length, block, padded):
    """The loop as generated C: the body's lane-wise jaxpr through :mod:`fccbf_jax.deploy.codegen`
    (each scalar operation a loop over ``block`` examples, which the compiler vectorises), inside a
    driver that runs every block's ``length`` iterations (blocks in parallel with OpenMP where the
    compiler has it), called through ``jax.pure_callback``."""
    lib = _c_library(step, [(r.dtype, ) for r in rows], block)
    dts = [np.dtype(r.dtype) for r in rows]

    def host(*arrays):
        bufs = [np.array(a, dtype=d, order="C", copy=True) for a, d in zip(arrays, dts)]
        rc = lib.fn(ctypes.c_int64(padded // block), ctypes.c_int64(length), *[b.ctypes.data for b in bufs])
        if rc != 0:
            raise RuntimeError(f"fused C loop returned {rc}")
        return bufs

    shapes = [jax.ShapeDtypeStruct((padded,), r.dtype) for r in rows]
    return jax.pure_callback(host, shapes, *rows)


class _CLoop:
    def __init__(self, path, n_rows):
        self._lib = ctypes.CDLL(str(path))
        self.fn = self._lib.fccbf_fused_loop
        self.fn.restype = ctypes.c_int
        self.fn.argtypes = [ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * n_rows


_C_CACHE: dict = {}
_C_SPLIT = 400       # lines per generated function (compile time grows superlinearly with a function's size)
_C_OPT = "-O2"


def _c_library(step, row_dtypes, block):
    from ..deploy import codegen

    avals = [jax.ShapeDtypeStruct((block,), d) for (d,) in row_dtypes]
    closed = jax.make_jaxpr(step)(*avals)
    n = len(avals)
    body = codegen.c_module([(closed, "fccbf_fused_body", [f"arg_in{i}" for i in range(n)],
                              [f"arg_out{i}" for i in range(n)])],
                            header_comment="one iteration of a fused loop, every operation over a block",
                            split=_C_SPLIT)
    ctypes_ = [codegen._ctype(np.dtype(d)) for (d,) in row_dtypes]
    row_args = ", ".join(f"{t} *row{i}" for i, t in enumerate(ctypes_))
    lines = ["", "#include <stdint.h>", "#include <stdlib.h>", "#include <string.h>",
             f"int fccbf_fused_loop(int64_t n_blocks, int64_t length, {row_args}) {{",
             "    int failed = 0;",
             "#pragma omp parallel reduction(|:failed)",
             "    {",
             "    void *ctx = malloc((size_t)fccbf_fused_body_ctx_size());",
             "    if (!ctx) failed = 1;",
             "#pragma omp for schedule(static)",
             "    for (int64_t b = 0; b < n_blocks; b++) {",
             "        if (!ctx) continue;"]
    for i, t in enumerate(ctypes_):
        lines += [f"        {t} x{i}[2][{block}];",
                  f"        memcpy(x{i}[0], row{i} + b * {block}, sizeof x{i}[0]);"]
    call = ", ".join(["ctx"] + [f"x{i}[k]" for i in range(n)] + [f"x{i}[1 - k]" for i in range(n)])
    lines += ["        int k = 0;",
              "        for (int64_t t = 0; t < length; t++) {",
              f"            failed |= fccbf_fused_body_with({call});",
              "            k = 1 - k;",
              "        }"]
    for i in range(n):
        lines.append(f"        memcpy(row{i} + b * {block}, x{i}[k], sizeof x{i}[0]);")
    lines += ["    }", "    free(ctx);", "    }", "    return failed;", "}", ""]
    source = body + "\n".join(lines)
    err = None
    for extra in (("-march=native", "-fopenmp"), ("-fopenmp",), ()):   # the best the compiler takes
        try:
            lib = codegen.build_library(source, (_C_OPT, "-fno-math-errno", *extra), prefix="fused")
            break
        except codegen.CodegenError as exc:
            err = exc
    else:
        raise err
    if lib not in _C_CACHE:
        _C_CACHE[lib] = _CLoop(lib, n)
    return _C_CACHE[lib]


class RolloutSummary(NamedTuple):
    """Per-example summaries of a closed loop, accumulated sample by sample."""

    peak_force: jax.Array  # max over samples of the true normal force (N)
    final_force: jax.Array  # the last sample's true normal force (N)
    status: jax.Array  # int32: the OR of every sample's status bits
    final_status: jax.Array  # int32: the last sample's status bits


def monte_carlo_summary(make_loop: Callable, batch_args: Any, steps: int, *, fused: bool = True,
                        block: int | None = None, backend: str | None = None, interpret: bool = False
                        ) -> RolloutSummary:
    """The closed loop for a batch, reduced to :class:`RolloutSummary` on the fly.

    ``make_loop(args) -> (carry0, step)`` builds one example's loop from its
    arguments (``args``: one example of ``batch_args``, whose leaves have the
    batch as their last axis); ``step(carry, k) -> (carry, record)`` is
    :func:`~fccbf_jax.sim.rollout.loop_step` with the example's plant, gains
    and belief bound. ``fused=True`` runs the batch in one Pallas kernel
    (:func:`fused_scan`); ``False`` in ``jax.vmap`` of ``lax.scan`` (the same
    numbers up to summation order: the reference). Returns batch-minor
    summaries ``(B,)``.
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
        c = fused_scan(body, c0, steps, block=block, backend=backend, interpret=interpret)
    else:
        c = jax.vmap(lambda c: lax.fori_loop(0, int(steps), lambda _, x: body(x), c), in_axes=-1, out_axes=-1)(c0)
    _, _, peak, last, status, final_status, _ = c
    return RolloutSummary(peak, last, status, final_status)

