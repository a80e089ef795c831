"""C source of a jitted function, generated from its jaxpr: the controller step without XLA's runtime.

Why: one call of an XLA-compiled step on the CPU runs each of its fused
kernels through XLA's thunk executor, about 0.7 us apiece on the 2-core
machine of ``docs/realtime.md``; the controller step is a few hundred small
kernels, so a single call costs 10x an empty compiled call. The arithmetic is
a few thousand flops. Emitted as straight-line C (static shapes, fixed-size
local arrays, loops over them) and compiled with the system's C compiler, the
same step is one function call.

One source of truth: the C is generated from the library's own jaxpr of the
step (the one :class:`~fccbf_jax.deploy.realtime.RealtimeController`
compiles), primitive by primitive, so it cannot drift from the JAX code; a
primitive the generator does not know raises :class:`CodegenError` naming it.
It is not bit-identical to XLA's code (summation order, ``libm`` vs XLA's own
``sin``/``exp``): ``tests/test_codegen.py`` bounds the difference (1e-12).

``jaxpr_to_c(closed_jaxpr, name, arg_names, out_names)`` is the generator;
:class:`CFunction` compiles a source with ``cc`` and calls it through
``ctypes``. The generated file is C99 with ``<math.h>`` and ``<stdint.h>``
only: a C or C++ host (a robot driver's 1 kHz callback) compiles it as it is.
"""

from __future__ import annotations

import ctypes
import heapq
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np

from .kernels import KERNELS

__all__ = ["CodegenError", "jaxpr_to_c", "c_module", "c_header", "CFunction", "build_library", "C_PRIMITIVES"]


class CodegenError(ValueError):
    """A jaxpr the C generator cannot translate (the message names the primitive)."""


_CTYPE = {"float64": "double", "float32": "float", "int64": "int64_t", "int32": "int32_t", "int16": "int16_t",
          "int8": "int8_t", "uint64": "uint64_t", "uint32": "uint32_t", "uint16": "uint16_t", "uint8": "uint8_t",
          "bool": "uint8_t"}


def c_type(dtype) -> str:
    name = np.dtype(dtype).name
    if name not in _CTYPE:
        raise CodegenError(f"dtype {name} has no C type here (accepted: {sorted(_CTYPE)})")
    return _CTYPE[name]


def is_float_dtype(dtype) -> bool:
    return np.issubdtype(np.dtype(dtype), np.floating)


def c_literal(value, dtype) -> str:
    """A C expression of exactly ``value`` in ``dtype`` (hex floats: no rounding in the round trip)."""
    name = np.dtype(dtype).name
    if name == "bool":
        return "1" if bool(value) else "0"
    if is_float_dtype(dtype):
        v = float(np.asarray(value, np.float64))
        if math.isnan(v):
            text = "NAN"
        elif math.isinf(v):
            text = "INFINITY" if v > 0 else "(-INFINITY)"
        else:
            text = f"({v.hex()})"
        return f"((float){text})" if name == "float32" else text
    v = int(value)
    return f"(({c_type(dtype)}){v}LL)" if name.startswith("int") else f"(({c_type(dtype)}){v}ULL)"


def _strides(shape) -> list[int]:
    out, acc = [], 1
    for d in reversed(shape):
        out.append(acc)
        acc *= int(d)
    return list(reversed(out))


def _flat(idx, shape) -> str:
    """Row-major flat offset of the multi-index ``idx`` (C expressions) in ``shape``."""
    terms = [f"({e})*{s}" if s != 1 else f"({e})" for e, s, d in zip(idx, _strides(shape), shape) if d != 1]
    return " + ".join(terms) if terms else "0"


class _Arr:
    """A value of the jaxpr in the C function: a name (array, pointer or constant), its shape and dtype."""

    __slots__ = ("name", "shape", "dtype", "scalar", "value")

    def __init__(self, name, shape, dtype, scalar=None, value=None):
        self.name, self.shape, self.dtype = name, tuple(int(d) for d in shape), np.dtype(dtype)
        self.scalar = scalar   # a C expression when the value is a literal scalar
        self.value = value     # and that scalar's value

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def at(self, flat: str) -> str:
        if self.scalar is not None:
            return self.scalar
        return f"{self.name}[{flat}]" if self.size != 1 else f"{self.name}[0]"


UNARY_OPS = {
    "neg": "(-{a})", "sin": "sin({a})", "cos": "cos({a})", "tan": "tan({a})", "asin": "asin({a})",
    "acos": "acos({a})", "atan": "atan({a})", "sinh": "sinh({a})", "cosh": "cosh({a})", "tanh": "tanh({a})",
    "sqrt": "sqrt({a})", "rsqrt": "(1 / sqrt({a}))", "cbrt": "cbrt({a})", "exp": "exp({a})", "exp2": "exp2({a})",
    "expm1": "expm1({a})", "log": "log({a})", "log1p": "log1p({a})", "floor": "floor({a})", "ceil": "ceil({a})",
    "logistic": "(1 / (1 + exp(-({a}))))", "erf": "erf({a})", "square": "(({a}) * ({a}))",
    "is_finite": "(isfinite({a}) != 0)", "sign": "(({a}) != ({a}) ? ({a}) : (({a}) > 0) - (({a}) < 0))",
}
_FLOAT_ONLY = {"sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "sqrt", "rsqrt", "cbrt", "exp",
               "exp2", "expm1", "log", "log1p", "floor", "ceil", "logistic", "erf", "is_finite"}
BINARY_OPS = {
    "add": "({a} + {b})", "add_any": "({a} + {b})", "sub": "({a} - {b})", "mul": "({a} * {b})",
    "div": "({a} / {b})", "atan2": "atan2({a}, {b})", "pow": "pow({a}, {b})", "nextafter": "nextafter({a}, {b})",
    # XLA's max/min propagate a NaN from either side (C's fmax does not)
    "max": "(({a}) != ({a}) ? ({a}) : (({b}) != ({b}) ? ({b}) : (({a}) > ({b}) ? ({a}) : ({b}))))",
    "min": "(({a}) != ({a}) ? ({a}) : (({b}) != ({b}) ? ({b}) : (({a}) < ({b}) ? ({a}) : ({b}))))",
    "eq": "({a} == {b})", "ne": "({a} != {b})", "lt": "({a} < {b})", "le": "({a} <= {b})", "gt": "({a} > {b})",
    "ge": "({a} >= {b})", "shift_left": "({a} << {b})", "shift_right_arithmetic": "({a} >> {b})",
}
_BITWISE = {"and": ("&&", "&"), "or": ("||", "|"), "xor": ("!=", "^")}
_ALIAS = {"reshape", "squeeze", "stop_gradient", "copy", "copy_p", "reduce_precision", "optimization_barrier"}
INLINED_CALLS = {"pjit": "jaxpr", "jit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
           "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr",
           "checkpoint": "jaxpr", "remat": "jaxpr", "custom_lin": None}
