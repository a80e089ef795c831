"""C of an element-wise jaxpr over several examples at once, in GCC's vector extensions.

The fused CPU loop (:mod:`fccbf_jax.jaxc.fused`) runs a body that the lane-wise
evaluation (:mod:`fccbf_jax.jaxc.lanes`) has reduced to a few thousand element-wise
operations on one scalar per example. :mod:`fccbf_jax.jaxc.codegen` writes
that body as scalar C, one example per call; gcc does not vectorise a loop of
such calls over a block's examples (docs/performance.md, "Fused batched rollouts"). Here
every value of the body is instead one vector of ``lanes`` examples
(``double __attribute__((vector_size(8 * lanes)))`` for float64), so each
operation is one vector instruction (AVX2: four float64 lanes) and the
values stay in registers.

What it translates: a jaxpr whose every value has one element (shape ``()``
or ``(1,)``), made of the arithmetic, comparison, logical, select,
conversion and ``max``/``min``/``abs`` primitives natively, and of the
element-wise primitives of :mod:`fccbf_jax.jaxc.codegen` lane by lane
(``sin``, ``sqrt``, ``atan2``, ...: the scalar C expression applied to each
lane, so its results are those of the scalar C). Anything else raises
:class:`~fccbf_jax.jaxc.codegen.CodegenError`, and the caller keeps the
scalar C.

Where the compiler targets AVX2 and ``FCCBF_LIBMVEC`` is defined, the libm
functions on four float64 lanes call glibc's vector versions (libmvec,
within 4 ulp) instead of libm once per lane.

Booleans are masks: a vector of int64, all bits set for true (what a vector
comparison gives). The generated function is
``static inline void name(const T0 *in0, ..., T *out0, ...)``, one vector per
argument and result.
"""

from __future__ import annotations

import numpy as np

from .codegen import BINARY_OPS, INLINED_CALLS, UNARY_OPS, CodegenError, c_type, is_float_dtype, c_literal, walk_jaxpr

__all__ = ["vector_function", "vector_types"]

_NATIVE_BINARY = {"add": "+", "add_any": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">="}
_LOGIC = {"and": "&", "or": "|", "xor": "^"}
_ALIAS = {"reshape", "squeeze", "stop_gradient", "copy", "copy_p", "reduce_precision", "optimization_barrier",
          "broadcast_in_dim"}
_INT_OF_WIDTH = {1: "int8_t", 2: "int16_t", 4: "int32_t", 8: "int64_t"}
MASK = "fv_mask"
# glibc's vector math (libmvec), AVX2 variants of four float64 lanes
_LIBMVEC = {n: f"_ZGVdN4v_{n}" for n in ("sin", "cos", "tan", "exp", "log", "log1p", "expm1", "tanh", "atan", "asin",
                                         "acos", "sinh", "cosh", "cbrt", "erf", "exp2")}
_LIBMVEC.update(atan2="_ZGVdN4vv_atan2", pow="_ZGVdN4vv_pow")


def _vname(dtype) -> str:
    d = np.dtype(dtype)
    return MASK if d == np.bool_ else f"fv_{d.name}"


def _ivname(dtype) -> str:
    """The vector of signed integers as wide as ``dtype``'s elements (for bit operations and masks)."""
    return f"fv_i{np.dtype(dtype).itemsize * 8}"


def vector_types(lanes: int, dtypes) -> str:
    """Typedefs of the vectors of ``lanes`` elements for ``dtypes`` (and the mask and the signed integers of
    each width they need)."""
    names = {_ivname(np.int64): ("int64_t", 8)}      # name: (C element type, bytes)
    for d in map(np.dtype, dtypes):
        if d != np.bool_:
            names[_vname(d)] = (c_type(d), d.itemsize)
            names[_ivname(d)] = (_INT_OF_WIDTH[d.itemsize], d.itemsize)
    out = [f"typedef int64_t {MASK} __attribute__((vector_size({8 * lanes})));"]
    out += [f"typedef {ct} {name} __attribute__((vector_size({size * lanes})));"
            for name, (ct, size) in sorted(names.items())]
    return "\n".join(out)


