"""The C generator (fccbf_jax.jaxc.codegen) against XLA on the primitives the controller step uses."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fccbf_jax.jaxc.codegen import CFunction, CodegenError, jaxpr_to_c

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                                reason="no C compiler")


def _many(x, m, i):
    """Touches every primitive family of the step: layout, reductions, indexing, control, eigh, NaN rules."""
    s = m + m.T
    parts = [
        jnp.sin(x) * jnp.cos(x[::-1]) + x ** 3 - jnp.sqrt(jnp.abs(x) + 1.0) + 1.0 / (x ** 2 + 1.0),
        m @ x, jnp.sum(m * x[None, :], axis=1), jnp.diagonal(m), jnp.cumsum(x), jnp.max(m, axis=0),
        jnp.min(m, axis=1), jnp.concatenate([x[:2], x[3:]]), jnp.stack([x[0], x[5]]),
        jnp.pad(x, (1, 2), constant_values=0.5), m.T.reshape(-1)[::7], x.at[i].set(5.0), x.at[i].add(2.0),
        jnp.where(x > 0, x, -2.0 * x), jnp.clip(x, -0.3, 0.4), jnp.arctan2(x, x[::-1] + 0.1),
        jnp.exp(-x ** 2), jnp.log1p(jnp.abs(x)), jnp.linalg.eigvalsh(s),
        jax.lax.cond(i > 2, lambda v: v * 2.0, lambda v: v - 1.0, x),
        jnp.maximum(jnp.where(x > 0.9, jnp.nan, x), 0.1), jnp.minimum(x, 0.2),
        jnp.stack([jnp.argmax(x), jnp.argmin(x), jnp.sum(jnp.isfinite(x / x[0]))]).astype(x.dtype),
        jnp.all(x > -3.0)[None].astype(x.dtype), jnp.any(x > 0.5)[None].astype(x.dtype),
        (jnp.arange(6) * i).astype(x.dtype),
        jnp.stack(jax.lax.unstack(m, axis=1)[::-1]),        # unstack (the tree arms' dynamics use it)
    ]
    return jnp.concatenate([jnp.ravel(p) for p in parts])


@pytest.fixture(scope="module")
def many_c(tmp_path_factory):
    spec = (jax.ShapeDtypeStruct((6,), jnp.float64), jax.ShapeDtypeStruct((6, 6), jnp.float64),
            jax.ShapeDtypeStruct((), jnp.int32))
    closed = jax.make_jaxpr(_many)(*spec)
    src = jaxpr_to_c(closed, "many", ("x", "m", "i"), ("out",))
    return CFunction(src, "many", 3, 1, build_dir=tmp_path_factory.mktemp("c")), jax.jit(_many)


def _c_call(fn, x, m, i, size):
    out = np.empty(size)
    fn._fn(x.ctypes.data, m.ctypes.data, np.array([i], np.int32).ctypes.data, out.ctypes.data)
    return out


@pytest.mark.parametrize("trial", range(4))
def test_generated_c_matches_xla(many_c, trial):
    fn, ref = many_c
    rng = np.random.default_rng(trial)
    x = rng.normal(0, 1, 6)
    if trial == 3:
        x[2] = 0.95           # a NaN into jnp.maximum: XLA's max propagates it, so must C's
    m = rng.normal(0, 1, (6, 6))
    i = int(rng.integers(0, 6))
    want = np.asarray(ref(x, m, np.int32(i)))
    got = _c_call(fn, x, m, i, want.size)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    ok = ~np.isnan(want)
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-12, atol=1e-12)


def test_float32_and_errors(tmp_path):
    f = lambda x: jnp.sum(jnp.sin(x) * x, axis=0)  # noqa: E731
    spec = jax.ShapeDtypeStruct((3, 4), jnp.float32)
    src = jaxpr_to_c(jax.make_jaxpr(f)(spec), "f32", ("x",), ("y",))
    assert "float" in src and "double *" not in src.split("int f32(")[1].split(")")[0]
    fn = CFunction(src, "f32", 1, 1, np.float32, build_dir=tmp_path)
    x = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    y = np.empty(4, np.float32)
    fn(x, y)
    np.testing.assert_allclose(y, np.asarray(jax.jit(f)(x)), rtol=1e-5)
    with pytest.raises(CodegenError, match="C-contiguous float32"):
        fn(x.astype(np.float64), y)
    # a while loop is a C loop (its carry permuted by the body: the results go through temporaries)
    g = lambda x: jax.lax.while_loop(lambda v: v[0][0, 0] < 3, lambda v: (v[1] + 1, v[0] + 1), (x, 2 * x))[0]  # noqa: E731
    fn = CFunction(jaxpr_to_c(jax.make_jaxpr(g)(spec), "loop", ("x",), ("y",)), "loop", 1, 1, np.float32,
                   build_dir=tmp_path)
    yl = np.empty((3, 4), np.float32)
    fn(x, yl)
    np.testing.assert_allclose(yl, np.asarray(jax.jit(g)(x)), rtol=1e-6)
    # a value made before the loop and read in its body keeps its buffer for the whole loop (a value the
    # body makes after that read once took it, and the second pass read the body's value instead)
    def h(x):
        k = jnp.sin(x) * 2.0

        def body(c):
            v, i = c
            t = v + k
            return jnp.cos(t) * 3.0 - t, i + 1
        return jax.lax.while_loop(lambda c: c[1] < 4, body, (x, 0))[0]
    fn = CFunction(jaxpr_to_c(jax.make_jaxpr(h)(spec), "reuse", ("x",), ("y",)), "reuse", 1, 1, np.float32,
                   build_dir=tmp_path)
    fn(x, yl)
    np.testing.assert_allclose(yl, np.asarray(jax.jit(h)(x)), rtol=1e-5, atol=1e-5)
    # an unknown primitive is named, not miscompiled
    srt = jax.make_jaxpr(lambda x: jnp.sort(x, axis=0))(spec)
    with pytest.raises(CodegenError, match="'sort'"):
        jaxpr_to_c(srt, "srt", ("x",), ("y",))
    with pytest.raises(CodegenError, match="building generated C failed"):
        CFunction("int broken(", "broken", 0, 0, build_dir=tmp_path)