_OTHER = {"broadcast_in_dim", "transpose", "slice", "concatenate", "stack", "split", "pad", "rev", "iota",
          "select_n", "convert_element_type", "integer_pow", "clamp", "reduce_sum", "reduce_max", "reduce_min",
          "reduce_prod", "reduce_and", "reduce_or", "argmax", "argmin", "cumsum", "cumprod", "cummax", "cummin",
          "gather", "scatter", "scatter-add", "scatter_add", "cond", "platform_index", "eigh", "not", "rem",
          "shift_right_logical", "dot_general", "abs", "while", "unstack"}
#: every primitive the generator translates
C_PRIMITIVES = frozenset(UNARY_OPS) | frozenset(BINARY_OPS) | frozenset(_BITWISE) | _ALIAS | frozenset(INLINED_CALLS) | _OTHER

_EIGH_HELPER = r"""
/* Eigen-decomposition of a symmetric n x n matrix (its lower triangle) by cyclic Jacobi rotations:
   vals ascending, vecs[:, k] the k-th eigenvector (row-major), as jax.lax.linalg.eigh. */
static void fccbf_eigh(int n, const double *a_in, double *vecs, double *vals) {
    double a[64 * 64];
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            a[i * n + j] = i >= j ? a_in[i * n + j] : a_in[j * n + i];
            vecs[i * n + j] = i == j;
        }
    for (int sweep = 0; sweep < 64; sweep++) {
        double off = 0, all = 0;
        for (int i = 0; i < n; i++)
            for (int j = 0; j < n; j++) {
                all += a[i * n + j] * a[i * n + j];
                if (i != j) off += a[i * n + j] * a[i * n + j];
            }
        if (!(off > 1e-30 * all)) break;    /* off-diagonal below 1e-15 of the norm: eigenvalues to rounding */
        for (int p = 0; p < n - 1; p++)
            for (int q = p + 1; q < n; q++) {
                double apq = a[p * n + q];
                if (fabs(apq) <= 1e-20 * sqrt(all)) continue;
                double theta = (a[q * n + q] - a[p * n + p]) / (2 * apq);
                double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
                double c = 1 / sqrt(t * t + 1), s = t * c;
                for (int k = 0; k < n; k++) {
                    double akp = a[k * n + p], akq = a[k * n + q];
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for (int k = 0; k < n; k++) {
                    double apk = a[p * n + k], aqk = a[q * n + k];
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for (int k = 0; k < n; k++) {
                    double vkp = vecs[k * n + p], vkq = vecs[k * n + q];
                    vecs[k * n + p] = c * vkp - s * vkq;
                    vecs[k * n + q] = s * vkp + c * vkq;
                }
            }
    }
    for (int i = 0; i < n; i++) vals[i] = a[i * n + i];
    for (int i = 1; i < n; i++)          /* insertion sort, ascending, columns along */
        for (int j = i; j > 0 && (vals[j] < vals[j - 1] || vals[j - 1] != vals[j - 1]); j--) {
            double t = vals[j]; vals[j] = vals[j - 1]; vals[j - 1] = t;
            for (int k = 0; k < n; k++) {
                double u = vecs[k * n + j]; vecs[k * n + j] = vecs[k * n + j - 1]; vecs[k * n + j - 1] = u;
            }
        }
}
"""


def walk_jaxpr(jaxpr, consts, args, literal, emit):
    """Translate ``jaxpr`` equation by equation: ``consts`` and ``args`` are the translated values of its
    constants and inputs, ``literal(value, dtype)`` translates a literal, ``emit(eqn, ins)`` an equation
    (returns its translated outputs). Returns the translated outputs of the jaxpr."""
    from jax.extend import core as jcore

    env = dict(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))

    def read(v):
        return literal(v.val, v.aval.dtype) if isinstance(v, jcore.Literal) else env[v]

    for eqn in jaxpr.eqns:
        env.update(zip(eqn.outvars, emit(eqn, [read(v) for v in eqn.invars])))
    return [read(v) for v in jaxpr.outvars]