class _Val:
    __slots__ = ("expr", "dtype")

    def __init__(self, expr, dtype):
        self.expr, self.dtype = expr, np.dtype(dtype)


class _VecEmitter:
    def __init__(self, lanes):
        self.lanes = lanes
        self.code: list[str] = []
        self.helpers: dict[str, str] = {}
        self.dtypes: set = set()
        self.count = 0

    def new(self, expr, dtype) -> _Val:
        self.count += 1
        name = f"v{self.count}"
        self.dtypes.add(np.dtype(dtype))
        self.code.append(f"    const {_vname(dtype)} {name} = {expr};")
        return _Val(name, dtype)

    def const(self, value, dtype) -> _Val:
        value = np.asarray(value, dtype)
        if value.size != 1:
            raise CodegenError(f"vector C: a constant of shape {value.shape}; only single elements")
        v = value.reshape(()).item()
        self.dtypes.add(np.dtype(dtype))
        if np.dtype(dtype) == np.bool_:
            return _Val(f"(({MASK}){{}} - {1 if v else 0})", dtype)
        return _Val(f"(({_vname(dtype)}){{}} + {c_literal(v, dtype)})", dtype)

    # -- masks and conversions ------------------------------------------------------------------------------
    def mask_of(self, expr, operand_dtype) -> str:
        """A comparison of two ``operand_dtype`` vectors as a mask (int64 lanes)."""
        if np.dtype(operand_dtype) != np.bool_ and np.dtype(operand_dtype).itemsize != 8:
            return f"__builtin_convertvector({expr}, {MASK})"
        return f"({expr})"

    def mask_for(self, mask, dtype) -> str:
        """``mask`` as lanes of integers as wide as ``dtype`` (to select ``dtype`` values)."""
        if np.dtype(dtype) == np.bool_ or np.dtype(dtype).itemsize == 8:
            return mask
        return f"__builtin_convertvector({mask}, {_ivname(dtype)})"

    def select(self, mask, on_true: _Val, on_false: _Val, dtype) -> str:
        """``mask ? on_true : on_false`` lane by lane, as bit operations."""
        if np.dtype(dtype) == np.bool_:
            return f"(({mask} & {on_true.expr}) | (~{mask} & {on_false.expr}))"
        it, vt = _ivname(dtype), _vname(dtype)
        m = self.mask_for(mask, dtype)
        return f"(({vt})((({it}){on_true.expr} & {m}) | (({it}){on_false.expr} & ~{m})))"

    def lane_helper(self, name, template, arg_dtypes, out_dtype) -> str:
        """A function applying the scalar C ``template`` to each lane (``{a}``, ``{b}``: the operands)."""
        key = f"fv_{name}_{'_'.join(np.dtype(d).name for d in arg_dtypes)}"
        if key in self.helpers:
            return key
        params = ", ".join(f"{_vname(d)} {'ab'[k]}" for k, d in enumerate(arg_dtypes))
        expr = template.format(**{"ab"[k]: f"{'ab'[k]}[i]" for k in range(len(arg_dtypes))})
        vt = _vname(out_dtype)
        text = (f"static inline {vt} {key}({params}) {{\n"
                f"    {vt} r;\n"
                f"    for (int i = 0; i < {self.lanes}; i++) r[i] = ({c_type(out_dtype)}){expr};\n"
                "    return r;\n}")
        mvec = _LIBMVEC.get(name) if self.lanes == 4 and all(np.dtype(d) == np.float64 for d in
                                                             (*arg_dtypes, out_dtype)) else None
        if mvec:      # glibc's vector version where the build targets AVX2, else the loop over the lanes
            names = ", ".join("ab"[k] for k in range(len(arg_dtypes)))
            text = (f"#if defined(__AVX2__) && defined(FCCBF_LIBMVEC)\n"
                    f"extern fv_float64 {mvec}({', '.join('fv_float64' for _ in arg_dtypes)});\n"
                    f"static inline fv_float64 {key}({params}) {{ return {mvec}({names}); }}\n"
                    f"#else\n{text}\n#endif")
        self.helpers[key] = text
        return key

    # -- jaxprs ---------------------------------------------------------------------------------------------
    def inline(self, jaxpr, consts, args) -> list[_Val]:
        consts = [c if isinstance(c, _Val) else self.const(np.asarray(c), np.asarray(c).dtype) for c in consts]
        return walk_jaxpr(jaxpr, consts, args, self.const, self.checked_eqn)

    def checked_eqn(self, eqn, ins) -> list[_Val]:
        for v in list(eqn.invars) + list(eqn.outvars):
            if int(np.prod(v.aval.shape)) != 1:
                raise CodegenError(f"vector C: primitive {eqn.primitive.name!r} on shape {v.aval.shape}; "
                                   "only single elements")
        return self.eqn(eqn, ins)

    def eqn(self, eqn, ins) -> list[_Val]:
        name, p = eqn.primitive.name, eqn.params
        out_dtype = np.dtype(eqn.outvars[0].aval.dtype) if eqn.outvars else None
        if name in INLINED_CALLS:
            key = INLINED_CALLS[name]
            sub = p.get(key) if key else None
            if sub is None:
                raise CodegenError(f"vector C: primitive {name!r}: no inner jaxpr to inline")
            return self.inline(sub.jaxpr, sub.consts, ins) if hasattr(sub, "jaxpr") else self.inline(sub, [], ins)
        if name in _ALIAS:
            return [_Val(ins[0].expr, out_dtype)]
        if name in _NATIVE_BINARY:
            a, b = ins
            return [self.new(f"{a.expr} {_NATIVE_BINARY[name]} {b.expr}", out_dtype)]
        if name == "neg":
            return [self.new(f"-{ins[0].expr}", out_dtype)]
        if name in _COMPARE:
            a, b = ins
            return [self.new(self.mask_of(f"{a.expr} {_COMPARE[name]} {b.expr}", a.dtype), np.bool_)]
        if name in _LOGIC:
            a, b = ins
            return [self.new(f"{a.expr} {_LOGIC[name]} {b.expr}", out_dtype)]
        if name == "not":
            return [self.new(f"~{ins[0].expr}", out_dtype)]
        if name == "select_n":
            pred, *cases = ins
            if pred.dtype == np.bool_:
                if len(cases) == 1:
                    return [cases[0]]
                return [self.new(self.select(pred.expr, cases[1], cases[0], out_dtype), out_dtype)]
            acc = cases[-1]     # an integer case index: as the scalar C, the first case whose index matches
            for k in range(len(cases) - 2, -1, -1):
                m = self.mask_of(f"{pred.expr} == {k}", pred.dtype)
                acc = self.new(self.select(m, cases[k], acc, out_dtype), out_dtype)
            return [acc]
        if name in ("max", "min"):
            a, b = ins
            op = ">" if name == "max" else "<"
            pick = _Val(self.select(self.mask_of(f"{a.expr} {op} {b.expr}", a.dtype), a, b, out_dtype), out_dtype)
            if not is_float_dtype(out_dtype):
                return [self.new(pick.expr, out_dtype)]
            # XLA's max/min propagate a NaN from either side
            inner = _Val(self.select(self.mask_of(f"{b.expr} != {b.expr}", b.dtype), b, pick, out_dtype), out_dtype)
            return [self.new(self.select(self.mask_of(f"{a.expr} != {a.expr}", a.dtype), a, inner, out_dtype),
                             out_dtype)]
        if name == "abs":
            (a,) = ins
            if is_float_dtype(out_dtype):
                bits = out_dtype.itemsize * 8
                return [self.new(f"(({_vname(out_dtype)})(({_ivname(out_dtype)}){a.expr} & "
                                 f"(({_ivname(out_dtype)}){{}} + (int{bits}_t)((1ULL << {bits - 1}) - 1))))",
                                 out_dtype)]
            neg = _Val(f"-{a.expr}", out_dtype)
            return [self.new(self.select(self.mask_of(f"{a.expr} < 0", a.dtype), neg, a, out_dtype), out_dtype)]
        if name == "convert_element_type":
            (a,) = ins
            if a.dtype == out_dtype:
                return [a]
            if out_dtype == np.bool_:
                return [self.new(self.mask_of(f"{a.expr} != 0", a.dtype), np.bool_)]
            if a.dtype == np.bool_:       # true (all bits set) -> 1
                src = f"({a.expr} & 1)"
                if out_dtype == np.int64:
                    return [self.new(src, out_dtype)]
                return [self.new(f"__builtin_convertvector({src}, {_vname(out_dtype)})", out_dtype)]
            return [self.new(f"__builtin_convertvector({a.expr}, {_vname(out_dtype)})", out_dtype)]
        if name == "integer_pow":
            (x,), y = ins, int(p["y"])
            acc, b, e = None, x, abs(y)       # jax's lowering order: binary exponentiation (same roundings)
            while e > 0:
                if e & 1:
                    acc = b if acc is None else self.new(f"{acc.expr} * {b.expr}", out_dtype)
                e >>= 1
                if e:
                    b = self.new(f"{b.expr} * {b.expr}", out_dtype)
            acc = acc if acc is not None else self.const(1, out_dtype)
            return [self.new(f"1 / {acc.expr}", out_dtype) if y < 0 else acc]
        if name == "rem" and not is_float_dtype(out_dtype):
            a, b = ins
            return [self.new(f"{a.expr} % {b.expr}", out_dtype)]
        if name == "rem":
            return [self.new(f"{self.lane_helper(name, 'fmod({a}, {b})', [a.dtype for a in ins], out_dtype)}"
                             f"({ins[0].expr}, {ins[1].expr})", out_dtype)]
        if name in UNARY_OPS or name in BINARY_OPS:
            if any(a.dtype == np.bool_ for a in ins) or out_dtype == np.bool_:
                raise CodegenError(f"vector C: primitive {name!r} on booleans")
            template = (UNARY_OPS | BINARY_OPS)[name]
            helper = self.lane_helper(name, template, [a.dtype for a in ins], out_dtype)
            return [self.new(f"{helper}({', '.join(a.expr for a in ins)})", out_dtype)]
        raise CodegenError(f"vector C: primitive {name!r} is not translated")


