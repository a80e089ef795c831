"""The fused C loop's vector form (GCC vector extensions, fccbf_jax.jaxc.vector_c) against its scalar form
and against jax.vmap of the same body."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from fccbf_jax.jaxc import codegen, vector_c
from fccbf_jax.jaxc import fused
from fccbf_jax.jaxc.fused import fused_scan


def _mixed(c):
    """A body with every kind of operation the vector form translates: NaN-propagating max/min, an integer
    case index, negative integer powers, libm calls, float32 and int32 beside float64, booleans."""
    x, f, n, flag = c
    z = jnp.where(n % 5 == 0, jnp.nan, x[1])                # a NaN in some lanes at some steps
    hi, lo = jnp.maximum(x[0], z), jnp.minimum(z, x[0])
    hi, lo = jnp.where(jnp.isnan(hi), -0.5, hi), jnp.where(jnp.isnan(lo), 0.5, lo)
    k = lax.select_n(n % 3, jnp.sin(x[0]), jnp.cos(x[1]), jnp.tanh(hi))
    u = (1.5 + jnp.abs(x[0])) ** -2
    v = (jnp.arctan2(lo, 1.0 + x[1] ** 2) + jnp.log1p(jnp.abs(hi)) + jnp.sqrt(jnp.abs(lo))
         + jnp.exp(-x[0] ** 2) + jnp.fmod(x[1], 0.7))
    w = jnp.power(1.0 + jnp.abs(x[1]), 0.3)
    x = jnp.stack([0.9 * k + 0.1 * u, 0.5 * v - 0.3 * w + 0.01 * (x[0] * 3).astype(jnp.int32)])
    f = f * jnp.float32(0.9) + jnp.float32(0.1) * jnp.cos(f) + x[0].astype(jnp.float32) * jnp.float32(0.01)
    flag = (flag ^ (x[0] > f.astype(x.dtype))) | ~(jnp.abs(n - 7) > 3)
    n = n + 1 + flag.astype(jnp.int32)
    return x, f, n, flag


def _case(batch=12):
    rng = np.random.default_rng(0)
    return (jnp.asarray(rng.uniform(-1.0, 1.0, (2, batch))), jnp.asarray(rng.uniform(-1, 1, batch), jnp.float32),
            jnp.asarray(rng.integers(0, 9, batch), jnp.int32), jnp.asarray(rng.uniform(size=batch) > 0.5))


@pytest.fixture
def count_vector(monkeypatch):
    """Counts the vector form's translations: (built, refused)."""
    calls = {"ok": 0, "refused": 0}
    orig = vector_c.vector_function

    def counted(*args, **kwargs):
        try:
            out = orig(*args, **kwargs)
        except codegen.CodegenError:
            calls["refused"] += 1
            raise
        calls["ok"] += 1
        return out

    monkeypatch.setattr(vector_c, "vector_function", counted)
    return calls


def test_vector_body_equals_the_scalar_body_and_matches_vmap(monkeypatch, count_vector):
    carry, length = _case(), 30
    want = jax.vmap(lambda c: lax.fori_loop(0, length, lambda _, v: _mixed(v), c), in_axes=-1, out_axes=-1)(carry)
    runs = {}
    for name, lanes, mvec in (("vector", 4, False), ("libmvec", 4, True), ("scalar", 0, False)):
        opts = fused.FusedOptions(lanes=lanes, libmvec=mvec)
        runs[name] = fused_scan(_mixed, carry, length, block=8, backend="c", options=opts)
    assert count_vector == {"ok": 2, "refused": 0}             # the vector form ran twice, not the fallback
    assert np.any(np.asarray(want[3])) and not np.all(np.asarray(want[3]))
    for g, m, s, w in zip(runs["vector"], runs["libmvec"], runs["scalar"], want, strict=True):
        g, m, s, w = np.asarray(g), np.asarray(m), np.asarray(s), np.asarray(w)
        assert g.dtype == m.dtype == w.dtype and g.shape == m.shape == w.shape
        np.testing.assert_array_equal(g, s)        # libm lane by lane: the scalar C's operations, in its order
        if np.issubdtype(g.dtype, np.floating):
            tol = 1e-5 if g.dtype == np.float32 else 1e-12
            np.testing.assert_allclose(g, w, rtol=tol, atol=tol)
            np.testing.assert_allclose(m, w, rtol=tol, atol=tol)     # libmvec: within a few ulp per call
        else:
            np.testing.assert_array_equal(g, w)
            np.testing.assert_array_equal(m, w)


def test_a_body_the_vector_form_lacks_runs_as_scalar_c(monkeypatch, count_vector):
    x = jnp.linspace(-3.0, 3.0, 8)
    got = fused_scan(lambda v: lax.clamp(-1.0, v * 1.5, 2.0), x, 3, block=4, backend="c",
                     options=fused.FusedOptions(lanes=4))
    assert count_vector == {"ok": 0, "refused": 1}
    want = x
    for _ in range(3):
        want = jnp.clip(want * 1.5, -1.0, 2.0)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_vector_function_names_what_it_cannot_translate():
    with pytest.raises(codegen.CodegenError, match=r"shape \(3,\)"):
        vector_c.vector_function(jax.make_jaxpr(lambda v: v * 2)(jnp.ones(3)), "f", 4)
    with pytest.raises(codegen.CodegenError, match="'clamp'"):
        vector_c.vector_function(jax.make_jaxpr(lambda v: lax.clamp(0.0, v, 1.0))(jnp.ones(())), "f", 4)
    src, dtypes, (ins, outs) = vector_c.vector_function(
        jax.make_jaxpr(lambda v, b: (jnp.where(b, v, -v), v > 0))(jnp.ones(()), jnp.ones((), bool)), "f", 4)
    assert ins == ["fv_float64", vector_c.MASK] and outs == ["fv_float64", vector_c.MASK]
    assert "static inline __attribute__((always_inline)) void f(" in src