class _Emitter:
    def __init__(self, kernels=None):
        self.kernels = KERNELS if kernels is None else kernels   # name -> hand-written C (.kernels)
        self.decls: dict[str, tuple[str, int, int]] = {}   # value name: (C type, elements, bytes each)
        self.code: list[str] = []
        self.consts: list[str] = []
        self.count = 0
        self.helpers: set[str] = set()
        self.depth = 1

    # -- values ---------------------------------------------------------------------------------------------
    def new(self, shape, dtype) -> _Arr:
        self.count += 1
        arr = _Arr(f"v{self.count}", shape, dtype)
        self.decls[arr.name] = (c_type(dtype), max(arr.size, 1), np.dtype(dtype).itemsize)
        return arr

    def const(self, value, dtype=None) -> _Arr:
        value = np.asarray(value) if dtype is None else np.asarray(value, dtype)
        if value.size == 1 and value.ndim == 0:
            return _Arr("", (), value.dtype, scalar=c_literal(value.item(), value.dtype), value=value.item())
        self.count += 1
        name = f"k{self.count}"
        body = ", ".join(c_literal(x, value.dtype) for x in value.ravel()) or "0"
        self.consts.append(f"static const {c_type(value.dtype)} {name}[{max(value.size, 1)}] = {{{body}}};")
        return _Arr(name, value.shape, value.dtype)

    def line(self, text: str):
        self.code.append("    " * self.depth + text)

    def loops(self, shape, prefix="i"):
        """Open nested loops over ``shape``; returns the index names (close with :meth:`close`)."""
        names = []
        for d, n in enumerate(shape):
            name = f"{prefix}{d}"
            if n != 1:
                self.line(f"for (int {name} = 0; {name} < {n}; {name}++) {{")
                self.depth += 1
            else:
                self.line(f"{{ const int {name} = 0; (void){name};")
                self.depth += 1
            names.append(name)
        return names

    def close(self, count):
        for _ in range(count):
            self.depth -= 1
            self.line("}")

    # -- jaxprs ---------------------------------------------------------------------------------------------
    def inline(self, jaxpr, consts, args) -> list[_Arr]:
        return walk_jaxpr(jaxpr, [c if isinstance(c, _Arr) else self.const(np.asarray(c)) for c in consts], args,
                          lambda value, dtype: self.const(np.asarray(value, dtype)), self.eqn)

    def eqn(self, eqn, ins) -> list[_Arr]:
        name = eqn.primitive.name
        p = eqn.params
        avals = [v.aval for v in eqn.outvars]
        if name in ("pjit", "jit") and p.get("name") in self.kernels:   # hand-written C for this function
            out = self.kernels[p["name"]](self, ins, avals, c_type)
            if out is not None:
                return out
        if name in INLINED_CALLS:
            key = INLINED_CALLS[name]
            sub = p.get(key) if key else None
            if sub is None:
                raise CodegenError(f"primitive {name!r}: no inner jaxpr to inline")
            if hasattr(sub, "jaxpr"):
                return self.inline(sub.jaxpr, sub.consts, ins)
            return self.inline(sub, [], ins)
        if name in _ALIAS:
            return [_Arr(a.name, av.shape, av.dtype, a.scalar, a.value) for a, av in zip(ins, avals)]
        handler = getattr(self, "p_" + name.replace("-", "_"), None)
        if name in UNARY_OPS:
            return [self.elementwise(UNARY_OPS[name], ins, avals[0], name)]
        if name in BINARY_OPS:
            return [self.elementwise(BINARY_OPS[name], ins, avals[0], name)]
        if name in _BITWISE:
            logical, bitwise = _BITWISE[name]
            op = logical if avals[0].dtype == np.bool_ else bitwise
            return [self.elementwise(f"({{a}} {op} {{b}})", ins, avals[0], name)]
        if handler is None:
            raise CodegenError(f"primitive {name!r} has no C translation (the translated ones: "
                               "fccbf_jax.jaxc.codegen.C_PRIMITIVES)")
        self.line(f"{{ /* {name} */")      # a block per equation: its temporaries stay local
        self.depth += 1
        out = handler(ins, avals, **p)
        self.depth -= 1
        self.line("}")
        return out if isinstance(out, list) else [out]

    # -- element-wise ---------------------------------------------------------------------------------------
    def _operand_access(self, a: _Arr, shape, idx) -> str:
        """``a``'s element at the output multi-index ``idx``: equal shapes share the flat index, size-1
        operands their only element, and others broadcast their size-1 (or missing leading) dimensions,
        as jax's element-wise primitives do."""
        if a.size == 1:
            return a.at("0")
        if tuple(a.shape) == tuple(shape):
            return a.at(_flat(idx, shape))
        pad = len(shape) - len(a.shape)
        if pad < 0 or any(d not in (1, n) for d, n in zip(a.shape, shape[pad:])):
            raise CodegenError(f"operand of shape {a.shape} does not broadcast to {tuple(shape)}")
        src = [("0" if d == 1 else idx[pad + k]) for k, d in enumerate(a.shape)]
        return a.at(_flat(src, a.shape))

    def elementwise(self, template, ins, aval, name) -> _Arr:
        if name in _FLOAT_ONLY and not is_float_dtype(ins[0].dtype):
            raise CodegenError(f"primitive {name!r} on {ins[0].dtype}: only floating point is translated")
        out = self.new(aval.shape, aval.dtype)
        cast = f"({c_type(aval.dtype)})"
        n = out.size
        if all(a.size == 1 or tuple(a.shape) == tuple(aval.shape) for a in ins):   # flat: one loop
            idx = "i" if n != 1 else "0"
            expr = template.format(**{"abc"[k]: a.at(idx if a.size != 1 else "0") for k, a in enumerate(ins)})
            if n == 1:
                self.line(f"{out.name}[0] = {cast}{expr};")
            else:
                self.line(f"for (int i = 0; i < {n}; i++) {out.name}[i] = {cast}{expr};")
            return out
        self.line("{")
        self.depth += 1
        idx = self.loops(aval.shape)
        expr = template.format(**{"abc"[k]: self._operand_access(a, aval.shape, idx) for k, a in enumerate(ins)})
        self.line(f"{out.name}[{_flat(idx, aval.shape)}] = {cast}{expr};")
        self.close(len(aval.shape))
        self.depth -= 1
        self.line("}")
        return out

    def p_abs(self, ins, avals):
        tpl = "fabs({a})" if is_float_dtype(avals[0].dtype) else "(({a}) < 0 ? -({a}) : ({a}))"
        return self.elementwise(tpl, ins, avals[0], "abs")

    def p_not(self, ins, avals):
        op = "!" if avals[0].dtype == np.bool_ else "~"
        return self.elementwise(f"({op}{{a}})", ins, avals[0], "not")

    def p_rem(self, ins, avals):
        tpl = "fmod({a}, {b})" if is_float_dtype(avals[0].dtype) else "({a} % {b})"
        return self.elementwise(tpl, ins, avals[0], "rem")

    def p_shift_right_logical(self, ins, avals):
        bits = np.dtype(avals[0].dtype).itemsize * 8
        return self.elementwise(f"((uint{bits}_t){{a}} >> {{b}})", ins, avals[0], "shift_right_logical")

    def p_integer_pow(self, ins, avals, y):
        (x,), aval = ins, avals[0]
        out = self.new(aval.shape, aval.dtype)
        # jax's lowering order: binary exponentiation (same roundings)
        n = out.size
        idx = "i" if n != 1 else "0"
        if n != 1:
            self.line(f"for (int i = 0; i < {n}; i++) {{")
        else:
            self.line("{")
        ct = c_type(aval.dtype)
        self.line(f"    {ct} b = {x.at(idx)}, acc = 1; int first = 1;")
        e = abs(int(y))
        steps = []
        while e > 0:
            if e & 1:
                steps.append("if (first) { acc = b; first = 0; } else acc = acc * b;")
            e >>= 1
            if e:
                steps.append("b = b * b;")
        for s in steps:
            self.line("    " + s)
        self.line(f"    {out.name}[{idx}] = {'1 / acc' if y < 0 else 'acc'};")
        self.line("}")
        return out

    def p_convert_element_type(self, ins, avals, new_dtype, **_):
        (x,), aval = ins, avals[0]
        if np.dtype(new_dtype) == x.dtype:
            return _Arr(x.name, aval.shape, aval.dtype, x.scalar, x.value)
        if np.dtype(new_dtype) == np.bool_:
            return self.elementwise("({a} != 0)", ins, aval, "convert_element_type")
        return self.elementwise("{a}", ins, aval, "convert_element_type")

    def p_select_n(self, ins, avals):
        pred, *cases = ins
        aval = avals[0]
        out = self.new(aval.shape, aval.dtype)
        idx = self.loops(aval.shape)
        acc = [self._operand_access(c, aval.shape, idx) for c in cases]

        def pick(k):
            return acc[k] if k == len(acc) - 1 else f"(fccbf_sel == {k} ? {acc[k]} : {pick(k + 1)})"

        # a name no argument takes (an argument called c once shadowed the case index here)
        self.line(f"{{ int fccbf_sel = (int){self._operand_access(pred, aval.shape, idx)}; "
                  f"{out.name}[{_flat(idx, aval.shape)}] = {pick(0)}; }}")
        self.close(len(aval.shape))
        return out

    def p_clamp(self, ins, avals):
        lo, x, hi = ins
        tpl = ("(({b}) != ({b}) ? ({b}) : (({b}) < ({a}) ? ({a}) : (({b}) > ({c}) ? ({c}) : ({b}))))")
        return self.elementwise(tpl, [lo, x, hi], avals[0], "clamp")

    def p_iota(self, ins, avals, dtype, shape, dimension, **_):
        out = self.new(shape, dtype)
        idx = self.loops(shape)
        self.line(f"{out.name}[{_flat(idx, shape)}] = ({c_type(dtype)}){idx[dimension]};")
        self.close(len(shape))
        return out

    # -- layout ---------------------------------------------------------------------------------------------
    def _copy(self, x: _Arr, shape, dtype, source) -> _Arr:
        """A new array of ``shape`` whose element at multi-index ``idx`` is ``x``'s at ``source(idx)``
        (the layout primitives: broadcast, transpose, slice, reverse, split)."""
        out = self.new(shape, dtype)
        idx = self.loops(shape)
        self.line(f"{out.name}[{_flat(idx, shape)}] = {x.at(_flat(source(idx), x.shape))};")
        self.close(len(shape))
        return out

    def p_broadcast_in_dim(self, ins, avals, shape, broadcast_dimensions, **_):
        x = ins[0]
        if x.scalar is not None:   # a literal broadcast: every element is the literal, no array
            return _Arr("", shape, avals[0].dtype, scalar=x.scalar, value=x.value)
        return self._copy(x, shape, avals[0].dtype, lambda idx: [idx[bd] if x.shape[d] != 1 else "0"
                                                                 for d, bd in enumerate(broadcast_dimensions)])

    def p_transpose(self, ins, avals, permutation):
        def source(idx):
            src = [None] * len(idx)
            for k, d in enumerate(permutation):
                src[d] = idx[k]
            return src

        return self._copy(ins[0], avals[0].shape, avals[0].dtype, source)

    def p_slice(self, ins, avals, start_indices, limit_indices, strides):
        strides = strides or (1,) * len(avals[0].shape)
        return self._copy(ins[0], avals[0].shape, avals[0].dtype,
                          lambda idx: [f"{s} + {i}*{st}" for s, i, st in zip(start_indices, idx, strides)])

    def p_rev(self, ins, avals, dimensions):
        shape = avals[0].shape
        return self._copy(ins[0], shape, avals[0].dtype,
                          lambda idx: [f"{n - 1} - {i}" if d in dimensions else i
                                       for d, (i, n) in enumerate(zip(idx, shape))])

    def _place(self, out, x, axis, offset, new_axis=False):
        idx = self.loops(x.shape, "j")
        dst = list(idx)
        if new_axis:
            dst.insert(axis, str(offset))
        else:
            dst[axis] = f"{offset} + {idx[axis]}"
        self.line(f"{out.name}[{_flat(dst, out.shape)}] = {x.at(_flat(idx, x.shape))};")
        self.close(len(x.shape))

    def p_concatenate(self, ins, avals, dimension):
        out = self.new(avals[0].shape, avals[0].dtype)
        offset = 0
        for x in ins:
            if x.size:
                self._place(out, x, dimension, offset)
            offset += x.shape[dimension]
        return out

    def p_stack(self, ins, avals, axis, **_):
        out = self.new(avals[0].shape, avals[0].dtype)
        for k, x in enumerate(ins):
            self._place(out, x, axis, k, new_axis=True)
        return out

    def p_split(self, ins, avals, sizes, axis):
        outs, offset = [], 0
        for aval, size in zip(avals, sizes):
            def source(idx, offset=offset):
                return [f"{offset} + {i}" if d == axis else i for d, i in enumerate(idx)]

            outs.append(self._copy(ins[0], aval.shape, aval.dtype, source))
            offset += size
        return outs

    def p_unstack(self, ins, avals, axis, **_):
        x = ins[0]
        return [self._copy(x, av.shape, av.dtype, lambda idx, k=k: [*idx[:axis], str(k), *idx[axis:]])
                for k, av in enumerate(avals)]

    def p_pad(self, ins, avals, padding_config):
        x, value = ins
        shape = avals[0].shape
        out = self.new(shape, avals[0].dtype)
        self.line(f"for (int i = 0; i < {max(out.size, 1)}; i++) {out.name}[i] = {value.at('0')};")
        idx = self.loops(x.shape, "j")
        dst = [f"{lo} + {i}*{interior + 1}" for (lo, _, interior), i in zip(padding_config, idx)]
        inside = " && ".join(f"({d}) >= 0 && ({d}) < {n}" for d, n in zip(dst, shape)) or "1"
        self.line(f"if ({inside}) {out.name}[{_flat(dst, shape)}] = {x.at(_flat(idx, x.shape))};")
        self.close(len(x.shape))
        return out

    # -- reductions -----------------------------------------------------------------------------------------
    def _reduce(self, x, aval, axes, init, update):
        out = self.new(aval.shape, aval.dtype)
        keep = [d for d in range(len(x.shape)) if d not in axes]
        idx = self.loops(aval.shape)
        ct = c_type(aval.dtype)
        self.line(f"{ct} acc = {init};")
        red = self.loops([x.shape[d] for d in axes], "r")
        src = [None] * len(x.shape)
        for k, d in enumerate(keep):
            src[d] = idx[k]
        for k, d in enumerate(axes):
            src[d] = red[k]
        self.line(f"{{ {ct} v = {x.at(_flat(src, x.shape))}; {update} }}")
        self.close(len(axes))
        self.line(f"{out.name}[{_flat(idx, aval.shape)}] = acc;")
        self.close(len(aval.shape))
        return out

    def p_reduce_sum(self, ins, avals, axes, **_):
        return self._reduce(ins[0], avals[0], axes, "0", "acc = acc + v;")

    def p_reduce_prod(self, ins, avals, axes, **_):
        return self._reduce(ins[0], avals[0], axes, "1", "acc = acc * v;")

    def p_reduce_max(self, ins, avals, axes, **_):
        init = "(-INFINITY)" if is_float_dtype(avals[0].dtype) else _int_bound(avals[0].dtype, "min")
        return self._reduce(ins[0], avals[0], axes, init, "if (v != v || v > acc) acc = (acc != acc) ? acc : v;")

    def p_reduce_min(self, ins, avals, axes, **_):
        init = "INFINITY" if is_float_dtype(avals[0].dtype) else _int_bound(avals[0].dtype, "max")
        return self._reduce(ins[0], avals[0], axes, init, "if (v != v || v < acc) acc = (acc != acc) ? acc : v;")

    def p_reduce_and(self, ins, avals, axes, **_):
        return self._reduce(ins[0], avals[0], axes, "1", "acc = acc && v;")

    def p_reduce_or(self, ins, avals, axes, **_):
        return self._reduce(ins[0], avals[0], axes, "0", "acc = acc || v;")

    def _arg(self, ins, avals, axes, index_dtype, better):
        x, aval = ins[0], avals[0]
        (axis,) = axes
        out = self.new(aval.shape, index_dtype)
        keep = [d for d in range(len(x.shape)) if d != axis]
        idx = self.loops(aval.shape)
        src = [None] * len(x.shape)
        for k, d in enumerate(keep):
            src[d] = idx[k]
        ct = c_type(x.dtype)
        src[axis] = "0"
        self.line(f"{ct} best = {x.at(_flat(src, x.shape))}; int bi = 0;")
        src[axis] = "r"
        self.line(f"for (int r = 1; r < {x.shape[axis]}; r++) {{ {ct} v = {x.at(_flat(src, x.shape))}; "
                  f"if (best != best) break; if (v != v || v {better} best) {{ best = v; bi = r; }} }}")
        self.line(f"{out.name}[{_flat(idx, aval.shape)}] = ({c_type(index_dtype)})bi;")
        self.close(len(aval.shape))
        return out

    def p_argmax(self, ins, avals, axes, index_dtype):
        return self._arg(ins, avals, axes, index_dtype, ">")

    def p_argmin(self, ins, avals, axes, index_dtype):
        return self._arg(ins, avals, axes, index_dtype, "<")

    def _cumulative(self, ins, avals, axis, reverse, update):
        x, aval = ins[0], avals[0]
        out = self.new(aval.shape, aval.dtype)
        other = [n if d != axis else 1 for d, n in enumerate(x.shape)]
        idx = self.loops(other)
        n = x.shape[axis]
        src = list(idx)
        src[axis] = f"{n - 1} - r" if reverse else "r"
        ct = c_type(aval.dtype)
        self.line(f"{ct} acc = 0; for (int r = 0; r < {n}; r++) {{ {ct} v = {x.at(_flat(src, x.shape))}; "
                  f"acc = (r == 0) ? v : ({update}); {out.name}[{_flat(src, x.shape)}] = acc; }}")
        self.close(len(other))
        return out

    def p_cumsum(self, ins, avals, axis, reverse):
        return self._cumulative(ins, avals, axis, reverse, "acc + v")

    def p_cumprod(self, ins, avals, axis, reverse):
        return self._cumulative(ins, avals, axis, reverse, "acc * v")

    def p_cummax(self, ins, avals, axis, reverse):
        return self._cumulative(ins, avals, axis, reverse, "(acc != acc || acc > v) ? acc : v")

    def p_cummin(self, ins, avals, axis, reverse):
        return self._cumulative(ins, avals, axis, reverse, "(acc != acc || acc < v) ? acc : v")

    def p_dot_general(self, ins, avals, dimension_numbers, **_):
        (lc, rc), (lb, rb) = dimension_numbers
        a, b = ins
        aval = avals[0]
        out = self.new(aval.shape, aval.dtype)
        a_free = [d for d in range(len(a.shape)) if d not in lc and d not in lb]
        b_free = [d for d in range(len(b.shape)) if d not in rc and d not in rb]
        idx = self.loops(aval.shape)
        red = self.loops([a.shape[d] for d in lc], "r")
        sa, sb = [None] * len(a.shape), [None] * len(b.shape)
        k = 0
        for da, db in zip(lb, rb):
            sa[da] = sb[db] = idx[k]
            k += 1
        for d in a_free:
            sa[d] = idx[k]
            k += 1
        for d in b_free:
            sb[d] = idx[k]
            k += 1
        for j, (da, db) in enumerate(zip(lc, rc)):
            sa[da] = sb[db] = red[j]
        # the accumulator lives in the output element: zero it before the first product
        first = " && ".join(f"{r} == 0" for r in red) or "1"
        o = f"{out.name}[{_flat(idx, aval.shape)}]"
        self.line(f"if ({first}) {o} = 0; {o} += {a.at(_flat(sa, a.shape))} * {b.at(_flat(sb, b.shape))};")
        self.close(len(lc))
        self.close(len(aval.shape))
        return out

    # -- indexing -------------------------------------------------------------------------------------------
    @staticmethod
    def _point_form(operand_rank, collapsed, index_map, batching, what):
        if tuple(collapsed) != tuple(range(operand_rank)) or tuple(index_map) != tuple(range(operand_rank)) or batching:
            raise CodegenError(f"{what}: only point {what}s (every operand dimension indexed, no windows) "
                               "are translated")

    def _point_coords(self, ind, idx, lead_shape, operand_shape, clamp: bool):
        """Open a block with ``c[k]``, the operand coordinates that ``ind`` holds at the loop index ``idx``
        (``ind`` of shape ``lead_shape + (k,)``), and ``ok``: each coordinate clamped into the operand
        (``clamp``) or, out of range, ``ok = 0`` (the caller drops or fills that element)."""
        k = len(operand_shape)
        coords = [f"(int64_t){ind.at(_flat(list(idx) + [str(d)], tuple(lead_shape) + (k,)))}" for d in range(k)]
        self.line("{ int64_t c[%d] = {%s}; int ok = 1;" % (k, ", ".join(coords)))
        for d, n in enumerate(operand_shape):
            if clamp:
                self.line(f"  if (c[{d}] < 0) c[{d}] = 0; if (c[{d}] > {n - 1}) c[{d}] = {n - 1};")
            else:
                self.line(f"  if (c[{d}] < 0 || c[{d}] >= {n}) ok = 0;")

    def p_gather(self, ins, avals, dimension_numbers, slice_sizes, mode, fill_value=None, **_):
        x, ind = ins
        dn = dimension_numbers
        if dn.offset_dims or any(s != 1 for s in slice_sizes):
            raise CodegenError("gather: only point gathers (slice sizes 1, no offset dims) are translated")
        self._point_form(len(x.shape), dn.collapsed_slice_dims, dn.start_index_map, dn.operand_batching_dims, "gather")
        aval = avals[0]
        out = self.new(aval.shape, aval.dtype)
        idx = self.loops(aval.shape)
        k = len(x.shape)
        fill = "FILL_OR_DROP" in str(mode)
        self._point_coords(ind, idx, aval.shape, x.shape, clamp=not fill)
        fv = c_literal(fill_value if fill_value is not None else (np.nan if is_float_dtype(aval.dtype) else 0), aval.dtype)
        src = _flat([f"c[{d}]" for d in range(k)], x.shape)
        self.line(f"  {out.name}[{_flat(idx, aval.shape)}] = ok ? {x.at(src)} : {fv}; }}")
        self.close(len(aval.shape))
        return out

    def _scatter(self, ins, avals, dimension_numbers, mode, add):
        x, ind, upd = ins
        dn = dimension_numbers
        if dn.update_window_dims:
            raise CodegenError("scatter: only point scatters (no window dims) are translated")
        self._point_form(len(x.shape), dn.inserted_window_dims, dn.scatter_dims_to_operand_dims,
                         dn.operand_batching_dims, "scatter")
        aval = avals[0]
        out = self.new(aval.shape, aval.dtype)
        self.line(f"for (int i = 0; i < {max(out.size, 1)}; i++) {out.name}[i] = {x.at('i')};")
        idx = self.loops(upd.shape, "j")
        k = len(x.shape)
        self._point_coords(ind, idx, upd.shape, x.shape, clamp="CLIP" in str(mode) or "PROMISE" in str(mode))
        dst = f"{out.name}[{_flat([f'c[{d}]' for d in range(k)], x.shape)}]"
        val = upd.at(_flat(idx, upd.shape))
        self.line(f"  if (ok) {dst} = {dst + ' + ' if add else ''}{val}; }}")
        self.close(len(upd.shape))
        return out

    def p_scatter(self, ins, avals, dimension_numbers, mode, **_):
        return self._scatter(ins, avals, dimension_numbers, mode, add=False)

    def p_scatter_add(self, ins, avals, dimension_numbers, mode, **_):
        return self._scatter(ins, avals, dimension_numbers, mode, add=True)

    # -- control and platform -------------------------------------------------------------------------------
    def p_platform_index(self, ins, avals, platforms, **_):
        choice = None
        for k, names in enumerate(platforms):
            if names is not None and "cpu" in names:
                choice = k
                break
        if choice is None:
            choice = next((k for k, names in enumerate(platforms) if names is None), None)
        if choice is None:
            raise CodegenError(f"platform_index: no branch for the CPU among {platforms}")
        return self.const(np.asarray(choice, avals[0].dtype))

    def p_cond(self, ins, avals, branches, **_):
        index, *ops = ins
        if index.value is not None:           # decided when generating (the platform): that branch only
            br = branches[int(min(max(int(index.value), 0), len(branches) - 1))]
            return self.inline(br.jaxpr, br.consts, ops)
        outs = [self.new(av.shape, av.dtype) for av in avals]
        self.line(f"{{ int fccbf_sel = (int){index.at('0')}; if (fccbf_sel < 0) fccbf_sel = 0; "
                  f"if (fccbf_sel > {len(branches) - 1}) fccbf_sel = {len(branches) - 1};")
        for k, br in enumerate(branches):
            self.line(f"if (fccbf_sel == {k}) {{")
            self.depth += 1
            res = self.inline(br.jaxpr, br.consts, ops)
            for o, r in zip(outs, res):
                self.line(f"for (int i = 0; i < {max(o.size, 1)}; i++) {o.name}[i] = {r.at('i')};")
            self.depth -= 1
            self.line("}")
        self.line("}")
        return outs

    def p_while(self, ins, avals, cond_jaxpr, body_jaxpr, cond_nconsts, body_nconsts, **_):
        """``lax.while_loop`` as a C loop: the carry in arrays of its own, the condition and the body
        inlined inside it (the body's results go through temporaries, so a body that permutes its carry is
        translated right). The loop runs as long as the jaxpr says: bound it there (a counter in the carry)."""
        cond_consts, body_consts = ins[:cond_nconsts], ins[cond_nconsts:cond_nconsts + body_nconsts]
        init = ins[cond_nconsts + body_nconsts:]
        carry = [self.new(av.shape, av.dtype) for av in avals]
        for c, x in zip(carry, init):
            self.line(f"for (int i = 0; i < {max(c.size, 1)}; i++) {c.name}[i] = {x.at('i')};")
        self.line("for (;;) {")
        self.depth += 1
        (go,) = self.inline(cond_jaxpr.jaxpr, cond_jaxpr.consts, [*cond_consts, *carry])
        self.line(f"if (!({go.at('0')})) break;")
        res = self.inline(body_jaxpr.jaxpr, body_jaxpr.consts, [*body_consts, *carry])
        tmps = [self.new(av.shape, av.dtype) for av in avals]
        for t, r in zip(tmps, res):
            self.line(f"for (int i = 0; i < {max(t.size, 1)}; i++) {t.name}[i] = {r.at('i')};")
        for c, t in zip(carry, tmps):
            self.line(f"for (int i = 0; i < {max(c.size, 1)}; i++) {c.name}[i] = {t.name}[i];")
        self.depth -= 1
        self.line("}")
        return carry

    def p_eigh(self, ins, avals, lower=True, sort_eigenvalues=True, subset_by_index=None, **_):
        x = ins[0]
        n = x.shape[-1]
        if len(x.shape) != 2 or n > 64 or not lower or not sort_eigenvalues or subset_by_index not in (None, (0, n)):
            raise CodegenError("eigh: only one lower, sorted, full decomposition of at most 64 x 64 is translated")
        self.helpers.add(_EIGH_HELPER)
        vecs, vals = (self.new(av.shape, av.dtype) for av in avals)
        self.line(f"{{ double a[{n * n}], v[{n * n}], w[{n}];")
        self.line(f"  for (int i = 0; i < {n * n}; i++) a[i] = (double){x.at('i')};")
        self.line(f"  fccbf_eigh({n}, a, v, w);")
        self.line(f"  for (int i = 0; i < {n * n}; i++) {vecs.name}[i] = v[i];")
        self.line(f"  for (int i = 0; i < {n}; i++) {vals.name}[i] = w[i]; }}")
        return [vecs, vals]