def vector_function(closed, name: str, lanes: int) -> tuple[str, list, list]:
    """``static inline void name(const T *in0, ..., T *out0, ...)``: ``closed`` (every value one element)
    over ``lanes`` examples at once. Returns the source (helpers, then the function; the typedefs are
    :func:`vector_types` of the returned dtypes) and the vector type names of the inputs and outputs."""
    em = _VecEmitter(lanes)
    jaxpr = closed.jaxpr
    args = [_Val(f"(*in{i})", v.aval.dtype) for i, v in enumerate(jaxpr.invars)]
    for v in jaxpr.invars:
        em.dtypes.add(np.dtype(v.aval.dtype))
    outs = em.inline(jaxpr, closed.consts, args)
    in_types = [_vname(v.aval.dtype) for v in jaxpr.invars]
    out_types = [_vname(v.aval.dtype) for v in jaxpr.outvars]
    params = ([f"const {t} *restrict in{i}" for i, t in enumerate(in_types)]
              + [f"{t} *restrict out{i}" for i, t in enumerate(out_types)])
    lines = [*em.helpers.values(), "",
             f"static inline __attribute__((always_inline)) void {name}({', '.join(params)}) {{", *em.code]
    lines += [f"    *out{i} = {o.expr};" for i, o in enumerate(outs)]
    lines += ["}", ""]
    return "\n".join(lines), sorted(em.dtypes, key=str), (in_types, out_types)