_VALUE = re.compile(r"\bv\d+\b")


def _int_bound(dtype, which: str) -> str:
    """The least or greatest value of an integer type as a C constant expression (``-9223372036854775808``
    is the negation of a constant too large for ``long long``: the compiler warns and reads it unsigned)."""
    info = np.iinfo(dtype)
    suffix = ("ULL" if info.min == 0 else "LL") if info.bits > 32 else ("U" if info.min == 0 else "")
    if which == "max":
        return f"{info.max}{suffix}"
    return f"({info.min + 1}{suffix} - 1)" if info.min < 0 else "0"


def _loop_blocks(code: list[str]) -> list[tuple[int, int]]:
    """``(first, last)`` lines of every ``for (;;)`` block of ``code`` (a while loop's), by brace depth."""
    blocks, opened, depth = [], [], 0
    for ln, text in enumerate(code):
        if text.strip().startswith("for (;;) {"):
            opened.append((ln, depth))
        depth += text.count("{") - text.count("}")
        while opened and depth <= opened[-1][1]:
            blocks.append((opened.pop()[0], ln))
    return blocks


def _share_buffers(decls: dict, code: list[str]) -> tuple[list[str], list[str], int]:
    """Local arrays shared by values whose lives do not overlap: the declarations, the renamed code and
    the bytes of stack.

    The body is straight-line at the level of the jaxpr's equations (loops
    stay inside one equation's block, a ``cond``'s branches are exclusive), so
    a value lives from the first line that names it to the last; a buffer
    of more than one element goes back to the pool after its value's last
    line and serves the next value of the same type and size that starts
    later; a scalar keeps its own variable (the compiler holds it in a
    register).
    A ``while`` loop (:meth:`_Emitter.p_while`, a ``for (;;)`` block) runs its lines again: a value made
    before the loop and read inside it lives to the loop's end (else a value made later in the body
    could take its buffer, and the next pass would read that instead).
    Without this, every value of a step of a few thousand equations has its
    own array (120 kB for the NDOB joint step), and a call touches all of it.
    """
    first, last = {}, {}
    for ln, text in enumerate(code):
        for m in _VALUE.finditer(text):
            first.setdefault(m.group(0), ln)
            last[m.group(0)] = ln
    for start, end in _loop_blocks(code):
        for ln in range(start, end + 1):
            for m in _VALUE.finditer(code[ln]):
                if first[m.group(0)] < start:
                    last[m.group(0)] = max(last[m.group(0)], end)
    free: dict[tuple, list[int]] = {}          # (C type, elements): free buffer ids
    live: list[tuple[int, int]] = []           # (last line, buffer id), a heap
    buffers: list[tuple] = []                  # (C type, elements, bytes each)
    rename = {}
    for name in sorted(first, key=first.__getitem__):
        start = first[name]
        while live and live[0][0] < start:
            _, b = heapq.heappop(live)
            free.setdefault(buffers[b][:2], []).append(b)
        ctype, size, itemsize = decls[name]
        pool = free.get((ctype, size)) if size > 1 else None   # a scalar keeps its own (a register)
        if pool:
            b = pool.pop()
        else:
            b = len(buffers)
            buffers.append((ctype, size, itemsize))
        rename[name] = f"b{b}"
        if size > 1:
            heapq.heappush(live, (last[name], b))
    out = [_VALUE.sub(lambda m: rename[m.group(0)], text) for text in code]
    lines = [f"    {ctype} b{k}[{size}];" for k, (ctype, size, _) in enumerate(buffers)]
    return lines, out, sum(size * itemsize for _, size, itemsize in buffers)


def _split_body(closed, name, arg_names, out_names, decls, code, split):
    """``code`` cut at statement boundaries into static functions of about ``split`` lines. The buffers
    and the arguments' pointers become the fields of one context (a struct on the heap: a part sees
    every value, and a thread its own), passed to every part."""
    ctx = f"{name}_ctx"
    params = _params(closed, arg_names, out_names, qualifier="")
    fields = [f"    {d.strip()}" for d in decls] + [f"    {p};" for p in params]
    names = set(arg_names) | set(out_names)
    pattern = re.compile(r"\b(b\d+|" + "|".join(re.escape(a) for a in sorted(names, key=len, reverse=True)) + r")\b")
    code = [pattern.sub(lambda m: "fcx->" + m.group(1), text) for text in code]
    out = ["", f"struct {ctx} {{", *fields, "};"]
    parts, current, depth = [], [], 0
    for text in code:
        current.append(text)
        depth += text.count("{") - text.count("}")
        if depth == 0 and len(current) >= split:
            parts.append(current)
            current = []
    if current:
        parts.append(current)
    for k, lines in enumerate(parts):
        out += ["", f"static void {name}_part{k}(struct {ctx} *restrict fcx) {{", *lines, "}"]
    sig = ", ".join(params)
    out += ["", "/* the context's size, for the caller's allocation */",
            f"long {name}_ctx_size(void) {{ return (long)sizeof(struct {ctx}); }}",
            "", f"/* one call with the caller's context (from {name}_ctx_size bytes) */",
            f"int {name}_with(void *context, {sig}) {{", f"    struct {ctx} *fcx = (struct {ctx} *)context;"]
    out += [f"    fcx->{a} = {a};" for a in list(arg_names) + list(out_names)]
    out += [f"    {name}_part{k}(fcx);" for k in range(len(parts))]
    out += ["    return 0;", "}"]
    return out


def _params(closed_jaxpr, arg_names, out_names, qualifier="restrict ") -> list[str]:
    """The C parameters of a generated function: ``const T *q arg`` per input, ``T *q out`` per output."""
    jaxpr = closed_jaxpr.jaxpr
    return ([f"const {c_type(v.aval.dtype)} *{qualifier}{a}" for a, v in zip(arg_names, jaxpr.invars)]
            + [f"{c_type(v.aval.dtype)} *{qualifier}{o}" for o, v in zip(out_names, jaxpr.outvars)])


def _signature(closed_jaxpr, name, arg_names, out_names) -> str:
    return f"int {name}({', '.join(_params(closed_jaxpr, arg_names, out_names))})"


def c_module(functions, *, header_comment: str = "", split: int | None = None, inline: bool = False,
             device: bool = False, kernels=None) -> str:
    """C99 source of several jaxprs: ``functions`` is a list of ``(closed_jaxpr, name, arg_names, out_names)``;
    each becomes ``int name(const T *arg0, ..., T *out0, ...)`` (returns 0).

    Every argument and result is a flat row-major array of its static shape;
    constants (the robot's parameters, for instance) are embedded exactly
    (hexadecimal floats). Raises :class:`CodegenError` for a primitive or a
    form it does not translate.

    ``split``: cut each function's body into static functions of about that
    many lines, which share the values through a context the caller
    allocates: ``long name_ctx_size(void)`` and ``int name_with(void *ctx,
    ...)`` replace ``name`` (a compiler optimises tens of thousands of lines
    in one function superlinearly slowly: the batched body of
    :mod:`fccbf_jax.jaxc.fused`). One function per module in this form.

    ``inline``: each function ``static inline`` and always inlined, for a
    driver in the same source (:mod:`fccbf_jax.jaxc.fused`); not with ``split``.
    ``device``: CUDA C++ instead, every function, helper and constant
    ``static __device__`` (the functions inlined), for a kernel that includes
    the source (:mod:`fccbf_jax.jaxc.cuda`); not with ``split``.
    ``kernels``: the hand-written C to write for ``jax.jit`` functions by name (default
    :data:`fccbf_jax.jaxc.kernels.KERNELS`; ``{}`` translates every equation).
    """
    if split is not None and len(functions) != 1:
        raise CodegenError("split: one function per module")
    if split is not None and (device or inline):
        raise CodegenError("split: not for inlined or device code")
    em = _Emitter(kernels)
    bodies, docs = [], []
    for closed, name, arg_names, out_names in functions:
        jaxpr = closed.jaxpr
        if len(arg_names) != len(jaxpr.invars) or len(out_names) != len(jaxpr.outvars):
            raise CodegenError(f"{name}: {len(jaxpr.invars)} arguments and {len(jaxpr.outvars)} results, got "
                               f"names {list(arg_names)} and {list(out_names)}")
        em.decls, em.code = {}, []
        args = [_Arr(a, v.aval.shape, v.aval.dtype) for a, v in zip(arg_names, jaxpr.invars)]
        results = em.inline(jaxpr, closed.consts, args)
        for r, o, v in zip(results, out_names, jaxpr.outvars):
            em.line(f"for (int i = 0; i < {max(int(np.prod(v.aval.shape)), 1)}; i++) {o}[i] = {r.at('i')};")
        decls, code, stack_bytes = _share_buffers(em.decls, em.code)
        if split is None:
            sig = _signature(closed, name, arg_names, out_names)
            if device:
                sig = "static __device__ __forceinline__ " + sig.replace("*restrict ", "*__restrict__ ")
            elif inline:
                sig = "static inline __attribute__((always_inline)) " + sig
            bodies += ["", sig + " {", *decls, *code, "    return 0;", "}"]
        else:
            bodies += _split_body(closed, name, arg_names, out_names, decls, code, int(split))
        docs.append(f" * int {name}(...): locals about {stack_bytes} bytes of stack\n"
                    + "\n".join(f" *   {a}: {v.aval.dtype}{list(v.aval.shape)}" for a, v in zip(arg_names, jaxpr.invars))
                    + "\n" + "\n".join(f" *   {o} (out): {v.aval.dtype}{list(v.aval.shape)}"
                                       for o, v in zip(out_names, jaxpr.outvars)))
    parts = [
        "/* Generated by fccbf_jax.jaxc.codegen from the jaxprs of jitted functions; do not edit.",
        f" * {header_comment}" if header_comment else " *",
        " * Flat row-major arrays in and out; every function returns 0.",
        *docs,
        " */",
        "#include <math.h>",
        "#include <stdint.h>",
        "",
        *[_on_device(h) if device else h for h in sorted(em.helpers)],
        *[_on_device(k) if device else k for k in em.consts],
        *bodies,
        "",
    ]
    return "\n".join(parts)


def _on_device(text: str) -> str:
    """A helper function or constant of :func:`c_module` as CUDA device code."""
    return re.sub(r"^static (?=\w)", "static __device__ ", text.lstrip("\n"), flags=re.M).replace(
        "restrict ", "__restrict__ ")


def jaxpr_to_c(closed_jaxpr, name: str, arg_names, out_names, *, header_comment: str = "", kernels=None) -> str:
    """C99 source of one jaxpr as ``int name(...)``: :func:`c_module` of one function."""
    return c_module([(closed_jaxpr, name, arg_names, out_names)], header_comment=header_comment, kernels=kernels)


def c_header(functions, *, guard: str = "FCCBF_GENERATED_H", extra: str = "") -> str:
    """A C/C++ header declaring the functions of :func:`c_module` (``extern "C"`` for C++)."""
    decls = [_signature(closed, name, a, o).replace("*restrict ", "*") + ";" for closed, name, a, o in functions]
    return "\n".join([f"#ifndef {guard}", f"#define {guard}", "#include <stdint.h>", extra,
                      "#ifdef __cplusplus", 'extern "C" {', "#endif", *decls, "#ifdef __cplusplus", "}", "#endif",
                      f"#endif  /* {guard} */", ""])


def compiler_command() -> list[str]:
    """The C compiler's command: ``$CC`` (split into words, so ``CC="ccache gcc"`` works), else ``cc``,
    ``gcc`` or ``clang`` on the PATH."""
    import shlex

    env = os.environ.get("CC")
    if env:
        try:
            words = shlex.split(env)
        except ValueError as exc:
            raise CodegenError(f"CC={env!r}: not a command line ({exc})") from None
        exe = shutil.which(words[0]) if words else None
        if exe is None:
            raise CodegenError(f"CC={env!r}: {words[0] if words else 'empty'!r} is not an executable "
                               "(set CC to a C compiler, or unset it to use cc/gcc/clang)")
        return [exe, *words[1:]]
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise CodegenError("no C compiler found (set CC, or install gcc or clang)")
    return [cc]


def build_library(source: str, flags=("-O2",), *, build_dir=None, prefix: str = "generated", libs=()) -> Path:
    """``source`` compiled (C99, ``flags``) to a shared library linked with ``libs`` (``-lname``) and libm,
    once (:func:`fccbf_jax.jaxc.cache.cached_build`: the user's verified build cache). Raises
    :class:`CodegenError` with the compiler's message if it fails."""
    from .cache import cached_build

    cc = compiler_command()
    return cached_build(source, lambda src, out: [*cc, *flags, "-std=c99", "-fPIC", "-shared", "-o",
                                                  str(out), str(src), *libs, "-lm"],
                        key=" ".join((*cc[1:], *flags, *libs)), compiler=cc[0], build_dir=build_dir,
                        folder="c", prefix=prefix, what="generated C", error=CodegenError)


def load_library(path) -> ctypes.CDLL:
    """A library of :func:`build_library` loaded (``dlopen``), or a :class:`CodegenError` that says why not
    (a compiler that builds for another machine, ``CC="gcc -m32"`` say)."""
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        raise CodegenError(f"the generated library {path} cannot be loaded ({exc}); was it built for this "
                           f"machine? (CC={os.environ.get('CC', '')!r})") from None


class CFunction:
    """A generated C function compiled to a shared library and called through ``ctypes``.

    ``CFunction(source, name, n_in, n_out, dtype)``; ``build_dir`` keeps the
    library (default: a cache folder keyed by the source's hash, so a second
    build of the same source is free). Arguments are C-contiguous NumPy arrays
    of ``dtype``; call :meth:`__call__` with the inputs and preallocated
    outputs (checked), or :attr:`raw` with their addresses (no checks).
    """

    def __init__(self, source: str, name: str, n_in: int, n_out: int, dtype=np.float64, *, build_dir=None,
                 flags=("-O2",)):
        self.source, self.name, self.dtype = source, name, np.dtype(dtype)
        lib = build_library(source, flags, build_dir=build_dir)     # one library per source: its functions share it
        self.library = lib
        self._lib = load_library(lib)
        self._fn = getattr(self._lib, name)
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_void_p] * (n_in + n_out)
        self.n_in, self.n_out = n_in, n_out

    def _ptr(self, a):
        if a.dtype != self.dtype or not a.flags.c_contiguous:
            raise CodegenError(f"{self.name}: arrays must be C-contiguous {self.dtype}, got {a.dtype}")
        return a.ctypes.data

    def __call__(self, *arrays):
        if len(arrays) != self.n_in + self.n_out:
            raise CodegenError(f"{self.name}: {self.n_in} inputs and {self.n_out} outputs, got {len(arrays)} arrays")
        return self._fn(*[self._ptr(a) for a in arrays])

    @property
    def raw(self):
        """The ``ctypes`` function itself (arguments: addresses as ints)."""
        return self._fn
